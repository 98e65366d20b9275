"""St. Lucia (Glover et al.): ``webcam_video.avi`` at 15 fps and ``fGPS.txt``, one ``lat,lon`` per frame.

The latitude is written without its minus sign (Brisbane is at 27.5 S), so ``lat_sign="south"``
(the default) makes every latitude negative; ``"north"`` keeps the file's sign. A line that cannot
be read keeps its frame slot (the file is frame-aligned) and is bridged from its neighbours.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dmc_mapping.core.geodesy import Datum, Track, geodetic_to_enu, valid_fix_mask

FPS = 15.0
LAT_SIGNS = ("south", "north")


class StLuciaFormatError(ValueError):
    """An fGPS file that cannot be used (missing, no valid line)."""


@dataclass
class StLuciaGps:
    lat: np.ndarray            # per frame; NaN where the line was unusable
    lon: np.ndarray
    skipped: Counter[str] = field(default_factory=Counter)
    source: str = ""

    def __len__(self) -> int:
        return len(self.lat)

    @property
    def valid(self) -> np.ndarray:
        return valid_fix_mask(self.lat, self.lon)

    def track(self, start_ns: int, fps: float = FPS, datum: Datum | None = None) -> tuple[Track, Datum]:
        """Frame i at ``start_ns + i / fps``; unusable lines bridged when at most a second long."""
        keep = np.flatnonzero(self.valid)
        enu, used = geodetic_to_enu(self.lat[keep], self.lon[keep], 0.0, datum)
        stamps = start_ns + np.round(keep * (1e9 / fps)).astype(np.int64)
        return Track(stamps, enu, max_gap_ns=int(1e9)), used


def parse_fgps(text: str, lat_sign: str = "south", source: str = "<fGPS>") -> StLuciaGps:
    if lat_sign not in LAT_SIGNS:
        raise ValueError(f"lat sign {lat_sign!r} is not one of {LAT_SIGNS}")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    lat = np.full(len(lines), np.nan)
    lon = np.full(len(lines), np.nan)
    skipped: Counter[str] = Counter()
    for i, line in enumerate(lines):
        fields = [f.strip() for f in line.replace("\t", ",").replace(" ", ",").split(",") if f.strip()]
        if len(fields) != 2:
            skipped["wrong_field_count"] += 1
            continue
        try:
            la, lo = float(fields[0]), float(fields[1])
        except ValueError:
            skipped["corrupt_row"] += 1
            continue
        if lat_sign == "south":
            la = -abs(la)
        if not valid_fix_mask(np.array([la]), np.array([lo]))[0]:
            skipped["out_of_range"] += 1
            continue
        lat[i], lon[i] = la, lo
    gps = StLuciaGps(lat, lon, skipped, source)
    if not gps.valid.any():
        raise StLuciaFormatError(f"{source}: no valid lat,lon line in {len(lines)} lines")
    return gps


def read_fgps(path: Path | str, lat_sign: str = "south") -> StLuciaGps:
    path = Path(path)
    if not path.is_file():
        raise StLuciaFormatError(f"GPS file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise StLuciaFormatError(f"GPS file {path} cannot be read: {exc}") from None
    return parse_fgps(text, lat_sign, str(path))
