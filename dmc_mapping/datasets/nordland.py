"""The NRK Nordland GPS logs: ``tid,lat,lon,speed,course,alt``, one fix per second.

``tid`` is the time of day as HHMMSScc (leading zeros dropped), lat/lon are degrees × 1e5. The
published files use CR-only line endings, repeat some seconds, miss others (tunnels, receiver
drop-outs) and hold a few corrupt rows (a row of floats, a fix near 0,0). Every defect is skipped
and counted by reason, never silently turned into a position.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dmc_mapping.core.geodesy import Datum, Track, geodetic_to_enu, path_length, valid_fix_mask

HEADER = ("tid", "lat", "lon", "speed", "course", "alt")
SCALE = 1e5
DAY_S = 86_400.0
SPIKE_WINDOW = 2          # neighbours each side used by the spike filter
SPIKE_LIMIT_M = 500.0     # a fix this far from its neighbours' median is a glitch


class GpsFormatError(ValueError):
    """A GPS file that cannot be used at all (missing, wrong header, no valid fix)."""


@dataclass
class NordlandGps:
    """Valid fixes of one season's log, in time order, with what was skipped and why."""

    seconds: np.ndarray        # seconds since the first fix's midnight (day wraps unrolled)
    lat: np.ndarray            # degrees
    lon: np.ndarray
    alt: np.ndarray            # metres (the file's decimetres / 10)
    rows: int = 0              # data rows in the file
    skipped: Counter[str] = field(default_factory=Counter)
    source: str = ""

    def __len__(self) -> int:
        return len(self.seconds)

    def gaps(self, longer_than_s: float) -> list[tuple[float, float]]:
        """(time of day s, length s) of each drop-out longer than ``longer_than_s``."""
        d = np.diff(self.seconds)
        return [(float(self.seconds[i]), float(d[i])) for i in np.flatnonzero(d > longer_than_s)]

    def enu(self, datum: Datum | None = None) -> tuple[np.ndarray, Datum]:
        return geodetic_to_enu(self.lat, self.lon, 0.0, datum)

    def path_length_m(self) -> float:
        return path_length(self.enu()[0])

    def track(self, start_ns: int, max_gap_s: float, datum: Datum | None = None) -> tuple[Track, Datum]:
        """The log as a :class:`Track` with stamps ``start_ns`` + (fix time − first fix time)."""
        enu, used = self.enu(datum)
        stamps = start_ns + np.round((self.seconds - self.seconds[0]) * 1e9).astype(np.int64)
        return Track(stamps, enu, max_gap_ns=int(max_gap_s * 1e9)), used


def tid_to_seconds(tid: int) -> float:
    """HHMMSScc -> seconds of the day; ValueError when a field is out of range."""
    if tid < 0:
        raise ValueError(f"negative tid {tid}")
    hours, rest = divmod(tid, 1_000_000)
    minutes, rest = divmod(rest, 10_000)
    secs, centi = divmod(rest, 100)
    if hours > 23 or minutes > 59 or secs > 59:
        raise ValueError(f"tid {tid} is not a time of day HHMMSScc")
    return hours * 3600.0 + minutes * 60.0 + secs + centi / 100.0


def _spikes(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """True for fixes far from the median of their neighbours (isolated glitches)."""
    n = len(lat)
    if n < 3:
        return np.zeros(n, dtype=bool)
    pad = SPIKE_WINDOW
    idx = np.clip(np.arange(n)[:, None] + np.arange(-pad, pad + 1)[None, :], 0, n - 1)
    med_lat = np.median(lat[idx], axis=1)
    med_lon = np.median(lon[idx], axis=1)
    north = (lat - med_lat) * 111_320.0
    east = (lon - med_lon) * 111_320.0 * np.cos(np.radians(med_lat))
    return np.hypot(north, east) > SPIKE_LIMIT_M


def _time_spikes(seconds: np.ndarray) -> np.ndarray:
    """True for times more than an hour from their neighbours' median (a corrupt tid)."""
    n = len(seconds)
    if n < 3:
        return np.zeros(n, dtype=bool)
    idx = np.clip(np.arange(n)[:, None] + np.arange(-SPIKE_WINDOW, SPIKE_WINDOW + 1)[None, :], 0, n - 1)
    diff = np.abs(seconds - np.median(seconds[idx], axis=1))
    return np.minimum(diff, DAY_S - diff) > 3600.0


def _unwrap_midnight(seconds: np.ndarray) -> np.ndarray:
    """Add a day each time the time of day drops by more than half a day (a run past midnight)."""
    drops = np.diff(seconds, prepend=seconds[:1]) < -DAY_S / 2
    return seconds + DAY_S * np.cumsum(drops)


def parse_nordland_gps(text: str, source: str = "<gps>") -> NordlandGps:
    """Parse a season's csv (CR, LF or CRLF line endings)."""
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    header_index = next((i for i, line in enumerate(lines) if line.strip()), None)
    if header_index is None:
        raise GpsFormatError(f"{source}: empty GPS file")
    header = tuple(c.strip().lower() for c in lines[header_index].split(","))
    if header != HEADER:
        raise GpsFormatError(f"{source}: header {lines[header_index].strip()!r} is not {','.join(HEADER)}")
    skipped: Counter[str] = Counter()
    parsed: list[tuple[float, float, float, float]] = []
    rows = 0
    for line in lines[header_index + 1 :]:
        if not line.strip():
            continue
        rows += 1
        fields = line.split(",")
        if len(fields) != len(HEADER):
            skipped["wrong_field_count"] += 1
            continue
        try:
            tid, ilat, ilon = int(fields[0]), int(fields[1]), int(fields[2])
            ialt = int(fields[5]) if fields[5].strip() else 0
            t = tid_to_seconds(tid)
        except ValueError:
            skipped["corrupt_row"] += 1
            continue
        if not valid_fix_mask(np.array([ilat / SCALE]), np.array([ilon / SCALE]))[0]:
            skipped["out_of_range"] += 1
            continue
        parsed.append((t, ilat / SCALE, ilon / SCALE, ialt / 10.0))
    table = np.array(parsed, dtype=float).reshape(-1, 4)
    # Isolated glitches first (a fix near 0,0 or a wild time), so one bad row cannot make every
    # later row look like time running backwards.
    spikes = _spikes(table[:, 1], table[:, 2])
    skipped["position_spike"] += int(spikes.sum())
    table = table[~spikes]
    time_spikes = _time_spikes(table[:, 0])
    skipped["time_spike"] += int(time_spikes.sum())
    table = table[~time_spikes]
    seconds = _unwrap_midnight(table[:, 0])
    keep = np.ones(len(seconds), dtype=bool)
    last = -np.inf
    for i, t in enumerate(seconds):
        if t <= last:
            keep[i] = False
        else:
            last = t
    skipped["duplicate_or_backwards_time"] += int((~keep).sum())
    table, seconds = table[keep], seconds[keep]
    skipped = Counter({k: v for k, v in skipped.items() if v})
    gps = NordlandGps(seconds, table[:, 1], table[:, 2], table[:, 3], rows, skipped, source)
    if len(gps) < 2:
        raise GpsFormatError(f"{source}: fewer than two valid fixes in {rows} rows ({dict(gps.skipped)})")
    return gps


def read_nordland_gps(path: Path | str) -> NordlandGps:
    path = Path(path)
    if not path.is_file():
        raise GpsFormatError(f"GPS file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise GpsFormatError(f"GPS file {path} cannot be read: {exc}") from None
    return parse_nordland_gps(text, str(path))
