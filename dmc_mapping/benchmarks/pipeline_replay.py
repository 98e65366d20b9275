"""The replays ``bench pipeline`` times: bag copies that continue one recording, the probe that sees
keyframes, decisions and the nodes' diagnostics, a lock-step replay and a real-rate one."""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmc_mapping.core.trajectory import stamp_to_ns

#: the four nodes of the pipeline (the replayer waits until each has matched its image publisher)
PIPELINE_NODES = 4
#: seconds a real-rate replay waits past its last image for the mapper's last decisions, beyond its join timeout
DRAIN_S = 5.0


@dataclass(frozen=True)
class BagCopy:
    path: Path
    stamps: list[int]  # image header stamps, in order
    period_s: float = 0.1  # bag-time seconds between two images (what a replay paces by)


def copy_rounds(bag: Path, out: Path, frames: int, rounds: int, after_ns: int = 0,
                name: str = "frames") -> tuple[str, list[BagCopy]]:  # fmt: skip
    """The first ``frames`` images of ``bag`` with their odometry (raw CDR), ``rounds`` times.

    Each copy's stamps continue one frame period after the previous copy's last (the first copy's
    after ``after_ns``, when given), so the nodes, kept running from round to round, see one
    continuous recording: no time jump, and no frame key the engine has already cached. Returns
    the image topic and the copies."""
    from rosbags.rosbag2 import Writer

    from dmc_mapping.datasets.bag_io import open_reader, raw_header_stamp, summarize, typestore, with_raw_header_stamp

    summary = summarize(bag)
    if summary.image_topic is None:
        raise ValueError(f"bag {bag} has no image topic")
    topics = {summary.image_topic, *([summary.odom_topic] if summary.odom_topic else [])}
    messages: list[tuple[str, str, int, bytes]] = []
    image_stamps: list[int] = []
    image_times: list[int] = []  # bag time
    reader = open_reader(bag)
    try:
        for connection, timestamp, raw in reader.messages():
            if connection.topic not in topics:
                continue
            if connection.topic == summary.image_topic:
                if len(image_stamps) == frames:
                    break
                image_stamps.append(raw_header_stamp(raw))
                image_times.append(timestamp)
            messages.append((connection.topic, connection.msgtype, timestamp, bytes(raw)))
    finally:
        reader.close()
    if len(image_stamps) < max(frames, 2):
        raise ValueError(f"bag {bag} has {len(image_stamps)} images, fewer than the {frames} asked for (warm-up included)")
    period = (image_stamps[-1] - image_stamps[0]) // (len(image_stamps) - 1)
    recorded = max(m[2] for m in messages) - min(m[2] for m in messages)  # bag time
    step = max(recorded, image_stamps[-1] - image_stamps[0]) + period  # stamps may differ from bag time
    first_stamp = min(min(raw_header_stamp(m[3]) for m in messages), min(m[2] for m in messages))
    base = max(0, after_ns + period - first_stamp) if after_ns else 0
    copies = []
    for index in range(rounds):
        offset = base + index * step
        path = out / f"{name}_{index}"
        writer = Writer(path, version=9)
        writer.open()
        connections: dict[str, Any] = {}
        try:
            for topic, msgtype, timestamp, raw in messages:
                if topic not in connections:
                    connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore())
                writer.write(connections[topic], timestamp + offset,
                             with_raw_header_stamp(raw, raw_header_stamp(raw) + offset))
        finally:
            writer.close()
        bag_period_s = (image_times[-1] - image_times[0]) / (len(image_times) - 1) / 1e9
        copies.append(BagCopy(path, [stamp + offset for stamp in image_stamps], bag_period_s))
    return summary.image_topic, copies


#: the harness's own node carries the probe and the replayer: the camera side, not one of the four
#: nodes, so it has no parameter services or rosout (entities the executor would scan on every wake-up)
PROBE_NODE_OPTIONS = {"start_parameter_services": False, "enable_rosout": False}


def probe_harness() -> Any:
    """A ``ros.harness.RosHarness`` whose own node is the probe's."""
    from dmc_mapping.ros.harness import RosHarness

    return RosHarness("bench_probe", node_options=PROBE_NODE_OPTIONS)


class Probe:
    """Keyframe arrival times and, once :meth:`record_decisions` is called, the mapper's decisions (by
    header stamp) on the harness's node, which also carries the replayer, so the replayer's
    publishers live in a participant that has already discovered every node."""

    def __init__(self, harness: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Image

        from dmc_mapping.ros.qos import DIAGNOSTICS_QOS, latched_qos

        self.harness = harness
        self.node = node = harness.node
        self.keyframes: dict[int, float] = {}
        self.decisions: dict[int, tuple[str, str]] = {}  # stamp -> (accepted|rejected|skipped, results missing)
        self.node_latencies: dict[str, list[float]] = {}  # node -> per-period p50 of its own latency
        self.recording = False
        self._lock = threading.Lock()
        node.create_subscription(Image, "/visual_map/keyframes", self._keyframe, latched_qos(1000))
        node.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostics, DIAGNOSTICS_QOS)

    def record_decisions(self) -> None:
        """Record the mapper's decisions from now on. Not before: in lock-step the replayer already
        takes each decision, and one more callback per frame would be the probe's cost, not the nodes'."""
        from diagnostic_msgs.msg import DiagnosticArray

        from dmc_mapping.ros.qos import DECISIONS_QOS

        self.node.create_subscription(DiagnosticArray, "/visual_map/decisions", self._decision, DECISIONS_QOS)

    def _diagnostics(self, msg: Any) -> None:
        """Each node's own latency (its processing time; the mapper's: image receipt to decision)."""
        if not self.recording:
            return
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "latency_ms_p50" in values:
                with self._lock:
                    self.node_latencies.setdefault(status.name.lstrip("/"), []).append(float(values["latency_ms_p50"]))

    def _keyframe(self, msg: Any) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        with self._lock:
            self.keyframes.setdefault(stamp, time.perf_counter())

    def _decision(self, msg: Any) -> None:
        if not msg.status:
            return
        missing = next((kv.value for kv in msg.status[0].values if kv.key == "missing"), "")
        with self._lock:
            self.decisions[stamp_to_ns(msg.header.stamp)] = (msg.status[0].message, missing)

    def wait_for_nodes(self, image_topic: str, timeout_s: float) -> bool:
        """Until the four nodes' image subscriptions and result publishers are discovered."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            node = self.node
            if (node.count_subscribers(image_topic) >= PIPELINE_NODES
                    and node.count_publishers("/visual_map/decisions") >= 1
                    and node.count_publishers("/scene_classifier/scene") >= 1
                    and node.count_publishers("/memorability/score") >= 1):
                return True
            time.sleep(0.1)
        return False

    def wait_for_decisions(self, stamps: Sequence[int], timeout_s: float) -> None:
        """Until every stamp has its decision, or ``timeout_s`` passed."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if all(stamp in self.decisions for stamp in stamps):
                    return
            time.sleep(0.1)

    def arrival(self, stamp: int) -> float | None:
        with self._lock:
            return self.keyframes.get(stamp)

    def decision(self, stamp: int) -> tuple[str, str] | None:
        with self._lock:
            return self.decisions.get(stamp)


def _replay(copy: BagCopy, probe: Probe, options: Any, on_progress: Any = None) -> Any:
    """Replay ``copy`` on the probe's node; the replay's counts and the time it finished."""
    from dmc_mapping.datasets.replay import BagReplayer

    replayer = BagReplayer(copy.path, options, node=probe.node, on_progress=on_progress)
    try:
        counts = replayer.run()
        return counts, time.perf_counter()
    finally:
        with probe.harness.paused():  # its publishers go while nothing spins (ros.harness)
            replayer.close()


def measure(copy: BagCopy, image_topic: str, warmup: int, probe: Probe, timeout_s: float) -> dict[str, Any]:
    """Replay a bag copy in lock-step; time the frames after ``warmup``.

    The replayer's progress callback runs right after it publishes an image: that is the image's
    publication time for the latency. In lock-step the replay returns once the mapper has decided
    on the last image, so the timed span runs from image ``warmup``'s publication to that decision."""
    from dmc_mapping.datasets.replay import ReplayOptions

    if not probe.wait_for_nodes(image_topic, timeout_s):
        raise RuntimeError(f"the nodes did not come up within {timeout_s:.0f} s (see their logs)")
    options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=timeout_s, wait_for_subscribers_s=timeout_s,
                            image_subscribers=PIPELINE_NODES, publish_clock=False)
    published: list[float] = []
    probe.recording = True  # the replayer itself waits for its publishers' matches before the first image
    counts, finished = _replay(copy, probe, options, lambda done, total: published.append(time.perf_counter()))
    time.sleep(1.0)  # the last keyframe's arrival; one more statistics period
    probe.recording = False
    latencies = []
    for k in range(warmup, len(copy.stamps)):
        arrival = probe.arrival(copy.stamps[k])
        if arrival is not None:
            latencies.append(1e3 * (arrival - published[k]))
    timed = len(copy.stamps) - warmup
    elapsed = finished - published[warmup]
    return {
        "frames": timed,
        "answered": counts.answered,
        "timeouts": counts.timeouts,
        "fps": timed / elapsed if elapsed > 0 else float("nan"),
        "latencies_ms": latencies,
    }


def measure_real_rate(copy: BagCopy, image_topic: str, rate_hz: float, probe: Probe, join_timeout_s: float,
                      timeout_s: float) -> dict[str, Any]:  # fmt: skip
    """Replay a bag copy at ``rate_hz`` images per second, as a camera would publish them (no
    lock-step), and count how the mapper decided each frame: with both results, without one
    (a network node was busy and dropped it), or skipped."""
    from dmc_mapping.datasets.replay import ReplayOptions

    if not probe.wait_for_nodes(image_topic, timeout_s):
        raise RuntimeError(f"the nodes did not come up within {timeout_s:.0f} s (see their logs)")
    options = ReplayOptions(rate=rate_hz * copy.period_s, wait_for_subscribers_s=timeout_s,
                            image_subscribers=PIPELINE_NODES, publish_clock=False)  # fmt: skip
    counts, _finished = _replay(copy, probe, options)
    probe.wait_for_decisions(copy.stamps, join_timeout_s + DRAIN_S)
    decisions = [probe.decision(stamp) for stamp in copy.stamps]
    both = sum(1 for d in decisions if d is not None and d[0] != "skipped" and not d[1])
    without = sum(1 for d in decisions if d is not None and d[0] != "skipped" and d[1])
    skipped = sum(1 for d in decisions if d is not None and d[0] == "skipped")
    return {
        "rate_hz": rate_hz,
        "published": counts.images,
        "decided_with_both": both,
        "decided_without_a_result": without,
        "skipped": skipped,
        "unanswered": len(copy.stamps) - both - without - skipped,
        "decided_with_both_share": both / len(copy.stamps),
        "replay_s": counts.elapsed_s,
    }


def summarise_replays(replays: Sequence[dict[str, Any]], probe: Probe) -> dict[str, Any]:
    """One figure set for several replays: the median fps, the latency over all their keyframes."""
    latencies = [ms for replay in replays for ms in replay["latencies_ms"]]
    return {
        "frames": sum(replay["frames"] for replay in replays),
        "answered": sum(replay["answered"] for replay in replays),
        "timeouts": sum(replay["timeouts"] for replay in replays),
        "fps": statistics.median(replay["fps"] for replay in replays),
        "fps_per_replay": [replay["fps"] for replay in replays],
        "keyframes": len(latencies),
        "latency_ms_p50": statistics.median(latencies) if latencies else float("nan"),
        "latency_ms_max": max(latencies) if latencies else float("nan"),
        "node_latency_ms_p50": {name: statistics.median(values) for name, values in sorted(probe.node_latencies.items())},
    }
