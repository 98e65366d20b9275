"""memorability_node over real DDS: results per frame, bad frames, runtime parameters, odometry skips."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from dmc_mapping.core.dynamic_objects import hog_available
from dmc_mapping.core.memorability import local_entropy
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.nodes.memorability_node import SCORE_TOPIC, MemorabilityNode
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import result_values
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_compressed, rgb_to_image
from dmc_mapping.ros.qos import RESULT_QOS

pytestmark = pytest.mark.ros

TOPIC = "/test_camera/image"
ODOM = "/test_odom"
RNG = np.random.default_rng(7)
FRAME = RNG.integers(0, 256, (96, 128, 3), dtype=np.uint8)
S = 1_000_000_000
#: a bound on a hang, never an assertion about speed
WAIT_S = 30.0


class FakeResMem:
    """Stands in for ResMem: a fixed score, and the frame keys it was asked for."""

    def __init__(self, score: float = 0.25) -> None:
        self.score = score
        self.keys: list[object] = []

    def __call__(self, key, rgb: np.ndarray) -> float:
        self.keys.append(key)
        return self.score


def left_half_detector(image: np.ndarray):
    """A 'person' covering the left half of every frame: staticity 0.5."""
    return [(0, 0, image.shape[1] / 2, image.shape[0])]


class Peer:
    """The test's side of one memorability node: a RosHarness hosts the node, and its own node
    publishes frames and odometry and records the results. The test drives the executor
    (``spin_in_thread=False``), so nothing arrives between two looks at a counter."""

    def __init__(self, ros: RosHarness, node: MemorabilityNode, transport: str) -> None:
        self.ros = ros
        self.node = node
        self.peer = ros.node
        self.transport = transport
        self.results = ros.record_messages(DiagnosticArray, SCORE_TOPIC)
        image_type = CompressedImage if transport == "compressed" else Image
        topic = f"{TOPIC}/compressed" if transport == "compressed" else TOPIC
        self.images = self.peer.create_publisher(image_type, topic, RESULT_QOS)
        self.odometry = self.peer.create_publisher(Odometry, ODOM, RESULT_QOS)
        assert self.spin_until(
            lambda: self.images.get_subscription_count() > 0
            and self.odometry.get_subscription_count() > 0
            and self.peer.count_publishers(SCORE_TOPIC) > 0
        ), "DDS discovery did not match the test topics"

    def spin_until(self, condition: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        return self.ros.spin_until(condition, timeout_s)

    def count(self, key: str) -> int:
        return self.node.statistics.get(key)

    def publish(self, rgb: np.ndarray, stamp_ns: int, frame_id: str = "camera") -> None:
        header = Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)
        msg = rgb_to_compressed(rgb, header, fmt="png") if self.transport == "compressed" else rgb_to_image(rgb, header)
        self.images.publish(msg)

    def settle(self, frames_in: int) -> None:
        """Wait until the node has taken ``frames_in`` frames and finished working on them."""
        assert self.spin_until(lambda: self.count("frames_in") >= frames_in and self.node._worker.idle())
        self.ros.executor.spin_once(timeout_sec=0.05)  # deliver a result published at the very end

    def score(self, rgb: np.ndarray, stamp_ns: int) -> tuple[Header, dict[str, str]]:
        before = len(self.results)
        self.publish(rgb, stamp_ns)
        assert self.spin_until(lambda: len(self.results) > before), "no result for a valid frame"
        array = self.results.snapshot()[-1]
        return array.header, result_values(array)[1]


@pytest.fixture
def start() -> Iterator[Callable[..., Peer]]:
    """Each call: a node under test (parameters, injected models) on a RosHarness of its own."""
    made: list[RosHarness] = []

    def make(parameters: dict | None = None, transport: str = "raw", **injected) -> Peer:
        ros = RosHarness("memorability_test_peer", spin_in_thread=False)
        made.append(ros)
        overrides = {"image_topic": TOPIC, "image_transport": transport, "odom_topic": ODOM, **(parameters or {})}
        return Peer(ros, ros.add_node(MemorabilityNode, overrides, **injected), transport)

    yield make
    for ros in made:
        ros.close()


def test_frame_gets_every_component_and_a_malformed_frame_is_skipped_and_counted(start) -> None:
    resmem = FakeResMem(0.25)
    h = start(memorability_model=resmem, detector=left_half_detector)
    header, values = h.score(FRAME, 5 * S)
    assert stamp_to_ns(header.stamp) == 5 * S and header.frame_id == "camera"
    entropy = local_entropy(FRAME)
    assert float(values["memorability"]) == 0.25
    assert float(values["entropy"]) == entropy  # full precision on the wire
    assert float(values["staticity"]) == 0.5
    assert float(values["score"]) == pytest.approx((0.25 + entropy + 0.5) / 3)
    assert resmem.keys == [(5 * S, "camera")]  # the shared engine's frame key

    # A raw image whose data is shorter than its size says: skipped, counted, the node goes on.
    h.images.publish(Image(header=Header(stamp=ns_to_stamp(6 * S)), height=96, width=128, encoding="rgb8",
                           step=384, data=bytes(100)))  # fmt: skip
    h.settle(frames_in=2)
    assert h.count("skipped_bad_image") == 1 and len(h.results) == 1
    header, _ = h.score(FRAME, 7 * S)
    assert stamp_to_ns(header.stamp) == 7 * S
    assert h.count("processed") == 2 and h.count("errors") == 0


def test_frames_the_scorer_refuses_are_skipped_and_counted(start) -> None:
    def refuses_thin_frames(key, rgb: np.ndarray) -> float:
        if rgb.shape[1] < 2:
            raise ValueError("too thin for this model")
        return 0.5

    h = start(memorability_model=refuses_thin_frames, detector=left_half_detector)
    h.publish(np.zeros((50, 1, 3), np.uint8), 1 * S)
    h.settle(frames_in=1)
    assert h.count("skipped_bad_image") == 1 and not h.results
    _, values = h.score(FRAME, 2 * S)
    assert float(values["memorability"]) == 0.5


def test_parameter_changes_apply_from_the_next_frame_and_invalid_ones_are_refused(start) -> None:
    h = start(memorability_model=FakeResMem(0.25), detector=left_half_detector)
    _, before = h.score(FRAME, 1 * S)

    result = h.node.set_parameters([Parameter("w_entropy", value=0.0), Parameter("w_memorability", value=3.0)])
    assert all(r.successful for r in result)
    _, after = h.score(FRAME, 2 * S)
    assert math.isnan(float(after["entropy"])) and not math.isnan(float(before["entropy"]))
    assert float(after["score"]) == pytest.approx((3 * 0.25 + 0.5) / 4)

    result = h.node.set_parameters([Parameter("entropy_radius", value=1), Parameter("w_entropy", value=1.0)])
    assert all(r.successful for r in result)
    _, radius_one = h.score(FRAME, 3 * S)
    assert float(radius_one["entropy"]) == pytest.approx(local_entropy(FRAME, radius=1))

    refusals = {
        "at least one": [Parameter(n, value=0.0) for n in ("w_memorability", "w_entropy", "w_staticity")],
        "detector_weights": [Parameter("detector", value="torchvision")],
        "one of": [Parameter("entropy_footprint", value="hexagon")],
    }
    for reason, change in refusals.items():
        outcome = h.node.set_parameters_atomically(change)
        assert not outcome.successful and reason in outcome.reason
    assert h.node.get_parameter("w_memorability").value == 3.0  # refused changes left the values alone
    assert not h.node.set_parameters_atomically([Parameter("w_entropy", value=-1.0)]).successful  # out of range


def test_a_change_whose_model_cannot_be_built_is_refused_and_the_working_one_kept(start, tmp_path) -> None:
    h = start(memorability_model=FakeResMem(0.25), parameters={"detector": "hog" if hog_available() else "none"})
    _, before = h.score(FRAME, 1 * S)
    missing = str(tmp_path / "missing_detector.pt")
    outcome = h.node.set_parameters_atomically(
        [Parameter("detector", value="torchvision"), Parameter("detector_weights", value=missing)]
    )
    assert not outcome.successful and "cannot be built" in outcome.reason
    assert h.node.get_parameter("detector").value != "torchvision"
    _, after = h.score(FRAME, 2 * S)
    assert after["staticity"] == before["staticity"]  # the working detector still runs
    assert h.count("processed") == 2


def test_switching_staticity_off_does_not_run_the_detector(start) -> None:
    calls = []

    def counting_detector(image: np.ndarray):
        calls.append(image.shape)
        return []

    h = start({"w_staticity": 0.0}, memorability_model=FakeResMem(0.75), detector=counting_detector)
    _, values = h.score(FRAME, 1 * S)
    assert math.isnan(float(values["staticity"])) and not calls
    assert h.node.set_parameters([Parameter("w_staticity", value=1.0)])[0].successful
    _, values = h.score(FRAME, 2 * S)
    assert float(values["staticity"]) == 1.0 and calls == [FRAME.shape]


def test_min_process_distance_skips_frames_close_to_the_last_processed(start) -> None:
    h = start({"min_process_distance": 5.0}, memorability_model=FakeResMem(), detector=left_half_detector)
    # No odometry yet: the frame is processed (distance unknown), and counted as such.
    h.score(FRAME, 1 * S)
    assert h.count("no_pose") == 1
    for second, x in ((0, 0.0), (10, 10.0), (20, 20.0)):  # 1 m/s along x
        odom = Odometry(header=Header(stamp=ns_to_stamp(second * S), frame_id="odom"))
        odom.pose.pose.position.x = x
        odom.pose.pose.orientation.w = 1.0
        h.odometry.publish(odom)
    nan_odom = Odometry(header=Header(stamp=ns_to_stamp(21 * S)))
    nan_odom.pose.pose.position.x = math.nan
    h.odometry.publish(nan_odom)
    assert h.spin_until(lambda: h.count("odom_in") == 4)
    assert h.count("odom_skipped_non_finite") == 1

    stamps = []
    for frames_in, second in enumerate((2, 4, 8, 9, 14, 15), start=2):
        h.publish(FRAME, second * S)
        h.settle(frames_in)
        stamps = [stamp_to_ns(r.header.stamp) // S for r in h.results.snapshot()]
    # 2 m is processed (the first with a pose), 4 m is 2 m on, 8 m is 6 m on, 9 skipped, 14 processed, 15 skipped.
    assert stamps == [1, 2, 8, 14]
    assert h.count("skipped_distance") == 3


def test_compressed_transport(start) -> None:
    h = start(transport="compressed", memorability_model=FakeResMem(), detector=left_half_detector)
    _, values = h.score(FRAME, 3 * S)
    assert float(values["entropy"]) == local_entropy(FRAME)  # PNG is lossless: the same pixels


def test_hog_detector_runs_where_opencv_has_it_and_is_switched_off_with_the_reason_where_not(start) -> None:
    h = start({"detector": "hog"}, memorability_model=FakeResMem(0.4))
    _, values = h.score(FRAME, 1 * S)
    component = str(h.node.statistics.snapshot()["staticity_component"])
    if hog_available():
        assert 0.0 <= float(values["staticity"]) <= 1.0 and component == "on"
    else:  # OpenCV 5: no HOGDescriptor
        assert math.isnan(float(values["staticity"])) and "HOGDescriptor" in component
        assert float(values["score"]) == pytest.approx((0.4 + float(values["entropy"])) / 2)


@pytest.mark.real_weights
@pytest.mark.slow
def test_real_resmem_in_the_node_equals_the_scorer(start, shared_data) -> None:
    cv2 = pytest.importorskip("cv2")
    pytest.importorskip("resmem")
    from dmc_mapping.models.resmem import get_resmem_scorer

    rgb = cv2.cvtColor(
        cv2.imread(str(shared_data / "scene_class_samples" / "nordland_station_frame_with_annotation_box.png")),
        cv2.COLOR_BGR2RGB,
    )
    h = start({"device": "cpu", "detector": "none"})
    _, values = h.score(rgb, 42 * S)
    expected = float(get_resmem_scorer(device="cpu", backend="auto").score_images([rgb])[0])  # the node's defaults
    assert 0.0 < float(values["memorability"]) < 1.0
    assert float(values["memorability"]) == pytest.approx(expected, abs=1e-5)
    assert math.isnan(float(values["staticity"]))


def test_one_trunk_pass_per_frame_with_the_scene_classifier_in_one_process(start, tmp_path) -> None:
    """Both nodes in one process over real DDS: each frame's trunk runs once for the two of them, and
    the memorability equals ResMem computed on its own."""
    cv2 = pytest.importorskip("cv2")
    torch = pytest.importorskip("torch")
    from dmc_mapping.models.backbones import BackboneSpec
    from dmc_mapping.models.engine import get_engine
    from dmc_mapping.models.resmem import ResMemHead, ResMemScorer
    from dmc_mapping.nodes.scene_classifier_node import SCENE_TOPIC, SceneClassifierNode

    for name, level in (("bright", 200), ("dark", 30)):
        (tmp_path / name).mkdir()
        for i in range(2):
            example = np.clip(RNG.normal(level, 20, (60, 80, 3)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(tmp_path / name / f"{i}.png"), example)
    torch.manual_seed(0)
    engine = get_engine(BackboneSpec("tiny"), "resmem", "cpu", backend="auto")  # the scene classifier's engine too
    scorer = ResMemScorer(engine, ResMemHead().eval())
    h = start(memorability_model=scorer.score_frame, detector=left_half_detector)
    passes_before_scene_node = engine.pass_count
    scene_parameters = {
        "image_topic": TOPIC, "odom_topic": ODOM, "scene_classes_dir": str(tmp_path), "backbone": "tiny",
        "preprocessing": "resmem", "device": "cpu",
    }  # fmt: skip
    h.ros.add_node(SceneClassifierNode, scene_parameters)  # destroyed with the harness
    assert engine.pass_count > passes_before_scene_node  # it embedded its references with this very engine
    scenes = h.ros.record_messages(DiagnosticArray, SCENE_TOPIC)
    assert h.spin_until(lambda: h.peer.count_publishers(SCENE_TOPIC) > 0 and h.images.get_subscription_count() >= 2)
    frames = [RNG.integers(0, 256, (72, 96, 3), dtype=np.uint8) for _ in range(3)]
    before = engine.pass_count
    for index, frame in enumerate(frames, start=1):
        h.publish(frame, index * S)
        assert h.spin_until(lambda n=index: len(h.results) >= n and len(scenes) >= n)
    assert engine.pass_count - before == len(frames)
    results = h.results.snapshot()
    assert [stamp_to_ns(a.header.stamp) for a in scenes.snapshot()] == [stamp_to_ns(a.header.stamp) for a in results]
    alone = scorer.score_trunk(engine.trunk(frames))
    published = [float(result_values(a)[1]["memorability"]) for a in results]
    np.testing.assert_allclose(published, alone, atol=1e-6, rtol=0)


def test_a_component_off_by_choice_is_a_note_and_one_that_failed_a_warning(start, tmp_path) -> None:
    from dmc_mapping.ros.diagnostics import OK, WARN

    h = start({"w_memorability": 0.0, "detector": "none"})
    h.score(FRAME, 1 * S)
    health = h.node.statistics.health()
    assert health.level == OK
    assert health.message == "ResMem off: w_memorability is 0; staticity off: detector is none"
    failed = start({"w_memorability": 0.0, "detector": "torchvision", "detector_weights": str(tmp_path / "absent.pt")})
    failed.score(FRAME, 2 * S)
    health = failed.node.statistics.health()
    assert health.level == WARN and health.message.startswith("staticity off: detector torchvision cannot be built")
    assert health.message.endswith("; ResMem off: w_memorability is 0")  # the warning leads, the note follows
