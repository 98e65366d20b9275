"""A map store written as a rosbag2 bag with the mapper's topics, for Foxglove, RViz or ``ros2 bag play``.

Per keyframe, at its own stamp: the image (``sensor_msgs/Image``, or ``CompressedImage`` on
``.../compressed``), its ``geometry_msgs/PoseStamped`` and its ``keyframe_info``, all three with
the image's header stamp exactly as the live topics carry them. At the first keyframe's stamp, one
``nav_msgs/Path`` and one ``visualization_msgs/MarkerArray`` of the whole map, so a player shows
the whole route from the start. Names are absolute (a bag has no namespace to resolve them in);
the keyframe topics are recorded as latched (reliable, transient local) like the mapper offers them.

Messages are built with the rosbags type store of ``bag_io`` (no rclpy), and written through its
``BagWriter``, which leaves no half-written bag behind.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.map_views import MarkerView, marker_view
from dmc_mapping.core.visual_map import METADATA_POSE_FRAME, Keyframe, MapStoreError, keyframe_info, open_map
from dmc_mapping.datasets.bag_io import (
    COMPRESSED_TYPE,
    DIAGNOSTIC_ARRAY_TYPE,
    IMAGE_TYPE,
    BagError,
    BagWriter,
    encode_jpeg,
    header,
    image_message,
    latched_qos_profiles,
    pose_message,
    typestore,
)

KEYFRAMES_TOPIC = "/visual_map/keyframes"
COMPRESSED_KEYFRAMES_TOPIC = KEYFRAMES_TOPIC + "/compressed"
KEYFRAME_POSES_TOPIC = "/visual_map/keyframe_poses"
KEYFRAME_INFO_TOPIC = "/visual_map/keyframe_info"
PATH_TOPIC = "/visual_map/path"
MARKERS_TOPIC = "/visual_map/markers"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
PATH_TYPE = "nav_msgs/msg/Path"
MARKER_ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"
#: the DiagnosticStatus name of a keyframe_info message (the mapper's node name)
KEYFRAME_INFO_STATUS_NAME = "dmc_mapper_node"
DEFAULT_POSE_FRAME = "odom"
KEYFRAME_HISTORY = 100  # depth of the latched keyframe topics, as the mapper offers them by default
METADATA_CUSTOM_DATA_KEY = "dmc_mapping.metadata"
PNG_COMPRESSION = 3


class ExportError(RuntimeError):
    """The bag cannot be written (the output exists, rosbags is missing, a write failed)."""


@dataclass
class ExportResult:
    """What an export wrote: keyframes, messages per topic, and the keyframes it could not read."""

    keyframes: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)


def _types() -> dict[str, Any]:
    return typestore().types


def format_value(value: object) -> str:
    """The live topic's rule (``ros.diagnostics.format_value``, which needs rclpy): floats at full precision."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def keyframe_image_message(kf: Keyframe) -> Any:
    """``sensor_msgs/Image`` of a stored keyframe: rgb8, mono8 or mono16 (little endian)."""
    return image_message(kf.image, kf.stamp_ns, kf.frame_id)


def compressed_image_message(kf: Keyframe, jpeg_quality: int = 90) -> Any:
    """``sensor_msgs/CompressedImage`` as image_transport's compressed plugin writes it: JPEG for 8-bit
    images, lossless PNG for 16-bit mono (JPEG has no 16-bit form); ``format`` says which."""
    import cv2

    image = kf.image
    if image.dtype == np.uint16:
        ok, buffer = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
        if not ok:
            raise ValueError(f"keyframe {kf.id}: PNG encoding failed")
        data, image_format = buffer.tobytes(), "mono16; png compressed mono16"
    elif image.ndim == 3:
        data, image_format = encode_jpeg(image, jpeg_quality), "rgb8; jpeg compressed bgr8"
    else:
        data, image_format = encode_jpeg(image, jpeg_quality), "mono8; jpeg compressed mono8"
    return _types()[COMPRESSED_TYPE](
        header=header(kf.stamp_ns, kf.frame_id), format=image_format, data=np.frombuffer(data, np.uint8)
    )


def keyframe_pose_message(kf: Keyframe, pose_frame: str) -> Any:
    """``geometry_msgs/PoseStamped`` of a keyframe: the image's stamp, in the map's pose frame."""
    return _types()[POSE_TYPE](header=header(kf.stamp_ns, pose_frame), pose=pose_message(kf.position, kf.orientation))


def keyframe_info_message(kf: Keyframe) -> Any:
    t = _types()
    status_type = t["diagnostic_msgs/msg/DiagnosticStatus"]
    status = status_type(
        level=status_type.OK, name=KEYFRAME_INFO_STATUS_NAME, message=kf.scene_class, hardware_id="",
        values=[t["diagnostic_msgs/msg/KeyValue"](key=k, value=format_value(v)) for k, v in keyframe_info(kf).items()],
    )
    return t[DIAGNOSTIC_ARRAY_TYPE](header=header(kf.stamp_ns, kf.frame_id), status=[status])


def path_message(keyframes: list[Keyframe], stamp_ns: int, pose_frame: str) -> Any:
    return _types()[PATH_TYPE](
        header=header(stamp_ns, pose_frame), poses=[keyframe_pose_message(kf, pose_frame) for kf in keyframes]
    )


def marker_array_message(view: MarkerView, stamp_ns: int, frame: str) -> Any:
    """The mapper's markers: DELETEALL (a player replaces any older view), the sphere list, the labels."""
    t = _types()
    marker_type = t["visualization_msgs/msg/Marker"]
    point, colour = t["geometry_msgs/msg/Point"], t["std_msgs/msg/ColorRGBA"]

    def rgba(value: tuple[float, float, float, float]) -> Any:
        return colour(r=value[0], g=value[1], b=value[2], a=value[3])

    def marker(kind: int, action: int, ns: str = "", marker_id: int = 0, position=(0.0, 0.0, 0.0),
               size=(0.0, 0.0, 0.0), points=(), colours=(), text: str = "", tint=(0.0, 0.0, 0.0, 0.0)) -> Any:
        pose = t["geometry_msgs/msg/Pose"](
            position=point(x=position[0], y=position[1], z=position[2]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        return marker_type(
            header=header(stamp_ns, frame), ns=ns, id=marker_id, type=kind, action=action, pose=pose,
            scale=t["geometry_msgs/msg/Vector3"](x=size[0], y=size[1], z=size[2]), color=rgba(tint),
            lifetime=t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
            points=[point(x=p[0], y=p[1], z=p[2]) for p in points], colors=[rgba(c) for c in colours],
            texture_resource="",
            texture=t[COMPRESSED_TYPE](header=header(0, ""), format="", data=np.empty(0, np.uint8)),
            uv_coordinates=[], text=text, mesh_resource="",
            mesh_file=t["visualization_msgs/msg/MeshFile"](filename="", data=np.empty(0, np.uint8)),
            mesh_use_embedded_materials=False,
        )

    diameter = view.sphere_diameter
    markers = [
        marker(marker_type.ARROW, marker_type.DELETEALL),
        marker(marker_type.SPHERE_LIST, marker_type.ADD, "keyframes", 0, size=(diameter,) * 3,
               points=view.points, colours=view.colours, tint=(1.0, 1.0, 1.0, 1.0)),
    ]
    markers += [
        marker(marker_type.TEXT_VIEW_FACING, marker_type.ADD, "labels", label.keyframe_index, label.position,
               size=(0.0, 0.0, view.text_height), text=label.text, tint=label.colour)
        for label in view.labels
    ]
    return t[MARKER_ARRAY_TYPE](markers=markers)


def export_map(
    map_path: str | Path,
    out: Path,
    storage: str = "mcap",
    pose_frame: str | None = None,
    compressed: bool = False,
    jpeg_quality: int = 90,
    marker_scale: float = 1.0,
    overwrite: bool = False,
    progress: bool = True,
) -> ExportResult:
    """Write every readable keyframe of ``map_path`` (a map file or a store URL) to the bag folder ``out``
    (see the module docstring).

    An unreadable keyframe is skipped (its error in ``ExportResult.skipped``, and on stderr); the map's
    metadata goes into the bag's custom data ``dmc_mapping.metadata``.
    """
    from tqdm import tqdm

    try:
        from rosbags.rosbag2 import WriterError
    except ImportError as exc:  # a full ROS install without the pip extras
        raise ExportError("map export needs the rosbags package (pip install rosbags)") from exc
    if not 1 <= jpeg_quality <= 100:
        raise ExportError(f"JPEG quality {jpeg_quality} is not in 1..100")
    if not marker_scale > 0:
        raise ExportError(f"marker scale must be positive, got {marker_scale}")
    result = ExportResult()
    with open_map(map_path) as store:
        metadata = store.metadata()
        frame = pose_frame or str(metadata.get(METADATA_POSE_FRAME) or DEFAULT_POSE_FRAME)
        headers = list(store.iter_keyframes(with_images=False))
        try:
            with BagWriter(out, storage=storage, overwrite=overwrite) as writer:
                writer.set_custom_data(METADATA_CUSTOM_DATA_KEY, json.dumps(metadata))
                image_topic, image_type = (
                    (COMPRESSED_KEYFRAMES_TOPIC, COMPRESSED_TYPE) if compressed else (KEYFRAMES_TOPIC, IMAGE_TYPE)
                )
                keyframe_qos = latched_qos_profiles(KEYFRAME_HISTORY)
                for topic, msgtype, qos in (
                    (PATH_TOPIC, PATH_TYPE, latched_qos_profiles(1)),
                    (MARKERS_TOPIC, MARKER_ARRAY_TYPE, latched_qos_profiles(1)),
                    (KEYFRAME_POSES_TOPIC, POSE_TYPE, keyframe_qos),
                    (KEYFRAME_INFO_TOPIC, DIAGNOSTIC_ARRAY_TYPE, keyframe_qos),
                    (image_topic, image_type, keyframe_qos),
                ):
                    writer.declare_topic(topic, msgtype, qos)
                if headers:
                    first = min(kf.stamp_ns for kf in headers)
                    view = marker_view([kf.position for kf in headers], [kf.scene_class for kf in headers],
                                       marker_scale)
                    writer.write(PATH_TOPIC, PATH_TYPE, first, path_message(headers, first, frame))
                    writer.write(MARKERS_TOPIC, MARKER_ARRAY_TYPE, first, marker_array_message(view, first, frame))
                for summary in tqdm(headers, desc="export", unit="kf", disable=not progress):
                    try:
                        kf = store.get(summary.id)
                    except MapStoreError as exc:
                        print(f"warning: {exc}", file=sys.stderr)
                        result.skipped.append(str(exc))
                        continue
                    image = compressed_image_message(kf, jpeg_quality) if compressed else keyframe_image_message(kf)
                    writer.write(KEYFRAME_POSES_TOPIC, POSE_TYPE, kf.stamp_ns, keyframe_pose_message(kf, frame))
                    writer.write(KEYFRAME_INFO_TOPIC, DIAGNOSTIC_ARRAY_TYPE, kf.stamp_ns, keyframe_info_message(kf))
                    writer.write(image_topic, image_type, kf.stamp_ns, image)
                    result.keyframes += 1
                result.messages = dict(writer.counts)
        except BagError as exc:  # names the bag already
            raise ExportError(str(exc)) from exc
        except (WriterError, OSError) as exc:
            raise ExportError(f"{out}: cannot write the bag ({exc})") from exc
    return result
