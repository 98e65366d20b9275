"""The map as the mapper announces it: the latched keyframe topics and the whole-map views.

A keyframe goes out on three topics with the image's exact header, so an exact-time synchronizer
pairs them: ``visual_map/keyframes`` (the image), ``visual_map/keyframe_poses`` (the odometry pose
at its stamp) and ``visual_map/keyframe_info`` (id, class, scores, reason, pose), all transient
local of depth ``keyframe_history``. ``visual_map/path`` and ``visual_map/markers`` carry the whole
map (``core.map_views``: the view ``map export`` draws too), latched, so a late RViz sees the map
so far. ``visual_map/decisions`` (one per frame) is the mapper's own and stays in the node.
"""

from __future__ import annotations

import math
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from dmc_mapping.core.map_views import MarkerView, marker_view
from dmc_mapping.core.trajectory import PoseSample
from dmc_mapping.core.visual_map import Keyframe, keyframe_info
from dmc_mapping.ros.conversions import ns_to_stamp, pose_to_msg
from dmc_mapping.ros.diagnostics import result_array
from dmc_mapping.ros.image_conversion import rgb_to_image
from dmc_mapping.ros.qos import latched_qos

#: visual_map/path and visual_map/markers carry the whole map: republished at most this often
VIEW_PERIOD_S = 1.0


def keyframe_pose(keyframe: Keyframe, frame_id: str) -> PoseStamped:
    pose = PoseStamped(header=Header(stamp=ns_to_stamp(keyframe.stamp_ns), frame_id=frame_id))
    pose.pose = pose_to_msg(PoseSample(keyframe.stamp_ns, keyframe.position, keyframe.orientation))
    return pose


def marker_array(view: MarkerView, frame_id: str, stamp) -> MarkerArray:
    """One sphere list of every keyframe (coloured by class) and a text label per class change;
    the array starts with DELETEALL, so a smaller map after a reset leaves no stale marker."""
    spheres = Marker(ns="keyframes", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD)
    spheres.header.frame_id = frame_id
    spheres.header.stamp = stamp
    spheres.pose.orientation.w = 1.0
    spheres.scale.x = spheres.scale.y = spheres.scale.z = view.sphere_diameter
    spheres.points = [Point(x=x, y=y, z=z) for x, y, z in view.points]
    spheres.colors = [ColorRGBA(r=r, g=g, b=b, a=a) for r, g, b, a in view.colours]
    markers = [Marker(action=Marker.DELETEALL), spheres]
    for label in view.labels:
        text = Marker(ns="labels", id=label.keyframe_index, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD,
                      text=label.text)  # fmt: skip
        text.header = spheres.header
        text.pose.position.x, text.pose.position.y, text.pose.position.z = label.position
        text.pose.orientation.w = 1.0
        text.scale.z = view.text_height
        r, g, b, a = label.colour
        text.color = ColorRGBA(r=r, g=g, b=b, a=a)
        markers.append(text)
    return MarkerArray(markers=markers)


class MapTopics:
    """The mapper's map publishers (the keyframe_info status is named after the node) and the
    keyframes the views are drawn from. The decision worker announces keyframes, the executor
    publishes the views when due, so the views' state is locked here."""

    def __init__(self, node: Node, history: int) -> None:
        self._node = node
        self._keyframe_qos = latched_qos(history)
        self._path = node.create_publisher(PathMsg, "visual_map/path", latched_qos(1))
        self._markers = node.create_publisher(MarkerArray, "visual_map/markers", latched_qos(1))
        self._make_keyframe_writers()
        self._lock = threading.Lock()
        self._poses: list[PoseStamped] = []
        self._classes: list[str] = []
        self._dirty = False
        self._published_at = -math.inf

    def __len__(self) -> int:
        with self._lock:
            return len(self._poses)

    def remember(self, keyframe: Keyframe, pose_frame: str) -> None:
        """A keyframe the views show (one already in an appended map, or one just announced)."""
        with self._lock:
            self._poses.append(keyframe_pose(keyframe, pose_frame))
            self._classes.append(keyframe.scene_class)

    def announce(self, header: Header, keyframe: Keyframe, pose_frame: str) -> None:
        """A new keyframe on the keyframe topics; the views are due within ``VIEW_PERIOD_S``."""
        self.publish_keyframe(header, keyframe, pose_frame)
        self.remember(keyframe, pose_frame)
        with self._lock:
            self._dirty = True

    @property
    def views_due_s(self) -> float | None:
        """When the views are next due (monotonic seconds), None while they show every keyframe."""
        with self._lock:
            return self._published_at + VIEW_PERIOD_S if self._dirty else None

    def publish_views_if_due(self, frame_id: str, marker_scale: float) -> None:
        due = self.views_due_s
        if due is not None and time.monotonic() >= due:
            self.publish_views(frame_id, marker_scale)

    def clear(self) -> None:
        with self._lock:
            self._poses.clear()
            self._classes.clear()

    def _make_keyframe_writers(self) -> None:
        self._image_writer = self._node.create_publisher(Image, "visual_map/keyframes", self._keyframe_qos)
        self._pose_writer = self._node.create_publisher(PoseStamped, "visual_map/keyframe_poses", self._keyframe_qos)
        self._info_writer = self._node.create_publisher(DiagnosticArray, "visual_map/keyframe_info", self._keyframe_qos)

    def publish_keyframe(self, header: Header, keyframe: Keyframe, pose_frame: str) -> None:
        """Image, pose and info of one keyframe, all with the image's header."""
        self._image_writer.publish(rgb_to_image(keyframe.image, header))
        self._pose_writer.publish(keyframe_pose(keyframe, pose_frame))
        # the same values `dmc-mapping map export` writes, so a bag of the map reads like the live topic
        self._info_writer.publish(result_array(header, self._node.get_name(), keyframe.scene_class, keyframe_info(keyframe)))

    def publish_views(self, frame_id: str, marker_scale: float) -> None:
        """Path and markers are latched whole-map messages: a late RViz sees the map so far."""
        with self._lock:
            self._dirty = False
            self._published_at = time.monotonic()
            poses, classes = list(self._poses), list(self._classes)
        stamp = self._node.get_clock().now().to_msg()
        self._path.publish(PathMsg(header=Header(stamp=stamp, frame_id=frame_id), poses=poses))
        positions = [(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in poses]
        self._markers.publish(marker_array(marker_view(positions, classes, marker_scale), frame_id, stamp))

    def forget_keyframes(self) -> None:
        """New keyframe writers after a reset: a late subscriber must not receive keyframes of the
        map that was just cleared (transient local would still hand them over)."""
        for publisher in (self._image_writer, self._pose_writer, self._info_writer):
            self._node.destroy_publisher(publisher)
        self._make_keyframe_writers()

    def destroy(self) -> None:
        for publisher in (self._image_writer, self._pose_writer, self._info_writer, self._path, self._markers):
            self._node.destroy_publisher(publisher)
