"""The map as the mapper announces it: the latched keyframe topics and the whole-map views.

A keyframe goes out on three topics with the image's exact header, so an exact-time synchronizer
pairs them: ``visual_map/keyframes`` (the image), ``visual_map/keyframe_poses`` (the odometry pose
at its stamp) and ``visual_map/keyframe_info`` (id, class, scores, reason, pose), all transient
local of depth ``keyframe_history``. ``visual_map/path`` and ``visual_map/markers`` carry the whole
map (``core.map_views``: the view ``map export`` draws too), latched, so a late RViz sees the map
so far. ``visual_map/decisions`` (one per frame) is the mapper's own and stays in the node.
"""

from __future__ import annotations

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
    """The mapper's map publishers (the keyframe_info status is named after the node)."""

    def __init__(self, node: Node, history: int) -> None:
        self._node = node
        self._keyframe_qos = latched_qos(history)
        self._path = node.create_publisher(PathMsg, "visual_map/path", latched_qos(1))
        self._markers = node.create_publisher(MarkerArray, "visual_map/markers", latched_qos(1))
        self._make_keyframe_writers()

    def _make_keyframe_writers(self) -> None:
        self._images = self._node.create_publisher(Image, "visual_map/keyframes", self._keyframe_qos)
        self._poses = self._node.create_publisher(PoseStamped, "visual_map/keyframe_poses", self._keyframe_qos)
        self._infos = self._node.create_publisher(DiagnosticArray, "visual_map/keyframe_info", self._keyframe_qos)

    def publish_keyframe(self, header: Header, keyframe: Keyframe, pose_frame: str) -> None:
        """Image, pose and info of one keyframe, all with the image's header."""
        self._images.publish(rgb_to_image(keyframe.image, header))
        self._poses.publish(keyframe_pose(keyframe, pose_frame))
        # the same values `dmc-mapping map export` writes, so a bag of the map reads like the live topic
        self._infos.publish(result_array(header, self._node.get_name(), keyframe.scene_class, keyframe_info(keyframe)))

    def publish_views(self, poses: list[PoseStamped], classes: list[str], frame_id: str, marker_scale: float) -> None:
        stamp = self._node.get_clock().now().to_msg()
        self._path.publish(PathMsg(header=Header(stamp=stamp, frame_id=frame_id), poses=poses))
        positions = [(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in poses]
        self._markers.publish(marker_array(marker_view(positions, classes, marker_scale), frame_id, stamp))

    def forget_keyframes(self) -> None:
        """New keyframe writers after a reset: a late subscriber must not receive keyframes of the
        map that was just cleared (transient local would still hand them over)."""
        for publisher in (self._images, self._poses, self._infos):
            self._node.destroy_publisher(publisher)
        self._make_keyframe_writers()

    def destroy(self) -> None:
        for publisher in (self._images, self._poses, self._infos, self._path, self._markers):
            self._node.destroy_publisher(publisher)
