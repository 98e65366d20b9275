"""Odometry buffer: path length and the pose at any image stamp, robust to bad odometry.

Images and odometry arrive at different rates, so the mapper asks for the pose at each image's
stamp and gets it by interpolating between the two odometry samples around it. Bad samples
(NaN/inf, a repeated or earlier stamp, a jump farther than ``max_jump_m``) are skipped and counted,
so one glitch never adds a bogus stretch to the path length that the keyframe distances rely on.

A real odometry reset (the source restarts at a new origin) would otherwise look like one jump
followed by samples that are all "far" from the last good one. When ``jump_confirmations``
consecutive far samples agree with each other (each within ``max_jump_m`` of the one before), the
last of them starts a new segment: the path length does not grow across the break and no pose is
interpolated across it.

``stamp_to_ns`` and ``odometry_to_pose`` read ROS messages by their fields only, so the same two
functions serve rclpy messages in the nodes and rosbags messages read from a bag.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

Vector3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]  # x, y, z, w

_NLERP_DOT = 0.9995  # above this cosine, slerp and normalised lerp agree to ~1e-7
_NS_PER_S = 1_000_000_000
#: odometry steps longer than this (m) are glitches unless a caller says otherwise
DEFAULT_MAX_JUMP_M = 50.0


@dataclass(frozen=True)
class PoseSample:
    stamp_ns: int
    position: Vector3
    orientation: Quaternion  # x, y, z, w


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (anything with ``sec`` and ``nanosec``: rclpy or rosbags)."""
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def odometry_to_pose(msg: Any) -> PoseSample:
    """The pose of a ``nav_msgs/Odometry`` (rclpy or rosbags) at its header stamp; validity (NaN,
    jumps) is judged by the Trajectory."""
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    return PoseSample(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        position=(float(p.x), float(p.y), float(p.z)),
        orientation=(float(q.x), float(q.y), float(q.z), float(q.w)),
    )


def _distance(a: Vector3, b: Vector3) -> float:
    return math.dist(a, b)


def unit_quaternion(q: Quaternion) -> Quaternion | None:
    """``q`` scaled to unit length; None for a zero or non-finite quaternion (no rotation at all)."""
    norm = math.sqrt(sum(c * c for c in q))
    if not math.isfinite(norm) or norm < 1e-9:
        return None
    return (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)


def slerp(q0: Quaternion, q1: Quaternion, t: float) -> Quaternion:
    """Spherical interpolation of unit quaternions along the shorter arc."""
    dot = sum(a * b for a, b in zip(q0, q1, strict=True))
    if dot < 0.0:  # q and -q are the same rotation: take the short way round
        q1 = (-q1[0], -q1[1], -q1[2], -q1[3])
        dot = -dot
    if dot > _NLERP_DOT:
        mixed = tuple(a + t * (b - a) for a, b in zip(q0, q1, strict=True))
        return unit_quaternion(mixed) or q0  # type: ignore[arg-type]
    theta = math.acos(min(dot, 1.0))
    sin_theta = math.sin(theta)
    w0 = math.sin((1.0 - t) * theta) / sin_theta
    w1 = math.sin(t * theta) / sin_theta
    return tuple(w0 * a + w1 * b for a, b in zip(q0, q1, strict=True))  # type: ignore[return-value]


def _lerp(a: Vector3, b: Vector3, t: float) -> Vector3:
    return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2]))


class Trajectory:
    """Odometry buffer: path length and pose at any image stamp by interpolation.

    Not thread-safe: the caller (one node callback group) serialises ``add`` and queries.
    """

    def __init__(
        self,
        max_jump_m: float = DEFAULT_MAX_JUMP_M,
        max_extrapolation_ns: int = 100_000_000,
        max_samples: int = 10_000,
        jump_confirmations: int = 3,
    ) -> None:
        if not math.isfinite(max_jump_m) or max_jump_m <= 0.0:
            raise ValueError(f"max_jump_m: {max_jump_m} must be a finite distance > 0")
        if max_extrapolation_ns < 0:
            raise ValueError(f"max_extrapolation_ns: {max_extrapolation_ns} must be >= 0")
        if max_samples < 2:
            raise ValueError(f"max_samples: {max_samples} must be >= 2 (interpolation needs two samples)")
        if jump_confirmations < 1:
            raise ValueError(f"jump_confirmations: {jump_confirmations} must be >= 1")
        self.max_jump_m = float(max_jump_m)
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self.max_samples = int(max_samples)
        self.jump_confirmations = int(jump_confirmations)
        self.skipped: Counter[str] = Counter()
        self.reset()

    def reset(self) -> None:
        """Forget every sample, the path length and the skip counters."""
        self._stamps: deque[int] = deque(maxlen=self.max_samples)
        self._samples: deque[PoseSample] = deque(maxlen=self.max_samples)
        self._path: deque[float] = deque(maxlen=self.max_samples)  # path length at each sample
        self._segments: deque[int] = deque(maxlen=self.max_samples)  # segment id of each sample
        self._segment = 0
        self._jump_run: list[PoseSample] = []
        self.path_length = 0.0
        self.skipped.clear()

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def segments_started(self) -> int:
        """How many odometry resets were accepted as new segments."""
        return self._segment

    @property
    def latest(self) -> PoseSample | None:
        return self._samples[-1] if self._samples else None

    def add(self, sample: PoseSample) -> bool:
        """Append one odometry sample; False when it was skipped (the reason is counted in ``skipped``)."""
        clean = self._cleaned(sample)
        if clean is None:
            return self._skip("non_finite")
        if self._samples:
            last = self._samples[-1]
            if clean.stamp_ns == last.stamp_ns:
                return self._skip("duplicate_stamp")
            if clean.stamp_ns < last.stamp_ns:
                return self._skip("time_backwards")
            step = _distance(last.position, clean.position)
            if step > self.max_jump_m:
                return self._jump(clean)
            self._jump_run.clear()
            self._append(clean, self.path_length + step)
        else:
            self._append(clean, self.path_length)
        return True

    def pose_at(self, stamp_ns: int) -> PoseSample | None:
        """Interpolated pose at a stamp; None before/after the buffer (beyond the extrapolation limit)
        or inside the break between two segments."""
        located = self._locate(stamp_ns)
        if located is None:
            return None
        i, j, t = located
        a, b = self._samples[i], self._samples[j]
        if i == j:
            return PoseSample(stamp_ns, a.position, a.orientation)
        return PoseSample(stamp_ns, _lerp(a.position, b.position, t), slerp(a.orientation, b.orientation, t))

    def path_position_at(self, stamp_ns: int) -> float | None:
        """Path length travelled up to a stamp (same availability as ``pose_at``)."""
        located = self._locate(stamp_ns)
        if located is None:
            return None
        i, j, t = located
        return self._path[i] + t * (self._path[j] - self._path[i])

    def segment_at(self, stamp_ns: int) -> int | None:
        """Which segment (odometry origin) a stamp is in (same availability as ``pose_at``): poses
        of two segments are in different frames and must not be composed."""
        located = self._locate(stamp_ns)
        return None if located is None else self._segments[located[0]]

    def _locate(self, stamp_ns: int) -> tuple[int, int, float] | None:
        """Indices of the samples around a stamp and the interpolation weight between them.

        Within ``max_extrapolation_ns`` outside the buffer the end sample is held (i == j): a
        linear extrapolation of noisy odometry would add error for no gain at image rates.
        """
        if not self._samples:
            return None
        stamp_ns = int(stamp_ns)
        first, last = self._stamps[0], self._stamps[-1]
        if stamp_ns <= first:
            return (0, 0, 0.0) if first - stamp_ns <= self.max_extrapolation_ns else None
        if stamp_ns >= last:
            n = len(self._stamps) - 1
            return (n, n, 0.0) if stamp_ns - last <= self.max_extrapolation_ns else None
        j = bisect.bisect_left(self._stamps, stamp_ns)
        i = j - 1
        if self._stamps[j] == stamp_ns:
            return (j, j, 0.0)
        if self._segments[i] != self._segments[j]:
            return None
        t = (stamp_ns - self._stamps[i]) / (self._stamps[j] - self._stamps[i])
        return (i, j, t)

    def _cleaned(self, sample: PoseSample) -> PoseSample | None:
        try:
            stamp = int(sample.stamp_ns)
            position = tuple(float(v) for v in sample.position)
            orientation = tuple(float(v) for v in sample.orientation)
        except (TypeError, ValueError, OverflowError):
            return None
        if len(position) != 3 or len(orientation) != 4 or stamp < 0:
            return None
        if not all(math.isfinite(v) for v in position):
            return None
        unit = unit_quaternion(orientation)  # type: ignore[arg-type]
        if unit is None:
            return None
        return PoseSample(stamp, position, unit)  # type: ignore[arg-type]

    def _skip(self, reason: str) -> bool:
        self.skipped[reason] += 1
        return False

    def _jump(self, sample: PoseSample) -> bool:
        """Skip a jump, unless it completes a run of agreeing samples: then it starts a new segment."""
        run = self._jump_run
        if run and (
            sample.stamp_ns <= run[-1].stamp_ns or _distance(run[-1].position, sample.position) > self.max_jump_m
        ):
            run.clear()
        run.append(sample)
        if len(run) < self.jump_confirmations:
            return self._skip("jump")
        run.clear()
        self._segment += 1
        self._append(sample, self.path_length)
        return True

    def _append(self, sample: PoseSample, path: float) -> None:
        self._stamps.append(sample.stamp_ns)
        self._samples.append(sample)
        self._path.append(path)
        self._segments.append(self._segment)
        self.path_length = path
