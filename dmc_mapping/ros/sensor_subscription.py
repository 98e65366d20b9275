"""A sensor subscription whose reliability follows the publishers on its topic.

A best-effort reader hears a reliable writer, but DDS then delivers a large fragmented sample only
if every fragment arrives first time: 640x480 rgb8 frames from a reliable publisher were lost at
half the rate of the camera. A reliable reader does not hear a best-effort writer at all. So,
like ros2cli's ``choose_qos``, the subscription is reliable when every publisher found is reliable
(and while none is found), best effort otherwise, and it is made again when the publishers change,
as a look at the graph every ``RECHECK_PERIOD_S`` finds. (Not on the subscription's ``matched``
events: rclpy's executor adds a destroyed event handler to its wait set when another thread of a
MultiThreadedExecutor destroys it meanwhile, and the spin thread dies; a plain subscription it skips.)
"""

from __future__ import annotations

from collections.abc import Callable

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription

#: seconds between looks at the topic's publishers
RECHECK_PERIOD_S = 1.0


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
        self._recheck = node.create_timer(RECHECK_PERIOD_S, self._recheck_publishers)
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
        self._subscription = self._node.create_subscription(self._msg_type, self.topic, self._callback, self._qos())

    def _recheck_publishers(self) -> None:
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
