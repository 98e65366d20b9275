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
    assert not own.observe(OFFSET)
    assert own.to_map((1.0, 2.0, 0.0), yaw(0.3)) == ((1.0, 2.0, 0.0), yaw(0.3))


def test_a_joining_robot_waits_for_agreeing_corrections_then_writes_in_the_map_frame() -> None:
    join = MapFrameAlignment(join_existing=True, confirmations=3)
    assert join.state is FrameState.WAITING
    for i in range(5):
        assert join.hold(i) is None
    assert not join.observe(OFFSET)
    assert not join.observe(RigidTransform((60.0, 0.0, 0.0)))  # a wrong match breaks the run
    assert not join.observe(OFFSET)
    assert not join.observe(OFFSET)
    assert join.state is FrameState.WAITING
    assert join.observe(RigidTransform((20.5, -5.0, 0.0), yaw(math.pi / 2 + 0.05)))  # three agreeing in a row
    assert join.state is FrameState.ALIGNED and join.release() == [0, 1, 2, 3, 4] and join.held == 0
    position, orientation = join.to_map((1.0, 0.0, 0.0), yaw(0.0))
    assert position == pytest.approx((20.5, -4.0, 0.0), abs=0.06)
    assert orientation == pytest.approx(yaw(math.pi / 2 + 0.05))


def test_corrections_follow_drift_but_one_outlier_does_not_move_the_frame() -> None:
    join = MapFrameAlignment(join_existing=True, confirmations=2)
    join.observe(OFFSET)
    assert join.observe(OFFSET)
    drifted = RigidTransform((21.0, -5.0, 0.0), OFFSET.rotation)
    join.observe(drifted)
    assert join.correction == drifted
    join.observe(RigidTransform((80.0, 0.0, 0.0)))  # a wrong confident match
    assert join.correction == drifted and join.counts["corrections_disagreeing"] == 1
    turned = RigidTransform(OFFSET.translation, yaw(math.pi / 2 + 0.5))  # agrees in position, not heading
    join.observe(turned)
    assert join.correction == drifted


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
