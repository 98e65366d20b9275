"""One map frame for a fleet: where a mapper's keyframe poses go when several robots build one map.

The first robot on an empty map defines the frame: its odometry frame is the map's frame, and its
keyframes are written as they come (``FrameState.OWN``). A robot that starts in a map that already
holds keyframes has odometry with an origin of its own, so its poses mean nothing in the map until
its localizer has matched it against the map: the mapper holds its keyframes (``WAITING``, at most
``max_held``, the oldest dropped and counted) until the confident ``map->odom`` corrections of the
last ``travel_m`` metres it drove agree: at least ``confirmations`` of them, and at least
``INLIER_SHARE`` of them, within ``agreement_m`` and ``agreement_rad`` of one another (the one with
most such neighbours, and those). Then it is ``ALIGNED``: the held keyframes and every later one are
written through the mean of those agreeing corrections (one match's error, a neighbouring keyframe,
averages out), renewed with every window that agrees, so odometry drift is corrected as the
localizer keeps matching; a window that does not agree changes nothing.

Why over distance driven, not a number of corrections in a row: a localizer that keeps matching one
keyframe while the robot drives on (past the end of the map, say) gives corrections that move with
the robot, a little each frame, and a few in a row agree; spread over ``travel_m`` of driving, only
the share within ``2 * agreement_m`` of driving can agree, less than ``INLIER_SHARE`` when
``travel_m`` is more than 3 ``agreement_m``. A robot that does not drive ``travel_m`` in the map
therefore never aligns.

A robot that never localizes never writes: its keyframes stay held (the newest ``max_held``), are
counted, and are dropped when it stops; nothing in another frame enters the shared map.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Generic, TypeVar

from dmc_mapping.core.rigid_transform import RigidTransform

Held = TypeVar("Held")

DEFAULT_CONFIRMATIONS = 3
DEFAULT_AGREEMENT_M = 1.0
DEFAULT_AGREEMENT_RAD = 0.2
DEFAULT_TRAVEL_M = 10.0
#: the share of a window's corrections that must agree
INLIER_SHARE = 2.0 / 3.0
#: corrections kept at most (a robot standing still while its localizer reports)
_MAX_RECENT = 1000
DEFAULT_MAX_HELD = 200


class FrameState(StrEnum):
    OWN = "own"  # this robot's odometry is the map frame (the first robot, or a single-robot map)
    WAITING = "waiting"  # the map has a frame of its own; keyframes are held until the localizer is confident
    ALIGNED = "aligned"  # keyframes are written through the localizer's map->odom


@dataclass
class MapFrameAlignment(Generic[Held]):
    """Holds keyframes until the map frame is known, then carries odometry poses into it."""

    join_existing: bool  # the map had keyframes (another robot's frame) when this mapper started
    confirmations: int = DEFAULT_CONFIRMATIONS
    agreement_m: float = DEFAULT_AGREEMENT_M
    agreement_rad: float = DEFAULT_AGREEMENT_RAD
    travel_m: float = DEFAULT_TRAVEL_M
    max_held: int = DEFAULT_MAX_HELD
    counts: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        if self.confirmations < 1 or self.max_held < 1 or not (self.agreement_m > 0 and self.agreement_rad > 0):
            raise ValueError("confirmations and max_held must be at least 1, agreement_m and agreement_rad positive")
        if not self.travel_m >= 0:
            raise ValueError("travel_m must not be negative")
        self.correction: RigidTransform | None = None
        self._recent: deque[tuple[RigidTransform, float]] = deque(maxlen=_MAX_RECENT)
        self._held: deque[Held] = deque()

    @property
    def state(self) -> FrameState:
        if not self.join_existing:
            return FrameState.OWN
        return FrameState.WAITING if self.correction is None else FrameState.ALIGNED

    @property
    def held(self) -> int:
        return len(self._held)

    def observe(self, map_to_odom: RigidTransform, travelled_m: float) -> bool:
        """A confident correction from the localizer, with the robot's odometry path length at its stamp;
        True when it made a waiting mapper aligned."""
        if not self.join_existing:
            return False
        self.counts["corrections"] += 1
        if self.correction is not None and not self._agree(map_to_odom, self.correction):
            self.counts["corrections_disagreeing"] += 1
        if self._recent and travelled_m < self._recent[-1][1]:
            self._recent.clear()  # the odometry restarted: its path length with it
        self._recent.append((map_to_odom, float(travelled_m)))
        window = self._window()
        if window is None:
            return False
        newly = self.correction is None
        self.correction = _mean(window)  # one match's error (a neighbouring keyframe) averages out
        if newly:
            self.counts["aligned"] += 1
        return newly

    def _window(self) -> list[RigidTransform] | None:
        """The agreeing corrections of the newest ones spanning ``travel_m`` of driving, if enough agree
        (older ones are let go)."""
        newest = self._recent[-1][1]
        while len(self._recent) > self.confirmations and newest - self._recent[1][1] >= self.travel_m:
            self._recent.popleft()  # the window without it still spans travel_m
        span = newest - self._recent[0][1]
        corrections = [c for c, _ in self._recent]
        if span < self.travel_m or len(corrections) < self.confirmations:
            return None
        centre = max(corrections, key=lambda c: sum(self._agree(c, other) for other in corrections))
        inliers = [c for c in corrections if self._agree(c, centre)]
        if len(inliers) >= max(self.confirmations, math.ceil(INLIER_SHARE * len(corrections))):
            return inliers
        return None

    def _agree(self, a: RigidTransform, b: RigidTransform) -> bool:
        return math.dist(a.translation, b.translation) <= self.agreement_m and rotation_angle(a, b) <= self.agreement_rad

    def to_map(self, position: Sequence[float], orientation: Sequence[float]) -> tuple[tuple, tuple]:
        """An odometry pose in the map frame (unchanged while this robot's odometry is the map frame)."""
        if self.correction is None:
            return tuple(position), tuple(orientation)
        pose = self.correction.compose(RigidTransform(tuple(position), tuple(orientation)))  # type: ignore[arg-type]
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


def _mean(transforms: Sequence[RigidTransform]) -> RigidTransform:
    """The mean of transforms that agree: mean translation, normalised mean quaternion (same hemisphere)."""
    first = transforms[0].rotation
    rotations = [t.rotation if sum(a * b for a, b in zip(t.rotation, first, strict=True)) >= 0
                 else tuple(-v for v in t.rotation) for t in transforms]  # fmt: skip
    translation = tuple(sum(t.translation[k] for t in transforms) / len(transforms) for k in range(3))
    rotation = tuple(sum(q[k] for q in rotations) / len(rotations) for k in range(4))
    return RigidTransform(translation, rotation)  # type: ignore[arg-type]


def rotation_angle(a: RigidTransform, b: RigidTransform) -> float:
    """The angle (rad) of the rotation between two orientations."""
    dot = abs(sum(x * y for x, y in zip(a.rotation, b.rotation, strict=True)))
    return 2.0 * math.acos(min(dot, 1.0))
