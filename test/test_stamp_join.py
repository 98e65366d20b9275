"""The stamp join pairs images with results and poses, and gives up on frames only for a reason."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmc_mapping.core.sampling import Strategy
from dmc_mapping.core.trajectory import PoseSample, Trajectory
from dmc_mapping.ros.stamp_join import Channel, JoinedFrame, SkipReason, StampJoin, required_channels

MS = 1_000_000
IDENTITY = (0.0, 0.0, 0.0, 1.0)
BOTH = (Channel.SCENE, Channel.MEMORABILITY)


class FakeClock:
    """Wall time under the test's control, so timeouts are exercised without sleeping."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def pose(stamp_ns: int, x: float) -> PoseSample:
    return PoseSample(stamp_ns, (x, 0.0, 0.0), IDENTITY)


def make_join(required=BOTH, **kwargs) -> tuple[StampJoin[str], FakeClock]:
    clock = FakeClock()
    trajectory = Trajectory(max_extrapolation_ns=kwargs.pop("max_extrapolation_ns", 100 * MS))
    return StampJoin(trajectory, required, clock=clock, **kwargs), clock


def odometry_until(join: StampJoin, end_ns: int, step_ns: int = 50 * MS, speed_m_per_s: float = 1.0) -> None:
    """Odometry from 0 to ``end_ns`` along x at a constant speed."""
    for stamp in range(0, end_ns + 1, step_ns):
        join.add_pose(pose(stamp, speed_m_per_s * stamp / 1e9))


def stamps(frames: list[JoinedFrame]) -> list[int]:
    return [f.stamp_ns for f in frames]


@pytest.mark.parametrize(
    ("strategy", "expected"),
    [
        (Strategy.DISTANCE, set()),
        (Strategy.MEMORABILITY, {Channel.MEMORABILITY}),
        (Strategy.CONTEXT, {Channel.SCENE}),
        (Strategy.DMC, {Channel.SCENE, Channel.MEMORABILITY}),
        ("dmc", {Channel.SCENE, Channel.MEMORABILITY}),
    ],
)
def test_required_channels_follow_the_strategy(strategy, expected) -> None:
    assert required_channels(strategy) == expected


def test_unknown_strategy_is_refused() -> None:
    with pytest.raises(ValueError):
        required_channels("random")


def test_frame_with_everything_is_ready_with_interpolated_pose() -> None:
    join, _ = make_join()
    odometry_until(join, 400 * MS)
    join.add_image(125 * MS, "img")
    join.add_result(Channel.SCENE, 125 * MS, "scene")
    assert join.drain() == []  # memorability still missing
    join.add_result(Channel.MEMORABILITY, 125 * MS, 0.8)
    (frame,) = join.drain()
    assert frame.ready and frame.skip_reason is None
    assert frame.image == "img"
    assert frame.result(Channel.SCENE) == "scene" and frame.result(Channel.MEMORABILITY) == 0.8
    assert frame.pose.position == pytest.approx((0.125, 0.0, 0.0))
    assert frame.path_position == pytest.approx(0.125)
    assert len(join) == 0


def test_results_arriving_before_their_image_are_matched() -> None:
    join, _ = make_join()
    odometry_until(join, 400 * MS)
    join.add_result(Channel.SCENE, 200 * MS, "scene")
    join.add_result(Channel.MEMORABILITY, 200 * MS, 0.3)
    assert join.drain() == []
    assert join.early_results == 2
    join.add_image(200 * MS, "img")
    (frame,) = join.drain()
    assert frame.ready and frame.results == {Channel.SCENE: "scene", Channel.MEMORABILITY: 0.3}
    assert join.early_results == 0


def test_frame_waits_for_odometry_past_its_stamp() -> None:
    join, clock = make_join(required=(), pose_wait_s=0.1)
    odometry_until(join, 100 * MS)
    join.add_image(120 * MS, "img")
    assert join.drain() == []  # the held pose of 100 ms would do, but interpolation is better
    clock.now += 0.05
    join.add_pose(pose(150 * MS, 0.15))
    (frame,) = join.drain()
    assert frame.ready and frame.pose.position[0] == pytest.approx(0.12)
    assert join.counters["held_pose"] == 0


def test_strict_timeout_skips_a_frame_whose_result_never_comes() -> None:
    join, clock = make_join(timeout_s=2.0, degrade=False)
    odometry_until(join, 400 * MS)
    join.add_image(100 * MS, "img")
    join.add_result(Channel.MEMORABILITY, 100 * MS, 0.5)
    clock.now += 1.9
    assert join.drain() == []
    clock.now += 0.2
    (frame,) = join.drain()
    assert not frame.ready
    assert frame.skip_reason is SkipReason.NO_SCENE
    assert frame.missing == ("scene",)
    assert join.counters["timeout"] == 1 and join.counters["skipped_no_scene"] == 1


def test_the_next_deadline_is_when_drain_releases_a_frame_without_new_input() -> None:
    join, clock = make_join(required=(Channel.SCENE,), pose_wait_s=0.1, timeout_s=2.0, degrade=False)
    assert join.next_deadline_s() is None
    odometry_until(join, 100 * MS)
    join.add_image(80 * MS, "waits for its scene result")
    arrived = clock.now
    assert join.next_deadline_s() == pytest.approx(arrived + 2.0)
    clock.now = arrived + 1.99
    assert join.drain() == []
    clock.now = arrived + 2.0 + 1e-6
    (frame,) = join.drain()
    assert frame.skip_reason is SkipReason.NO_SCENE
    assert join.next_deadline_s() is None
    # complete, but newer than the last odometry: released at the pose wait, not the timeout
    join.add_image(150 * MS, "waits for odometry past it")
    join.add_result(Channel.SCENE, 150 * MS, "scene")
    arrived = clock.now
    assert join.drain() == []
    assert join.next_deadline_s() == pytest.approx(arrived + 0.1)
    clock.now = arrived + 0.1 + 1e-6  # a timer fires just after its deadline
    (frame,) = join.drain()
    assert frame.ready and join.counters["held_pose"] == 1


def test_after_pose_wait_a_complete_frame_settles_for_the_held_pose() -> None:
    """The last frames of a recording, and lock-step replays that hold odometry back until a decision."""
    join, clock = make_join(required=(Channel.SCENE,), pose_wait_s=0.1, timeout_s=5.0)
    odometry_until(join, 100 * MS)
    join.add_image(150 * MS, "last frame")  # 50 ms after the last odometry, within extrapolation
    clock.now += 0.2
    assert join.drain() == []  # the scene result is still missing: pose_wait does not release it
    join.add_result(Channel.SCENE, 150 * MS, "scene")
    (frame,) = join.drain()
    assert frame.ready and frame.pose.position[0] == pytest.approx(0.1)
    assert join.counters["held_pose"] == 1


def test_beyond_the_extrapolation_limit_no_pose_is_held() -> None:
    join, clock = make_join(required=(), pose_wait_s=0.1, timeout_s=1.0, max_extrapolation_ns=100 * MS)
    odometry_until(join, 100 * MS)
    join.add_image(300 * MS, "far ahead of odometry")
    clock.now += 0.5
    assert join.drain() == []
    clock.now += 0.5
    (frame,) = join.drain()
    assert frame.skip_reason is SkipReason.NO_POSE


def test_without_any_odometry_frames_time_out_as_no_pose() -> None:
    join, clock = make_join(required=(Channel.SCENE,), timeout_s=1.0)
    join.add_image(100 * MS, "img")
    join.add_result(Channel.SCENE, 100 * MS, "scene")
    assert join.drain() == []
    clock.now += 1.0
    (frame,) = join.drain()
    assert frame.skip_reason is SkipReason.NO_POSE and frame.missing == ("pose",)


def test_image_before_the_first_odometry_is_skipped_as_soon_as_odometry_passes_it() -> None:
    join, _ = make_join(required=())
    join.add_image(100 * MS, "too early")
    for stamp in range(1000 * MS, 1300 * MS, 50 * MS):
        join.add_pose(pose(stamp, stamp / 1e9))
    (frame,) = join.drain()
    assert frame.skip_reason is SkipReason.NO_POSE
    assert join.counters["overtaken"] == 1


def test_a_newer_result_means_the_producer_skipped_the_waiting_frame() -> None:
    join, _ = make_join(timeout_s=60.0, degrade=False)
    odometry_until(join, 1000 * MS)
    join.add_image(100 * MS, "a")
    join.add_result(Channel.SCENE, 100 * MS, "scene a")
    join.add_image(200 * MS, "b")
    assert join.drain() == []
    # The memorability node skipped frame a (e.g. min_process_distance) and went on to b.
    join.add_result(Channel.MEMORABILITY, 200 * MS, 0.9)
    out = join.drain()
    assert stamps(out) == [100 * MS]
    assert out[0].skip_reason is SkipReason.NO_MEMORABILITY
    join.add_result(Channel.SCENE, 200 * MS, "scene b")
    (b,) = join.drain()
    assert b.ready and b.image == "b"


def test_an_overtaken_older_frame_leaves_skipped_just_before_the_newer_one() -> None:
    join, clock = make_join(timeout_s=1.0, degrade=False)
    odometry_until(join, 1000 * MS)
    join.add_image(100 * MS, "a")
    join.add_image(200 * MS, "b")
    join.add_result(Channel.MEMORABILITY, 100 * MS, 0.1)
    join.add_result(Channel.MEMORABILITY, 200 * MS, 0.2)
    assert join.drain() == []  # a may still get its scene result: b waits behind it
    join.add_result(Channel.SCENE, 200 * MS, "scene b")  # overtakes a: a can no longer complete
    out = join.drain()
    assert clock.now == 100.0  # resolved without waiting for the timeout
    assert [(f.stamp_ns, f.ready) for f in out] == [(100 * MS, False), (200 * MS, True)]


def test_strict_full_buffer_evicts_the_oldest_frames_and_counts_them() -> None:
    join, _ = make_join(max_frames=3, timeout_s=60.0, degrade=False)
    odometry_until(join, 1000 * MS)
    for i in range(1, 6):
        join.add_image(i * 100 * MS, f"img{i}")
    out = join.drain()
    assert stamps(out) == [100 * MS, 200 * MS]
    assert all(f.skip_reason is SkipReason.EVICTED for f in out)
    assert join.counters["skipped_evicted"] == 2
    assert len(join) == 3


def test_distance_strategy_needs_no_results_and_memorability_needs_only_memorability() -> None:
    join, _ = make_join(required=required_channels(Strategy.DISTANCE))
    odometry_until(join, 1000 * MS)
    join.add_image(100 * MS, "a")
    (a,) = join.drain()
    assert a.ready and a.results == {}

    join.required = required_channels(Strategy.MEMORABILITY)
    join.add_image(200 * MS, "b")
    assert join.drain() == []
    join.add_result(Channel.MEMORABILITY, 200 * MS, 0.4)
    (b,) = join.drain()
    assert b.ready and b.result(Channel.SCENE) is None


def test_changing_the_strategy_releases_frames_that_no_longer_need_a_result() -> None:
    join, _ = make_join(required=required_channels(Strategy.DMC), timeout_s=60.0)
    odometry_until(join, 1000 * MS)
    join.add_image(100 * MS, "a")
    join.add_result(Channel.SCENE, 100 * MS, "scene")
    assert join.drain() == []
    join.required = required_channels(Strategy.CONTEXT)
    (a,) = join.drain()
    assert a.ready


def test_a_frame_overtaken_by_results_still_waits_for_its_odometry() -> None:
    """The mapper can take an image before the odometry sent with it while the networks have already
    answered a newer frame: the results are settled, the pose is still coming."""
    join, clock = make_join(timeout_s=2.0, pose_wait_s=0.1, max_extrapolation_ns=100 * MS)
    odometry_until(join, 50 * MS)
    join.add_image(200 * MS, "a")  # beyond the last odometry's extrapolation: no pose to hold yet
    join.add_result(Channel.SCENE, 233 * MS, "newer")
    join.add_result(Channel.MEMORABILITY, 233 * MS, 0.5)
    join.add_image(233 * MS, "b")  # the newer results meet their image: a's results never come
    clock.now += 0.5
    assert join.drain() == []  # overtaken, but its odometry has not come
    join.add_pose(pose(200 * MS, 0.2))
    a, b = join.drain()  # b has its results and takes the pose held from 200 ms
    assert a.ready and a.pose.position[0] == pytest.approx(0.2) and set(a.missing) == {"scene", "memorability"}
    assert b.ready and b.missing == ()


def test_old_and_duplicate_images_are_skipped_at_once() -> None:
    join, _ = make_join(required=())
    odometry_until(join, 1000 * MS)
    join.add_image(300 * MS, "c")
    assert stamps(join.drain()) == [300 * MS]
    join.add_image(300 * MS, "c again")
    join.add_image(200 * MS, "b, late")
    join.add_image(500 * MS, "e")
    join.add_image(500 * MS, "e again")
    out = join.drain()
    reasons = {f.image: f.skip_reason for f in out}
    assert reasons == {
        "c again": SkipReason.DUPLICATE_STAMP,
        "b, late": SkipReason.OUT_OF_ORDER,
        "e again": SkipReason.DUPLICATE_STAMP,
        "e": None,
    }


def test_late_duplicate_and_orphan_results_are_counted_not_matched() -> None:
    join, clock = make_join(timeout_s=1.0, degrade=False)
    odometry_until(join, 1000 * MS)
    join.add_image(100 * MS, "a")
    join.add_result(Channel.SCENE, 100 * MS, "scene")
    join.add_result(Channel.SCENE, 100 * MS, "scene twice")
    clock.now += 1.0
    (a,) = join.drain()
    assert a.skip_reason is SkipReason.NO_MEMORABILITY and a.result(Channel.SCENE) == "scene"
    join.add_result(Channel.MEMORABILITY, 100 * MS, 0.5)  # too late
    join.add_result(Channel.MEMORABILITY, 150 * MS, 0.5)  # its image never comes
    join.add_image(200 * MS, "b")
    join.add_result(Channel.SCENE, 200 * MS, "scene b")
    join.add_result(Channel.MEMORABILITY, 200 * MS, 0.7)
    (b,) = join.drain()
    assert b.ready
    assert join.counters["duplicate_result"] == 1
    assert join.counters["late_result"] == 1
    assert join.counters["orphan_result"] == 1
    assert join.early_results == 0


def test_early_results_are_bounded_and_the_farthest_future_goes_first() -> None:
    join, _ = make_join(max_frames=2, max_early_results=3)
    odometry_until(join, 1000 * MS)
    for i in range(10):
        join.add_result(Channel.SCENE, (900 - i) * MS, "bogus, far ahead")
    join.add_result(Channel.SCENE, 100 * MS, "real")
    assert join.early_results == 3
    assert join.counters["orphan_result"] == 8
    join.add_image(100 * MS, "a")
    join.add_result(Channel.MEMORABILITY, 100 * MS, 0.5)
    (a,) = join.drain()
    assert a.ready and a.result(Channel.SCENE) == "real"


def test_a_timed_out_frame_is_decided_by_the_branches_it_has() -> None:
    join, clock = make_join(timeout_s=2.0)
    odometry_until(join, 400 * MS)
    join.add_image(100 * MS, "img")
    join.add_result(Channel.MEMORABILITY, 100 * MS, 0.5)
    clock.now += 2.1
    (frame,) = join.drain()
    assert frame.ready and frame.missing == ("scene",)
    assert frame.result(Channel.MEMORABILITY) == 0.5
    assert join.counters["decided_without_scene"] == 1 and join.counters["timeout"] == 1


def test_a_silent_channel_holds_no_frame_until_it_speaks_again() -> None:
    """The scene classifier is down: after one timeout, frames are decided as they come."""
    join, clock = make_join(timeout_s=2.0)
    odometry_until(join, 2000 * MS)
    join.add_image(100 * MS, "first")
    join.add_result(Channel.MEMORABILITY, 100 * MS, 0.5)
    clock.now += 2.1
    assert stamps(join.drain()) == [100 * MS]
    join.add_image(200 * MS, "second")
    join.add_result(Channel.MEMORABILITY, 200 * MS, 0.5)
    (second,) = join.drain()  # no wait: the scene channel is silent
    assert second.ready and second.missing == ("scene",)
    join.add_image(300 * MS, "third")
    join.add_result(Channel.SCENE, 300 * MS, "back")  # the classifier is back: frames wait for it again
    join.add_image(400 * MS, "fourth")
    join.add_result(Channel.MEMORABILITY, 400 * MS, 0.5)
    (third,) = join.drain()  # overtaken: memorability of 400 came, 300's never will
    assert third.ready and third.missing == ("memorability",)
    assert join.drain() == []  # fourth waits for its scene result
    join.add_result(Channel.SCENE, 400 * MS, "scene")
    (fourth,) = join.drain()
    assert fourth.ready and fourth.missing == ()


def test_a_full_buffer_decides_its_oldest_frame_when_it_has_a_pose() -> None:
    join, _ = make_join(max_frames=3, timeout_s=60.0)
    odometry_until(join, 1000 * MS)
    for i in range(1, 6):
        join.add_image(i * 100 * MS, f"img{i}")
    out = join.drain()
    assert stamps(out) == [100 * MS, 200 * MS]
    assert all(f.ready and f.missing == ("memorability", "scene") for f in out)
    assert join.counters["evicted"] == 2 and join.counters["skipped_evicted"] == 0


def test_stamps_far_ahead_of_odometry_are_refused() -> None:
    join, _ = make_join(required=(Channel.SCENE,), max_future_s=10.0)
    odometry_until(join, 1000 * MS)
    join.add_image(3600 * 10**9, "an hour ahead")
    join.add_result(Channel.SCENE, 3600 * 10**9, "an hour ahead")
    (bogus,) = join.drain()
    assert bogus.skip_reason is SkipReason.FUTURE_STAMP
    assert join.counters["future_result"] == 1 and join.early_results == 0
    join.add_image(500 * MS, "real")  # not out of order: the bogus stamp never became the newest
    join.add_result(Channel.SCENE, 500 * MS, "scene")
    (real,) = join.drain()
    assert real.ready


def test_before_any_odometry_the_clock_is_the_reference_for_future_stamps() -> None:
    now = [0]
    join, _ = make_join(required=(), max_future_s=10.0, now_ns=lambda: now[0])
    join.add_image(3600 * 10**9, "no reference yet: accepted")
    assert join.drain() == []
    now[0] = 100 * 10**9
    join.add_image(3700 * 10**9, "an hour ahead of the clock")
    assert [f.skip_reason for f in join.drain()] == [SkipReason.FUTURE_STAMP]


def test_flush_emits_every_pending_frame_and_reset_forgets_everything() -> None:
    join, _ = make_join(timeout_s=60.0, degrade=False)
    odometry_until(join, 1000 * MS)
    join.add_image(100 * MS, "a")
    join.add_image(200 * MS, "b")
    join.add_result(Channel.SCENE, 200 * MS, "scene b")
    join.add_result(Channel.MEMORABILITY, 200 * MS, 0.2)
    join.add_result(Channel.SCENE, 300 * MS, "early")
    out = join.flush()
    assert [(f.stamp_ns, f.ready) for f in out] == [(100 * MS, False), (200 * MS, True)]
    assert len(join) == 0

    join.add_image(500 * MS, "c")
    join.reset()
    assert len(join) == 0 and join.early_results == 0
    join.add_image(100 * MS, "a after reset")  # not out of order any more: the past is forgotten
    assert join.drain() == []  # and the trajectory is empty again
    assert join.flush()[0].skip_reason is SkipReason.NO_POSE


def test_invalid_construction_is_refused() -> None:
    with pytest.raises(ValueError, match="max_frames"):
        StampJoin(Trajectory(), max_frames=0)
    with pytest.raises(ValueError, match="timeout_s"):
        StampJoin(Trajectory(), timeout_s=0.0)
    with pytest.raises(ValueError, match="pose_wait_s"):
        StampJoin(Trajectory(), pose_wait_s=-1.0)
    with pytest.raises(ValueError, match="max_future_s"):
        StampJoin(Trajectory(), max_future_s=-1.0)


@st.composite
def interleavings(draw):
    """Frames with or without each result, their events in any order, odometry throughout."""
    n = draw(st.integers(min_value=1, max_value=12))
    frames = [(i, draw(st.booleans()), draw(st.booleans())) for i in range(1, n + 1)]
    events = []
    for i, has_scene, has_mem in frames:
        events.append(("image", i))
        if has_scene:
            events.append(("scene", i))
        if has_mem:
            events.append(("mem", i))
    order = draw(st.permutations(events))
    ticks = draw(st.lists(st.floats(min_value=0.0, max_value=0.6), min_size=len(order), max_size=len(order)))
    strategy = draw(st.sampled_from(list(Strategy)))
    max_frames = draw(st.integers(min_value=1, max_value=6))
    degrade = draw(st.booleans())
    return frames, order, ticks, strategy, max_frames, degrade


@settings(max_examples=150, deadline=None)
@given(interleavings())
def test_every_image_leaves_exactly_once_and_ready_means_complete(case) -> None:
    """Strict: ready means every required result. Degraded: ready names what it lacks in ``missing``."""
    frames, order, ticks, strategy, max_frames, degrade = case
    required = required_channels(strategy)
    join, clock = make_join(required=required, max_frames=max_frames, timeout_s=1.0, degrade=degrade)
    odometry_until(join, 2000 * MS)
    out: list[JoinedFrame] = []
    for (kind, i), tick in zip(order, ticks, strict=True):
        stamp = i * 100 * MS
        if kind == "image":
            join.add_image(stamp, i)
        else:
            join.add_result(Channel.SCENE if kind == "scene" else Channel.MEMORABILITY, stamp, i)
        clock.now += tick
        out += join.drain()
    out += join.flush()

    assert sorted(f.image for f in out) == [i for i, _, _ in frames]
    ready = [f for f in out if f.ready]
    for frame in ready:
        absent = {str(c) for c in required - frame.results.keys()}
        assert set(frame.missing) == absent and "pose" not in frame.missing
        assert degrade or not absent
    assert stamps(ready) == sorted(stamps(ready))
    published = {
        i: {c for c, has in ((Channel.SCENE, has_scene), (Channel.MEMORABILITY, has_mem)) if has}
        for i, has_scene, has_mem in frames
    }
    for frame in out:
        assert frame.results.keys() <= published[frame.image]
        if not frame.ready:
            assert frame.skip_reason is not None


def test_a_result_stamped_ahead_of_every_image_gives_up_on_no_frame() -> None:
    """One scene result stamped 9 s ahead (bogus): the frames before it still wait for their own."""
    join, _ = make_join(timeout_s=60.0)
    odometry_until(join, 2000 * MS)
    join.add_result(Channel.SCENE, 9100 * MS, "bogus")
    for stamp in (100 * MS, 200 * MS):
        join.add_image(stamp, f"frame {stamp}")
        join.add_result(Channel.MEMORABILITY, stamp, 0.5)
    assert join.drain() == [] and join.counters["overtaken"] == 0
    for stamp in (100 * MS, 200 * MS):
        join.add_result(Channel.SCENE, stamp, "scene")
    assert [frame.missing for frame in join.drain()] == [(), ()]
