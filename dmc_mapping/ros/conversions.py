"""Stamps and poses between ROS messages and the core's plain types."""

from __future__ import annotations

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose
from nav_msgs.msg import Odometry

from dmc_mapping.core.trajectory import PoseSample

_NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    sec, nanosec = divmod(int(ns), _NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def odometry_to_pose(msg: Odometry) -> PoseSample:
    """The odometry pose at its header stamp; validity (NaN, jumps) is judged by the Trajectory."""
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    return PoseSample(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        position=(float(p.x), float(p.y), float(p.z)),
        orientation=(float(q.x), float(q.y), float(q.z), float(q.w)),
    )


def pose_to_msg(sample: PoseSample) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in sample.position)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in sample.orientation)
    return pose
