"""One map frame for a fleet: where a mapper's keyframe poses go when several robots build one map.

The first robot on an empty map defines the frame: its odometry frame is the map's frame, and its
keyframes are written as they come (``FrameState.OWN``). A robot that starts in a map that already
holds keyframes has odometry with an origin of its own, so its poses mean nothing in the map until
its localizer has matched it against the map: the mapper holds its keyframes (``WAITING``, at most
``max_held``, the oldest dropped and counted) until ``confirmations`` confident ``map->odom``
corrections in a row agree within ``agreement_m`` and ``agreement_rad``; then it is ``ALIGNED``: the held keyframes and
every later one are written through the newest agreeing correction (odometry drift is corrected as
the localizer keeps matching). A correction that disagrees is counted and only replaces the one in
use once ``confirmations`` agreeing ones follow it.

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
DEFAULT_AGREEMENT_M = 2.0
DEFAULT_AGREEMENT_RAD = 0.2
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
    max_held: int = DEFAULT_MAX_HELD
    counts: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        if self.confirmations < 1 or self.max_held < 1 or not (self.agreement_m > 0 and self.agreement_rad > 0):
            raise ValueError("confirmations and max_held must be at least 1, agreement_m and agreement_rad positive")
        self.correction: RigidTransform | None = None
        self._recent: deque[RigidTransform] = deque(maxlen=self.confirmations)
        self._held: deque[Held] = deque()

    @property
    def state(self) -> FrameState:
        if not self.join_existing:
            return FrameState.OWN
        return FrameState.WAITING if self.correction is None else FrameState.ALIGNED

    @property
    def held(self) -> int:
        return len(self._held)

    def observe(self, map_to_odom: RigidTransform) -> bool:
        """A confident correction from the localizer; True when it made a waiting mapper aligned."""
        if not self.join_existing:
            return False
        self.counts["corrections"] += 1
        if self.correction is not None and not self._agree(map_to_odom, self.correction):
            self.counts["corrections_disagreeing"] += 1
        self._recent.append(map_to_odom)
        recent = list(self._recent)
        consistent = all(self._agree(a, b) for i, a in enumerate(recent) for b in recent[i + 1 :])
        if len(recent) < self.confirmations or not consistent:
            if self.correction is not None and self._agree(map_to_odom, self.correction):
                self.correction = map_to_odom  # agrees with the one in use: follow the drift
            return False
        newly = self.correction is None
        self.correction = map_to_odom
        if newly:
            self.counts["aligned"] += 1
        return newly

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


def rotation_angle(a: RigidTransform, b: RigidTransform) -> float:
    """The angle (rad) of the rotation between two orientations."""
    dot = abs(sum(x * y for x, y in zip(a.rotation, b.rotation, strict=True)))
    return 2.0 * math.acos(min(dot, 1.0))
