"""Stamps and odometry between ROS messages and the core's plain types."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry

from dmc_mapping.core.trajectory import PoseSample, odometry_to_pose, stamp_to_ns
from dmc_mapping.ros.conversions import ns_to_stamp, pose_to_msg


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789])
def test_stamp_round_trip(ns: int) -> None:
    stamp = ns_to_stamp(ns)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert stamp_to_ns(stamp) == ns


def test_stamp_to_ns_of_a_message_stamp() -> None:
    assert stamp_to_ns(Time(sec=12, nanosec=5)) == 12_000_000_005
    assert stamp_to_ns(SimpleNamespace(sec=12, nanosec=5)) == 12_000_000_005  # a rosbags stamp: fields only


def test_odometry_pose_round_trip() -> None:
    msg = Odometry()
    msg.header.stamp = Time(sec=3, nanosec=250)
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = 1.5, -2.0, 0.25
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = 0.6, 0.8
    sample = odometry_to_pose(msg)
    assert sample == PoseSample(3_000_000_250, (1.5, -2.0, 0.25), (0.0, 0.0, 0.6, 0.8))
    assert pose_to_msg(sample) == msg.pose.pose


def test_nan_odometry_passes_through_for_the_trajectory_to_judge() -> None:
    msg = Odometry()
    msg.pose.pose.position.x = float("nan")
    sample = odometry_to_pose(msg)
    assert sample.position[0] != sample.position[0]
