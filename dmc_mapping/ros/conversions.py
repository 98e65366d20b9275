"""Stamps and poses of ROS messages built from the core's plain types.

Reading a stamp or an odometry pose needs no message type, so those live in ``core.trajectory``
(``stamp_to_ns``, ``odometry_to_pose``: bag readers use them too); building a message does.
"""

from __future__ import annotations

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose

from dmc_mapping.core.trajectory import PoseSample

_NS_PER_S = 1_000_000_000


def ns_to_stamp(ns: int) -> Time:
    sec, nanosec = divmod(int(ns), _NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def pose_to_msg(sample: PoseSample) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in sample.position)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in sample.orientation)
    return pose
