"""rosbag2 reading and writing with rosbags (no rclpy), for converters, synth and replay.

Every bag the package writes has the same shape: camera images on ``/camera/image_raw`` (or
``CompressedImage`` on ``/camera/image_raw/compressed``), ``nav_msgs/Odometry`` on ``/odom``, and
ground-truth scene labels on ``/ground_truth/scene`` when labels exist. Bag timestamps equal header
stamps, and for one frame the odometry and label are written before the image so that a replay
delivers them first.
"""

from __future__ import annotations

import functools
import shutil
import struct
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from dmc_mapping.core.image_decoding import DEFAULT_MAX_IMAGE_PIXELS, ImageDecodeError, check_pixels, decode_bgr
from dmc_mapping.core.trajectory import DEFAULT_MAX_JUMP_M, Trajectory, odometry_to_pose, stamp_to_ns

IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_IMAGE_TOPIC = IMAGE_TOPIC + "/compressed"
ODOM_TOPIC = "/odom"
LABEL_TOPIC = "/ground_truth/scene"
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
ODOM_TYPE = "nav_msgs/msg/Odometry"
DIAGNOSTIC_ARRAY_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
STORAGES = ("mcap", "sqlite3")
LABEL_STATUS_NAME = "ground_truth"


class BagError(RuntimeError):
    """A bag that cannot be read or written; the message names the bag and what is wrong."""


@functools.cache
def typestore() -> Any:
    """The Jazzy type store (built once: it parses every message definition)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _msg(name: str) -> Any:
    return typestore().types[name]


def header(stamp_ns: int, frame_id: str) -> Any:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    stamp = _msg("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)
    return _msg("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id)


def _cdr_byte_order(raw: bytes | memoryview) -> str:
    """CDR starts with a 4-byte encapsulation header whose byte 1 is 1 for little-endian data."""
    return "<" if bytes(raw[1:2]) == b"\x01" else ">"


def raw_header_stamp(raw: bytes | memoryview) -> int:
    """Header stamp (ns) of a serialised message that starts with a ``std_msgs/Header`` (images,
    odometry, diagnostics) without deserialising the rest: ``int32 sec``, ``uint32 nanosec`` at 4."""
    sec, nanosec = struct.unpack_from(_cdr_byte_order(raw) + "iI", raw, 4)
    return sec * 1_000_000_000 + nanosec


def with_raw_header_stamp(raw: bytes | memoryview, stamp_ns: int) -> bytes:
    """A copy of such a serialised message with its header stamp set to ``stamp_ns``."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    changed = bytearray(raw)
    struct.pack_into(_cdr_byte_order(raw) + "iI", changed, 4, sec, nanosec)
    return bytes(changed)


def image_message(image: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """``sensor_msgs/Image``: rgb8 (HxWx3), mono8 (HxW), or mono16 for an HxW uint16 image (little
    endian, as a map store may hold depth-like keyframes); anything else is written as 8 bits."""
    if image.ndim == 2 and image.dtype == np.uint16:
        encoding, pixels = "mono16", np.ascontiguousarray(image, dtype="<u2")
    else:
        pixels = np.ascontiguousarray(image, dtype=np.uint8)
        if pixels.ndim == 2:
            encoding = "mono8"
        elif pixels.ndim == 3 and pixels.shape[2] == 3:
            encoding = "rgb8"
        else:
            raise ValueError(f"image of shape {pixels.shape} is neither HxW nor HxWx3")
    height, width = pixels.shape[:2]
    return _msg(IMAGE_TYPE)(
        header=header(stamp_ns, frame_id), height=height, width=width, encoding=encoding,
        is_bigendian=0, step=pixels.nbytes // max(height, 1), data=pixels.reshape(-1).view(np.uint8),
    )


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    import cv2

    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality {quality} is not in 1..100")
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def compressed_message(rgb: np.ndarray, stamp_ns: int, frame_id: str, quality: int = 90) -> Any:
    data = np.frombuffer(encode_jpeg(rgb, quality), dtype=np.uint8)
    return _msg(COMPRESSED_TYPE)(header=header(stamp_ns, frame_id), format="rgb8; jpeg compressed bgr8", data=data)


def pose_message(position: Sequence[float], orientation: Sequence[float]) -> Any:
    """``geometry_msgs/Pose`` from a position (x, y, z) and a quaternion (x, y, z, w)."""
    geo = typestore().types
    x, y, z = (float(v) for v in position)
    qx, qy, qz, qw = (float(v) for v in orientation)
    return geo["geometry_msgs/msg/Pose"](
        position=geo["geometry_msgs/msg/Point"](x=x, y=y, z=z),
        orientation=geo["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


def odometry_message(
    stamp_ns: int, position: tuple[float, float, float], orientation: tuple[float, float, float, float],
    frame_id: str = "map", child_frame_id: str = "base_link", speed: float = 0.0,
) -> Any:
    """Odometry with pose and forward speed; covariances zero (unknown) as the converters have no model."""
    geo = typestore().types
    vector3 = geo["geometry_msgs/msg/Vector3"]
    twist = geo["geometry_msgs/msg/Twist"](
        linear=vector3(x=float(speed), y=0.0, z=0.0), angular=vector3(x=0.0, y=0.0, z=0.0)
    )
    return _msg(ODOM_TYPE)(
        header=header(stamp_ns, frame_id), child_frame_id=child_frame_id,
        pose=geo["geometry_msgs/msg/PoseWithCovariance"](pose=pose_message(position, orientation), covariance=np.zeros(36)),
        twist=geo["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def label_message(stamp_ns: int, label: str, frame_id: str = "camera") -> Any:
    """Ground-truth scene label: one status, ``message`` = class, value ``class`` (the scene topic's shape)."""
    geo = typestore().types
    status = geo["diagnostic_msgs/msg/DiagnosticStatus"](
        level=0, name=LABEL_STATUS_NAME, message=label, hardware_id="",
        values=[geo["diagnostic_msgs/msg/KeyValue"](key="class", value=label)],
    )
    return _msg(DIAGNOSTIC_ARRAY_TYPE)(header=header(stamp_ns, frame_id), status=[status])


def remove_output(path: Path, overwrite: bool) -> None:
    """Refuse an existing output unless ``overwrite``; then remove it so no stale file survives."""
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise BagError(f"{path} already exists (use --overwrite to replace it)")
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()


def latched_qos_profiles(depth: int) -> list:
    """rosbag2's offered-QoS record of a reliable, transient-local publisher keeping ``depth`` messages."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    infinite = QosTime(2147483647, 4294967295)  # rosbag2's spelling of "no deadline/lifespan"
    return [
        Qos(QosHistory.KEEP_LAST, max(1, int(depth)), QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
            infinite, infinite, QosLiveliness.AUTOMATIC, infinite, avoid_ros_namespace_conventions=False)
    ]


class BagWriter:
    """One dataset bag: images, odometry and labels, with counts; a failed write leaves no bag."""

    def __init__(self, path: Path | str, storage: str = "mcap", overwrite: bool = False,
                 compressed: bool = False, jpeg_quality: int = 90, camera_frame: str = "camera") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if storage not in STORAGES:
            raise BagError(f"storage {storage!r} is not one of {', '.join(STORAGES)}")
        if not 1 <= jpeg_quality <= 100:
            raise BagError(f"JPEG quality {jpeg_quality} is not in 1..100")
        self.path = Path(path)
        remove_output(self.path, overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        self.compressed = compressed
        self.jpeg_quality = jpeg_quality
        self.camera_frame = camera_frame
        self.counts: dict[str, int] = {}
        self._connections: dict[str, Any] = {}
        self._open = False

    def __enter__(self) -> BagWriter:
        self._writer.open()
        self._open = True
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self._open = False
        if exc_type is None:
            self._writer.close()
            return
        # A half-written bag would look valid to a later reader: remove it.
        try:
            self._writer.close()
        finally:
            shutil.rmtree(self.path, ignore_errors=True)

    def declare_topic(self, topic: str, msgtype: str, offered_qos: list | None = None) -> None:
        """Register a topic before its first message, with the QoS a player should offer (``ros2 bag
        play`` republishes a latched topic as transient local only when the bag says so)."""
        if topic in self._connections:
            raise BagError(f"{self.path}: topic {topic} is declared already")
        qos = {} if offered_qos is None else {"offered_qos_profiles": offered_qos}
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore(), **qos)

    def set_custom_data(self, key: str, value: str) -> None:
        """A key/value string kept in the bag's metadata.yaml (``custom_data``)."""
        self._writer.set_custom_data(key, value)

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore())
        data = typestore().serialize_cdr(msg, msgtype)
        self._writer.write(self._connections[topic], int(stamp_ns), data)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    @property
    def image_topic(self) -> str:
        return COMPRESSED_IMAGE_TOPIC if self.compressed else IMAGE_TOPIC

    def write_image(self, stamp_ns: int, rgb: np.ndarray) -> None:
        if self.compressed:
            msg = compressed_message(rgb, stamp_ns, self.camera_frame, self.jpeg_quality)
            self.write(COMPRESSED_IMAGE_TOPIC, COMPRESSED_TYPE, stamp_ns, msg)
        else:
            self.write(IMAGE_TOPIC, IMAGE_TYPE, stamp_ns, image_message(rgb, stamp_ns, self.camera_frame))

    def write_odometry(self, stamp_ns: int, position: tuple[float, float, float],
                       orientation: tuple[float, float, float, float], frame_id: str = "map", speed: float = 0.0) -> None:
        self.write(ODOM_TOPIC, ODOM_TYPE, stamp_ns, odometry_message(stamp_ns, position, orientation, frame_id, speed=speed))

    def write_label(self, stamp_ns: int, label: str) -> None:
        self.write(LABEL_TOPIC, DIAGNOSTIC_ARRAY_TYPE, stamp_ns, label_message(stamp_ns, label, self.camera_frame))


@dataclass(frozen=True)
class BagSummary:
    """What a bag holds: topic -> (type, message count), and the image topic found."""

    path: Path
    topics: dict[str, tuple[str, int]]
    image_topic: str | None
    odom_topic: str | None
    label_topic: str | None
    message_count: int


def open_reader(path: Path | str) -> Any:
    """An opened rosbags Reader, or BagError naming the bag and the problem (missing, corrupt)."""
    from rosbags.rosbag2 import Reader

    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise BagError(f"bag {path} has no metadata.yaml (not a rosbag2 folder, or a truncated copy)")
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises several types for corrupt metadata/storage
        raise BagError(f"bag {path} cannot be opened: {exc}") from None
    return reader


def summarize(path: Path | str, require_image: bool = True, require_odom: bool = True) -> BagSummary:
    """Inspect a bag's topics; BagError names a required topic that is missing."""
    reader = open_reader(path)
    try:
        topics = {c.topic: (c.msgtype, int(c.msgcount)) for c in reader.connections}
        count = int(reader.message_count)
    finally:
        reader.close()
    image_topic = next((t for t, (ty, _) in sorted(topics.items()) if ty in IMAGE_TYPES), None)
    odom_topic = next((t for t, (ty, _) in sorted(topics.items()) if ty == ODOM_TYPE), None)
    label_topic = LABEL_TOPIC if topics.get(LABEL_TOPIC, ("",))[0] == DIAGNOSTIC_ARRAY_TYPE else None
    missing = []
    if require_image and image_topic is None:
        missing.append(f"an image topic ({IMAGE_TOPIC} as {IMAGE_TYPE} or {COMPRESSED_IMAGE_TOPIC} as {COMPRESSED_TYPE})")
    if require_odom and odom_topic is None:
        missing.append(f"an odometry topic ({ODOM_TOPIC} as {ODOM_TYPE})")
    if missing:
        found = ", ".join(f"{t} ({ty})" for t, (ty, _) in sorted(topics.items())) or "no topics"
        raise BagError(f"bag {path} lacks {' and '.join(missing)}; it has {found}")
    return BagSummary(Path(path), topics, image_topic, odom_topic, label_topic, count)


def decode_image(msg: Any, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """HxWx3 RGB uint8 from a deserialised rosbags Image (rgb8/bgr8/mono8) or CompressedImage;
    ValueError (``core.image_decoding.ImageDecodeError``) for one that does not decode or that the
    nodes' limits refuse (more than ``max_pixels``, a JPEG that costs too much to decode)."""
    import cv2

    if hasattr(msg, "format"):
        try:
            bgr = decode_bgr(msg.data, max_pixels)
        except ImageDecodeError as error:
            raise ImageDecodeError(f"compressed image ({msg.format!r}): {error}") from None
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    check_pixels(int(msg.width), int(msg.height), max_pixels)
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "8UC1": 1, "8UC3": 3}.get(msg.encoding)
    if channels is None:
        raise ValueError(f"image encoding {msg.encoding!r} is not supported here")
    if msg.step < msg.width * channels or len(msg.data) < msg.step * msg.height:
        raise ValueError(f"image {msg.width}x{msg.height} step {msg.step} does not fit {len(msg.data)} bytes")
    rows = np.asarray(msg.data, dtype=np.uint8)[: msg.step * msg.height].reshape(msg.height, msg.step)
    pixels = rows[:, : msg.width * channels].reshape(msg.height, msg.width, channels)
    if channels == 1:
        return np.repeat(pixels, 3, axis=2)
    return pixels[:, :, ::-1].copy() if msg.encoding == "bgr8" else pixels.copy()


@dataclass
class ReadReport:
    """What a pass over a bag could read: messages its index lists, messages read, and the unreadable."""

    expected: int = 0  # messages the bag's index lists for the topics read
    read: int = 0  # messages read and deserialised
    corrupt: int = 0  # messages read whose bytes do not deserialise
    stopped: str = ""  # why the storage reader gave up before the end ("" when it did not)

    @property
    def unreadable(self) -> int:
        """Messages the index promises that could not be delivered whole."""
        return max(self.expected - self.read, 0)

    def describe(self) -> str:
        text = f"{self.unreadable} of {self.expected} messages could not be read"
        details = [f"{self.corrupt} do not deserialise"] if self.corrupt else []
        if self.stopped:
            details.append(f"the reader stopped: {self.stopped}")
        return text + (f" ({'; '.join(details)})" if details else "")


def iter_checked(
    path: Path | str, topics: tuple[str, ...], skip_corrupt: bool = False, report: ReadReport | None = None
) -> Iterator[tuple[Any, int, bytes, Any]]:
    """(connection, bag timestamp ns, raw CDR, deserialised message) in bag order, every message checked.

    A message whose bytes do not deserialise, a storage that fails part-way and a bag that yields
    fewer messages than its index lists (a damaged chunk read as nothing) are all unreadable. By
    default the first is a BagError naming the bag and the count; with ``skip_corrupt`` they are
    counted in ``report`` and the pass goes on with what can be read.
    """
    report = report if report is not None else ReadReport()
    reader = open_reader(path)
    try:
        connections = [c for c in reader.connections if c.topic in topics]
        if not connections:  # rosbags reads every topic when given none
            return
        report.expected += sum(int(c.msgcount) for c in connections)
        messages = reader.messages(connections=connections)
        while True:
            try:
                connection, timestamp, raw = next(messages)
            except StopIteration:
                break
            except Exception as exc:  # rosbags raises several types for damaged storage
                report.stopped = f"{type(exc).__name__}: {exc}"
                break
            try:
                msg = typestore().deserialize_cdr(raw, connection.msgtype)
            except Exception as exc:
                report.corrupt += 1
                if not skip_corrupt:
                    raise BagError(f"bag {path}: a {connection.topic} message at {timestamp} ns does not "
                                   f"deserialise ({exc}); --skip-corrupt goes on without it") from None  # fmt: skip
                continue
            report.read += 1
            yield connection, int(timestamp), raw, msg
    finally:
        reader.close()
    if report.unreadable and not skip_corrupt:
        raise BagError(f"bag {path} is corrupt or truncated: {report.describe()}; --skip-corrupt goes on without them")


def iter_messages(
    path: Path | str, topics: tuple[str, ...], skip_corrupt: bool = False, report: ReadReport | None = None
) -> Iterator[tuple[str, int, Any]]:
    """(topic, bag timestamp ns, deserialised message) in bag order for the given topics (see ``iter_checked``)."""
    for connection, timestamp, _raw, msg in iter_checked(path, topics, skip_corrupt, report):
        yield connection.topic, timestamp, msg


def read_labels_from_bag(path: Path | str) -> dict[int, str]:
    """Ground-truth labels of a bag: image stamp ns -> class."""
    messages = (msg for _, _, msg in iter_messages(path, (LABEL_TOPIC,)))
    return {stamp_to_ns(msg.header.stamp): msg.status[0].message for msg in messages if msg.status}


def iter_images(path: Path | str) -> Iterator[tuple[int, np.ndarray]]:
    """(header stamp ns, RGB image) for every image of a bag, in bag order."""
    image_topic = summarize(path, require_odom=False).image_topic or IMAGE_TOPIC
    for _, _, msg in iter_messages(path, (image_topic,)):
        yield stamp_to_ns(msg.header.stamp), decode_image(msg)


def bag_trajectory(bag: Path, max_jump_m: float = DEFAULT_MAX_JUMP_M, skipped: Counter[str] | None = None) -> Trajectory:
    """The bag's odometry as a Trajectory, every sample held (glitches counted in ``skipped`` as
    ``odometry_<reason>``); BagError when the bag has no odometry. The one reader of a bag's
    trajectory, so a frame's pose is the same in every experiment and engine."""
    summary = summarize(bag)
    trajectory = Trajectory(max_jump_m=max_jump_m, max_samples=max(2, summary.topics[summary.odom_topic][1] + 1))
    for _, _, msg in iter_messages(bag, (summary.odom_topic,)):
        trajectory.add(odometry_to_pose(msg))
    if skipped is not None:
        for reason, count in trajectory.skipped.items():
            skipped[f"odometry_{reason}"] += count
    return trajectory
