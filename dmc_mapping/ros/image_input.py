"""Camera input as ``image_transport`` users expect, and as a live stream needs it.

* Transports: raw ``Image`` on the topic, ``CompressedImage`` on ``<topic>/compressed``, or
  ``auto``: whichever of the two has publishers (raw when both do; both are listened to until one
  appears, and again when the chosen one loses its publishers). The transport in use is a gauge on
  /diagnostics.
* Reliability follows the publishers (``ros.sensor_subscription``), so a reliable camera or bag
  replay loses no large frame in DDS.
* Decoding cannot be weaponised: the size is checked against ``max_image_pixels`` before any
  decode and every decoder failure is a counted ``bad_image`` skip (``ros.image_conversion``).
* Frames lost before the node are counted as ``lost_in_transport`` (``ros.stream_cadence``: gaps
  in the publisher's sequence numbers while the topic has one publisher, in the stamp cadence
  otherwise), apart from the latest-only queue's ``dropped_by_queue``.

Nodes composed in one process (``dmc-mapping run``) each receive the same compressed image; it is
decoded once for all of them (:data:`DECODED_FRAMES`).
"""

from __future__ import annotations

import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Hashable

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.ros.diagnostics import NodeStatistics
from dmc_mapping.ros.image_conversion import (
    DEFAULT_MAX_IMAGE_PIXELS,
    ImageConversionError,
    check_pixels,
    message_to_rgb,
)
from dmc_mapping.ros.sensor_subscription import SensorSubscription
from dmc_mapping.ros.stream_cadence import SequenceGaps, StreamCadence

TRANSPORTS = ("auto", "raw", "compressed")
#: camera messages a subscription's history holds: a burst of this many survives a busy executor
IMAGE_DEPTH = 50
#: streams (frame ids) of one topic whose cadence is tracked; more are not followed
MAX_CADENCE_STREAMS = 8
_MESSAGE_TYPES = {"raw": Image, "compressed": CompressedImage}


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

    def to_rgb(self, msg: Image | CompressedImage, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
        """HxWx3 uint8 RGB of ``msg``; ImageConversionError when it is not a usable image."""
        if not isinstance(msg, CompressedImage):
            return message_to_rgb(msg, max_pixels)
        stamp = msg.header.stamp
        key = (stamp.sec, stamp.nanosec, msg.header.frame_id, msg.format, len(msg.data), zlib.crc32(msg.data))
        with self._lock:
            rgb = self._frames.get(key)
            if rgb is not None:
                self._frames.move_to_end(key)
                self.shared += 1
        if rgb is not None:
            check_pixels(rgb.shape[1], rgb.shape[0], max_pixels)  # another node may allow larger frames
            return rgb
        rgb = message_to_rgb(msg, max_pixels)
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
    """The topic a transport's messages travel on (``auto`` is not a topic: ask for raw or compressed)."""
    if transport not in _MESSAGE_TYPES:
        raise ValueError(f"image_transport {transport!r} names no topic (raw or compressed)")
    return f"{topic.rstrip('/')}/compressed" if transport == "compressed" else topic


class ImageInput:
    """The camera subscription of a node; ``on_frame(header, rgb)`` sees only valid frames."""

    def __init__(
        self,
        node: Node,
        topic: str,
        transport: str,
        on_frame: Callable[[Header, np.ndarray], None],
        stats: NodeStatistics,
        on_bad_image: Callable[[Header, str], None] | None = None,
        max_image_pixels: Callable[[], int] = lambda: DEFAULT_MAX_IMAGE_PIXELS,
    ) -> None:
        """``on_bad_image(header, reason)`` hears every refused frame (the mapper answers it with a
        decision); ``max_image_pixels`` is read per frame, so a parameter change applies at once."""
        if transport not in TRANSPORTS:
            raise ValueError(f"image_transport must be one of {', '.join(TRANSPORTS)}, not {transport!r}")
        self._node = node
        self._topic = topic
        self.transport = transport
        self._on_frame = on_frame
        self._on_bad_image = on_bad_image
        self._stats = stats
        self._max_image_pixels = max_image_pixels
        self._cadences: dict[str, StreamCadence] = {}
        self._sequences: dict[tuple[str, int], SequenceGaps] = {}  # (transport, subscription generation)
        self._subscriptions: dict[str, SensorSubscription] = {}
        self._constructed = False
        candidates = ("raw", "compressed") if transport == "auto" else (transport,)
        for candidate in candidates:
            self._subscribe(candidate)
        self._constructed = True
        self._choose_transport()

    @property
    def topics(self) -> list[str]:
        """The resolved topics listened to now."""
        return [subscription.topic for subscription in self._subscriptions.values()]

    @property
    def in_use(self) -> str:
        """The transport frames come from ("raw", "compressed", or "raw+compressed" while searching)."""
        return "+".join(self._subscriptions)

    def destroy(self) -> None:
        for subscription in self._subscriptions.values():
            subscription.destroy()
        self._subscriptions.clear()

    def _subscribe(self, transport: str) -> None:
        self._subscriptions[transport] = SensorSubscription(
            self._node,
            _MESSAGE_TYPES[transport],
            image_topic_for(self._topic, transport),
            lambda msg, info: self._on_message(transport, msg, info),
            IMAGE_DEPTH,
            on_change=self._node.get_logger().info,
            on_publishers=self._choose_transport,  # the gauges follow reliability changes for every transport
        )

    def _choose_transport(self) -> None:
        """auto: keep the transport that has publishers (raw first), listen to both while neither has."""
        if self.transport == "auto" and self._constructed:
            with_publishers = [t for t in _MESSAGE_TYPES if t in self._subscriptions
                               and self._subscriptions[t].publisher_count > 0]  # fmt: skip
            if with_publishers and len(self._subscriptions) > 1:
                for transport in [t for t in self._subscriptions if t != with_publishers[0]]:
                    self._subscriptions.pop(transport).destroy()
                self._node.get_logger().info(f"image_transport auto: {self.in_use} on {self.topics[0]}")
            elif not with_publishers and len(self._subscriptions) == 1:
                for transport in [t for t in _MESSAGE_TYPES if t not in self._subscriptions]:
                    self._subscribe(transport)
        self._stats.set("image_transport", self.in_use)
        self._stats.set("image_reliability", ",".join(s.reliability_name for s in self._subscriptions.values()))

    def _on_message(self, transport: str, msg: Image | CompressedImage, info: dict) -> None:
        self._stats.count("frames_in")
        self._count_losses(transport, msg.header, info)
        try:
            rgb = DECODED_FRAMES.to_rgb(msg, int(self._max_image_pixels()))
        except ImageConversionError as error:
            self._stats.count("skipped_bad_image")
            self._stats.warn_throttled("bad_image", f"skipping a bad image on {self.in_use}: {error}")
            if self._on_bad_image is not None:
                self._on_bad_image(msg.header, str(error))
            return
        self._on_frame(msg.header, rgb)

    def _count_losses(self, transport: str, header: Header, info: dict) -> None:
        subscription = self._subscriptions.get(transport)
        sequence = info.get("publication_sequence_number")
        lost = 0
        if subscription is not None and subscription.publishers == 1 and sequence:
            gaps = self._sequences.setdefault((transport, subscription.generation), SequenceGaps())
            lost = gaps.observe(int(sequence))
        elif (cadence := self._cadence(header.frame_id)) is not None:
            update = cadence.observe(stamp_to_ns(header.stamp))
            lost = update.lost
            if update.paused:
                self._stats.count("stream_pauses")
        if lost:
            self._stats.count("lost_in_transport", lost)
            self._stats.warn_throttled("lost_in_transport", f"{lost} camera frames lost before this node")

    def _cadence(self, frame_id: str) -> StreamCadence | None:
        cadence = self._cadences.get(frame_id)
        if cadence is None and len(self._cadences) < MAX_CADENCE_STREAMS:
            cadence = self._cadences[frame_id] = StreamCadence()
        return cadence


def create_image_subscription(
    node: Node,
    topic: str,
    transport: str,
    callback: Callable[[Header, np.ndarray], None],
    stats: NodeStatistics,
    max_image_pixels: Callable[[], int] = lambda: DEFAULT_MAX_IMAGE_PIXELS,
) -> ImageInput:
    """The per-frame nodes' camera input: ``callback(header, rgb)`` for every valid frame."""
    return ImageInput(node, topic, transport, callback, stats, max_image_pixels=max_image_pixels)
