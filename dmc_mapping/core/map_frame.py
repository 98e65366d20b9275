"""One map frame for a fleet: where a mapper's keyframe poses go when several robots build one map.

The first robot on an empty map defines the frame: its odometry frame is the map's frame, and its
keyframes are written as they come (``FrameState.OWN``). A robot that starts in a map that already
holds keyframes has odometry with an origin of its own, so its poses mean nothing in the map until
its localizer has matched it against the map: the mapper holds its keyframes (``WAITING``, at most
``max_held``, the oldest dropped and counted) until it knows the rigid transform map <- odom.

That transform is fitted, not averaged. Each confident match gives a pair: where the robot was in
its odometry at the matched image's stamp, and where the localizer placed it in the map then
(:class:`FramePair`). A single match's map->odom takes its rotation from one keyframe's recorded
orientation (another robot's heading at that place: 0.06 rad off in a bend of the sample route), so
a mean of corrections is as far off in heading as the keyframes it averages, and a heading error
grows with every metre driven. Positions do not have that error: the heading of the transform that
carries the pairs' odometry positions onto their map positions (2-D Kabsch, :func:`fit_rigid_2d`)
is as good as the pairs' position error over their baseline. :func:`robust_fit` finds it among
wrong matches: two-pair hypotheses, the one that most pairs agree with (within ``agreement_m``),
refitted by least squares on those inliers until they stay the same.

A fit is **good enough** (:meth:`MapFrameAlignment.good_enough`) when at least ``confirmations``
pairs and two thirds of those kept are inliers, the inliers span ``travel_m`` of driving, and the
heading's standard deviation (:attr:`FrameFit.heading_stddev_rad`: the position error, from the
residuals but at least ``agreement_m / 2``, over the root sum of the inliers' squared distances from
their centroid) is within
``heading_stddev_rad``. The first such fit makes the mapper ``ALIGNED``: the held keyframes and
every later one are written through it. Later pairs **refine** it only when a refit of every pair
kept is good enough, has more inliers (new evidence) and agrees with the current fit (no inlier's
position moves by more than ``agreement_m``); otherwise the frame stays as it is and a refit that
disagrees is counted (``refinements_refused``). The fit is over every pair kept (``MAX_PAIRS``),
not a sliding window, so it settles instead of walking.

Why over distance driven: a localizer that keeps matching one keyframe while the robot drives on
(past the end of the map, say) gives map positions that stay put while the odometry moves: no rigid
transform carries more than a couple of metres of such driving onto one point, so over ``travel_m``
those pairs never reach two thirds. A robot that does not drive ``travel_m`` in the map never aligns.

A match against one of this robot's own keyframes (``wrote``) is not a pair: that keyframe's map
position came from this fit, so it would only feed the estimate back to itself (and the lag of a
match at the frontier of a growing map would walk it). Odometry that restarts (its path length goes
back) drops the pairs and the fit: the robot waits again.

A robot that never localizes never writes: its keyframes stay held (the newest ``max_held``), are
counted, and are dropped when it stops; nothing in another frame enters the shared map.
"""

from __future__ import annotations

import math
import random
from collections import Counter, OrderedDict, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Generic, TypeVar

import numpy as np

from dmc_mapping.core.rigid_transform import RigidTransform
from dmc_mapping.core.trajectory import Vector3

Held = TypeVar("Held")

DEFAULT_CONFIRMATIONS = 3
DEFAULT_AGREEMENT_M = 1.0
DEFAULT_TRAVEL_M = 10.0
DEFAULT_HEADING_STDDEV_RAD = 0.025
DEFAULT_MAX_HELD = 200
#: the share of the pairs kept that must be inliers of a fit
INLIER_SHARE = 2.0 / 3.0
#: pairs kept at most (the oldest let go): at a confident match per 1.5 m keyframe, 1.5 km of driving
MAX_PAIRS = 1000
#: two-pair hypotheses tried at most by robust_fit (all of them below this)
MAX_HYPOTHESES = 300
#: least-squares refits on the inliers at most, until the inliers stay the same
_REFITS = 10


class FrameState(StrEnum):
    OWN = "own"  # this robot's odometry is the map frame (the first robot, or a single-robot map)
    WAITING = "waiting"  # the map has a frame of its own; keyframes are held until the fit is good enough
    ALIGNED = "aligned"  # keyframes are written through the fitted map <- odom


@dataclass(frozen=True)
class FramePair:
    """One confident match: the robot's position in its odometry and in the map at the matched
    image's stamp, and its odometry path length then."""

    odom: Vector3
    map: Vector3
    travelled_m: float


@dataclass(frozen=True)
class FrameFit:
    """A fitted map <- odom (a heading and a translation) and what it rests on."""

    yaw: float  # radians: the odometry frame's heading in the map frame
    translation: Vector3  # the odometry frame's origin in the map frame (z: the inliers' mean height offset)
    pairs: int  # pairs kept when it was fitted
    inliers: int  # of them within agreement_m of it
    residual_m: float  # RMS distance of the inliers' map positions from their fitted odometry positions
    baseline_m: float  # the length of the inliers' odometry positions along their main direction
    travel_m: float  # odometry path length between the first and the last inlier
    heading_stddev_rad: float  # the heading's standard deviation (the module docstring)
    odom_points: np.ndarray = field(repr=False, compare=False)  # the inliers' odometry x-y, (n, 2)

    @property
    def transform(self) -> RigidTransform:
        return RigidTransform(self.translation, yaw_rotation(self.yaw))

    def place(self, odom: np.ndarray) -> np.ndarray:
        """Odometry x-y points (n, 2) in the map frame."""
        return odom @ _rotation(self.yaw).T + np.array(self.translation[:2])


def _extent(points: np.ndarray) -> float:
    """How far points (n, 2) reach along their main direction (the centred points' first principal axis)."""
    centred = points - points.mean(axis=0)
    axis = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    along = centred @ axis
    return float(along.max() - along.min())


def yaw_rotation(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def fit_rigid_2d(odom: np.ndarray, map_: np.ndarray) -> tuple[float, np.ndarray]:
    """The heading and x-y translation that carry ``odom`` (n, 2) onto ``map_`` (n, 2) with the least
    squared error (2-D Kabsch: the rotation from the centred points' cross-covariance)."""
    odom_centre, map_centre = odom.mean(axis=0), map_.mean(axis=0)
    a, b = odom - odom_centre, map_ - map_centre
    yaw = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    return yaw, map_centre - _rotation(yaw) @ odom_centre


def _rotation(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _residuals(yaw: np.ndarray, translation: np.ndarray, odom: np.ndarray, map_: np.ndarray) -> np.ndarray:
    """Distances (h, n) of the map points from the odometry points carried by each of h hypotheses."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * odom[None, :, 0] - s * odom[None, :, 1] + translation[:, 0:1] - map_[None, :, 0]
    y = s * odom[None, :, 0] + c * odom[None, :, 1] + translation[:, 1:2] - map_[None, :, 1]
    return np.hypot(x, y)


def robust_fit(odom: np.ndarray, map_: np.ndarray, inlier_m: float,
               start: tuple[float, np.ndarray] | None = None) -> tuple[float, np.ndarray, np.ndarray]:  # fmt: skip
    """The rigid 2-D fit most pairs agree with, and its inliers (a boolean mask): RANSAC over
    two-pair hypotheses (every pair of pairs, or ``MAX_HYPOTHESES`` drawn with a seed: the same pairs
    give the same fit), plus ``start`` (the current fit) when given; the hypothesis with most pairs
    within ``inlier_m`` (the smaller sum of squared residuals among those) is refitted by least
    squares on its inliers until they stay the same."""
    n = len(odom)
    if n < 2:
        raise ValueError("a rigid fit needs two pairs at least")
    combinations = n * (n - 1) // 2
    if combinations <= MAX_HYPOTHESES:
        first, second = np.triu_indices(n, k=1)
    else:
        draw = random.Random(n)
        chosen = [draw.sample(range(n), 2) for _ in range(MAX_HYPOTHESES)]
        first, second = np.array([c[0] for c in chosen]), np.array([c[1] for c in chosen])
    odom_step, map_step = odom[second] - odom[first], map_[second] - map_[first]
    yaws = np.arctan2(map_step[:, 1], map_step[:, 0]) - np.arctan2(odom_step[:, 1], odom_step[:, 0])
    c, s = np.cos(yaws), np.sin(yaws)
    midpoint_odom, midpoint_map = (odom[first] + odom[second]) / 2, (map_[first] + map_[second]) / 2
    translations = midpoint_map - np.stack([c * midpoint_odom[:, 0] - s * midpoint_odom[:, 1],
                                            s * midpoint_odom[:, 0] + c * midpoint_odom[:, 1]], axis=1)  # fmt: skip
    if start is not None:
        yaws, translations = np.append(yaws, start[0]), np.vstack([translations, start[1]])
    residuals = _residuals(yaws, translations, odom, map_)
    inside = residuals <= inlier_m
    cost = np.where(inside, residuals**2, 0.0).sum(axis=1)
    best = int(np.lexsort((cost, -inside.sum(axis=1)))[0])
    yaw, translation, inliers = float(yaws[best]), translations[best], inside[best]
    for _ in range(_REFITS):
        if inliers.sum() < 2:
            break
        yaw, translation = fit_rigid_2d(odom[inliers], map_[inliers])
        refitted = _residuals(np.array([yaw]), translation[None, :], odom, map_)[0] <= inlier_m
        if np.array_equal(refitted, inliers):
            break
        inliers = refitted
    return yaw, translation, inliers


@dataclass(frozen=True)
class MatchedCorrection:
    """A confident match with its correction: the map->odom, the matched image's stamp and keyframe."""

    map_to_odom: RigidTransform
    query_stamp_ns: int
    keyframe_id: int


def confident_match(values: Mapping[str, str]) -> tuple[int, int] | None:
    """(pose stamp, matched keyframe id) of a ``localizer/match`` status's values when confident,
    else None; ValueError when a value the join needs is missing or not a number."""
    if values.get("confident") != "true":
        return None
    try:
        return int(values["pose_stamp_ns"]), int(values["keyframe_id"])
    except (KeyError, ValueError) as error:
        raise ValueError(f"a confident match without a pose_stamp_ns and keyframe_id: {error}") from None


class CorrectionJoin:
    """The localizer publishes a confident match's map->odom (stamped with the pose it was carried
    to) and the match (stamped with its image; the pose stamp and keyframe among its values) on two
    topics: joined here by the pose stamp they share, whichever comes first. The last ``keep`` of
    each side wait for the other; a correction whose match never comes is let go."""

    def __init__(self, keep: int = 32) -> None:
        self._keep = keep
        self._corrections: OrderedDict[int, RigidTransform] = OrderedDict()
        self._matches: OrderedDict[int, tuple[int, int]] = OrderedDict()

    def add_correction(self, pose_stamp_ns: int, map_to_odom: RigidTransform) -> MatchedCorrection | None:
        match = self._matches.pop(pose_stamp_ns, None)
        if match is not None:
            return MatchedCorrection(map_to_odom, *match)
        _remember(self._corrections, pose_stamp_ns, map_to_odom, self._keep)
        return None

    def add_match(self, pose_stamp_ns: int, query_stamp_ns: int, keyframe_id: int) -> MatchedCorrection | None:
        correction = self._corrections.pop(pose_stamp_ns, None)
        if correction is not None:
            return MatchedCorrection(correction, query_stamp_ns, keyframe_id)
        _remember(self._matches, pose_stamp_ns, (query_stamp_ns, keyframe_id), self._keep)
        return None


def _remember(waiting: OrderedDict, key: int, value: object, keep: int) -> None:
    waiting[key] = value
    waiting.move_to_end(key)
    while len(waiting) > keep:
        waiting.popitem(last=False)


@dataclass
class MapFrameAlignment(Generic[Held]):
    """Holds keyframes until the map frame is known, then carries odometry poses into it."""

    join_existing: bool  # the map had keyframes (another robot's frame) when this mapper started
    confirmations: int = DEFAULT_CONFIRMATIONS
    agreement_m: float = DEFAULT_AGREEMENT_M
    travel_m: float = DEFAULT_TRAVEL_M
    heading_stddev_rad: float = DEFAULT_HEADING_STDDEV_RAD
    max_held: int = DEFAULT_MAX_HELD
    counts: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        if self.confirmations < 2 or self.max_held < 1:
            raise ValueError("confirmations must be at least 2 (a rigid fit needs two pairs), max_held at least 1")
        if not (self.agreement_m > 0 and self.heading_stddev_rad > 0):
            raise ValueError("agreement_m and heading_stddev_rad must be positive")
        if not self.travel_m >= 0:
            raise ValueError("travel_m must not be negative")
        self.fit: FrameFit | None = None
        self._pairs: deque[FramePair] = deque(maxlen=MAX_PAIRS)
        self._held: deque[Held] = deque()
        self._own: set[int] = set()

    @property
    def state(self) -> FrameState:
        if not self.join_existing:
            return FrameState.OWN
        return FrameState.WAITING if self.fit is None else FrameState.ALIGNED

    @property
    def held(self) -> int:
        return len(self._held)

    def wrote(self, keyframe_id: int) -> None:
        """A keyframe this robot wrote: matches against it are this fit fed back, not pairs."""
        if self.join_existing:
            self._own.add(int(keyframe_id))

    def observe(self, pair: FramePair, keyframe_id: int | None = None) -> bool:
        """A confident match (against ``keyframe_id``); True when it made a waiting mapper aligned."""
        if not self.join_existing:
            return False
        if keyframe_id is not None and keyframe_id in self._own:
            self.counts["own_matches"] += 1
            return False
        if self._pairs and pair.travelled_m < self._pairs[-1].travelled_m:
            self.restart()
        self._pairs.append(pair)
        self.counts["pairs"] += 1
        if self.fit is not None and self._residual(self.fit, pair) > self.agreement_m:
            self.counts["pairs_outlying"] += 1
        candidate = self.fit_pairs()
        if candidate is None or not self.good_enough(candidate):
            return False
        if self.fit is None:
            self.fit = candidate
            self.counts["aligned"] += 1
            return True
        if not self._consistent(candidate, self.fit):
            self.counts["refinements_refused"] += 1
        elif candidate.inliers > self.fit.inliers:
            self.fit = candidate
            self.counts["refined"] += 1
        return False

    def restart(self) -> None:
        """The odometry restarted: its earlier positions, and the fit made of them, are in another frame."""
        if self._pairs or self.fit is not None:
            self.counts["odometry_restarts"] += 1
        self._pairs.clear()
        self.fit = None

    def fit_pairs(self) -> FrameFit | None:
        """The robust fit of every pair kept (the current fit one of its hypotheses), None below two pairs."""
        if len(self._pairs) < 2:
            return None
        odom = np.array([p.odom for p in self._pairs], dtype=float)
        map_ = np.array([p.map for p in self._pairs], dtype=float)
        start = None if self.fit is None else (self.fit.yaw, np.array(self.fit.translation[:2]))
        yaw, translation, inliers = robust_fit(odom[:, :2], map_[:, :2], self.agreement_m, start)
        count = int(inliers.sum())
        if count < 2:
            return None
        points = odom[inliers, :2]
        residuals = _residuals(np.array([yaw]), translation[None, :], points, map_[inliers, :2])[0]
        spread = float(np.sum((points - points.mean(axis=0)) ** 2))
        sigma = max(math.sqrt(float(np.sum(residuals**2)) / max(2 * count - 3, 1)), self.agreement_m / 2.0)
        travelled = [p.travelled_m for p, inside in zip(self._pairs, inliers, strict=True) if inside]
        z = float(np.mean(map_[inliers, 2] - odom[inliers, 2]))
        return FrameFit(
            yaw=yaw,
            translation=(float(translation[0]), float(translation[1]), z),
            pairs=len(self._pairs),
            inliers=count,
            residual_m=float(np.sqrt(np.mean(residuals**2))),
            baseline_m=_extent(points),
            travel_m=max(travelled) - min(travelled),
            heading_stddev_rad=sigma / math.sqrt(spread) if spread > 0 else math.inf,
            odom_points=points,
        )

    def good_enough(self, fit: FrameFit) -> bool:
        """Enough inliers (``confirmations``, two thirds of the pairs), over ``travel_m`` of driving,
        with a heading known within ``heading_stddev_rad``."""
        return (fit.inliers >= max(self.confirmations, math.ceil(INLIER_SHARE * fit.pairs))
                and fit.travel_m >= self.travel_m and fit.heading_stddev_rad <= self.heading_stddev_rad)  # fmt: skip

    def _consistent(self, candidate: FrameFit, current: FrameFit) -> bool:
        """No inlier of the candidate lands more than ``agreement_m`` from where the current fit puts it."""
        moved = np.linalg.norm(candidate.place(candidate.odom_points) - current.place(candidate.odom_points), axis=1)
        return float(moved.max()) <= self.agreement_m

    @staticmethod
    def _residual(fit: FrameFit, pair: FramePair) -> float:
        return math.dist(fit.place(np.array([pair.odom[:2]], dtype=float))[0], pair.map[:2])

    def diagnostics(self) -> dict[str, object]:
        """What /diagnostics shows of the map frame (the counts, and the current fit's figures)."""
        values: dict[str, object] = {"map_frame": str(self.state)}
        values.update((f"map_frame_{key}", n) for key, n in sorted(self.counts.items()) if not key.startswith("held"))
        if self.fit is not None:
            values.update(
                map_frame_yaw_rad=round(self.fit.yaw, 4),
                map_frame_inliers=self.fit.inliers,
                map_frame_residual_m=round(self.fit.residual_m, 3),
                map_frame_baseline_m=round(self.fit.baseline_m, 1),
                map_frame_heading_stddev_rad=round(self.fit.heading_stddev_rad, 4),
            )
        return values

    def to_map(self, position: Sequence[float], orientation: Sequence[float]) -> tuple[tuple, tuple]:
        """An odometry pose in the map frame (unchanged while this robot's odometry is the map frame)."""
        if self.fit is None:
            return tuple(position), tuple(orientation)
        pose = self.fit.transform.compose(RigidTransform(tuple(position), tuple(orientation)))  # type: ignore[arg-type]
        return pose.translation, pose.rotation

    def hold(self, item: Held) -> Held | None:
        """Keep a keyframe until the frame is known; the oldest one dropped when full (returned)."""
        self._held.append(item)
        self.counts["held"] += 1
        if len(self._held) > self.max_held:
            self.counts["held_dropped"] += 1
            return self._held.popleft()
        return None

    def release(self) -> list[Held]:
        """Every held keyframe, oldest first (once aligned, to be written)."""
        items = list(self._held)
        self._held.clear()
        return items
