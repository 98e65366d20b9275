"""GPS fixes to a local ENU ``map`` frame (REP 105) and headings along a track.

Pure numpy + pymap3d so converters, evaluation and tests share one definition of "where a frame
was taken": the origin is the first valid fix unless a datum is given, x = east, y = north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d


@dataclass(frozen=True)
class Datum:
    """Origin of the local ENU frame (degrees, metres above the ellipsoid)."""

    lat: float
    lon: float
    alt: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat) and -90.0 <= self.lat <= 90.0):
            raise ValueError(f"datum latitude {self.lat!r} is not in [-90, 90]")
        if not (math.isfinite(self.lon) and -180.0 <= self.lon <= 180.0):
            raise ValueError(f"datum longitude {self.lon!r} is not in [-180, 180]")
        if not math.isfinite(self.alt):
            raise ValueError(f"datum altitude {self.alt!r} is not finite")

    @classmethod
    def parse(cls, text: str) -> Datum:
        """``"lat,lon"`` or ``"lat,lon,alt"`` as written on a command line."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) not in (2, 3):
            raise ValueError(f"datum {text!r}: expected lat,lon or lat,lon,alt")
        try:
            values = [float(p) for p in parts]
        except ValueError as exc:
            raise ValueError(f"datum {text!r}: {exc}") from None
        return cls(*values)


def valid_fix_mask(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """True where a fix is a finite, in-range coordinate (0,0 counts as a receiver drop-out)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    finite = np.isfinite(lat) & np.isfinite(lon)
    in_range = (np.abs(np.where(finite, lat, 0.0)) <= 90.0) & (np.abs(np.where(finite, lon, 0.0)) <= 180.0)
    null_island = (lat == 0.0) & (lon == 0.0)
    return finite & in_range & ~null_island


def geodetic_to_enu(
    lat: np.ndarray, lon: np.ndarray, alt: np.ndarray | float = 0.0, datum: Datum | None = None
) -> tuple[np.ndarray, Datum]:
    """Fixes (degrees) to ENU metres [N, 3] about ``datum`` (default: the first fix).

    Raises ValueError when any fix is invalid: callers filter with :func:`valid_fix_mask` first, so
    a bad row can never silently become a point near the origin.
    """
    lat = np.asarray(lat, dtype=float).ravel()
    lon = np.asarray(lon, dtype=float).ravel()
    alt_arr = np.broadcast_to(np.asarray(alt, dtype=float), lat.shape).astype(float)
    if lat.shape != lon.shape:
        raise ValueError(f"{lat.size} latitudes but {lon.size} longitudes")
    if lat.size == 0:
        raise ValueError("no GPS fixes")
    bad = ~valid_fix_mask(lat, lon) | ~np.isfinite(alt_arr)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} invalid fixes (first at index {int(np.argmax(bad))})")
    origin = datum or Datum(float(lat[0]), float(lon[0]), float(alt_arr[0]))
    east, north, up = pymap3d.geodetic2enu(lat, lon, alt_arr, origin.lat, origin.lon, origin.alt)
    return np.stack([np.asarray(east), np.asarray(north), np.asarray(up)], axis=1), origin


def path_length(points: np.ndarray) -> float:
    """Sum of the straight segments between consecutive points (metres)."""
    points = np.asarray(points, dtype=float)
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def headings_from_track(points: np.ndarray, min_step: float = 1e-3) -> np.ndarray:
    """Yaw (radians, ENU: 0 = east, counter-clockwise) of each point from its neighbours.

    The heading of a point is the direction of the next movement of at least ``min_step`` metres
    (the last point takes the previous heading), so a stationary stretch keeps the heading it had
    instead of spinning on GPS noise. A track that never moves has heading 0.
    """
    points = np.asarray(points, dtype=float)
    n = len(points)
    yaw = np.zeros(n)
    if n < 2:
        return yaw
    # Walk backwards: each point looks at the next point that is far enough away.
    next_yaw: float | None = None
    for i in range(n - 2, -1, -1):
        d = points[i + 1, :2] - points[i, :2]
        if math.hypot(d[0], d[1]) >= min_step:
            next_yaw = math.atan2(d[1], d[0])
        yaw[i] = next_yaw if next_yaw is not None else math.nan
    yaw[n - 1] = yaw[n - 2]
    # Points after the last movement have no forward look: carry the last known heading.
    known = np.isfinite(yaw)
    if not known.any():
        return np.zeros(n)
    last = yaw[np.flatnonzero(known)[-1]]
    yaw[~known] = last
    return yaw


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Rotation about +z as (x, y, z, w), the geometry_msgs order."""
    half = 0.5 * float(yaw)
    return (0.0, 0.0, math.sin(half), math.cos(half))


class Track:
    """A timed ENU track (GPS fixes) answering "where and heading which way" at any stamp.

    Between two fixes the position is interpolated linearly and the heading is the direction of
    the next movement (:func:`headings_from_track`). A stamp inside a gap between fixes longer
    than ``max_gap_ns``, or outside the track, has no pose: converters skip and count such frames
    rather than invent a position.
    """

    def __init__(self, stamps_ns: np.ndarray, points: np.ndarray, max_gap_ns: int | None = None) -> None:
        self.stamps = np.asarray(stamps_ns, dtype=np.int64)
        self.points = np.asarray(points, dtype=float)
        if self.stamps.ndim != 1 or len(self.stamps) == 0 or self.points.shape != (len(self.stamps), 3):
            raise ValueError(f"track needs N stamps and N x 3 points, got {self.stamps.shape} and {self.points.shape}")
        if np.any(np.diff(self.stamps) <= 0):
            raise ValueError("track stamps must be strictly increasing")
        self.max_gap_ns = max_gap_ns
        self.yaw = headings_from_track(self.points)

    @property
    def start_ns(self) -> int:
        return int(self.stamps[0])

    @property
    def end_ns(self) -> int:
        return int(self.stamps[-1])

    def pose(self, stamp_ns: int) -> tuple[tuple[float, float, float], float] | str:
        """(position, yaw) at ``stamp_ns``, or the reason there is none: "outside_gps" or "gps_gap"."""
        stamp = int(stamp_ns)
        if stamp < self.start_ns or stamp > self.end_ns:
            return "outside_gps"
        j = int(np.searchsorted(self.stamps, stamp, side="right")) - 1
        if j >= len(self.stamps) - 1 or self.stamps[j] == stamp:
            p = self.points[j]
            return (float(p[0]), float(p[1]), float(p[2])), float(self.yaw[j])
        t0, t1 = int(self.stamps[j]), int(self.stamps[j + 1])
        if self.max_gap_ns is not None and t1 - t0 > self.max_gap_ns:
            return "gps_gap"
        a = (stamp - t0) / (t1 - t0)
        p = self.points[j] * (1.0 - a) + self.points[j + 1] * a
        return (float(p[0]), float(p[1]), float(p[2])), float(self.yaw[j])

    def gaps(self, min_gap_ns: int) -> list[tuple[int, int]]:
        """(start stamp, length ns) of every gap between fixes longer than ``min_gap_ns``."""
        d = np.diff(self.stamps)
        return [(int(self.stamps[i]), int(d[i])) for i in np.flatnonzero(d > min_gap_ns)]
