"""Pair each camera frame with its per-frame results and its interpolated pose, by image stamp.

The mapper receives four independent streams: images, odometry, scene results and memorability
results (the last two stamped with the image they describe, and possibly arriving before it). This
module is the rendezvous. It is pure Python (no rclpy), so its rules are unit-tested without ROS.

Rules (why each exists):

* Frames leave in stamp order, oldest first, each exactly once: either *ready* (everything the
  strategy needs is there) or *skipped* with a reason. Algorithm 1 measures distance along the path,
  so deciding a newer frame before an older one would make the path run backwards.
* Which results a frame needs depends on the strategy (``required_channels``): ``distance`` needs
  only a pose, ``memorability`` the memorability score, ``context`` the scene result, ``dmc`` both.
* A frame waits for odometry at or past its stamp, so its pose is interpolated rather than held
  from the last sample, but only for ``pose_wait_s`` of wall time once everything else is there:
  then it settles for the last pose held (within the trajectory's ``max_extrapolation_ns``). That
  covers the last frames of a recording and a lock-step replay, which publishes the odometry
  recorded after an image only once the image has been decided.
* A frame is given up on ("skipped", never accepted) when a required input can no longer arrive:

  - *overtaken*: a producer publishes its results in stamp order (one worker thread per node,
    reliable in-order DDS delivery per writer), so a result newer than a waiting frame means that
    producer dropped or deliberately skipped the frame (``min_process_distance``). Only a result
    whose image has arrived counts: one stamped ahead of every real frame (a bogus stamp) would
    otherwise give up on every frame before it. Odometry newer
    than the frame without a pose at its stamp (a gap, or the frame predates the first odometry)
    means the pose never comes. This rule does not depend on replay speed at all.
  - *timeout*: ``timeout_s`` seconds of **wall time** since the image arrived, for a producer that
    stopped altogether. Wall time, not stamp time, because the stamps of a bag replayed at 10x
    advance ten times faster than the classifier can work; a replay at any rate only changes how
    often the overtaken rule fires first.
  - *evicted*: the buffer holds at most ``max_frames`` waiting frames; the oldest leaves when full.

* A frame whose results cannot come is still decided, by the branches whose inputs it has
  (``degrade``, the default): distance coverage must never depend on the networks. It leaves
  *ready* with the absent channels in ``missing`` (counted ``decided_without_<channel>``); only a
  missing pose skips it. A channel that let a frame time out is *silent* until its next result, so
  the frames after it do not each wait ``timeout_s`` for a node that is down. ``degrade=False``
  (``require_all_results``) skips such frames instead, for experiments that need every result.
* Results that arrive before their image wait (bounded per stream; when full, the farthest-future
  one goes, so a flood of bogus future stamps cannot push real results out) and are matched when
  the image arrives. Results for a frame already emitted are counted as ``late_result`` and dropped.
* A stamp more than ``max_future_s`` ahead of the newest odometry (or of the owner's clock before
  any odometry) is refused and counted: one bogus stamp must not hold back or reset every real frame.
"""

from __future__ import annotations

import bisect
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Generic, Protocol, TypeVar

from dmc_mapping.core.sampling import Strategy
from dmc_mapping.core.trajectory import PoseSample

ImageT = TypeVar("ImageT")


class Channel(StrEnum):
    """A per-frame result stream, published with the image's header stamp."""

    SCENE = "scene"
    MEMORABILITY = "memorability"


class SkipReason(StrEnum):
    """Why a frame left the join without being decided."""

    NO_POSE = "no_pose"
    NO_SCENE = "no_scene"
    NO_MEMORABILITY = "no_memorability"
    EVICTED = "evicted"
    OUT_OF_ORDER = "out_of_order"
    DUPLICATE_STAMP = "duplicate_stamp"
    FUTURE_STAMP = "future_stamp"


_MISSING_REASON = {Channel.SCENE: SkipReason.NO_SCENE, Channel.MEMORABILITY: SkipReason.NO_MEMORABILITY}

_REQUIRED: dict[Strategy, frozenset[Channel]] = {
    Strategy.DISTANCE: frozenset(),
    Strategy.MEMORABILITY: frozenset({Channel.MEMORABILITY}),
    Strategy.CONTEXT: frozenset({Channel.SCENE}),
    Strategy.DMC: frozenset({Channel.SCENE, Channel.MEMORABILITY}),
}


def required_channels(strategy: Strategy | str) -> frozenset[Channel]:
    """The result streams a strategy cannot decide without (a pose is always required)."""
    return _REQUIRED[Strategy(strategy)]


class PoseSource(Protocol):
    """What the join needs from ``core.trajectory.Trajectory``."""

    def add(self, sample: PoseSample) -> bool: ...

    def pose_at(self, stamp_ns: int) -> PoseSample | None: ...

    def path_position_at(self, stamp_ns: int) -> float | None: ...

    def reset(self) -> None: ...


@dataclass(frozen=True)
class JoinedFrame(Generic[ImageT]):
    """One frame leaving the join. ``skip_reason is None`` means it is ready for a decision."""

    stamp_ns: int
    image: ImageT
    pose: PoseSample | None
    path_position: float | None
    results: dict[Channel, Any]
    skip_reason: SkipReason | None = None
    missing: tuple[str, ...] = ()  # every input that was missing when a frame was skipped

    @property
    def ready(self) -> bool:
        return self.skip_reason is None

    def result(self, channel: Channel) -> Any | None:
        return self.results.get(channel)


@dataclass
class _Pending(Generic[ImageT]):
    stamp_ns: int
    image: ImageT
    arrived_s: float
    results: dict[Channel, Any] = field(default_factory=dict)


class StampJoin(Generic[ImageT]):
    """Bounded rendezvous of images, odometry and per-frame results; see the module docstring.

    Feed it with ``add_image``, ``add_pose`` and ``add_result``, then call ``drain()`` (after each
    input, and at ``next_deadline_s()`` so that timeouts fire) to get the frames that are resolved,
    in stamp order. Not thread-safe: the owning node serialises its callbacks.
    """

    def __init__(
        self,
        trajectory: PoseSource,
        required: Iterable[Channel] = (),
        max_frames: int = 60,
        timeout_s: float = 2.0,
        pose_wait_s: float = 0.1,
        max_early_results: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        degrade: bool = True,
        max_future_s: float = 0.0,
        now_ns: Callable[[], int | None] = lambda: None,
    ) -> None:
        """``clock`` is wall time (timeouts); ``now_ns`` is the owner's ROS clock, the reference of
        ``max_future_s`` (0 disables it) until odometry arrives, None or 0 when it has none."""
        if max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if not pose_wait_s >= 0:
            raise ValueError(f"pose_wait_s must be >= 0, got {pose_wait_s}")
        if not max_future_s >= 0:
            raise ValueError(f"max_future_s must be >= 0, got {max_future_s}")
        self._trajectory = trajectory
        self.required = frozenset(required)
        self.max_frames = max_frames
        self.timeout_s = timeout_s
        self.pose_wait_s = pose_wait_s
        self.max_early_results = max_early_results if max_early_results is not None else 4 * max_frames
        self._clock = clock
        self.degrade = degrade
        self.max_future_s = max_future_s
        self._now_ns = now_ns
        self._silent: set[Channel] = set()
        self.counters: Counter[str] = Counter()
        self._pending: list[_Pending[ImageT]] = []  # sorted by stamp
        self._early: dict[Channel, dict[int, Any]] = {channel: {} for channel in Channel}
        self._latest_result_ns: dict[Channel, int] = {}
        self._latest_pose_ns: int | None = None
        self._last_emitted_ns: int | None = None
        self._out: list[JoinedFrame[ImageT]] = []

    # --- inputs ---------------------------------------------------------------------------

    def add_image(self, stamp_ns: int, image: ImageT) -> None:
        """Queue a frame; an image older than one already emitted is skipped at once."""
        self.counters["images"] += 1
        if self.too_far_ahead(stamp_ns):
            self._skip_now(stamp_ns, image, SkipReason.FUTURE_STAMP)
            return
        if self._last_emitted_ns is not None and stamp_ns <= self._last_emitted_ns:
            reason = SkipReason.DUPLICATE_STAMP if stamp_ns == self._last_emitted_ns else SkipReason.OUT_OF_ORDER
            self._skip_now(stamp_ns, image, reason)
            return
        index = bisect.bisect_left([p.stamp_ns for p in self._pending], stamp_ns)
        if index < len(self._pending) and self._pending[index].stamp_ns == stamp_ns:
            self._skip_now(stamp_ns, image, SkipReason.DUPLICATE_STAMP)
            return
        frame = _Pending(stamp_ns, image, self._clock())
        for channel, early in self._early.items():
            if stamp_ns in early:
                frame.results[channel] = early.pop(stamp_ns)
                self._answered(channel, stamp_ns)
        self._pending.insert(index, frame)
        while len(self._pending) > self.max_frames:
            oldest = self._pending.pop(0)
            self.counters["evicted"] += 1
            located = self._locate(oldest.stamp_ns)
            self._emit(oldest, located, None if self.degrade and located is not None else SkipReason.EVICTED)

    def add_pose(self, sample: PoseSample) -> bool:
        """Add odometry to the trajectory; False when the trajectory refused it (its counters say why)."""
        accepted = self._trajectory.add(sample)
        if accepted and (self._latest_pose_ns is None or sample.stamp_ns > self._latest_pose_ns):
            self._latest_pose_ns = sample.stamp_ns
        return accepted

    def add_result(self, channel: Channel, stamp_ns: int, result: Any) -> None:
        """Attach a scene or memorability result to its frame, or keep it until the image arrives."""
        self.counters[f"{channel}_results"] += 1
        if self.too_far_ahead(stamp_ns):
            self.counters["future_result"] += 1
            return
        self._silent.discard(channel)
        for frame in self._pending:
            if frame.stamp_ns == stamp_ns:
                if channel in frame.results:
                    self.counters["duplicate_result"] += 1
                else:
                    frame.results[channel] = result
                    self._answered(channel, stamp_ns)
                return
        if self._last_emitted_ns is not None and stamp_ns <= self._last_emitted_ns:
            self.counters["late_result"] += 1
            return
        early = self._early[channel]
        if stamp_ns in early:
            self.counters["duplicate_result"] += 1
            return
        early[stamp_ns] = result
        if len(early) > self.max_early_results:
            del early[max(early)]  # the farthest future is the least likely to meet its image
            self.counters["orphan_result"] += 1

    def too_far_ahead(self, stamp_ns: int) -> bool:
        """True for a stamp more than ``max_future_s`` ahead of the newest odometry (or the clock)."""
        if self.max_future_s <= 0:
            return False
        reference = self._latest_pose_ns if self._latest_pose_ns is not None else self._now_ns()
        return bool(reference) and stamp_ns - reference > self.max_future_s * 1e9  # type: ignore[operator]

    # --- outputs --------------------------------------------------------------------------

    def drain(self) -> list[JoinedFrame[ImageT]]:
        """Resolve what can be resolved now and return the frames leaving the join, oldest first.

        A waiting frame that may still complete holds back every newer frame (stamp order); the
        timeout bounds that wait.
        """
        now = self._clock()
        while self._pending:
            frame = self._pending[0]
            located = self._locate(frame.stamp_ns)
            final = self._pose_final(frame.stamp_ns)
            waited_s = now - frame.arrived_s
            awaited = [name for name in self._waiting_for(frame, located) if name != "pose"]
            results_overtaken = bool(awaited) and self._results_overtaken(frame)
            if waited_s >= self.timeout_s and (awaited or not final):
                self.counters["timeout"] += 1
                if self.degrade:
                    self._silent |= self.required - frame.results.keys()
            elif located is None and final:
                self.counters["overtaken"] += 1  # odometry went past the stamp: no pose will come
            elif awaited and not results_overtaken:
                break  # a result may still come
            elif not final:
                # Results are settled, the pose is not: odometry past the stamp may still come (an
                # image can be taken before the odometry sent with it), else the held pose will do.
                if located is None or waited_s < self.pose_wait_s:
                    break
                self.counters["held_pose"] += 1
            elif results_overtaken:
                self.counters["overtaken"] += 1
            self._pending.pop(0)
            self._emit(frame, located)
        self._prune_early()
        out, self._out = self._out, []
        return out

    def next_deadline_s(self) -> float | None:
        """When ``drain()`` next releases a frame without any new input (the oldest frame's pose
        wait or timeout, on the join's clock); None while no frame waits. The owner can arm a
        timer for that moment instead of polling."""
        if not self._pending:
            return None
        frame = self._pending[0]
        located = self._locate(frame.stamp_ns)
        awaited = [name for name in self._waiting_for(frame, located) if name != "pose"]
        if located is not None and (not awaited or self._results_overtaken(frame)):
            # results settled, waiting only for odometry past its stamp (else drain() released it already)
            return frame.arrived_s + min(self.pose_wait_s, self.timeout_s)
        return frame.arrived_s + self.timeout_s

    def flush(self) -> list[JoinedFrame[ImageT]]:
        """Give up waiting: emit every pending frame, ready or skipped (shutdown, map save)."""
        out = self.drain()
        while self._pending:
            frame = self._pending.pop(0)
            self._emit(frame, self._locate(frame.stamp_ns))
        self._prune_early()
        out += self._out
        self._out = []
        return out

    def reset(self) -> None:
        """Forget every pending frame and result, and the trajectory: for when time restarts (a looped
        bag), after which nothing waiting can be matched any more. Call ``flush`` first to keep them."""
        self._pending.clear()
        for early in self._early.values():
            early.clear()
        self._latest_result_ns.clear()
        self._silent.clear()
        self._latest_pose_ns = None
        self._last_emitted_ns = None
        self._out.clear()
        self._trajectory.reset()

    def __len__(self) -> int:
        """Frames waiting for inputs."""
        return len(self._pending)

    @property
    def early_results(self) -> int:
        """Results held for images that have not arrived yet."""
        return sum(len(early) for early in self._early.values())

    # --- internals ------------------------------------------------------------------------

    def _locate(self, stamp_ns: int) -> tuple[PoseSample, float] | None:
        pose = self._trajectory.pose_at(stamp_ns)
        path_position = self._trajectory.path_position_at(stamp_ns) if pose is not None else None
        return None if pose is None or path_position is None else (pose, path_position)

    def _pose_final(self, stamp_ns: int) -> bool:
        """Odometry at or past the stamp has arrived, so the pose is interpolated, not held."""
        return self._latest_pose_ns is not None and self._latest_pose_ns >= stamp_ns

    def _missing(self, frame: _Pending[ImageT], located: tuple[PoseSample, float] | None) -> tuple[str, ...]:
        """Every input the frame lacks now: the pose, then the required channels by name."""
        missing = [] if located is not None else ["pose"]
        missing += sorted(str(channel) for channel in self.required - frame.results.keys())
        return tuple(missing)

    def _waiting_for(self, frame: _Pending[ImageT], located: tuple[PoseSample, float] | None) -> tuple[str, ...]:
        """The missing inputs worth waiting for: a silent channel's result is not (degrade only)."""
        silent = {str(channel) for channel in self._silent} if self.degrade else set()
        return tuple(name for name in self._missing(frame, located) if name not in silent)

    def _answered(self, channel: Channel, stamp_ns: int) -> None:
        """A result met its image: the producer has answered up to here (the overtaken rule's
        evidence). A result whose image has not come proves nothing: its stamp may be bogus."""
        latest = self._latest_result_ns.get(channel)
        if latest is None or stamp_ns > latest:
            self._latest_result_ns[channel] = stamp_ns

    def _results_overtaken(self, frame: _Pending[ImageT]) -> bool:
        """True when a missing result provably never arrives: its producer already answered a newer frame."""
        missing_results = self.required - frame.results.keys()
        return any(self._latest_result_ns.get(channel, frame.stamp_ns) > frame.stamp_ns for channel in missing_results)

    def _skip_now(self, stamp_ns: int, image: ImageT, reason: SkipReason) -> None:
        self.counters[f"skipped_{reason}"] += 1
        self._out.append(JoinedFrame(stamp_ns, image, None, None, {}, reason, ()))

    def _emit(
        self, frame: _Pending[ImageT], located: tuple[PoseSample, float] | None, reason: SkipReason | None = None
    ) -> None:
        """Queue a frame for output: ready when it has a pose and (unless ``degrade``) every required
        result, else skipped for its first missing input."""
        pose, path_position = located if located is not None else (None, None)
        missing = self._missing(frame, located)
        if reason is None and missing and (missing[0] == "pose" or not self.degrade):
            reason = SkipReason.NO_POSE if missing[0] == "pose" else _MISSING_REASON[Channel(missing[0])]
        self.counters["ready" if reason is None else f"skipped_{reason}"] += 1
        if reason is None:
            for name in missing:
                self.counters[f"decided_without_{name}"] += 1
        self._out.append(JoinedFrame(frame.stamp_ns, frame.image, pose, path_position, dict(frame.results), reason, missing))
        self._last_emitted_ns = frame.stamp_ns

    def _prune_early(self) -> None:
        """Early results at or before the last emitted frame can never meet their image."""
        if self._last_emitted_ns is None:
            return
        for early in self._early.values():
            stale = [stamp for stamp in early if stamp <= self._last_emitted_ns]
            for stamp in stale:
                del early[stamp]
            self.counters["orphan_result"] += len(stale)
