"""``dmc-mapping map info|export``: inspect a map store, or write it as a rosbag2 bag.

The export builds ROS messages with the rosbags typestore (no rclpy), so a map can be opened in
Foxglove or replayed with ``ros2 bag play`` on a machine without the package's nodes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from dmc_mapping.core.visual_map import (
    METADATA_POSE_FRAME,
    SCHEMA_VERSION,
    Keyframe,
    MapStoreError,
    VisualMap,
    keyframe_info,
)

KEYFRAMES_TOPIC = "/visual_map/keyframes"
KEYFRAME_INFO_TOPIC = "/visual_map/keyframe_info"
PATH_TOPIC = "/visual_map/path"
#: the DiagnosticStatus name of a keyframe_info message (the mapper's node name)
KEYFRAME_INFO_STATUS_NAME = "dmc_mapper_node"
DEFAULT_POSE_FRAME = "odom"
KEYFRAME_HISTORY = 100  # depth of the latched keyframe topics, as the mapper offers them
_NS_PER_S = 1_000_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="{info,export}")
    info = sub.add_parser("info", help="counts by scene class and reason, extent, path length, metadata")
    info.add_argument("map", type=Path, help="map store file (.db)")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    export = sub.add_parser("export", help="write the map as a rosbag2 bag (keyframes, keyframe info, path)")
    export.add_argument("map", type=Path, help="map store file (.db)")
    export.add_argument("out", type=Path, help="bag folder to create (must not exist)")
    export.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag2 storage plugin")
    export.add_argument(
        "--pose-frame",
        default=None,
        help=f"frame of the keyframe poses (default: metadata {METADATA_POSE_FRAME!r}, else {DEFAULT_POSE_FRAME!r})",
    )


def run(args: argparse.Namespace) -> int:
    try:
        if args.action == "info":
            summary = summarise(args.map)
            print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
            return 0
        written, skipped = export_bag(args.map, args.out, storage=args.storage, pose_frame=args.pose_frame)
    except (MapStoreError, ExportError) as exc:
        print(f"dmc-mapping map {args.action}: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {written} keyframes to {args.out} ({args.storage})")
    if skipped:
        print(f"dmc-mapping map export: skipped {skipped} unreadable keyframes (see warnings above)", file=sys.stderr)
        return 1
    return 0


# --- info --------------------------------------------------------------------------------------


def summarise(map_path: Path) -> dict[str, object]:
    """Counts, extent and path lengths of a map, read without decoding images."""
    by_class: Counter[str] = Counter()
    by_reason: Counter[str] = Counter()
    lows, highs = [math.inf] * 3, [-math.inf] * 3
    first_stamp = last_stamp = None
    odometry_path = polyline = 0.0
    previous = None
    with VisualMap.open(map_path) as store:
        for kf in store.iter_keyframes(with_images=False):
            by_class[kf.scene_class] += 1
            by_reason[kf.reason] += 1
            lows = [min(a, b) for a, b in zip(lows, kf.position, strict=True)]
            highs = [max(a, b) for a, b in zip(highs, kf.position, strict=True)]
            first_stamp = kf.stamp_ns if first_stamp is None else min(first_stamp, kf.stamp_ns)
            last_stamp = kf.stamp_ns if last_stamp is None else max(last_stamp, kf.stamp_ns)
            if previous is not None:
                polyline += math.dist(previous.position, kf.position)
                if math.isfinite(kf.distance_since_last):
                    odometry_path += kf.distance_since_last
            previous = kf
        count = len(store)
        descriptors = {}
        for name in store.descriptor_names():
            ids, matrix = store.descriptors(name)
            descriptors[name] = {"count": len(ids), "dim": int(matrix.shape[1])}
        metadata = store.metadata()
    return {
        "map": str(map_path),
        "schema_version": SCHEMA_VERSION,
        "keyframes": count,
        "by_scene_class": dict(by_class.most_common()),
        "by_reason": dict(by_reason.most_common()),
        "extent": {"min": lows, "max": highs} if count else None,
        "first_stamp_ns": first_stamp,
        "last_stamp_ns": last_stamp,
        "duration_s": (last_stamp - first_stamp) / _NS_PER_S if count else 0.0,
        "path_length_m": odometry_path,
        "keyframe_polyline_m": polyline,
        "descriptors": descriptors,
        "metadata": metadata,
    }


def format_summary(summary: dict[str, object]) -> str:
    lines = [
        f"map: {summary['map']} (schema {summary['schema_version']})",
        f"keyframes: {summary['keyframes']}",
    ]
    if summary["keyframes"]:
        extent = summary["extent"]
        axes = ", ".join(
            f"{axis} [{low:.2f}, {high:.2f}]" for axis, low, high in zip("xyz", extent["min"], extent["max"], strict=True)
        )
        lines += [
            f"duration: {summary['duration_s']:.1f} s (stamps {summary['first_stamp_ns']} .. {summary['last_stamp_ns']})",
            f"path length between keyframes (odometry): {summary['path_length_m']:.1f} m",
            f"keyframe polyline length: {summary['keyframe_polyline_m']:.1f} m",
            f"extent (m): {axes}",
        ]
    for title, key in (("by scene class", "by_scene_class"), ("by reason", "by_reason")):
        lines.append(f"{title}:")
        lines += [f"  {name:<24} {n}" for name, n in summary[key].items()]
    if summary["descriptors"]:
        lines.append("descriptors:")
        lines += [f"  {name:<24} {d['count']} x {d['dim']}" for name, d in summary["descriptors"].items()]
    lines.append("metadata:")
    lines += [f"  {key}: {json.dumps(value)}" for key, value in summary["metadata"].items()]
    return "\n".join(lines)


# --- export ------------------------------------------------------------------------------------


class ExportError(RuntimeError):
    """The bag cannot be written (the output exists, rosbags is missing, a write failed)."""


def format_value(value: object) -> str:
    """Same rule as the live topic (ros.diagnostics.format_value): floats at full precision."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


class MessageFactory:
    """ROS 2 Jazzy messages of the map's topics, built with a rosbags typestore (no rclpy)."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self._types = self.typestore.types

    def header(self, stamp_ns: int, frame_id: str):
        sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
        return self._types["std_msgs/msg/Header"](
            stamp=self._types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
        )

    def image(self, kf: Keyframe):
        image = kf.image
        height, width = image.shape[:2]
        if image.ndim == 3:
            encoding, step = "rgb8", 3 * width
        elif image.dtype == np.uint16:
            encoding, step = "mono16", 2 * width
        else:
            encoding, step = "mono8", width
        data = np.frombuffer(np.ascontiguousarray(image).astype(image.dtype.newbyteorder("<")).tobytes(), np.uint8)
        return self._types["sensor_msgs/msg/Image"](
            header=self.header(kf.stamp_ns, kf.frame_id), height=height, width=width, encoding=encoding,
            is_bigendian=0, step=step, data=data,
        )

    def keyframe_info(self, kf: Keyframe):
        key_value = self._types["diagnostic_msgs/msg/KeyValue"]
        status_type = self._types["diagnostic_msgs/msg/DiagnosticStatus"]
        status = status_type(
            level=status_type.OK, name=KEYFRAME_INFO_STATUS_NAME, message=kf.scene_class, hardware_id="",
            values=[key_value(key=k, value=format_value(v)) for k, v in keyframe_info(kf).items()],
        )
        return self._types["diagnostic_msgs/msg/DiagnosticArray"](
            header=self.header(kf.stamp_ns, kf.frame_id), status=[status]
        )

    def path(self, keyframes: list[Keyframe], stamp_ns: int, frame_id: str):
        t = self._types
        poses = [
            t["geometry_msgs/msg/PoseStamped"](
                header=self.header(kf.stamp_ns, frame_id),
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=kf.position[0], y=kf.position[1], z=kf.position[2]),
                    orientation=t["geometry_msgs/msg/Quaternion"](
                        x=kf.orientation[0], y=kf.orientation[1], z=kf.orientation[2], w=kf.orientation[3]
                    ),
                ),
            )
            for kf in keyframes
        ]
        return t["nav_msgs/msg/Path"](header=self.header(stamp_ns, frame_id), poses=poses)

    def serialize(self, message) -> bytes:
        return bytes(self.typestore.serialize_cdr(message, message.__msgtype__))


def _latched_qos(depth: int):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    infinite = QosTime(2147483647, 4294967295)  # rosbag2's spelling of "no deadline/lifespan"
    return [
        Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, infinite, infinite,
            QosLiveliness.AUTOMATIC, infinite, avoid_ros_namespace_conventions=False)
    ]


def export_bag(
    map_path: Path, out: Path, storage: str = "mcap", pose_frame: str | None = None, progress: bool = True
) -> tuple[int, int]:
    """Write every keyframe as Image + keyframe info at its own stamp, and one Path of all keyframe poses
    at the first keyframe's stamp (so a player shows the whole map from the start).

    Returns (keyframes written, unreadable keyframes skipped).
    """
    from tqdm import tqdm

    try:
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
    except ImportError as exc:  # a full ROS install without the pip extras
        raise ExportError("map export needs the rosbags package (pip install rosbags)") from exc
    if out.exists():
        raise ExportError(f"{out}: exists already; choose a new bag folder")
    factory = MessageFactory()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    written, skipped = 0, 0
    with VisualMap.open(map_path) as store:
        metadata = store.metadata()
        frame = pose_frame or str(metadata.get(METADATA_POSE_FRAME, DEFAULT_POSE_FRAME))
        headers = list(store.iter_keyframes(with_images=False))
        try:
            with Writer(out, version=9, storage_plugin=plugin) as writer:
                writer.set_custom_data("dmc_mapping.metadata", json.dumps(metadata))
                kwargs = {"typestore": factory.typestore}
                images = writer.add_connection(
                    KEYFRAMES_TOPIC, "sensor_msgs/msg/Image", offered_qos_profiles=_latched_qos(KEYFRAME_HISTORY), **kwargs
                )
                infos = writer.add_connection(
                    KEYFRAME_INFO_TOPIC, "diagnostic_msgs/msg/DiagnosticArray",
                    offered_qos_profiles=_latched_qos(KEYFRAME_HISTORY), **kwargs,
                )
                path = writer.add_connection(
                    PATH_TOPIC, "nav_msgs/msg/Path", offered_qos_profiles=_latched_qos(1), **kwargs
                )
                if headers:
                    first = min(kf.stamp_ns for kf in headers)
                    writer.write(path, first, factory.serialize(factory.path(headers, first, frame)))
                for header in tqdm(headers, desc="export", unit="kf", disable=not progress):
                    try:
                        kf = store.get(header.id)
                    except MapStoreError as exc:
                        print(f"warning: {exc}", file=sys.stderr)
                        skipped += 1
                        continue
                    writer.write(images, kf.stamp_ns, factory.serialize(factory.image(kf)))
                    writer.write(infos, kf.stamp_ns, factory.serialize(factory.keyframe_info(kf)))
                    written += 1
        except (WriterError, OSError) as exc:
            raise ExportError(f"{out}: cannot write the bag ({exc})") from exc
    return written, skipped
