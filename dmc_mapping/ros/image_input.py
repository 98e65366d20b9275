"""Camera input as ``image_transport`` users expect: raw ``Image`` on the topic, or
``CompressedImage`` on ``<topic>/compressed``; bad frames are counted and skipped here.

Nodes composed in one process (``dmc-mapping run``) each receive the same compressed image; it is
decoded once for all of them (:data:`DECODED_FRAMES`)."""

from __future__ import annotations

import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Hashable

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.subscription import Subscription
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from dmc_mapping.ros.diagnostics import NodeStatistics
from dmc_mapping.ros.image_conversion import ImageConversionError, message_to_rgb
from dmc_mapping.ros.qos import SENSOR_QOS

TRANSPORTS = ("raw", "compressed")


class DecodedFrames:
    """Compressed frames decoded once per process, for every node that receives them.

    The key is the message's stamp, frame id, format and a CRC-32 of its bytes (microseconds, well
    below a decode), so two cameras or replays sharing stamps never mix. The shared array is
    read-only: no node can change another's frame. Raw images are converted each time (a copy,
    cheaper than hashing them), and a failed decode is not cached: each node counts its own skip.
    """

    def __init__(self, size: int = 8) -> None:
        self._size = size
        self._frames: OrderedDict[Hashable, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.decoded = 0
        self.shared = 0

    def to_rgb(self, msg: Image | CompressedImage) -> np.ndarray:
        """HxWx3 uint8 RGB of ``msg``; ImageConversionError when it is not a usable image."""
        if not isinstance(msg, CompressedImage):
            return message_to_rgb(msg)
        stamp = msg.header.stamp
        key = (stamp.sec, stamp.nanosec, msg.header.frame_id, msg.format, len(msg.data), zlib.crc32(msg.data))
        with self._lock:
            rgb = self._frames.get(key)
            if rgb is not None:
                self._frames.move_to_end(key)
                self.shared += 1
                return rgb
        rgb = message_to_rgb(msg)
        rgb.setflags(write=False)
        with self._lock:
            self.decoded += 1
            self._frames[key] = rgb
            while len(self._frames) > self._size:
                self._frames.popitem(last=False)
        return rgb


#: the process's decoded compressed frames
DECODED_FRAMES = DecodedFrames()


def image_topic_for(topic: str, transport: str) -> str:
    if transport not in TRANSPORTS:
        raise ValueError(f"image_transport must be one of {', '.join(TRANSPORTS)}, not {transport!r}")
    return f"{topic.rstrip('/')}/compressed" if transport == "compressed" else topic


def create_image_subscription(
    node: Node,
    topic: str,
    transport: str,
    callback: Callable[[Header, np.ndarray], None],
    stats: NodeStatistics,
    qos: QoSProfile = SENSOR_QOS,
) -> Subscription:
    """Subscribe to ``topic`` with ``transport``; ``callback(header, rgb)`` sees only valid frames."""
    message_type = CompressedImage if transport == "compressed" else Image
    full_topic = image_topic_for(topic, transport)

    def on_message(msg: Image | CompressedImage) -> None:
        stats.count("frames_in")
        try:
            rgb = DECODED_FRAMES.to_rgb(msg)
        except ImageConversionError as error:
            stats.count("skipped_bad_image")
            stats.warn_throttled("bad_image", f"skipping a bad image on {full_topic}: {error}")
            return
        callback(msg.header, rgb)

    return node.create_subscription(message_type, full_topic, on_message, qos)
