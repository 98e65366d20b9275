"""Bag replay over real DDS: byte-identical round trip, lock-step answers, clear errors."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.datasets import synth
from dmc_mapping.datasets.bag_io import BagError, BagWriter, open_reader
from dmc_mapping.ros.harness import RosHarness

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay")
    synth.generate(synth.SynthConfig(out=out, traversals=1, frames=20, size=(64, 48), references_per_class=1,
                                     compressed=False), show_progress=False)
    return out / "traversal_0"


def _recorded(bag: Path) -> dict[str, list[bytes]]:
    reader = open_reader(bag)
    try:
        out: dict[str, list[bytes]] = {}
        for connection, _, raw in reader.messages():
            out.setdefault(connection.topic, []).append(bytes(raw))
        return out
    finally:
        reader.close()


def test_round_trip_every_message_byte_identical(bag: Path) -> None:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions, message_class

    recorded = _recorded(bag)
    received: dict[str, list[bytes]] = {topic: [] for topic in recorded}
    clocks: list[int] = []
    lock = threading.Lock()
    side = RosHarness("round_trip_listener")
    qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
    summary_types = {c.topic: c.msgtype for c in open_reader(bag).connections}
    for topic in recorded:
        def store(data: bytes, topic: str = topic) -> None:
            with lock:
                received[topic].append(bytes(data))

        side.node.create_subscription(message_class(summary_types[topic]), topic, store, qos, raw=True)
    side.node.create_subscription(Clock, "/clock", lambda m: clocks.append(stamp_to_ns(m.clock)), qos)
    try:
        with BagReplayer(bag, ReplayOptions(rate=0.0, reliable=True, wait_for_subscribers_s=10.0)) as replayer:
            assert replayer.wait_for_subscribers(10.0, topics=[*recorded, "/clock"])
            assert not replayer.wait_for_subscribers(0.2, count=2)  # one listener is not two
            counts = replayer.run()
            deadline = threading.Event()
            for _ in range(100):
                with lock:
                    if all(len(received[t]) == len(recorded[t]) for t in recorded) and len(clocks) == 20:
                        break
                deadline.wait(0.05)
    finally:
        side.close()
    assert counts.images == 20 and counts.messages == 60
    assert received == recorded
    assert clocks == sorted(clocks) and len(clocks) == 20 and clocks[0] == synth.EPOCH_NS


def test_lockstep_waits_for_one_answer_per_image(bag: Path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Image

    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions
    from dmc_mapping.ros.qos import RESULT_QOS, SENSOR_QOS

    side = RosHarness("decision_stand_in")
    seen: list[int] = []
    odom_before_image: list[bool] = []
    last_odom: list[int] = []
    decisions = side.node.create_publisher(DiagnosticArray, "/visual_map/decisions", RESULT_QOS)

    def on_odom(msg: Odometry) -> None:
        last_odom.append(stamp_to_ns(msg.header.stamp))

    def on_image(msg: Image) -> None:   # a slow mapper: answers each image after some work
        stamp = stamp_to_ns(msg.header.stamp)
        seen.append(stamp)
        odom_before_image.append(stamp in last_odom)
        threading.Event().wait(0.02)
        decisions.publish(DiagnosticArray(header=msg.header))

    # SENSOR_QOS (best effort) as the mapper subscribes: the reliable lock-step publisher reaches it.
    # Odometry first: when both are ready at once the executor serves subscriptions in creation order.
    side.node.create_subscription(Odometry, "/odom", on_odom, SENSOR_QOS)
    side.node.create_subscription(Image, "/camera/image_raw", on_image, SENSOR_QOS)
    try:
        options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=10.0, wait_for_subscribers_s=10.0)
        with BagReplayer(bag, options) as replayer:
            counts = replayer.run()
    finally:
        side.close()
    assert counts.images == 20
    assert counts.answered == 20 and counts.timeouts == 0
    assert len(seen) == 20 and seen == sorted(set(seen))
    assert all(odom_before_image)


def test_lockstep_without_a_responder_times_out_and_counts(bag: Path) -> None:
    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions

    options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=0.05, wait_for_subscribers_s=0.0)
    with BagReplayer(bag, options) as replayer:
        counts = replayer.run()
    assert counts.images == 20 and counts.answered == 0 and counts.timeouts == 20


def test_remap_publishes_under_the_new_name(bag: Path) -> None:
    from sensor_msgs.msg import Image

    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions
    from dmc_mapping.ros.qos import RESULT_QOS

    side = RosHarness("remap_listener")
    got: list[int] = []
    side.node.create_subscription(Image, "/front/image", lambda m: got.append(m.width), RESULT_QOS)
    try:
        options = ReplayOptions(rate=0.0, lockstep=False, reliable=True, remaps={"/camera/image_raw": "/front/image"})
        with BagReplayer(bag, options) as replayer:
            replayer.run()
            for _ in range(100):
                if len(got) == 20:
                    break
                threading.Event().wait(0.05)
    finally:
        side.close()
    assert got == [64] * 20


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dmc_mapping.cli", "replay", *args], capture_output=True, text=True,
                          env=os.environ.copy(), timeout=120)


def test_truncated_corrupt_and_missing_bags_are_clear_errors(bag: Path, tmp_path: Path) -> None:
    truncated = tmp_path / "truncated"
    shutil.copytree(bag, truncated)
    mcap = next(truncated.glob("*.mcap"))
    os.truncate(mcap, mcap.stat().st_size // 2)
    corrupt = tmp_path / "corrupt"
    shutil.copytree(bag, corrupt)
    next(corrupt.glob("*.mcap")).write_bytes(b"not an mcap file at all")
    broken_yaml = tmp_path / "yaml"
    shutil.copytree(bag, broken_yaml)
    (broken_yaml / "metadata.yaml").write_text("rosbag2_bagfile_information: [")
    for path, words in [(truncated, "cannot be opened"), (corrupt, "cannot be opened"), (broken_yaml, "cannot be opened"),
                        (tmp_path / "nowhere", "does not exist"), (tmp_path, "no metadata.yaml")]:
        result = _cli(str(path), "--quiet")
        assert result.returncode == 2, (path, result.stderr)
        assert words in result.stderr and str(path) in result.stderr
        assert "Traceback" not in result.stderr


def test_missing_image_or_odometry_topic_is_named(tmp_path: Path) -> None:
    import numpy as np

    no_odom = tmp_path / "no_odom"
    with BagWriter(no_odom) as writer:
        writer.write_image(1, np.zeros((4, 4, 3), np.uint8))
    no_image = tmp_path / "no_image"
    with BagWriter(no_image) as writer:
        writer.write_odometry(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    result = _cli(str(no_odom))
    assert result.returncode == 2 and "/odom" in result.stderr and "Traceback" not in result.stderr
    result = _cli(str(no_image))
    assert result.returncode == 2 and "/camera/image_raw" in result.stderr
    from dmc_mapping.datasets.replay import BagReplayer

    with pytest.raises(BagError, match="odometry"):
        BagReplayer(no_odom)


def test_bad_options_are_refused(bag: Path) -> None:
    result = _cli(str(bag), "--rate", "-1")
    assert result.returncode == 2 and "rate" in result.stderr
    result = _cli(str(bag), "--remap", "nonsense")
    assert result.returncode == 2 and "FROM:=TO" in result.stderr


def test_lockstep_through_the_real_mapper_gives_one_decision_per_image(bag: Path, tmp_path: Path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray

    from dmc_mapping.datasets.bag_io import iter_images
    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions
    from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode
    from dmc_mapping.ros.qos import RESULT_QOS

    side = RosHarness("mapper_host")
    side.add_node(DmcMapperNode, {"map_path": str(tmp_path / "map.db"), "strategy": "distance"})
    decisions: list[int] = []

    def on_decision(msg: DiagnosticArray) -> None:
        decisions.append(stamp_to_ns(msg.header.stamp))

    side.node.create_subscription(DiagnosticArray, "/visual_map/decisions", on_decision, RESULT_QOS)
    try:
        options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=30.0, wait_for_subscribers_s=30.0)
        with BagReplayer(bag, options) as replayer:
            counts = replayer.run()
        for _ in range(100):
            if len(decisions) >= 20:
                break
            threading.Event().wait(0.05)
    finally:
        side.close()
    stamps = [s for s, _ in iter_images(bag)]
    assert counts.images == 20 and counts.answered == 20 and counts.timeouts == 0
    assert decisions == stamps


def _corrupt_one_image(bag: Path, tmp_path: Path) -> Path:
    """A copy of ``bag`` whose 5th image's CDR claims a frame id of 4 GB: it no longer deserialises."""
    copy = tmp_path / "one_corrupt_message"
    shutil.copytree(bag, copy)
    mcap = next(copy.glob("*.mcap"))
    reader = open_reader(copy)
    try:
        raws = [bytes(raw) for c, _, raw in reader.messages() if c.topic == "/camera/image_raw"]
    finally:
        reader.close()
    data = mcap.read_bytes()
    at = data.index(raws[4])
    frame_id_length = at + 4 + 8  # encapsulation header, then the stamp's sec and nanosec
    mcap.write_bytes(data[:frame_id_length] + b"\xf0\xff\xff\xff" + data[frame_id_length + 4:])
    return copy


def _undercounted(bag: Path, tmp_path: Path) -> Path:
    """A copy whose index promises 5 images more than the storage holds (a chunk lost on the way)."""
    copy = tmp_path / "short"
    shutil.copytree(bag, copy)
    metadata = copy / "metadata.yaml"
    text = metadata.read_text()
    marker = "    topic_metadata:\n      name: /camera/image_raw\n"
    before, after = text.split(marker)
    head, _, count = before.rpartition("message_count: ")
    metadata.write_text(f"{head}message_count: {int(count) + 5}\n{marker}{after}")
    return copy


def test_unreadable_messages_fail_the_replay_with_the_count_unless_skip_corrupt(bag: Path, tmp_path: Path) -> None:
    corrupt = _corrupt_one_image(bag, tmp_path)
    short = _undercounted(bag, tmp_path)
    for path, words in [(corrupt, "does not deserialise"), (short, "5 of 65 messages could not be read")]:
        result = _cli(str(path), "--quiet", "--rate", "0", "--wait-subscribers", "0")
        assert result.returncode == 2, result.stdout + result.stderr
        assert words in result.stderr and "--skip-corrupt" in result.stderr and "Traceback" not in result.stderr
    result = _cli(str(corrupt), "--quiet", "--rate", "0", "--wait-subscribers", "0", "--skip-corrupt")
    assert result.returncode == 0, result.stderr
    assert "published 59 messages (19 images)" in result.stdout
    assert "skipped as corrupt: 1 of 60 messages could not be read (1 do not deserialise)" in result.stdout
    result = _cli(str(short), "--quiet", "--rate", "0", "--wait-subscribers", "0", "--skip-corrupt")
    assert result.returncode == 0 and "skipped as corrupt: 5 of 65" in result.stdout, result.stdout


def test_lockstep_into_a_namespace_reaches_a_mapper_there(bag: Path, tmp_path: Path) -> None:
    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions
    from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode

    side = RosHarness("namespaced_mapper_host")
    side.add_node(DmcMapperNode, {"map_path": str(tmp_path / "map.db"), "strategy": "distance"}, namespace="/robot1")
    try:
        options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=30.0, wait_for_subscribers_s=30.0,
                                namespace="robot1")
        with BagReplayer(bag, options) as replayer:
            assert replayer.options.topic("/camera/image_raw") == "/robot1/camera/image_raw"
            counts = replayer.run()
    finally:
        side.close()
    assert counts.images == 20 and counts.answered == 20 and counts.timeouts == 0
    with pytest.raises(ValueError, match="namespace"):
        ReplayOptions(namespace="robot 1").validate()
    with pytest.raises(ValueError, match="image subscribers"):
        ReplayOptions(image_subscribers=0).validate()
