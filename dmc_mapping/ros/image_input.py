"""Camera input as ``image_transport`` users expect: raw ``Image`` on the topic, or
``CompressedImage`` on ``<topic>/compressed``; bad frames are counted and skipped here."""

from __future__ import annotations

from collections.abc import Callable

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
            rgb = message_to_rgb(msg)
        except ImageConversionError as error:
            stats.count("skipped_bad_image")
            stats.warn_throttled("bad_image", f"skipping a bad image on {full_topic}: {error}")
            return
        callback(msg.header, rgb)

    return node.create_subscription(message_type, full_topic, on_message, qos)
