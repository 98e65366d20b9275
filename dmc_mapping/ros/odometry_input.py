"""Odometry as the per-frame nodes (scene classifier, memorability, localizer) need it.

Each of them asks "how far along the path was this image taken?" from its own worker thread
while odometry arrives on the executor's, so the buffer is locked here once. Bad samples are
skipped by ``core.trajectory.Trajectory`` and counted on /diagnostics as
``odom_skipped_<reason>``; stamps much older than the newest (a bag started again, three in a
row: one stale sample is only skipped) restart the buffer instead of being refused forever.
``min_process_distance`` lives here too: a stationary or slow robot then costs no network time.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from nav_msgs.msg import Odometry
from std_msgs.msg import Header

from dmc_mapping.core.trajectory import PoseSample, Trajectory, odometry_to_pose, stamp_to_ns
from dmc_mapping.ros.diagnostics import NodeStatistics
from dmc_mapping.ros.time_jump import TimeJumpDetector, Verdict


def frame_key(header: Header) -> tuple[int, str]:
    """The shared engine's cache key of a frame: every node of a process must use the same one."""
    return stamp_to_ns(header.stamp), header.frame_id


@dataclass(frozen=True)
class CameraFrame:
    """A frame admitted for processing, as a node's worker receives it."""

    header: Header
    rgb: np.ndarray
    path_position: float | None  # metres along the odometry path at the image stamp, None without odometry


class OdometryTracker:
    def __init__(
        self,
        stats: NodeStatistics,
        time_jump_reset_s: Callable[[], float],
        on_restart: Callable[[], None] | None = None,
    ) -> None:
        """``time_jump_reset_s`` is read at every sample, so a parameter change applies at once;
        ``on_restart`` is called when odometry time restarts or the odometry jumps to a new origin."""
        self._stats = stats
        self._on_restart = on_restart
        self._lock = threading.Lock()
        self._trajectory = Trajectory()
        self._time: TimeJumpDetector[PoseSample] = TimeJumpDetector(time_jump_reset_s)
        self._last_processed: float | None = None

    def on_odometry(self, msg: Odometry) -> None:
        self._stats.count("odom_in")
        sample = odometry_to_pose(msg)
        with self._lock:
            outcome = self._time.observe(sample.stamp_ns, sample)
            if outcome.dropped:
                self._stats.count("odom_skipped_stale", len(outcome.dropped))
            if outcome.verdict is Verdict.STALE:
                return  # held: a restart of time would use it
            restarted = outcome.verdict is Verdict.RESTART
            if restarted:
                self._trajectory.reset()
                self._last_processed = None
            segments = self._trajectory.segments_started
            for held in outcome.released if restarted else (sample,):
                self._add(held)
            new_origin = self._trajectory.segments_started > segments
        if restarted:
            self._stats.count("time_resets")
            self._stats.logger.info("odometry time jumped back (a restarted bag?): odometry buffer restarted")
        if new_origin:
            self._stats.count("odom_new_origins")
            self._stats.logger.info("odometry jumped to a new origin (its publisher reset): poses before it "
                                    "are not composed with poses after it")  # fmt: skip
        if (restarted or new_origin) and self._on_restart is not None:
            self._on_restart()

    def _add(self, sample: PoseSample) -> None:
        before = self._trajectory.skipped.copy()
        if not self._trajectory.add(sample):
            reason = next(iter(self._trajectory.skipped - before), "invalid")
            self._stats.count(f"odom_skipped_{reason}")
            self._stats.warn_throttled("odom", f"odometry sample at {sample.stamp_ns} ns skipped: {reason}")

    def path_position_at(self, stamp_ns: int) -> float | None:
        with self._lock:
            return self._trajectory.path_position_at(stamp_ns)

    def motion_since(self, stamp_ns: int) -> tuple[PoseSample, PoseSample, float] | None:
        """(pose at ``stamp_ns``, newest pose, metres driven between them), read under one lock;
        None when the stamp is outside the buffer, or before a jump of the odometry to a new origin
        (the two poses are then in different frames). The localizer moves a match to "now" with it."""
        with self._lock:
            then = self._trajectory.pose_at(stamp_ns)
            newest = self._trajectory.latest
            if then is None or newest is None:
                return None
            if self._trajectory.segment_at(stamp_ns) != self._trajectory.segment_at(newest.stamp_ns):
                return None
            start = self._trajectory.path_position_at(stamp_ns)
            end = self._trajectory.path_position_at(newest.stamp_ns)
        travelled = abs(end - start) if start is not None and end is not None else 0.0
        return then, newest, travelled

    def admit(self, stamp_ns: int, min_distance: float) -> tuple[bool, float | None]:
        """(process this frame?, its path position). With ``min_distance`` > 0, a frame closer than
        that to the last processed one is refused and counted ``skipped_distance``; a frame without
        a pose is processed (counted ``no_pose``), since refusing it would starve a robot without odometry."""
        with self._lock:
            position = self._trajectory.path_position_at(stamp_ns)
            last = self._last_processed
        if min_distance > 0.0:
            if position is None:
                self._stats.count("no_pose")
            elif last is not None and abs(position - last) < min_distance:
                self._stats.count("skipped_distance")
                return False, position
        return True, position

    def mark_processed(self, position: float | None) -> None:
        if position is not None:
            with self._lock:
                self._last_processed = position
