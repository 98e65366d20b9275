"""Odometry as the per-frame nodes (scene classifier, memorability, localizer) need it.

Each of them asks "how far along the path was this image taken?" from its own worker thread
while odometry arrives on the executor's, so the buffer is locked here once. Bad samples are
skipped by ``core.trajectory.Trajectory`` and counted on /diagnostics as
``odom_skipped_<reason>``; stamps much older than the newest (a bag started again, three in a
row: one stale sample is only skipped) restart the buffer instead of being refused forever.
``min_process_distance`` lives here too: a stationary or slow robot then costs no network time.

The localizer carries a match to "now" with :meth:`OdometryTracker.motion_at`: odometry and camera
are separate DDS streams, and on a loaded machine the newest odometry is often older than the image
being processed (measured: more than 100 ms older for 63 of 200 frames), so it waits a bounded time
for odometry at or past the image stamp, as the mapper's stamp join does (``join_pose_wait_s``),
and says why when a pose cannot be carried (:class:`NotCarried`). It does not wait while odometry is
silent (none yet, or none for a second): a robot without odometry must not pay the wait per frame.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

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


class NotCarried(StrEnum):
    """Why a pose could not be carried by odometry from its image stamp to the newest odometry."""

    NO_ODOMETRY = "no_odometry"  # no odometry received (yet, or since a restart)
    LATE = "odometry_late"  # after the wait, the newest odometry is still older than the image
    GAP = "odometry_gap"  # the image stamp lies before the odometry kept, or in a break of it
    BREAK = "odometry_break"  # the odometry jumped to a new origin between the image and now


#: odometry silent this long (wall seconds, or 4 waits if longer) is not waited for
SILENT_ODOMETRY_S = 1.0


@dataclass(frozen=True)
class Motion:
    """The odometry around one image stamp, read under one lock after the wait.

    ``then`` is the pose interpolated at the image stamp (held from the nearest sample within the
    trajectory's extrapolation limit), ``newest`` the newest sample, ``travelled_m`` the path
    between them; ``not_carried`` is None when the pose can be carried to ``newest`` (odometry
    at or past the image stamp, same origin), else the reason."""

    path_position: float | None
    then: PoseSample | None
    newest: PoseSample | None
    travelled_m: float
    not_carried: NotCarried | None
    waited_s: float = 0.0

    @property
    def composable(self) -> tuple[PoseSample, PoseSample, float] | None:
        """(then, newest, travelled) when both poses are in one odometry frame: the argument of
        ``core.pose_estimate.estimate_pose`` (a held pose, odometry slightly late, still composes)."""
        if self.then is None or self.newest is None or self.not_carried in (NotCarried.BREAK, NotCarried.GAP):
            return None
        return self.then, self.newest, self.travelled_m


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
        self._arrived = threading.Condition(self._lock)  # a sample was added (motion_at waits on it)
        self._last_arrival_s: float | None = None  # monotonic wall time of the last sample
        self._closed = False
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
            self._last_arrival_s = time.monotonic()
            self._arrived.notify_all()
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

    def motion_at(self, stamp_ns: int, wait_s: float) -> Motion:
        """The odometry around an image stamp, after waiting up to ``wait_s`` wall seconds for a
        sample at or past it (no wait while odometry is silent, see the module docstring)."""
        started = time.monotonic()
        with self._arrived:
            silent_after = max(SILENT_ODOMETRY_S, 4.0 * wait_s)
            if self._last_arrival_s is not None and started - self._last_arrival_s <= silent_after:
                self._arrived.wait_for(lambda: self._closed or self._newest_stamp() >= stamp_ns, wait_s)
            waited = time.monotonic() - started
            trajectory = self._trajectory
            newest = trajectory.latest
            then = trajectory.pose_at(stamp_ns)
            path_position = trajectory.path_position_at(stamp_ns)
            if newest is None:
                return Motion(None, None, None, 0.0, NotCarried.NO_ODOMETRY, waited)
            if then is None:
                late = stamp_ns > newest.stamp_ns
                return Motion(None, None, newest, 0.0, NotCarried.LATE if late else NotCarried.GAP, waited)
            if trajectory.segment_at(stamp_ns) != trajectory.segment_at(newest.stamp_ns):
                return Motion(path_position, then, newest, 0.0, NotCarried.BREAK, waited)
            end = trajectory.path_position_at(newest.stamp_ns)
        travelled = abs(end - path_position) if end is not None and path_position is not None else 0.0
        reason = NotCarried.LATE if newest.stamp_ns < stamp_ns else None
        return Motion(path_position, then, newest, travelled, reason, waited)

    def _newest_stamp(self) -> int:
        latest = self._trajectory.latest
        return -1 if latest is None else latest.stamp_ns

    def close(self) -> None:
        """Release a worker waiting in :meth:`motion_at` (the node stops)."""
        with self._arrived:
            self._closed = True
            self._arrived.notify_all()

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
