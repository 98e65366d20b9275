"""Trajectory: path length, interpolation, and every kind of bad odometry skipped and counted."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmc_mapping.core.trajectory import PoseSample, Trajectory, slerp

IDENTITY = (0.0, 0.0, 0.0, 1.0)
MS = 1_000_000


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def sample(t_ms: int, x: float, y: float = 0.0, z: float = 0.0, q=IDENTITY) -> PoseSample:
    return PoseSample(t_ms * MS, (x, y, z), q)


def straight(trajectory: Trajectory, n: int = 5, step_m: float = 1.0, dt_ms: int = 100) -> None:
    for i in range(n):
        assert trajectory.add(sample(i * dt_ms, i * step_m))


def test_path_length_sums_the_steps() -> None:
    trajectory = Trajectory()
    for t, (x, y) in enumerate([(0, 0), (3, 4), (3, 0), (0, 0)]):
        assert trajectory.add(sample(t * 100, x, y))
    assert trajectory.path_length == pytest.approx(5 + 4 + 3)
    assert len(trajectory) == 4


def test_pose_and_path_position_are_interpolated_between_samples() -> None:
    trajectory = Trajectory()
    trajectory.add(sample(0, 0.0, q=yaw_quaternion(0.0)))
    trajectory.add(sample(100, 2.0, 2.0, q=yaw_quaternion(math.pi / 2)))
    pose = trajectory.pose_at(25 * MS)
    assert pose is not None and pose.stamp_ns == 25 * MS
    assert pose.position == pytest.approx((0.5, 0.5, 0.0))
    assert pose.orientation == pytest.approx(yaw_quaternion(math.pi / 8))
    assert trajectory.path_position_at(25 * MS) == pytest.approx(math.hypot(2, 2) / 4)
    exact = trajectory.pose_at(100 * MS)
    assert exact is not None and exact.position == (2.0, 2.0, 0.0)


def test_slerp_takes_the_short_way_and_stays_unit() -> None:
    a, b = yaw_quaternion(0.1), yaw_quaternion(-0.1)
    negated_b = tuple(-c for c in b)
    mid = slerp(a, negated_b, 0.5)
    assert math.sqrt(sum(c * c for c in mid)) == pytest.approx(1.0)
    # -b is the same rotation as b: the midpoint is yaw 0 (up to sign), not a half turn
    assert abs(mid[3]) == pytest.approx(1.0)


def test_outside_the_buffer_holds_the_end_pose_within_the_extrapolation_limit() -> None:
    trajectory = Trajectory(max_extrapolation_ns=50 * MS)
    straight(trajectory, n=3)  # t = 0, 100, 200 ms
    held = trajectory.pose_at(240 * MS)
    assert held is not None and held.position == (2.0, 0.0, 0.0)
    assert trajectory.path_position_at(240 * MS) == pytest.approx(2.0)
    assert trajectory.pose_at(251 * MS) is None
    assert trajectory.path_position_at(-60 * MS) is None
    assert trajectory.pose_at(-50 * MS) is not None


def test_empty_trajectory_has_no_pose() -> None:
    trajectory = Trajectory()
    assert trajectory.pose_at(0) is None and trajectory.path_position_at(0) is None
    assert trajectory.latest is None


@pytest.mark.parametrize(
    "bad",
    [
        PoseSample(500 * MS, (math.nan, 0.0, 0.0), IDENTITY),
        PoseSample(500 * MS, (0.0, math.inf, 0.0), IDENTITY),
        PoseSample(500 * MS, (0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0)),
        PoseSample(500 * MS, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)),
        PoseSample(math.nan, (0.0, 0.0, 0.0), IDENTITY),  # type: ignore[arg-type]
        PoseSample(500 * MS, (0.0, 0.0), IDENTITY),  # type: ignore[arg-type]
        PoseSample(-1, (0.0, 0.0, 0.0), IDENTITY),
    ],
)
def test_non_finite_samples_are_skipped_and_counted(bad: PoseSample) -> None:
    trajectory = Trajectory()
    straight(trajectory)
    assert trajectory.add(bad) is False
    assert trajectory.skipped == {"non_finite": 1}
    assert trajectory.path_length == pytest.approx(4.0)
    assert trajectory.add(sample(600, 5.0))
    assert trajectory.path_length == pytest.approx(5.0)


def test_duplicate_and_backwards_stamps_are_skipped_and_counted() -> None:
    trajectory = Trajectory()
    straight(trajectory)  # last stamp 400 ms at x = 4
    assert trajectory.add(sample(400, 4.5)) is False
    assert trajectory.add(sample(300, 40.0)) is False
    assert trajectory.skipped == {"duplicate_stamp": 1, "time_backwards": 1}
    assert trajectory.path_length == pytest.approx(4.0)
    assert trajectory.latest == sample(400, 4.0)


def test_a_single_jump_is_skipped_and_never_enters_the_path_length() -> None:
    trajectory = Trajectory(max_jump_m=10.0)
    straight(trajectory)
    assert trajectory.add(sample(500, 1000.0)) is False
    assert trajectory.add(sample(600, 5.0))
    assert trajectory.skipped == {"jump": 1}
    assert trajectory.path_length == pytest.approx(5.0)
    pose = trajectory.pose_at(550 * MS)
    assert pose is not None and pose.position == pytest.approx((4.75, 0.0, 0.0))


def test_an_odometry_reset_starts_a_new_segment_after_agreeing_samples() -> None:
    trajectory = Trajectory(max_jump_m=10.0, jump_confirmations=3)
    straight(trajectory)  # x = 0..4 at 0..400 ms
    assert trajectory.add(sample(500, 100.0)) is False
    assert trajectory.add(sample(600, 101.0)) is False
    assert trajectory.add(sample(700, 102.0)) is True  # third agreeing sample: a new origin
    assert trajectory.add(sample(800, 103.0)) is True
    assert trajectory.skipped == {"jump": 2}
    assert trajectory.segments_started == 1
    assert trajectory.path_length == pytest.approx(4.0 + 1.0)  # the break itself adds nothing
    assert trajectory.pose_at(550 * MS) is None  # no interpolation across the break
    assert trajectory.path_position_at(550 * MS) is None
    assert trajectory.path_position_at(750 * MS) == pytest.approx(4.5)


def test_scattered_jumps_never_confirm_a_new_segment() -> None:
    trajectory = Trajectory(max_jump_m=10.0, jump_confirmations=2)
    straight(trajectory)
    assert not trajectory.add(sample(500, 100.0))
    assert not trajectory.add(sample(600, -100.0))  # disagrees with the previous far sample
    assert not trajectory.add(sample(700, 300.0))
    assert trajectory.segments_started == 0 and trajectory.skipped["jump"] == 3


def test_memory_is_bounded_and_old_stamps_fall_out() -> None:
    trajectory = Trajectory(max_samples=10, max_extrapolation_ns=0)
    straight(trajectory, n=100)
    assert len(trajectory) == 10
    assert trajectory.path_length == pytest.approx(99.0)
    assert trajectory.pose_at(0) is None
    assert trajectory.path_position_at(9550 * MS) == pytest.approx(95.5)


def test_reset_forgets_everything() -> None:
    trajectory = Trajectory()
    straight(trajectory)
    trajectory.add(sample(0, 0.0))
    trajectory.reset()
    assert len(trajectory) == 0 and trajectory.path_length == 0.0 and not trajectory.skipped
    assert trajectory.add(sample(0, 7.0)) and trajectory.path_length == 0.0


@pytest.mark.parametrize(
    "kwargs",
    [{"max_jump_m": 0.0}, {"max_jump_m": math.nan}, {"max_extrapolation_ns": -1}, {"max_samples": 1},
     {"jump_confirmations": 0}],
)
def test_invalid_construction_is_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        Trajectory(**kwargs)


garbage = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-5.0, max_value=5.0),
)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(min_value=-3, max_value=10), garbage, garbage, st.booleans()),
        min_size=1,
        max_size=60,
    )
)
def test_path_length_is_finite_monotonic_and_pose_queries_never_fail(rows) -> None:
    trajectory = Trajectory(max_jump_m=3.0, max_samples=20)
    stamp_ms, previous_length, accepted_count = 0, 0.0, 0
    for dt, x, y, bad_quaternion in rows:
        stamp_ms += dt
        q = (0.0, 0.0, 0.0, 0.0) if bad_quaternion else IDENTITY
        accepted = trajectory.add(sample(stamp_ms, x, y, q=q))
        accepted_count += accepted
        assert math.isfinite(trajectory.path_length)
        assert trajectory.path_length >= previous_length
        assert trajectory.path_length - previous_length <= (3.0 if accepted else 0.0) + 1e-9
        previous_length = trajectory.path_length
        for query in (stamp_ms - 5, stamp_ms, stamp_ms + 5):
            position = trajectory.path_position_at(query * MS)
            pose = trajectory.pose_at(query * MS)
            assert (position is None) == (pose is None)
            if pose is not None:
                assert all(math.isfinite(v) for v in pose.position + pose.orientation)
    # every sample is either kept or counted under a reason
    assert accepted_count + sum(trajectory.skipped.values()) == len(rows)
