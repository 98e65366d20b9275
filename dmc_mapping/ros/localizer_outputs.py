"""What the localizer publishes from a match: the messages of ``core.pose_estimate``'s estimate.

``localizer/pose`` (the robot in the map frame, now), ``localizer/match`` (the search's account)
and the map→odom correction, on ``localizer/map_to_odom`` from confident matches and, where
``tf2_ros`` is importable (a full ROS install), on /tf with every frame: the last correction,
stamped ``tolerance`` ahead, as amcl re-sends its transform between updates so that lookups at
the newest odometry succeed.
"""

from __future__ import annotations

import importlib.util
import math
import threading
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from rclpy.node import Node
from std_msgs.msg import Header

from dmc_mapping.core.localization import MatchResult
from dmc_mapping.core.pose_estimate import PoseEstimate
from dmc_mapping.core.rigid_transform import RigidTransform
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import result_array
from dmc_mapping.ros.odometry_input import Motion
from dmc_mapping.ros.qos import RESULT_QOS

#: a full ROS install: map→odom goes on /tf too
TF2_AVAILABLE = importlib.util.find_spec("tf2_ros") is not None
#: yaw variance (rad^2) of a pose with the keyframe's recorded heading (30 degrees standard deviation)
ORIENTATION_VARIANCE = 0.25
#: the variance of what the pose does not estimate, as robot_localization and nav2 read it: a term
#: so large that a filter fusing the pose ignores it (a 0 would claim certainty)
UNKNOWN_VARIANCE = 1.0e6
#: row-major 6x6 (x, y, z, roll, pitch, yaw) diagonal indices of geometry_msgs' covariance
X, Y, Z, ROLL, PITCH, YAW = (axis * 7 for axis in range(6))
#: row-major indices of the x-y correlation (row x column y, row y column x)
XY, YX = 1, 6


def pose_covariance(estimate: PoseEstimate) -> list[float]:
    """The row-major 6x6 covariance of a pose (REP 103 axes): x and y from the match (an ellipse
    along the route for a confident one: x-y correlated), the heading from the keyframe's recorded
    yaw when known; z, roll and pitch are not estimated (a place match on a ground route says
    nothing of them), so they carry :data:`UNKNOWN_VARIANCE`, not 0."""
    covariance = [0.0] * 36
    covariance[X], covariance[XY], covariance[Y] = estimate.uncertainty.covariance()
    covariance[YX] = covariance[XY]
    covariance[Z] = covariance[ROLL] = covariance[PITCH] = UNKNOWN_VARIANCE
    covariance[YAW] = ORIENTATION_VARIANCE if estimate.orientation_known else UNKNOWN_VARIANCE
    return covariance


def pose_message(estimate: PoseEstimate, map_frame: str) -> PoseWithCovarianceStamped:
    pose = PoseWithCovarianceStamped(header=Header(stamp=ns_to_stamp(estimate.stamp_ns), frame_id=map_frame))
    position, o = pose.pose.pose.position, pose.pose.pose.orientation
    position.x, position.y, position.z = estimate.pose.translation
    o.x, o.y, o.z, o.w = estimate.pose.rotation
    pose.pose.covariance = pose_covariance(estimate)
    return pose


def transform_message(transform: RigidTransform, stamp_ns: int, parent: str, child: str) -> TransformStamped:
    message = TransformStamped(header=Header(stamp=ns_to_stamp(stamp_ns), frame_id=parent), child_frame_id=child)
    t, r = message.transform.translation, message.transform.rotation
    t.x, t.y, t.z = transform.translation
    r.x, r.y, r.z, r.w = transform.rotation
    return message


def _finite_or_nan(value: float) -> object:
    return value if math.isfinite(value) else "nan"


def not_carried_reason(motion: Motion) -> str:
    """Why a pose was not carried to the newest odometry: the odometry's reason, else the keyframe's
    orientation was unknown (an older map: nothing to compose with)."""
    return motion.not_carried.value if motion.not_carried is not None else "no_orientation"


def match_values(result: MatchResult, estimate: PoseEstimate, prior: str, descriptor: str, motion: Motion,
                 map_keyframes: int) -> dict[str, object]:  # fmt: skip
    """The values of a ``localizer/match`` status (docs/localization.md lists them)."""
    values: dict[str, object] = {
        "keyframe_id": result.keyframe_id,
        "distance": result.distance,
        "score": result.score,
        "margin": _finite_or_nan(result.margin),
        "confident": result.confident,
        "reason": result.reason,
        "scene_class": result.scene_class,
        "window": result.window_label,
        "window_start_id": result.window_start_id,
        "window_end_id": result.window_end_id,
        "candidates": result.n_candidates,
        "velocity": result.velocity,
        "prior": prior,
        "spread_m": _finite_or_nan(result.spread_m),
        "off_map_m": result.off_map_m,
        "keyframe_spacing_m": result.keyframe_spacing_m,
        "map_keyframes": map_keyframes,
        "position_stddev_m": estimate.position_stddev_m,
        "cross_track_stddev_m": estimate.uncertainty.cross_m,
        "track_heading_rad": "" if estimate.uncertainty.heading is None else estimate.uncertainty.heading,
        **{f"stddev_{term}_m": value for term, value in estimate.terms.items()},
        "pose_stamp_ns": estimate.stamp_ns,
        "carried": estimate.carried,
        "not_carried": "" if estimate.carried else not_carried_reason(motion),
        "odom_wait_ms": 1000.0 * motion.waited_s,
        "descriptor": descriptor,
        "path_position": "" if motion.path_position is None else motion.path_position,
    }
    return values


#: /tf gets the last map→odom again at most this often between corrections (odometry may come at 100 Hz)
TF_RESEND_PERIOD_NS = 50_000_000


class LocalizerOutputs:
    """The localizer's publishers, and the last map→odom correction they re-send."""

    def __init__(self, node: Node, publish_tf: bool) -> None:
        self._node = node
        self._pose = node.create_publisher(PoseWithCovarianceStamped, "localizer/pose", RESULT_QOS)
        self._match = node.create_publisher(DiagnosticArray, "localizer/match", RESULT_QOS)
        self._correction_pub = node.create_publisher(TransformStamped, "localizer/map_to_odom", RESULT_QOS)
        self._broadcaster = self._make_broadcaster() if publish_tf else None
        self._lock = threading.Lock()  # the worker publishes, the odometry callback re-sends and forgets
        self._correction: TransformStamped | None = None
        self._epoch = 0  # odometry restarts so far: a correction computed before one is stale
        self._sent_ns = -TF_RESEND_PERIOD_NS  # the odometry stamp /tf was last sent for

    def _make_broadcaster(self) -> Any:
        if not TF2_AVAILABLE:
            self._node.get_logger().warning("publish_tf: tf2_ros is not importable here; map->odom is published "
                                            "on localizer/map_to_odom only")  # fmt: skip
            return None
        from tf2_ros import TransformBroadcaster  # a full ROS install only

        return TransformBroadcaster(self._node)

    def publish_pose(self, estimate: PoseEstimate, map_frame: str) -> None:
        self._pose.publish(pose_message(estimate, map_frame))

    def publish_match(self, header: Header, confident: bool, values: dict[str, object]) -> None:
        match_header = Header(stamp=header.stamp, frame_id=header.frame_id)
        message = "confident" if confident else "unconfident"
        self._match.publish(result_array(match_header, self._node.get_name(), message, values))

    @property
    def epoch(self) -> int:
        """Read before the odometry motion a correction is computed from (``publish_correction``)."""
        with self._lock:
            return self._epoch

    def publish_correction(self, estimate: PoseEstimate, confident: bool, map_frame: str, odom_frame: str,
                           tolerance_s: float, epoch: int) -> bool:  # fmt: skip
        """A confident match with a correction updates map->odom and /tf (True), unless the odometry
        restarted after ``epoch`` was read: the correction was then against the odometry before."""
        if not confident or estimate.map_to_odom is None:
            return False
        with self._lock:
            if epoch != self._epoch:
                return False
            self._correction = transform_message(estimate.map_to_odom, estimate.stamp_ns, map_frame, odom_frame)
            self._correction_pub.publish(self._correction)
            self._sent_ns = -TF_RESEND_PERIOD_NS
        self.resend_tf(estimate.stamp_ns, tolerance_s)
        return True

    def resend_tf(self, odom_stamp_ns: int, tolerance_s: float) -> None:
        """/tf gets the last correction again, stamped ``tolerance_s`` past the newest odometry, as
        amcl stamps it: a tf lookup at the odometry's time succeeds between two (slow) CNN frames."""
        if self._broadcaster is None:
            return
        with self._lock:
            last = self._correction
            if last is None or odom_stamp_ns < self._sent_ns + TF_RESEND_PERIOD_NS:
                return
            self._sent_ns = odom_stamp_ns
        ahead = Header(stamp=ns_to_stamp(odom_stamp_ns + int(tolerance_s * 1e9)), frame_id=last.header.frame_id)
        self._broadcaster.sendTransform(
            TransformStamped(header=ahead, child_frame_id=last.child_frame_id, transform=last.transform)
        )

    def forget_correction(self) -> None:
        """Odometry restarted: the correction was against the odometry before."""
        with self._lock:
            self._correction = None
            self._epoch += 1

    def destroy(self) -> None:
        for publisher in (self._pose, self._match, self._correction_pub):
            self._node.destroy_publisher(publisher)
        if self._broadcaster is not None:
            self._node.destroy_publisher(self._broadcaster.pub_tf)
