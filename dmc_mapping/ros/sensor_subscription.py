"""A sensor subscription whose reliability follows the publishers on its topic.

A best-effort reader hears a reliable writer, but DDS then delivers a large fragmented sample only
if every fragment arrives first time: 640x480 rgb8 frames from a reliable publisher were lost at
half the rate of the camera. A reliable reader does not hear a best-effort writer at all. So,
like ros2cli's ``choose_qos``, the subscription is reliable when every publisher found is reliable
(and while none is found), best effort otherwise, and it is made again when the publishers change:
the ``matched`` and ``incompatible_qos`` events say when, a short one-shot timer later the graph
says what (discovery fills the graph cache a little after the event).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription

#: seconds between a graph event and the look at the publishers it announced
RECHECK_DELAY_S = 0.2


def choose_reliability(publisher_reliabilities: list[ReliabilityPolicy], current: ReliabilityPolicy) -> ReliabilityPolicy:
    """Reliable when every publisher is reliable, best effort when any is not; ``current`` when none is found."""
    if not publisher_reliabilities:
        return current
    if all(policy == ReliabilityPolicy.RELIABLE for policy in publisher_reliabilities):
        return ReliabilityPolicy.RELIABLE
    return ReliabilityPolicy.BEST_EFFORT


class SensorSubscription:
    """One topic, one callback; the underlying rclpy subscription is replaced when reliability must change."""

    def __init__(
        self,
        node: Node,
        msg_type: type,
        topic: str,
        callback: Callable[..., None],
        depth: int,
        on_change: Callable[[str], None] | None = None,
        on_publishers: Callable[[], None] | None = None,
    ) -> None:
        """``callback`` may take ``(msg)`` or ``(msg, message_info)`` as rclpy allows; ``on_change`` hears
        a line whenever the reliability changes (for the log), ``on_publishers`` is called after every
        look at the publishers (they may have come or gone)."""
        self._node = node
        self._msg_type = msg_type
        self.topic = node.resolve_topic_name(topic)
        self._callback = callback
        self._depth = depth
        self._on_change = on_change
        self._on_publishers = on_publishers
        self.reliability = ReliabilityPolicy.RELIABLE
        self.publishers = 0  # publishers found at the last look (events update it)
        self.generation = 0  # counts the rclpy subscriptions made: a new one hears a writer afresh
        self._subscription: Subscription | None = None
        self._recheck = node.create_timer(RECHECK_DELAY_S, self._recheck_publishers, autostart=False)
        self._subscribe()
        self._choose_reliability()  # the owner is told of publishers only once it holds this subscription

    @property
    def publisher_count(self) -> int:
        return self._node.count_publishers(self.topic)

    def publisher_reliabilities(self) -> list[ReliabilityPolicy]:
        return [info.qos_profile.reliability for info in self._node.get_publishers_info_by_topic(self.topic)]

    def destroy(self) -> None:
        self._recheck.cancel()
        self._node.destroy_timer(self._recheck)
        if self._subscription is not None:
            self._node.destroy_subscription(self._subscription)
            self._subscription = None

    def _qos(self) -> QoSProfile:
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self._depth,
            reliability=self.reliability,
            durability=DurabilityPolicy.VOLATILE,
        )

    def _subscribe(self) -> None:
        self.generation += 1
        events = SubscriptionEventCallbacks(matched=self._on_graph_event, incompatible_qos=self._on_graph_event)
        self._subscription = self._node.create_subscription(
            self._msg_type, self.topic, self._callback, self._qos(), event_callbacks=events
        )

    def _on_graph_event(self, _info: Any) -> None:
        self._recheck.reset()

    def _recheck_publishers(self) -> None:
        self._recheck.cancel()
        if self._subscription is None:
            return
        self._choose_reliability()
        if self._on_publishers is not None:
            self._on_publishers()

    def _choose_reliability(self) -> None:
        reliabilities = self.publisher_reliabilities()
        self.publishers = len(reliabilities)
        chosen = choose_reliability(reliabilities, self.reliability)
        if chosen != self.reliability and self._subscription is not None:
            self._node.destroy_subscription(self._subscription)
            self.reliability = chosen
            self._subscribe()
            if self._on_change is not None:
                self._on_change(f"{self.topic}: publishers changed, subscribing {self.reliability_name}")

    @property
    def reliability_name(self) -> str:
        return "reliable" if self.reliability == ReliabilityPolicy.RELIABLE else "best effort"
