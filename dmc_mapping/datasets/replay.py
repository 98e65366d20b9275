"""``dmc-mapping replay``: publish a bag's messages as recorded, optionally in lock-step with the mapper.

Messages go out as the bag's raw CDR (``Publisher.publish(bytes)``), so nothing is deserialised
and what a subscriber receives is byte-for-byte what was recorded. ``/clock`` follows the bag
time for nodes with ``use_sim_time``. With ``lockstep`` the next image is published only once
``/visual_map/decisions`` has answered the previous one (or a timeout passes, counted), so an
offline run loses no frame however slow the models are; the other topics (odometry, ground truth)
go out in bag order before the image they precede.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.datasets.bag_io import (
    IMAGE_TYPES,
    ODOM_TYPE,
    BagError,
    ReadReport,
    iter_checked,
    raw_header_stamp,
    summarize,
)

DECISIONS_TOPIC = "/visual_map/decisions"
CLOCK_TOPIC = "/clock"
#: a ROS namespace: tokens of letters, digits and underscores, not starting with a digit, separated by /
_NAMESPACE = re.compile(r"/?([A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*)?/?")


@dataclass(frozen=True)
class ReplayOptions:
    """How to replay; ``rate`` 0 publishes as fast as the subscribers allow (no pacing)."""

    rate: float = 1.0
    lockstep: bool = False
    lockstep_timeout_s: float = 30.0
    decisions_topic: str = DECISIONS_TOPIC
    remaps: Mapping[str, str] = field(default_factory=dict)
    publish_clock: bool = True
    #: publish camera and odometry reliably (as a recorder or driver usually offers them); the
    #: subscribers follow their publishers, and a best-effort 640x480 raw frame is lost half the time
    reliable: bool = True
    namespace: str = ""  # replay into this namespace: /camera/image_raw becomes /<namespace>/camera/image_raw
    skip_corrupt: bool = False  # go on past unreadable messages (counted) instead of failing
    wait_for_subscribers_s: float = 5.0  # before the first message, wait this long for an image subscriber
    #: ... for this many: a lock-step replay into several nodes waits until each has matched the
    #: new image publisher, or a node that matches late misses the first frame and never answers
    image_subscribers: int = 1
    #: once they are seen, wait this long more: a subscriber's side of a match can lag the
    #: publisher's, and a message sent in that gap is lost on a best-effort subscription
    settle_s: float = 0.5

    def validate(self) -> None:
        if not self.rate >= 0.0:
            raise ValueError(f"rate {self.rate!r} must be >= 0 (0 = as fast as possible)")
        if not self.lockstep_timeout_s > 0.0:
            raise ValueError(f"lock-step timeout {self.lockstep_timeout_s!r} must be > 0 s")
        if not self.wait_for_subscribers_s >= 0.0:
            raise ValueError(f"subscriber wait {self.wait_for_subscribers_s!r} must be >= 0 s")
        if self.image_subscribers < 1:
            raise ValueError(f"image subscribers {self.image_subscribers!r} must be >= 1")
        if not self.settle_s >= 0.0:
            raise ValueError(f"settle time {self.settle_s!r} must be >= 0 s")
        if not _NAMESPACE.fullmatch(self.namespace):
            raise ValueError(f"namespace {self.namespace!r} is not a valid ROS namespace")

    def topic(self, bag_topic: str) -> str:
        """Where a bag topic is published: its remap, else the bag's name moved into ``namespace``."""
        if bag_topic in self.remaps:
            return self.remaps[bag_topic]
        namespace = self.namespace.strip("/")
        return f"/{namespace}/{bag_topic.lstrip('/')}" if namespace and bag_topic != CLOCK_TOPIC else bag_topic


@dataclass
class ReplayCounts:
    """What a replay published, and how the lock-step went."""

    messages: int = 0
    images: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    answered: int = 0            # images answered on the decisions topic (lock-step)
    timeouts: int = 0            # images whose answer did not come within the timeout
    skipped_topics: dict[str, str] = field(default_factory=dict)   # topic -> why it was not published
    elapsed_s: float = 0.0
    read: ReadReport = field(default_factory=ReadReport)  # what could not be read (with skip_corrupt)


def parse_remap(text: str) -> tuple[str, str]:
    """``FROM:=TO`` as in ``ros2 bag play --remap``."""
    source, sep, target = text.partition(":=")
    if not sep or not source or not target:
        raise ValueError(f"remap {text!r} is not FROM:=TO")
    return source, target


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Name`` (ImportError/AttributeError when absent)."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


class BagReplayer:
    """Replays one bag on a node.

    Pass a ``node`` that the caller spins (in another thread: :meth:`run` blocks while waiting
    for decisions), or none and the replayer hosts its own node in a ``ros.harness.RosHarness``
    (a private context spun in a thread). ``on_progress(images_done, images_total)`` is called
    after every image.
    """

    def __init__(self, bag: Path | str, options: ReplayOptions | None = None, node: Any | None = None,
                 on_progress: Callable[[int, int], None] | None = None) -> None:
        self.bag = Path(bag)
        self.options = options or ReplayOptions()
        self.options.validate()
        self.summary = summarize(self.bag)
        self.on_progress = on_progress
        self._harness: Any = None  # a ros.harness.RosHarness when the replayer hosts its own node
        if node is None:
            from dmc_mapping.ros.harness import RosHarness

            self._harness = RosHarness("bag_replayer")
            node = self._harness.node
        self.node = node
        self._answered: set[int] = set()
        self._condition = threading.Condition()
        self._publishers: dict[str, Any] = {}
        self.counts = ReplayCounts()
        self._create_publishers()
        self._decisions = None
        if self.options.lockstep:
            from diagnostic_msgs.msg import DiagnosticArray

            from dmc_mapping.ros.qos import RESULT_QOS

            self._decisions = self.node.create_subscription(
                DiagnosticArray, self.options.topic(self.options.decisions_topic), self._on_decision, RESULT_QOS)

    # ------------------------------------------------------------------------------ set-up
    def _qos_for(self, msgtype: str) -> Any:
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        from dmc_mapping.ros.qos import RESULT_QOS, SENSOR_QOS

        sensor = msgtype in IMAGE_TYPES or msgtype == ODOM_TYPE
        if not sensor:
            return RESULT_QOS
        if self.options.lockstep or self.options.reliable:
            # the nodes' subscriptions follow their publishers: reliable here, so large frames are not lost
            return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE)
        return SENSOR_QOS

    def _create_publishers(self) -> None:
        for topic, (msgtype, _count) in sorted(self.summary.topics.items()):
            try:
                cls = message_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                self.counts.skipped_topics[topic] = f"message type {msgtype} is not installed"
                continue
            self._publishers[topic] = self.node.create_publisher(cls, self.options.topic(topic), self._qos_for(msgtype))
        self._clock = None
        if self.options.publish_clock and CLOCK_TOPIC not in self.summary.topics:   # a recorded /clock is replayed as is
            from rosgraph_msgs.msg import Clock

            from dmc_mapping.ros.qos import RESULT_QOS

            self._clock = self.node.create_publisher(Clock, self.options.remaps.get(CLOCK_TOPIC, CLOCK_TOPIC), RESULT_QOS)

    def _on_decision(self, msg: Any) -> None:
        with self._condition:
            self._answered.add(stamp_to_ns(msg.header.stamp))
            self._condition.notify_all()

    def wait_for_subscribers(self, timeout_s: float, topics: Sequence[str] | None = None, count: int = 1) -> bool:
        """Wait until the given bag topics (default: the image topic) have ``count`` matched
        subscribers each, and, in lock-step, our decisions subscription a matched publisher; False
        after ``timeout_s``."""
        wanted = [self.summary.image_topic or ""] if topics is None else list(topics)
        publishers = [self._publishers.get(t) or (self._clock if t == CLOCK_TOPIC else None) for t in wanted]
        deadline = time.monotonic() + timeout_s
        while True:
            ready = all(p is not None and p.get_subscription_count() >= count for p in publishers)
            if self._decisions is not None:
                ready = ready and self._decisions.get_publisher_count() > 0
            if ready:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)

    # ------------------------------------------------------------------------------- replay
    def run(self) -> ReplayCounts:
        """Publish every message once, in bag order; BagError if the bag turns out corrupt."""
        from rosgraph_msgs.msg import Clock

        options = self.options
        if options.wait_for_subscribers_s > 0:
            if self.wait_for_subscribers(options.wait_for_subscribers_s, count=options.image_subscribers):
                time.sleep(options.settle_s)
            else:
                self.node.get_logger().warning(f"no subscriber for {self.summary.image_topic} after "
                                               f"{options.wait_for_subscribers_s:.1f} s; replaying anyway")
        image_topic = self.summary.image_topic
        images_total = self.summary.topics[image_topic][1] if image_topic else 0
        counts = self.counts
        started = time.monotonic()
        wall_anchor: float | None = None
        bag_anchor = 0
        last_clock: int | None = None
        # Lock-step waits for an image's answer just before the NEXT image, so the odometry recorded
        # after an image is already out and the mapper can interpolate its pose instead of holding it.
        unanswered: int | None = None
        try:
            messages = iter_checked(self.bag, tuple(self._publishers), options.skip_corrupt, counts.read)
            try:
                for connection, timestamp, raw, _msg in messages:
                    if wall_anchor is None:
                        wall_anchor, bag_anchor = time.monotonic(), timestamp
                    if connection.topic == image_topic and unanswered is not None:
                        wall_anchor += self._wait_for_answer(unanswered)  # keep the bag's spacing after the wait
                        unanswered = None
                    if options.rate > 0:
                        delay = wall_anchor + (timestamp - bag_anchor) / 1e9 / options.rate - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                    if self._clock is not None and timestamp != last_clock:
                        clock = Clock()
                        clock.clock.sec, clock.clock.nanosec = divmod(int(timestamp), 1_000_000_000)
                        self._clock.publish(clock)
                        last_clock = timestamp
                    self._publishers[connection.topic].publish(bytes(raw))
                    counts.messages += 1
                    counts.per_topic[connection.topic] = counts.per_topic.get(connection.topic, 0) + 1
                    if connection.topic != image_topic:
                        continue
                    counts.images += 1
                    if options.lockstep:
                        unanswered = raw_header_stamp(raw)
                    if self.on_progress is not None:
                        self.on_progress(counts.images, images_total)
                if unanswered is not None:
                    self._wait_for_answer(unanswered)
            except BagError as exc:
                raise BagError(f"{exc} (after {counts.messages} messages were published)") from None
        finally:
            counts.elapsed_s = time.monotonic() - started
        return counts

    def _wait_for_answer(self, stamp_ns: int) -> float:
        start = time.monotonic()
        with self._condition:
            answered = self._condition.wait_for(lambda: stamp_ns in self._answered, self.options.lockstep_timeout_s)
            if answered:
                self.counts.answered += 1
                # answers for this frame and anything older are settled
                self._answered = {s for s in self._answered if s > stamp_ns}
            else:
                self.counts.timeouts += 1
        if not answered and self.counts.timeouts % 100 == 1:   # the first, then every 100th
            self.node.get_logger().warning(
                f"no decision on {self.options.decisions_topic} for image {stamp_ns} within "
                f"{self.options.lockstep_timeout_s:g} s; going on ({self.counts.timeouts} timed out so far)")
        return time.monotonic() - start

    def close(self) -> None:
        """Destroy what the replayer created: its harness (node and all) when it hosts its own node,
        else its entities on the caller's node (stop that node's executor meanwhile: ``ros.harness``)."""
        if self._harness is not None:
            self._harness.close()
            self._harness = None
            self._publishers.clear()
            self._clock = self._decisions = None
            return
        for pub in self._publishers.values():
            self.node.destroy_publisher(pub)
        self._publishers.clear()
        if self._clock is not None:
            self.node.destroy_publisher(self._clock)
            self._clock = None
        if self._decisions is not None:
            self.node.destroy_subscription(self._decisions)
            self._decisions = None

    def __enter__(self) -> BagReplayer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ReplayOptions()
    parser.add_argument("bag", type=Path, help="rosbag2 folder (mcap or sqlite3)")
    parser.add_argument("--rate", type=float, default=d.rate, help="time scale (default 1; 0 = as fast as possible)")
    parser.add_argument("--lockstep", action="store_true",
                        help=f"publish the next image only after {DECISIONS_TOPIC} answered the previous one")
    parser.add_argument("--lockstep-timeout", type=float, default=d.lockstep_timeout_s,
                        help="seconds to wait for a decision before going on (counted; default %(default)s)")
    parser.add_argument("--decisions-topic", default=d.decisions_topic, help="topic answering each image in lock-step")
    parser.add_argument("--remap", action="append", default=[], metavar="FROM:=TO", help="publish topic FROM as TO")
    parser.add_argument("--clock", action=argparse.BooleanOptionalAction, default=d.publish_clock,
                        help="publish /clock from the bag time (default on)")
    parser.add_argument("--reliable", action=argparse.BooleanOptionalAction, default=d.reliable,
                        help="publish images and odometry reliably (default; --no-reliable: best effort)")
    parser.add_argument("--namespace", default=d.namespace,
                        help="replay into this namespace (/camera/image_raw -> /NS/camera/image_raw; lock-step "
                             "waits for /NS/visual_map/decisions)")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="go on past messages that cannot be read, and report them (default: fail)")
    parser.add_argument("--wait-subscribers", type=float, default=d.wait_for_subscribers_s,
                        help="seconds to wait for an image subscriber before starting (default %(default)s)")
    parser.add_argument("--image-subscribers", type=int, default=d.image_subscribers, metavar="N",
                        help="wait for N image subscribers (lock-step into the four nodes: 4; default %(default)s)")
    parser.add_argument("--settle", type=float, default=d.settle_s,
                        help="seconds to wait once subscribers are seen, for their side of the match (default %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    try:
        options = ReplayOptions(rate=args.rate, lockstep=args.lockstep, lockstep_timeout_s=args.lockstep_timeout,
                                decisions_topic=args.decisions_topic, remaps=dict(parse_remap(r) for r in args.remap),
                                publish_clock=args.clock, reliable=args.reliable, namespace=args.namespace,
                                skip_corrupt=args.skip_corrupt, wait_for_subscribers_s=args.wait_subscribers,
                                image_subscribers=args.image_subscribers, settle_s=args.settle)
        options.validate()
        summarize(args.bag)
    except (ValueError, BagError) as exc:
        print(f"dmc-mapping replay: {exc}", file=sys.stderr)
        return 2
    bar = tqdm(desc="replay", unit="image", disable=args.quiet)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        with BagReplayer(args.bag, options, on_progress=progress) as replayer:
            counts = replayer.run()
    except BagError as exc:
        print(f"dmc-mapping replay: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    finally:
        bar.close()
    line = f"published {counts.messages} messages ({counts.images} images) in {counts.elapsed_s:.1f} s"
    if options.lockstep:
        line += f"; {counts.answered} answered, {counts.timeouts} timed out"
    for topic, why in counts.skipped_topics.items():
        line += f"; skipped {topic}: {why}"
    if counts.read.unreadable:
        line += f"; skipped as corrupt: {counts.read.describe()}"
    print(line)
    return 0
