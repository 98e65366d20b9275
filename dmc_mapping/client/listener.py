"""``KeyframeListener``: the mapper's keyframes as complete records, on any rclpy node.

A keyframe travels as three standard messages with the image's exact header stamp:
``visual_map/keyframes`` (sensor_msgs/Image), ``visual_map/keyframe_poses``
(geometry_msgs/PoseStamped) and ``visual_map/keyframe_info`` (diagnostic_msgs/DiagnosticArray),
all reliable + transient local with depth ``keyframe_history``. The listener subscribes with the
same QoS (so a late joiner gets the latest ``history`` keyframes), pairs them by stamp and hands
out ``Keyframe`` records through a callback, or through ``records()``/``take()``.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import Executor
from rclpy.node import Node
from sensor_msgs.msg import Image

from dmc_mapping.client.records import (
    ImagePart,
    InfoPart,
    Keyframe,
    KeyframeAssembler,
    Part,
    PosePart,
    parse_info,
)
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.ros.diagnostics import result_values
from dmc_mapping.ros.image_conversion import ImageConversionError, message_to_rgb
from dmc_mapping.ros.qos import latched_qos

DEFAULT_PREFIX = "visual_map"
DEFAULT_HISTORY = 100  # the mapper's keyframe_history default
_SPIN_STEP_S = 0.1
#: what ``counts()`` reports, always all of them
COUNTERS = ("complete", "incomplete", "missing_image", "missing_pose", "missing_info", "duplicate_part",
            "bad_image", "bad_info")


class KeyframeListener:
    """Complete keyframe records from the three keyframe topics under ``prefix``.

    ``prefix`` is resolved like any topic name of ``node``: relative (the default ``visual_map``)
    follows the node's namespace, ``/robot1/visual_map`` names another robot's map. ``history``
    should equal the mapper's ``keyframe_history``. With ``on_keyframe`` every record goes to that
    callback (on the executor's thread); without it records wait in a queue of ``queue_size`` for
    ``records()`` or ``take()`` (the oldest unread one leaves when it is full, counted).

    A keyframe re-sent by the mapper's ``~/republish_keyframes`` arrives again, with the same id.
    """

    def __init__(
        self,
        node: Node,
        prefix: str = DEFAULT_PREFIX,
        history: int = DEFAULT_HISTORY,
        on_keyframe: Callable[[Keyframe], None] | None = None,
        max_pending: int | None = None,
        queue_size: int = 1000,
    ) -> None:
        if history < 1:
            raise ValueError(f"history must be at least 1, got {history}")
        self._node = node
        self._on_keyframe = on_keyframe
        # a late joiner may get all `history` images before the first pose: the buffer holds twice that
        self._assembler = KeyframeAssembler(max_pending or 2 * history)
        self._lock = threading.Lock()
        self._queue: queue.Queue[Keyframe] = queue.Queue(maxsize=max(1, queue_size))
        self._dropped_unread = 0
        qos = latched_qos(history)
        group = MutuallyExclusiveCallbackGroup()  # parts never race in the assembler
        base = prefix.rstrip("/")
        self._subscriptions = [
            node.create_subscription(Image, f"{base}/keyframes", self._on_image, qos, callback_group=group),
            node.create_subscription(PoseStamped, f"{base}/keyframe_poses", self._on_pose, qos, callback_group=group),
            node.create_subscription(DiagnosticArray, f"{base}/keyframe_info", self._on_info, qos, callback_group=group),
        ]

    @property
    def topics(self) -> list[str]:
        """The three topics, fully resolved."""
        return [subscription.topic_name for subscription in self._subscriptions]

    def counts(self) -> dict[str, int]:
        """complete, incomplete (+ missing_image/pose/info), duplicate_part, bad_image, bad_info,
        dropped_unread, and pending (stamps still waiting for a part)."""
        with self._lock:
            counts = {key: self._assembler.counts[key] for key in COUNTERS}
            counts["pending"] = self._assembler.pending
        counts["dropped_unread"] = self._dropped_unread
        return counts

    def take(self) -> list[Keyframe]:
        """Every record that arrived since the last call (never blocks; another thread spins)."""
        records = []
        while True:
            try:
                records.append(self._queue.get_nowait())
            except queue.Empty:
                return records

    def records(self, idle_timeout_s: float | None = None, executor: Executor | None = None) -> Iterator[Keyframe]:
        """Records as they arrive; ends after ``idle_timeout_s`` without one (None: never).

        With ``executor`` (one the node was added to) the iterator spins it itself, for a program
        with no spinning thread; without it, another thread must spin the node.
        """
        def renewed() -> float | None:
            return None if idle_timeout_s is None else time.monotonic() + idle_timeout_s

        deadline = renewed()
        while deadline is None or time.monotonic() < deadline:
            wait_s = _SPIN_STEP_S if deadline is None else min(_SPIN_STEP_S, deadline - time.monotonic())
            record = self._next_record(max(0.0, wait_s), executor)
            if record is not None:
                yield record
                deadline = renewed()

    def _next_record(self, wait_s: float, executor: Executor | None) -> Keyframe | None:
        """The next queued record, spinning ``executor`` (or waiting on another thread) up to ``wait_s``."""
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            pass
        try:
            if executor is None:
                return self._queue.get(timeout=wait_s)
            executor.spin_once(timeout_sec=wait_s)
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        """Destroy the subscriptions (the node stays); parts still waiting are counted incomplete."""
        for subscription in self._subscriptions:
            self._node.destroy_subscription(subscription)
        self._subscriptions = []
        with self._lock:
            self._assembler.flush()

    # --- callbacks -------------------------------------------------------------------------

    def _on_image(self, msg: Image) -> None:
        try:
            part = ImagePart(msg.header.frame_id, message_to_rgb(msg))
        except ImageConversionError as exc:
            self._count_bad("bad_image", f"keyframe image dropped: {exc}")
            return
        self._add(Part.IMAGE, stamp_to_ns(msg.header.stamp), part)

    def _on_pose(self, msg: PoseStamped) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        part = PosePart(msg.header.frame_id, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
        self._add(Part.POSE, stamp_to_ns(msg.header.stamp), part)

    def _on_info(self, msg: DiagnosticArray) -> None:
        try:
            _, values = result_values(msg)
            part = parse_info(values)
        except ValueError as exc:  # InfoError, or an array without a status
            self._count_bad("bad_info", f"keyframe_info dropped: {exc}")
            return
        self._add(Part.INFO, stamp_to_ns(msg.header.stamp), part)

    def _count_bad(self, key: str, warning: str) -> None:
        with self._lock:
            self._assembler.counts[key] += 1
        self._node.get_logger().warning(warning, throttle_duration_sec=5.0)

    def _add(self, part: Part, stamp_ns: int, payload: ImagePart | PosePart | InfoPart) -> None:
        with self._lock:
            record = self._assembler.add(part, stamp_ns, payload)
        if record is None:
            return
        if self._on_keyframe is not None:
            self._on_keyframe(record)
            return
        while True:
            try:
                self._queue.put_nowait(record)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self._dropped_unread += 1
                except queue.Empty:
                    pass
