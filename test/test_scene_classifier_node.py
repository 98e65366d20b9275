"""scene_classifier_node over real DDS with the tiny backbone: topic contract, reload, parameters."""

from __future__ import annotations

import pathlib
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.nodes.scene_classifier_node import CLASSES_TOPIC, PARAMETERS, SCENE_TOPIC, SceneClassifierNode
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import ERROR, OK, result_values
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_compressed, rgb_to_image
from dmc_mapping.ros.qos import latched_qos

pytestmark = pytest.mark.ros

#: a bound on a hang, never an assertion about speed
WAIT_S = 30.0
START_NS = 1_700_000_000 * 1_000_000_000
BRIGHT, DARK = 225, 25


def _frame(level: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(level + rng.normal(0, 12, (48, 64, 3)), 0, 255).astype(np.uint8)


def _classes(root: pathlib.Path) -> pathlib.Path:
    for name, level in {"bright": BRIGHT, "dark": DARK}.items():
        (root / name).mkdir(parents=True)
        for i in range(3):
            cv2.imwrite(str(root / name / f"{i}.png"), _frame(level, 100 + i + level))
    (root / "dark" / "README.txt").write_text("not an image")
    return root


class Peer:
    """The node under test on a RosHarness whose own node plays camera/odometry and records results.

    The harness's spin thread runs one SingleThreadedExecutor, as every host of these nodes does:
    the embedding runs on the node's worker thread, and no test needs two callbacks at once (a
    reload is awaited before the next frame is published)."""

    def __init__(self, ros: RosHarness, classes_dir: pathlib.Path | str, **params: object) -> None:
        self.ros = ros
        overrides = {"backbone": "tiny", "device": "cpu", "scene_classes_dir": str(classes_dir), **params}
        self.node = ros.add_node(SceneClassifierNode, overrides)
        self.peer = ros.node
        self.results = ros.record_messages(DiagnosticArray, SCENE_TOPIC)
        self.image_pub = self.peer.create_publisher(Image, "/camera/image_raw", 10)
        self.compressed_pub = self.peer.create_publisher(CompressedImage, "/camera/image_raw/compressed", 10)
        self.odom_pub = self.peer.create_publisher(Odometry, "/odom", 10)
        camera = self.compressed_pub if params.get("image_transport") == "compressed" else self.image_pub
        self.wait_for(lambda: camera.get_subscription_count() > 0, "the node's image subscription")
        self.wait_for(lambda: self.peer.count_publishers(SCENE_TOPIC) > 0, "the node's result publisher")

    def wait_for(self, condition: Callable[[], bool], what: str) -> None:
        if not self.ros.spin_until(condition, WAIT_S):
            raise AssertionError(f"timed out waiting for {what}")

    def received(self) -> list[DiagnosticArray]:
        return self.results.snapshot()

    def publish(self, rgb: np.ndarray, index: int, compressed: bool = False) -> int:
        stamp_ns = START_NS + index * 100_000_000
        header = Header(stamp=ns_to_stamp(stamp_ns), frame_id="camera")
        if compressed:
            self.compressed_pub.publish(rgb_to_compressed(rgb, header, fmt="png"))
        else:
            self.image_pub.publish(rgb_to_image(rgb, header))
        return stamp_ns

    def classify(self, rgb: np.ndarray, index: int, compressed: bool = False) -> tuple[str, dict[str, str], int]:
        """Publish one frame and wait for its result (by stamp); one frame at a time, so none is dropped."""
        stamp_ns = self.publish(rgb, index, compressed)

        def mine() -> DiagnosticArray | None:
            return next((m for m in self.received() if stamp_to_ns(m.header.stamp) == stamp_ns), None)

        self.wait_for(lambda: mine() is not None, f"the result of frame {index}")
        msg = mine()
        assert msg is not None
        message, values = result_values(msg)
        return message, values, stamp_ns

    def call_reload(self) -> tuple[bool, str]:
        """~/reload_classes: (success, message)."""
        return self.ros.trigger("/scene_classifier_node/reload_classes", timeout_s=WAIT_S)

    def set_parameters(self, **values: object):
        return self.node.set_parameters([Parameter(k, value=v) for k, v in values.items()])


@pytest.fixture
def start() -> Iterator[Callable[..., Peer]]:
    """Each call: a node under test on a RosHarness of its own, closed after the test."""
    made: list[RosHarness] = []

    def make(classes_dir: pathlib.Path | str, **params: object) -> Peer:
        made.append(RosHarness("scene_test_peer"))
        return Peer(made[-1], classes_dir, **params)

    yield make
    for ros in made:
        ros.close()


def test_frames_are_classified_with_the_topic_contract(start, tmp_path: pathlib.Path) -> None:
    peer = start(_classes(tmp_path / "classes"))
    message, values, stamp_ns = peer.classify(_frame(BRIGHT, 1), 1)
    assert message == "bright" and values["class"] == "bright"
    assert set(values) == {"class", "score", "rejected", "distance/bright", "distance/dark"}
    assert float(values["score"]) == float(values["distance/bright"]) < float(values["distance/dark"])
    assert values["rejected"] == "false"
    message, _, _ = peer.classify(_frame(DARK, 2), 2)
    assert message == "dark"
    msg = next(m for m in peer.received() if stamp_to_ns(m.header.stamp) == stamp_ns)
    assert msg.header.frame_id == "camera"
    assert peer.node._stats.get("processed") == 2


def test_without_scene_classes_context_is_off_by_design_and_says_so_once(start, tmp_path: pathlib.Path) -> None:
    """The default (scene_classes_dir empty): OK "context off" on /diagnostics and on the latched classes
    topic (which a late subscriber gets, as the mapper does), frames counted and nothing published or
    warned per frame; classes set at run time switch it on, a folder that cannot be read is an ERROR."""
    peer = start("")
    peer.publish(_frame(BRIGHT, 1), 1)
    peer.wait_for(lambda: peer.node._stats.get("skipped_no_classes") >= 1, "the frame to be counted")
    assert peer.received() == []
    health = peer.node._stats.health()
    assert (health.level, health.message) == (OK, "context off: no scene classes configured")
    late = peer.ros.record_messages(DiagnosticArray, f"/{CLASSES_TOPIC}", latched_qos())
    peer.wait_for(lambda: len(late) >= 1, "the latched classes state")
    message, values = result_values(late.snapshot()[-1])
    assert message == "context off" and values == {"state": "context off", "scene_classes_dir": ""}
    assert "no_classes" not in peer.node._stats._last_warned  # said once at start-up, not per frame
    classes_dir = _classes(tmp_path / "classes")
    assert peer.set_parameters(scene_classes_dir=str(classes_dir))[0].successful
    peer.wait_for(lambda: result_values(late.snapshot()[-1])[0] == "classifying", "the classes to be announced")
    assert result_values(late.snapshot()[-1])[1] == {"state": "classifying", "scene_classes_dir": str(classes_dir),
                                                     "class/bright": "3", "class/dark": "3"}  # fmt: skip
    assert peer.node._stats.health().message == "working"
    assert peer.classify(_frame(DARK, 2), 2)[0] == "dark"


def test_configured_classes_that_cannot_be_read_are_an_error(start, tmp_path: pathlib.Path) -> None:
    peer = start(tmp_path / "absent")
    health = peer.node._stats.health()
    assert health.level == ERROR and health.message.startswith("no scene classes: no usable scene classes")
    late = peer.ros.record_messages(DiagnosticArray, f"/{CLASSES_TOPIC}", latched_qos())
    peer.wait_for(lambda: len(late) >= 1, "the latched classes state")
    assert late.snapshot()[-1].status[0].level == ERROR
    assert result_values(late.snapshot()[-1])[0].startswith("idle: no usable scene classes")


def test_compressed_transport(start, tmp_path: pathlib.Path) -> None:
    peer = start(_classes(tmp_path / "classes"), image_transport="compressed")
    assert peer.classify(_frame(DARK, 3), 1, compressed=True)[0] == "dark"


def test_missing_classes_keep_the_node_up_until_a_reload_succeeds(start, tmp_path: pathlib.Path) -> None:
    classes_dir = tmp_path / "later"
    peer = start(classes_dir)
    peer.publish(_frame(BRIGHT, 1), 1)
    peer.wait_for(lambda: peer.node._stats.get("skipped_no_classes") >= 1, "the frame to be skipped")
    assert peer.received() == []
    succeeded, message = peer.call_reload()
    assert not succeeded and "does not exist" in message
    _classes(classes_dir)
    succeeded, message = peer.call_reload()
    assert succeeded, message
    assert message == "2 classes: bright (3), dark (3); 1 files skipped"
    assert peer.classify(_frame(BRIGHT, 2), 2)[0] == "bright"


def test_reload_reads_new_classes_without_restarting(start, tmp_path: pathlib.Path) -> None:
    classes_dir = _classes(tmp_path / "classes")
    peer = start(classes_dir)
    grey = 125
    (classes_dir / "grey").mkdir()
    for i in range(2):
        cv2.imwrite(str(classes_dir / "grey" / f"{i}.png"), _frame(grey, 300 + i))
    assert peer.call_reload()[0]
    message, values, _ = peer.classify(_frame(grey, 4), 1)
    assert message == "grey" and "distance/grey" in values


def test_runtime_parameters_apply_and_invalid_ones_are_refused(start, tmp_path: pathlib.Path) -> None:
    peer = start(_classes(tmp_path / "classes"))
    assert peer.classify(_frame(BRIGHT, 1), 1)[0] == "bright"
    assert all(r.successful for r in peer.set_parameters(rejection="global", rejection_threshold=1e-6))
    message, values, _ = peer.classify(_frame(BRIGHT, 2), 2)
    assert message == "undefined" and values["rejected"] == "true"
    refused = peer.set_parameters(aggregation="vote")
    assert not refused[0].successful and "aggregation" in refused[0].reason
    refused = peer.set_parameters(backbone="vgg16_places")
    assert not refused[0].successful and "backbone must be" in refused[0].reason
    refused = peer.set_parameters(backbone="torchvision:resnet18")
    assert not refused[0].successful and "checkpoint_path" in refused[0].reason
    refused = peer.set_parameters(device="gpu")
    assert not refused[0].successful and "cuda:N" in refused[0].reason
    if not torch.cuda.is_available():  # a GPU by index is refused by the same rule as "cuda"
        refused = peer.set_parameters(device="cuda:1")
        assert not refused[0].successful and "no CUDA GPU" in refused[0].reason
    assert all(r.successful for r in peer.set_parameters(rejection="none", aggregation="knn", knn_k=1))
    assert peer.classify(_frame(DARK, 3), 3)[0] == "dark"


def test_changes_that_would_leave_the_node_without_a_model_are_refused(start, tmp_path: pathlib.Path) -> None:
    classes_dir = _classes(tmp_path / "classes")
    peer = start(classes_dir)
    assert peer.classify(_frame(BRIGHT, 1), 1)[0] == "bright"
    refusals = {
        "does not exist": [Parameter("scene_classes_dir", value=str(tmp_path / "absent"))],
        "cannot build the embedding": [Parameter("backbone", value="torchvision:resnet18"),
                                       Parameter("checkpoint_path", value=str(tmp_path / "missing.pt"))],
    }  # fmt: skip
    for reason, change in refusals.items():
        outcome = peer.node.set_parameters_atomically(change)
        assert not outcome.successful and reason in outcome.reason, outcome.reason
    assert peer.node.get_parameter("scene_classes_dir").value == str(classes_dir)
    assert peer.classify(_frame(DARK, 2), 2)[0] == "dark"  # the working model and classes are kept
    (classes_dir / "empty_class").mkdir()  # one empty folder beside good ones is skipped, not fatal
    succeeded, message = peer.call_reload()
    assert succeeded and "2 classes" in message, message
    assert peer.classify(_frame(BRIGHT, 3), 3)[0] == "bright"


def test_a_bad_head_leaves_the_node_idle_with_a_reason(start, tmp_path: pathlib.Path) -> None:
    head = tmp_path / "head.pt"
    head.write_bytes(b"not a head")
    peer = start(_classes(tmp_path / "classes"), head_path=str(head))
    assert str(peer.node._stats.snapshot()["state"]).startswith("idle: cannot build the embedding")
    succeeded, message = peer.call_reload()
    assert not succeeded and "head.pt" in message


def test_a_trained_head_is_used_for_the_embedding(start, tmp_path: pathlib.Path) -> None:
    from dmc_mapping.models.heads import HeadInfo, ProjectionHead, save_head

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(3)
        head = ProjectionHead(64, 8, 16)
    path = tmp_path / "head.pt"
    save_head(path, head, HeadInfo(backbone="tiny", classes=("bright", "dark"), in_dim=64, out_dim=8, hidden_dim=16))
    peer = start(_classes(tmp_path / "classes"), head_path=str(path))
    assert peer.node._stats.snapshot()["state"] == "classifying"
    assert peer.node._references is not None and peer.node._references.dim == 8  # the head's output
    message, values, _ = peer.classify(_frame(DARK, 5), 1)
    assert message == "dark" and 0.0 <= float(values["score"]) <= 2.0  # distances of unit vectors


def test_min_process_distance_skips_frames_of_a_standing_robot(start, tmp_path: pathlib.Path) -> None:
    peer = start(_classes(tmp_path / "classes"), min_process_distance=5.0)
    peer.wait_for(lambda: peer.odom_pub.get_subscription_count() > 0, "the node's odometry subscription")
    for i in range(6):  # odometry standing still at x = 0 across the frames' stamps, one sample at a time
        odom = Odometry()
        odom.header = Header(stamp=ns_to_stamp(START_NS + i * 50_000_000), frame_id="odom")
        odom.pose.pose.orientation.w = 1.0
        peer.odom_pub.publish(odom)
        peer.wait_for(lambda n=i + 1: peer.node._stats.get("odom_in") == n, f"odometry sample {i}")
    peer.classify(_frame(BRIGHT, 1), 1)
    peer.publish(_frame(BRIGHT, 2), 2)
    peer.wait_for(lambda: peer.node._stats.get("skipped_distance") == 1, "the second frame to be skipped")
    assert peer.node._stats.get("processed") == 1


def test_parameter_table_matches_the_config_file(repo_root: pathlib.Path) -> None:
    import yaml

    config = yaml.safe_load((repo_root / "config" / "dmc_mapping.yaml").read_text())
    section = config["/**/scene_classifier_node"]["ros__parameters"]
    assert section == {spec.name: spec.default for spec in PARAMETERS}


def test_two_nodes_in_one_process_share_one_trunk_pass_per_frame(start, tmp_path: pathlib.Path) -> None:
    from dmc_mapping.models.backbones import BackboneSpec
    from dmc_mapping.models.engine import get_engine

    classes_dir = _classes(tmp_path / "classes")
    peer = start(classes_dir)
    second_parameters = {"backbone": "tiny", "device": "cpu", "scene_classes_dir": str(classes_dir)}
    peer.ros.add_node(SceneClassifierNode, second_parameters, node_name="second_scene_classifier")
    peer.wait_for(lambda: peer.image_pub.get_subscription_count() >= 2, "both image subscriptions")
    engine = get_engine(BackboneSpec("tiny"), "resmem", "cpu", backend="auto")  # the nodes' default
    passes_before = engine.pass_count
    stamp_ns = peer.publish(_frame(DARK, 7), 777)  # a stamp no other test uses: nothing cached

    def results() -> list[DiagnosticArray]:
        return [m for m in peer.received() if stamp_to_ns(m.header.stamp) == stamp_ns]

    peer.wait_for(lambda: len(results()) == 2, "both nodes' results")
    assert {result_values(m)[0] for m in results()} == {"dark"}
    assert {m.status[0].name for m in results()} == {"/scene_classifier_node", "/second_scene_classifier"}
    assert engine.pass_count == passes_before + 1
