"""dmc_mapping.client: records paired by stamp (pure), read from a map file, and heard over real DDS
from a publisher that follows the keyframe topic contract (docs/client.md)."""

from __future__ import annotations

import itertools
import math
import sqlite3
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from dmc_mapping.client import Keyframe as Record
from dmc_mapping.client import KeyframeAssembler, read_map
from dmc_mapping.client.records import ImagePart, InfoError, InfoPart, Part, PosePart, parse_info
from dmc_mapping.core.visual_map import KEYFRAME_INFO_KEYS, Keyframe, MapStoreError, VisualMap, keyframe_info

WAIT_S = 30.0  # bounds on a hang, never assertions about speed
START_NS = 1_700_000_000_000_000_000


def stored_keyframe(i: int, image: np.ndarray | None = None) -> Keyframe:
    rng = np.random.default_rng(i)
    return Keyframe(
        stamp_ns=START_NS + i * 100_000_001,
        frame_id="camera",
        position=(1.5 * i, -0.5 * i, 0.25),
        orientation=(0.0, 0.0, math.sin(0.1 * i), math.cos(0.1 * i)),
        scene_class=("tunnel", "station")[i % 2],
        score=math.nan if i == 1 else 0.2 + i / 10,
        memorability=0.5 + i / 100,
        reason=("context", "distance")[i % 2],
        distance_since_last=0.0 if i == 0 else 3.25,
        path_position=3.25 * i,
        image=rng.integers(0, 256, (12, 16, 3), dtype=np.uint8) if image is None else image,
        id=i + 1,
    )


def parts_of(kf: Keyframe) -> dict[Part, object]:
    values = {key: str(value) for key, value in keyframe_info(kf).items()}
    return {
        Part.IMAGE: ImagePart(kf.frame_id, kf.image),
        Part.POSE: PosePart("odom", kf.position, kf.orientation),
        Part.INFO: parse_info(values),
    }


def same(record: Record, kf: Keyframe, pose_frame: str = "odom") -> None:
    """The record carries every field of the keyframe it was made from."""
    assert (record.id, record.stamp_ns, record.frame_id, record.pose_frame_id) == (kf.id, kf.stamp_ns, kf.frame_id,
                                                                                   pose_frame)
    assert record.position == pytest.approx(kf.position) and record.orientation == pytest.approx(kf.orientation)
    assert (record.scene_class, record.reason) == (kf.scene_class, kf.reason)
    for name in ("score", "memorability", "distance_since_last", "path_position"):
        assert getattr(record, name) == pytest.approx(getattr(kf, name), nan_ok=True), name
    assert record.image.dtype == np.uint8 and record.image.shape[2] == 3


# --- pairing (pure) ----------------------------------------------------------------------------


@pytest.mark.parametrize("order", list(itertools.permutations(Part)))
def test_three_parts_in_any_order_make_one_record(order: tuple[Part, ...]) -> None:
    kf = stored_keyframe(3)
    assembler = KeyframeAssembler()
    parts = parts_of(kf)
    results = [assembler.add(part, kf.stamp_ns, parts[part]) for part in order]
    assert results[:2] == [None, None]
    same(results[2], kf)
    np.testing.assert_array_equal(results[2].image, kf.image)
    assert assembler.pending == 0 and assembler.counts["complete"] == 1


def test_parts_of_different_stamps_never_pair() -> None:
    first, second = stored_keyframe(0), stored_keyframe(1)
    assembler = KeyframeAssembler()
    assert assembler.add(Part.IMAGE, first.stamp_ns, parts_of(first)[Part.IMAGE]) is None
    assert assembler.add(Part.POSE, second.stamp_ns, parts_of(second)[Part.POSE]) is None
    assert assembler.add(Part.INFO, first.stamp_ns, parts_of(first)[Part.INFO]) is None
    assert assembler.pending == 2


def test_a_full_buffer_drops_the_oldest_stamp_and_counts_what_it_lacked() -> None:
    assembler = KeyframeAssembler(max_pending=2)
    kfs = [stored_keyframe(i) for i in range(3)]
    assembler.add(Part.IMAGE, kfs[0].stamp_ns, parts_of(kfs[0])[Part.IMAGE])
    assembler.add(Part.INFO, kfs[1].stamp_ns, parts_of(kfs[1])[Part.INFO])
    assembler.add(Part.POSE, kfs[2].stamp_ns, parts_of(kfs[2])[Part.POSE])  # evicts kfs[0]
    assert assembler.counts["incomplete"] == 1
    assert (assembler.counts["missing_pose"], assembler.counts["missing_info"]) == (1, 1)
    assert assembler.counts["missing_image"] == 0
    # the evicted stamp's later parts start a new wait (evicting kfs[1]) instead of completing a record
    assert assembler.add(Part.POSE, kfs[0].stamp_ns, parts_of(kfs[0])[Part.POSE]) is None
    assert assembler.counts["incomplete"] == 2
    assert assembler.flush() == 2 and assembler.counts["incomplete"] == 4 and assembler.pending == 0


def test_a_repeated_part_is_counted_and_the_newer_kept() -> None:
    kf = stored_keyframe(2)
    assembler = KeyframeAssembler()
    parts = parts_of(kf)
    assembler.add(Part.POSE, kf.stamp_ns, PosePart("odom", (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0)))
    assembler.add(Part.POSE, kf.stamp_ns, parts[Part.POSE])
    assembler.add(Part.IMAGE, kf.stamp_ns, parts[Part.IMAGE])
    record = assembler.add(Part.INFO, kf.stamp_ns, parts[Part.INFO])
    assert assembler.counts["duplicate_part"] == 1
    assert record.position == pytest.approx(kf.position)


def test_info_parsing_reads_the_contract_keys_and_refuses_bad_ones() -> None:
    values = {key: str(value) for key, value in keyframe_info(stored_keyframe(1)).items()}
    assert set(values) == set(KEYFRAME_INFO_KEYS)
    info = parse_info(values)
    assert isinstance(info, InfoPart) and info.id == 2 and math.isnan(info.score)
    with pytest.raises(InfoError, match="'reason'"):
        parse_info({k: v for k, v in values.items() if k != "reason"})
    with pytest.raises(InfoError, match="memorability"):
        parse_info({**values, "memorability": "high"})
    with pytest.raises(InfoError, match="id"):
        parse_info({**values, "id": "7.5"})
    with pytest.raises(ValueError, match="max_pending"):
        KeyframeAssembler(max_pending=0)


# --- map files ---------------------------------------------------------------------------------


def test_read_map_yields_the_records_of_a_map_file(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    mono16 = np.arange(12 * 16, dtype=np.uint16).reshape(12, 16) * 300
    originals = [stored_keyframe(0), stored_keyframe(1, image=mono16), stored_keyframe(2)]
    with VisualMap.open(path, "create", image_format="png") as store:
        store.set_metadata("pose_frame_id", "map")
        for kf in originals:
            kf.id = None
            store.append(kf)
    records = list(read_map(path))
    assert [r.id for r in records] == [1, 2, 3]
    for record, kf in zip(records, originals, strict=True):
        same(record, kf, pose_frame="map")
    np.testing.assert_array_equal(records[0].image, originals[0].image)
    # mono16 reads as the live topic's conversion does: the top byte, repeated to RGB
    np.testing.assert_array_equal(records[1].image, np.repeat((mono16 >> 8).astype(np.uint8)[:, :, None], 3, axis=2))


def test_read_map_skips_an_unreadable_keyframe_only_when_asked(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    with VisualMap.open(path, "create", image_format="png") as store:
        for i in range(3):
            store.append(stored_keyframe(i))
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE keyframes SET image = x'00010203' WHERE id = 2")
    with pytest.raises(MapStoreError, match="keyframe 2"):
        list(read_map(path))
    errors: list[str] = []
    assert [r.id for r in read_map(path, errors=errors)] == [1, 3]
    assert len(errors) == 1 and "keyframe 2" in errors[0]
    with pytest.raises(MapStoreError):
        list(read_map(tmp_path / "missing.db"))


# --- over real DDS -------------------------------------------------------------------------------


@pytest.fixture
def ros() -> Iterator[object]:
    """One rclpy context and executor per test, which the test spins itself."""
    from dmc_mapping.ros.harness import RosHarness

    with RosHarness("client_test", spin_in_thread=False) as harness:
        yield harness.context, harness.executor


class ContractPublisher:
    """Publishes keyframes as the mapper does: image, pose and info with the image's header stamp,
    reliable + transient local with depth ``history``."""

    def __init__(self, context: object, history: int, namespace: str = "") -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.node import Node
        from sensor_msgs.msg import Image

        from dmc_mapping.ros.qos import latched_qos

        self.node = Node("contract_publisher", namespace=namespace, context=context)
        qos = latched_qos(history)
        self.images = self.node.create_publisher(Image, "visual_map/keyframes", qos)
        self.poses = self.node.create_publisher(PoseStamped, "visual_map/keyframe_poses", qos)
        self.infos = self.node.create_publisher(DiagnosticArray, "visual_map/keyframe_info", qos)

    def messages(self, kf: Keyframe) -> dict[Part, object]:
        from geometry_msgs.msg import PoseStamped
        from std_msgs.msg import Header

        from dmc_mapping.ros.conversions import ns_to_stamp
        from dmc_mapping.ros.diagnostics import result_array
        from dmc_mapping.ros.image_conversion import rgb_to_image

        header = Header(stamp=ns_to_stamp(kf.stamp_ns), frame_id=kf.frame_id)
        pose = PoseStamped(header=Header(stamp=header.stamp, frame_id="odom"))
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = kf.position
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = kf.orientation
        return {
            Part.IMAGE: rgb_to_image(kf.image, header),
            Part.POSE: pose,
            Part.INFO: result_array(header, "dmc_mapper_node", kf.scene_class, keyframe_info(kf)),
        }

    def publish(self, message: object, part: Part) -> None:
        {Part.IMAGE: self.images, Part.POSE: self.poses, Part.INFO: self.infos}[part].publish(message)

    def publish_keyframe(self, kf: Keyframe, order: tuple[Part, ...] = tuple(Part)) -> None:
        messages = self.messages(kf)
        for part in order:
            self.publish(messages[part], part)


def spin_until(executor: object, done: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not done():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        executor.spin_once(timeout_sec=0.05)


def subscribed(publisher: ContractPublisher) -> bool:
    return all(p.get_subscription_count() > 0 for p in (publisher.images, publisher.poses, publisher.infos))


@pytest.mark.ros
def test_live_keyframes_arrive_as_complete_records(ros: tuple) -> None:
    from rclpy.node import Node

    from dmc_mapping.client import KeyframeListener

    context, executor = ros
    publisher = ContractPublisher(context, history=10)
    consumer = Node("consumer", context=context)
    received: list[Record] = []
    listener = KeyframeListener(consumer, history=10, on_keyframe=received.append)
    for node in (publisher.node, consumer):
        executor.add_node(node)
    spin_until(executor, lambda: subscribed(publisher), "the listener's subscriptions")
    originals = [stored_keyframe(i) for i in range(4)]
    orders = list(itertools.permutations(Part))
    for i, kf in enumerate(originals):
        publisher.publish_keyframe(kf, orders[i % len(orders)])
    spin_until(executor, lambda: len(received) == len(originals), "four records")
    for record, kf in zip(sorted(received, key=lambda r: r.id), originals, strict=True):
        same(record, kf)
        np.testing.assert_array_equal(record.image, kf.image)
    assert listener.counts()["complete"] == 4 and listener.counts()["pending"] == 0
    assert listener.topics == ["/visual_map/keyframes", "/visual_map/keyframe_poses", "/visual_map/keyframe_info"]
    listener.close()


@pytest.mark.ros
def test_a_late_joiner_gets_the_latest_history_keyframes(ros: tuple) -> None:
    """Published before the listener exists: transient local hands over the last ``history`` of each topic."""
    from rclpy.node import Node

    from dmc_mapping.client import KeyframeListener

    context, executor = ros
    history = 3
    publisher = ContractPublisher(context, history=history, namespace="robot1")
    executor.add_node(publisher.node)
    originals = [stored_keyframe(i) for i in range(5)]
    for kf in originals:
        publisher.publish_keyframe(kf)
    consumer = Node("late_consumer", namespace="robot1", context=context)
    executor.add_node(consumer)
    listener = KeyframeListener(consumer, history=history)
    records = list(itertools.islice(listener.records(idle_timeout_s=WAIT_S, executor=executor), history))
    assert [r.id for r in records] == [kf.id for kf in originals[-history:]]
    for record, kf in zip(records, originals[-history:], strict=True):
        same(record, kf)
    assert listener.topics[0] == "/robot1/visual_map/keyframes"  # relative names follow the namespace
    listener.close()
    assert listener.counts()["incomplete"] == 0


@pytest.mark.ros
def test_partial_and_malformed_keyframes_are_dropped_and_counted(ros: tuple) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from dmc_mapping.client import KeyframeListener
    from dmc_mapping.ros.diagnostics import result_array

    context, executor = ros
    publisher = ContractPublisher(context, history=10)
    consumer = Node("consumer", context=context)
    listener = KeyframeListener(consumer, history=10)
    for node in (publisher.node, consumer):
        executor.add_node(node)
    spin_until(executor, lambda: subscribed(publisher), "the listener's subscriptions")
    no_info, no_image, bad_info, whole = (stored_keyframe(i) for i in range(4))
    publisher.publish_keyframe(no_info, (Part.IMAGE, Part.POSE))
    publisher.publish_keyframe(no_image, (Part.POSE, Part.INFO))
    publisher.publish_keyframe(bad_info, (Part.IMAGE, Part.POSE))
    header = publisher.messages(bad_info)[Part.INFO].header
    publisher.publish(result_array(header, "dmc_mapper_node", "x", {"id": "not a number"}), Part.INFO)
    publisher.publish(DiagnosticArray(header=header), Part.INFO)  # no status at all
    publisher.publish_keyframe(whole)
    records = list(itertools.islice(listener.records(idle_timeout_s=WAIT_S, executor=executor), 1))
    assert [r.id for r in records] == [whole.id]
    spin_until(executor, lambda: listener.counts().get("bad_info", 0) == 2, "both malformed infos")
    listener.close()
    counts = listener.counts()
    assert counts["complete"] == 1
    assert counts["incomplete"] == 3
    assert (counts["missing_info"], counts["missing_image"], counts["missing_pose"]) == (2, 1, 0)


def docs_example(repo_root: Path, marker: str) -> str:
    """The python block that follows ``<!-- example: marker`` in docs/client.md."""
    text = (repo_root / "docs" / "client.md").read_text()
    after = text[text.index(f"<!-- example: {marker}"):]
    start = after.index("```python\n") + len("```python\n")
    return after[start:after.index("```", start)]


@pytest.mark.ros
def test_the_documented_example_node_keeps_the_keyframes(ros: tuple, repo_root: Path) -> None:
    context, executor = ros
    namespace: dict[str, object] = {"__name__": "docs_example"}
    exec(compile(docs_example(repo_root, "keyframe_store"), "docs/client.md", "exec"), namespace)
    store = namespace["KeyframeStore"](context=context)
    publisher = ContractPublisher(context, history=100)
    for node in (publisher.node, store):
        executor.add_node(node)
    spin_until(executor, lambda: subscribed(publisher), "the example's subscriptions")
    originals = [stored_keyframe(i) for i in range(3)]
    for kf in [*originals, originals[0]]:  # the last one as ~/republish_keyframes would re-send it
        publisher.publish_keyframe(kf)
    spin_until(executor, lambda: store.listener.counts()["complete"] == 4, "four records")
    assert sorted(store.keyframes) == [kf.id for kf in originals]
    same(store.keyframes[2], originals[1])


@pytest.mark.ros
def test_an_exported_map_played_back_reads_like_the_map_file(ros: tuple, tmp_path: Path) -> None:
    """``map export`` and the listener agree: the bag's keyframe topics, published as recorded (raw
    CDR, latched, before the consumer starts, as ``ros2 bag play`` would), give read_map's records."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import Image

    from dmc_mapping.client import KeyframeListener
    from dmc_mapping.datasets.map_export import export_map
    from dmc_mapping.ros.qos import latched_qos

    context, executor = ros
    path, bag = tmp_path / "map.db", tmp_path / "bag"
    mono16 = np.arange(12 * 16, dtype=np.uint16).reshape(12, 16) * 300
    with VisualMap.open(path, "create", image_format="png") as store:
        store.set_metadata("pose_frame_id", "map")
        for i, image in enumerate((None, mono16, None)):
            kf = stored_keyframe(i, image)
            kf.id = None
            store.append(kf)
    export_map(path, bag, progress=False)
    player = Node("player", context=context)
    types = {"sensor_msgs/msg/Image": Image, "geometry_msgs/msg/PoseStamped": PoseStamped,
             "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray}
    publishers = {}
    with Reader(bag) as reader:
        for connection, _, raw in reader.messages():
            if connection.msgtype in types:
                if connection.topic not in publishers:
                    publishers[connection.topic] = player.create_publisher(
                        types[connection.msgtype], connection.topic, latched_qos(100))
                publishers[connection.topic].publish(bytes(raw))
    assert set(publishers) == {"/visual_map/keyframes", "/visual_map/keyframe_poses", "/visual_map/keyframe_info"}
    consumer = Node("consumer", context=context)
    for node in (player, consumer):
        executor.add_node(node)
    listener = KeyframeListener(consumer)
    heard = sorted(itertools.islice(listener.records(idle_timeout_s=WAIT_S, executor=executor), 3), key=lambda r: r.id)
    for record, expected in zip(heard, read_map(path), strict=True):
        np.testing.assert_array_equal(record.image, expected.image)
        assert record.position == expected.position and record.orientation == expected.orientation
        assert (record.id, record.stamp_ns, record.frame_id, record.pose_frame_id, record.scene_class, record.reason) \
            == (expected.id, expected.stamp_ns, expected.frame_id, expected.pose_frame_id, expected.scene_class,
                expected.reason)
        for name in ("score", "memorability", "distance_since_last", "path_position"):
            assert getattr(record, name) == pytest.approx(getattr(expected, name), nan_ok=True), name


@pytest.mark.ros
def test_queued_records_with_a_spinning_thread_keep_the_newest(ros: tuple) -> None:
    """No callback: records queue up for take()/records(); a full queue drops the oldest unread, counted."""
    import threading

    from rclpy.node import Node

    from dmc_mapping.client import KeyframeListener

    context, executor = ros
    publisher = ContractPublisher(context, history=10)
    consumer = Node("consumer", context=context)
    listener = KeyframeListener(consumer, history=10, queue_size=2)
    for node in (publisher.node, consumer):
        executor.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin)
    spinner.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while not subscribed(publisher):
            assert time.monotonic() < deadline, "gave up waiting for the listener's subscriptions"
            time.sleep(0.05)
        originals = [stored_keyframe(i) for i in range(3)]
        for kf in originals:
            publisher.publish_keyframe(kf)
        while listener.counts()["complete"] < 3:
            assert time.monotonic() < deadline, "gave up waiting for three records"
            time.sleep(0.05)
        assert [r.id for r in listener.take()] == [kf.id for kf in originals[1:]]
        assert listener.counts()["dropped_unread"] == 1
        assert list(listener.records(idle_timeout_s=0.2)) == []  # nothing left: the iterator ends when idle
    finally:
        stop.set()
        spinner.join()


@pytest.mark.ros
def test_the_real_mapper_in_a_namespace_gives_the_records_of_its_map_file(ros: tuple, tmp_path: Path) -> None:
    """KeyframeListener against dmc_mapper_node itself: late joiners get the latched history, and
    ~/republish_keyframes sends every stored keyframe again, each record equal to the map file's."""
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header
    from std_srvs.srv import Trigger

    from dmc_mapping.client import KeyframeListener
    from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode
    from dmc_mapping.ros.conversions import ns_to_stamp
    from dmc_mapping.ros.image_conversion import rgb_to_image
    from dmc_mapping.ros.qos import RESULT_QOS

    context, executor = ros
    map_path = tmp_path / "map.db"
    mapper = DmcMapperNode(context=context, namespace="robot1", parameter_overrides=[
        Parameter("map_path", value=str(map_path)), Parameter("strategy", value="distance"),
        Parameter("distance_interval", value=1.0), Parameter("keyframe_history", value=2)])  # fmt: skip
    robot = Node("robot", namespace="robot1", context=context)
    camera = robot.create_publisher(Image, "camera/image_raw", RESULT_QOS)
    odometry = robot.create_publisher(Odometry, "odom", RESULT_QOS)
    decided: set[int] = set()
    robot.create_subscription(DiagnosticArray, "visual_map/decisions",
                              lambda m: decided.add(m.header.stamp.sec), RESULT_QOS)  # fmt: skip
    for node in (mapper, robot):
        executor.add_node(node)
    spin_until(executor, lambda: camera.get_subscription_count() > 0 and odometry.get_subscription_count() > 0, "mapper")
    for second in range(1, 7):
        for stamp in (second, second + 0.5):
            msg = Odometry(header=Header(stamp=ns_to_stamp(int(stamp * 1e9)), frame_id="odom"))
            msg.pose.pose.position.x = 1.5 * stamp
            msg.pose.pose.orientation.w = 1.0
            odometry.publish(msg)
        image = np.full((12, 16, 3), 40 * second, np.uint8)
        camera.publish(rgb_to_image(image, Header(stamp=ns_to_stamp(second * 10**9), frame_id="camera")))
        spin_until(executor, lambda s=second: s in decided, f"the decision on frame {second}")
    stored = list(read_map(map_path))
    assert len(stored) == 6

    consumer = Node("consumer", namespace="robot1", context=context)
    executor.add_node(consumer)
    received: list[Record] = []
    listener = KeyframeListener(consumer, history=2, on_keyframe=received.append)
    spin_until(executor, lambda: len(received) == 2, "the latched history")
    assert [r.id for r in received] == [r.id for r in stored[-2:]]
    listener.close()
    received.clear()  # a consumer that wants the whole map subscribes deep enough to hold it
    listener = KeyframeListener(consumer, history=len(stored), on_keyframe=received.append)
    spin_until(executor, lambda: len(received) == 2, "the latched history again")
    client = consumer.create_client(Trigger, "dmc_mapper_node/republish_keyframes")
    spin_until(executor, client.service_is_ready, "the republish service")
    future = client.call_async(Trigger.Request())
    spin_until(executor, future.done, "the republish answer")
    assert future.result().success and "republished 6 keyframes" in future.result().message
    spin_until(executor, lambda: len(received) == 8, "every keyframe again")
    for record, original in zip(received[2:], stored, strict=True):
        assert (record.id, record.stamp_ns, record.position, record.orientation, record.scene_class) == (
            original.id, original.stamp_ns, original.position, original.orientation, original.scene_class)
        np.testing.assert_array_equal(record.image, original.image)
    listener.close()
    mapper.destroy_node()
