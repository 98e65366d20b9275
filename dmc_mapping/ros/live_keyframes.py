"""The mapper's keyframes as another node follows them live: ``visual_map/keyframes`` and
``visual_map/keyframe_info`` paired by header stamp, handed over on a thread of their own.

The two topics are separate DDS readers, so a keyframe's image and info arrive in either order,
and a node started after the mapper first receives the history the mapper still holds
(transient local). Describing a keyframe may take a network pass, so pairs are handed to
``on_keyframe`` on a worker thread and the executor never waits for it; an exception there skips
that keyframe (counted ``keyframes_skipped``), never the rest. A keyframe whose values are
non-finite or absurd (``core.descriptor_index.keyframe_refusal``: one at 1e308 m once made every
later frame fail) is refused where it enters, counted ``keyframes_refused``, never indexed.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Mapping

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import Image

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.ros.diagnostics import NodeStatistics
from dmc_mapping.ros.qos import latched_qos

#: keyframe images or infos waiting for their partner (same stamp) before the oldest is dropped
MAX_PENDING_KEYFRAMES = 200


class KeyframeRefused(ValueError):
    """A keyframe whose values cannot enter the index (non-finite, absurd, missing): counted, never indexed."""


def _number(values: Mapping[str, str], key: str) -> float | None:
    """A value of keyframe_info as a float (None when absent); KeyframeRefused when it is not a number."""
    if key not in values:
        return None
    try:
        return float(values[key])
    except ValueError:
        raise KeyframeRefused(f"{key} {values[key]!r} is not a number") from None


def keyframe_pose_values(values: Mapping[str, str]) -> tuple[
        tuple[float, float, float], tuple[float, float, float, float] | None, float | None, float | None]:  # fmt: skip
    """(position, orientation or None for an older mapper, path position or None, distance since the
    last keyframe or None) of a keyframe_info; a missing position is refused. The values are not
    judged here: ``core.descriptor_index.keyframe_refusal`` does that for every map source."""
    position = tuple(_number(values, key) for key in ("x", "y", "z"))
    if None in position:
        raise KeyframeRefused("keyframe_info without a position (x, y, z)")
    quaternion = tuple(_number(values, key) for key in ("qx", "qy", "qz", "qw"))
    orientation = None if None in quaternion else quaternion
    return position, orientation, _number(values, "path_position"), _number(values, "distance_since_last")  # type: ignore[return-value]


class LiveKeyframes:
    """Subscribes to the two keyframe topics (depth ``history``) and calls ``on_keyframe(image, info)``."""

    def __init__(self, node: Node, stats: NodeStatistics, history: int,
                 on_keyframe: Callable[[Image, DiagnosticArray], None]) -> None:  # fmt: skip
        self._node = node
        self._stats = stats
        self._on_keyframe = on_keyframe
        self._images: dict[int, Image] = {}
        self._infos: dict[int, DiagnosticArray] = {}
        self._queue: queue.Queue[tuple[Image, DiagnosticArray] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=f"{node.get_name()}-keyframes", daemon=True)
        self._thread.start()
        qos = latched_qos(history)
        self._subscriptions = [
            node.create_subscription(Image, "visual_map/keyframes", self._on_image, qos),
            node.create_subscription(DiagnosticArray, "visual_map/keyframe_info", self._on_info, qos),
        ]

    def _on_image(self, msg: Image) -> None:
        self._pair(stamp_to_ns(msg.header.stamp), image=msg)

    def _on_info(self, msg: DiagnosticArray) -> None:
        self._pair(stamp_to_ns(msg.header.stamp), info=msg)

    def _pair(self, stamp_ns: int, image: Image | None = None, info: DiagnosticArray | None = None) -> None:
        if image is not None:
            self._images[stamp_ns] = image
        if info is not None:
            self._infos[stamp_ns] = info
        if stamp_ns in self._images and stamp_ns in self._infos:
            self._queue.put((self._images.pop(stamp_ns), self._infos.pop(stamp_ns)))
        for pending in (self._images, self._infos):
            while len(pending) > MAX_PENDING_KEYFRAMES:
                pending.pop(min(pending))
                self._stats.count("keyframes_unpaired")

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                self._on_keyframe(*item)
            except KeyframeRefused as refusal:
                self._stats.count("keyframes_refused")
                self._stats.warn_throttled("keyframe_refused", f"live keyframe refused: {refusal}")
            except Exception as error:  # one bad keyframe must not stop the live index
                self._stats.count("keyframes_skipped")
                self._stats.warn_throttled("keyframe", f"skipping a live keyframe: {error}")

    def destroy(self) -> None:
        """Stop the worker (after the keyframes already paired) and, while the context lives, unsubscribe."""
        self._queue.put(None)
        self._thread.join(5.0)
        if self._node.context.ok():
            for subscription in self._subscriptions:
                self._node.destroy_subscription(subscription)
