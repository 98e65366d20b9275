"""One map frame for a fleet (core.map_frame): hold until the localizer agrees with itself, then carry
odometry poses into the map frame; bounded and counted while a robot never localizes."""

from __future__ import annotations

import math

import pytest

from dmc_mapping.core.map_frame import FrameState, MapFrameAlignment
from dmc_mapping.core.rigid_transform import RigidTransform


def yaw(angle: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2))


OFFSET = RigidTransform((20.0, -5.0, 0.0), yaw(math.pi / 2))  # map -> odom of the second robot


def test_the_first_robot_defines_the_frame_and_writes_at_once() -> None:
    own = MapFrameAlignment(join_existing=False)
    assert own.state is FrameState.OWN
    assert not own.observe(OFFSET, 0.0)
    assert own.to_map((1.0, 2.0, 0.0), yaw(0.3)) == ((1.0, 2.0, 0.0), yaw(0.3))


def test_a_joining_robot_waits_for_corrections_that_agree_over_its_driving() -> None:
    join = MapFrameAlignment(join_existing=True, confirmations=3, travel_m=5.0)
    assert join.state is FrameState.WAITING
    for i in range(5):
        assert join.hold(i) is None
    assert not join.observe(RigidTransform((60.0, 0.0, 0.0)), 0.0)  # wrong matches
    assert not join.observe(RigidTransform((90.0, 0.0, 0.0)), 1.0)
    assert not join.observe(OFFSET, 2.0)
    assert not join.observe(OFFSET, 4.0)  # 4 m driven: not yet
    assert not join.observe(OFFSET, 5.0)  # 0 .. 5 m: 3 of 5 agree, less than two thirds
    assert join.state is FrameState.WAITING
    assert join.observe(RigidTransform((20.5, -5.0, 0.0), yaw(math.pi / 2 + 0.05)), 6.0)  # 1 .. 6 m: 4 of 5
    assert join.state is FrameState.ALIGNED and join.release() == [0, 1, 2, 3, 4] and join.held == 0
    # the mean of the agreeing corrections (three of OFFSET, one 0.5 m and 0.05 rad off)
    position, orientation = join.to_map((1.0, 0.0, 0.0), yaw(0.0))
    assert position == pytest.approx((20.125, -4.0, 0.0), abs=0.02)
    assert orientation == pytest.approx(yaw(math.pi / 2 + 0.0125), abs=1e-4)


def test_a_localizer_stuck_on_one_keyframe_never_aligns_a_driving_robot() -> None:
    """Matching the map's last keyframe while driving on: each correction moves with the robot, by
    less than the agreement per frame, so any few in a row agree, but not two thirds over 10 m."""
    join = MapFrameAlignment(join_existing=True, confirmations=3, travel_m=10.0)
    for step in range(100):
        assert not join.observe(RigidTransform((20.0 + 0.5 * step, -5.0, 0.0), OFFSET.rotation), 0.5 * step)
    assert join.state is FrameState.WAITING


def test_corrections_follow_drift_but_disagreeing_ones_do_not_move_the_frame() -> None:
    join = MapFrameAlignment(join_existing=True, confirmations=2, travel_m=2.0)
    join.observe(OFFSET, 0.0)
    assert join.observe(OFFSET, 2.0)
    join.observe(RigidTransform((21.0, -5.0, 0.0), OFFSET.rotation), 4.0)
    drifted = join.correction  # the window 2 .. 4 m agrees within 2 m: its mean
    assert drifted.translation == pytest.approx((20.5, -5.0, 0.0))
    join.observe(RigidTransform((80.0, 0.0, 0.0)), 6.0)  # a wrong confident match: 1 of 2 agree
    assert join.correction == drifted and join.counts["corrections_disagreeing"] == 1
    join.observe(RigidTransform((80.0, 0.0, 0.0), yaw(math.pi / 2 + 0.5)), 8.0)  # in place, heading off
    assert join.correction == drifted


def test_a_restarted_odometry_starts_the_window_again() -> None:
    join = MapFrameAlignment(join_existing=True, confirmations=2, travel_m=5.0)
    join.observe(RigidTransform((99.0, 0.0, 0.0)), 100.0)
    assert not join.observe(OFFSET, 0.0)  # path length went back: the old correction is forgotten
    assert join.observe(OFFSET, 5.0)


def test_a_robot_that_never_localizes_keeps_only_the_newest_keyframes_counted() -> None:
    join = MapFrameAlignment(join_existing=True, max_held=3)
    dropped = [join.hold(i) for i in range(5)]
    assert dropped == [None, None, None, 0, 1]
    assert join.held == 3 and join.counts["held"] == 5 and join.counts["held_dropped"] == 2
    assert join.release() == [2, 3, 4]


def test_invalid_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        MapFrameAlignment(join_existing=True, confirmations=0)
    with pytest.raises(ValueError):
        MapFrameAlignment(join_existing=True, agreement_m=0.0)
