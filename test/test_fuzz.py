"""Hostile input against the four nodes, running together over real DDS.

Each case sends one kind of bad input (images, odometry, results, stamps, service bursts,
parameters, the map file) and asserts three things: the outcome is counted where the issue says it
is, every node is still alive (a good frame afterwards still gets its scene result, its memorability
score, its mapper decision and a localizer match), and the map store passes ``PRAGMA
integrity_check``. The managed mapper and localizer get hostile lifecycle requests through
lifecycle_msgs the same way: each is refused with a log line, and the node still configures,
activates and answers a frame.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from helpers_images import repeated_scan_jpeg
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header
from std_srvs.srv import SetBool, Trigger

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import Keyframe, VisualMap
from dmc_mapping.nodes.dmc_mapper_lifecycle_node import DmcMapperLifecycleNode
from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode
from dmc_mapping.nodes.localizer_lifecycle_node import LocalizerLifecycleNode
from dmc_mapping.nodes.localizer_node import LocalizerNode
from dmc_mapping.nodes.memorability_node import MemorabilityNode
from dmc_mapping.nodes.scene_classifier_node import SceneClassifierNode
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import result_values
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_compressed, rgb_to_image
from dmc_mapping.ros.qos import RESULT_QOS

pytestmark = [pytest.mark.ros, pytest.mark.slow]

S = 1_000_000_000
#: a bound on a hang, never an assertion about speed (generous: the suite runs on loaded machines)
WAIT_S = 60.0
RNG = np.random.default_rng(11)
FRAME = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)
RELIABLE_SENSOR = RESULT_QOS  # reliable, depth 50: what a camera driver or bag player offers


def _classes(folder: Path) -> Path:
    for name, grey in (("bright", 220), ("dark", 30)):
        (folder / name).mkdir(parents=True)
        for i in range(2):
            image = np.clip(np.full((48, 64, 3), grey, np.int16) + RNG.integers(-10, 10, (48, 64, 3)), 0, 255)
            cv2.imwrite(str(folder / name / f"{i}.png"), image.astype(np.uint8))
    return folder


def _map(path: Path) -> Path:
    with VisualMap.open(path, "create") as store:
        for i in range(4):
            store.append(Keyframe(
                stamp_ns=(i + 1) * S, frame_id="camera", position=(float(i), 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                scene_class="bright", score=0.1, memorability=0.5, reason="distance", distance_since_last=1.0,
                path_position=float(i), image=RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8),
            ))  # fmt: skip
    return path


@dataclass
class FourNodes:
    """The four nodes on one ``RosHarness``, whose own node is the peer that feeds and watches them."""

    transport: str
    map_path: Path
    harness: RosHarness
    nodes: dict[str, Node]
    decisions: dict[int, str] = field(default_factory=dict)  # image stamp -> reason
    decision_values: dict[int, dict[str, str]] = field(default_factory=dict)
    scenes: set[int] = field(default_factory=set)
    scores: set[int] = field(default_factory=set)
    matches: set[int] = field(default_factory=set)
    next_stamp_ns: int = 100 * S

    def __post_init__(self) -> None:
        self.lock = threading.Lock()
        self.peer = self.harness.node
        self.peer.create_subscription(DiagnosticArray, "visual_map/decisions", self._on_decision, RESULT_QOS)
        self.peer.create_subscription(DiagnosticArray, "scene_classifier/scene", self._seen(self.scenes), RESULT_QOS)
        self.peer.create_subscription(DiagnosticArray, "memorability/score", self._seen(self.scores), RESULT_QOS)
        self.peer.create_subscription(DiagnosticArray, "/localizer/match", self._seen(self.matches), RESULT_QOS)
        topic = "camera/image_raw" + ("/compressed" if self.transport == "compressed" else "")
        self.images = self.peer.create_publisher(CompressedImage if self.transport == "compressed" else Image, topic,
                                                 RELIABLE_SENSOR)  # fmt: skip
        self.odometry = self.peer.create_publisher(Odometry, "odom", RELIABLE_SENSOR)
        self.scene_results = self.peer.create_publisher(DiagnosticArray, "scene_classifier/scene", RESULT_QOS)
        self.memorability_results = self.peer.create_publisher(DiagnosticArray, "memorability/score", RESULT_QOS)
        assert self.wait(lambda: self.images.get_subscription_count() >= 4 and self.odometry.get_subscription_count() >= 4)

    def _on_decision(self, msg: DiagnosticArray) -> None:
        _, values = result_values(msg)
        with self.lock:
            self.decisions[stamp_to_ns(msg.header.stamp)] = values["reason"]
            self.decision_values[stamp_to_ns(msg.header.stamp)] = values

    def _seen(self, stamps: set[int]) -> Callable[[DiagnosticArray], None]:
        def record(msg: DiagnosticArray) -> None:
            with self.lock:
                stamps.add(stamp_to_ns(msg.header.stamp))

        return record

    @staticmethod
    def wait(condition: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return True
            time.sleep(0.01)
        return condition()

    def value(self, node: str, key: str) -> int:
        """A counter or gauge of a node's /diagnostics statistics (0 when absent)."""
        found = self.nodes[node]._stats.snapshot().get(key, 0)  # type: ignore[attr-defined]
        return int(found) if isinstance(found, int | float) else 0

    def stamp(self) -> int:
        self.next_stamp_ns += S // 10
        return self.next_stamp_ns

    def publish_odometry(self, stamp_ns: int, x: float | None = None, **pose: float) -> None:
        msg = Odometry()
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = "odom"
        msg.pose.pose.position.x = float(stamp_ns / S) if x is None else x
        msg.pose.pose.orientation.w = 1.0
        for name, number in pose.items():
            setattr(msg.pose.pose.orientation if name.startswith("q") else msg.pose.pose.position,
                    name.removeprefix("q"), number)  # fmt: skip
        self.odometry.publish(msg)

    def good_image(self, stamp_ns: int) -> Image | CompressedImage:
        header = Header(stamp=ns_to_stamp(stamp_ns), frame_id="camera")
        return rgb_to_compressed(FRAME, header, fmt="png") if self.transport == "compressed" else rgb_to_image(FRAME, header)

    def check_alive(self) -> int:
        """A good frame still gets every node's answer, and the map file is intact; its stamp."""
        stamp = self.stamp()
        self.publish_odometry(stamp - S // 20)
        self.images.publish(self.good_image(stamp))
        self.publish_odometry(stamp + S // 20)
        with_answers = lambda: {stamp} <= self.decisions.keys() and stamp in self.scenes and stamp in self.scores  # noqa: E731
        assert self.wait(with_answers), f"no answer for a good frame at {stamp} (decided {stamp in self.decisions})"
        assert self.wait(lambda: stamp in self.matches), "the localizer did not match a good frame"
        assert self.decisions[stamp] not in ("bad_image", "future_stamp"), self.decisions[stamp]
        assert self.harness.is_spinning
        with sqlite3.connect(self.map_path) as connection:
            assert connection.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        return stamp


class FakeResMem:
    def __call__(self, key, rgb: np.ndarray) -> float:
        return 0.5


@pytest.fixture(scope="module", params=["raw", "compressed"])
def pipeline(request, tmp_path_factory) -> Iterator[FourNodes]:
    transport = request.param
    folder = tmp_path_factory.mktemp(f"fuzz_{transport}")
    map_path = folder / "map.db"
    common = {"image_transport": transport}
    overrides = {
        "scene_classifier_node": {**common, "backbone": "tiny", "device": "cpu",
                                  "scene_classes_dir": str(_classes(folder / "classes"))},
        "memorability_node": {**common, "detector": "none", "w_staticity": 0.0},
        "dmc_mapper_node": {**common, "map_path": str(map_path), "map_busy_timeout_s": 0.2, "join_timeout_s": 1.0},
        "localizer_node": {"image_transport": transport, "map_path": str(_map(folder / "localizer_map.db")),
                           "image_topic": "/camera/image_raw"},
    }  # fmt: skip
    classes = {"scene_classifier_node": SceneClassifierNode, "memorability_node": MemorabilityNode,
               "dmc_mapper_node": DmcMapperNode, "localizer_node": LocalizerNode}  # fmt: skip
    harness = RosHarness("fuzz_peer")
    nodes: dict[str, Node] = {}
    for name, cls in classes.items():
        extra = {"memorability_model": FakeResMem()} if cls is MemorabilityNode else {}
        nodes[name] = harness.add_node(cls, overrides[name], **extra)
    pipe = FourNodes(transport, map_path, harness, nodes)
    pipe.check_alive()
    yield pipe
    harness.close()


# --- images ---------------------------------------------------------------------------------------

ALL_FOUR = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")


def _raw(stamp_ns: int, **fields: object) -> Image:
    msg = rgb_to_image(FRAME, Header(stamp=ns_to_stamp(stamp_ns), frame_id="camera"))
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def _jpeg_with_size(width: int, height: int) -> bytes:
    data = bytearray(rgb_to_compressed(FRAME, fmt="jpeg").data)
    at = 2
    while data[at + 1] not in (0xC0, 0xC1, 0xC2):
        at += 2 + int.from_bytes(data[at + 2 : at + 4], "big")
    data[at + 5 : at + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def _png_with_size(width: int, height: int) -> bytes:
    data = bytearray(rgb_to_compressed(FRAME, fmt="png").data)
    data[16:24] = width.to_bytes(4, "big") + height.to_bytes(4, "big")
    return bytes(data)


RAW_CASES: dict[str, dict[str, object]] = {
    "unsupported encoding": {"encoding": "yuv422_yuy2"},
    "empty encoding": {"encoding": ""},
    "zero width": {"width": 0},
    "zero height": {"height": 0},
    "step shorter than a row": {"step": 10},
    "data shorter than step x height": {"data": bytes(100)},
    "data longer than step x height": {"data": bytes(64 * 48 * 3 + 7)},
    "size beyond max_image_pixels": {"width": 100_000, "height": 100_000, "step": 300_000},
    "mono16 with an odd byte count": {"encoding": "mono16", "step": 128, "data": bytes(128 * 48 - 1)},
    "a row step of 2 GB": {"step": 2**31 - 1},
}
COMPRESSED_CASES: dict[str, tuple[str, bytes]] = {
    "no data": ("jpeg", b""),
    "garbage": ("jpeg", bytes(RNG.integers(0, 256, 600, dtype=np.uint8))),
    "a JPEG claiming 65500x65500": ("jpeg", _jpeg_with_size(65500, 65500)),
    "a PNG claiming 12000x12000 (decompression bomb)": ("png", _png_with_size(12000, 12000)),
    "a truncated JPEG": ("jpeg", rgb_to_compressed(FRAME, fmt="jpeg").data[:200]),
    "a truncated PNG": ("png", rgb_to_compressed(FRAME, fmt="png").data[:60]),
    "format png, JPEG data": ("png", rgb_to_compressed(FRAME, fmt="jpeg").data),
    "compressedDepth": ("16UC1; compressedDepth png", rgb_to_compressed(FRAME, fmt="png").data),
    "format names no codec": ("theora", rgb_to_compressed(FRAME, fmt="jpeg").data),
    "only a JPEG start marker": ("jpeg", b"\xff\xd8"),
    "only a PNG signature": ("png", b"\x89PNG\r\n\x1a\n"),
    "BMP data": ("bmp", cv2.imencode(".bmp", FRAME)[1].tobytes()),
    "a JPEG whose frame header is cut": ("jpeg", b"\xff\xd8\xff\xc0\x00\x11\x08"),
    "a 98 kB progressive 4096x2160 JPEG of 2000 scans (decoding cost)": ("jpeg", repeated_scan_jpeg(4096, 2160, 2000)),
}


def _assert_bad_image_counted(pipeline: FourNodes, msg: Image | CompressedImage) -> None:
    before = {name: pipeline.value(name, "skipped_bad_image") for name in ALL_FOUR}
    stamp = stamp_to_ns(msg.header.stamp)
    pipeline.images.publish(msg)
    assert pipeline.wait(lambda: pipeline.decisions.get(stamp) == "bad_image")
    assert pipeline.wait(lambda: all(pipeline.value(n, "skipped_bad_image") == before[n] + 1 for n in ALL_FOUR))
    pipeline.check_alive()


@pytest.mark.parametrize("pipeline", ["raw"], indirect=True)
@pytest.mark.parametrize("case", list(RAW_CASES))
def test_a_bad_raw_image_is_counted_by_every_node_and_answered_by_the_mapper(pipeline: FourNodes, case: str) -> None:
    _assert_bad_image_counted(pipeline, _raw(pipeline.stamp(), **RAW_CASES[case]))


@pytest.mark.parametrize("pipeline", ["compressed"], indirect=True)
@pytest.mark.parametrize("case", list(COMPRESSED_CASES))
def test_a_bad_compressed_image_is_counted_by_every_node_and_answered_by_the_mapper(pipeline: FourNodes, case: str) -> None:
    fmt, data = COMPRESSED_CASES[case]
    header = Header(stamp=ns_to_stamp(pipeline.stamp()), frame_id="camera")
    _assert_bad_image_counted(pipeline, CompressedImage(header=header, format=fmt, data=data))


def test_an_image_an_hour_ahead_is_refused_and_does_not_hold_back_later_frames(pipeline: FourNodes) -> None:
    stamp = pipeline.stamp()
    pipeline.publish_odometry(stamp)
    future = stamp + 3600 * S
    pipeline.images.publish(pipeline.good_image(future))
    assert pipeline.wait(lambda: pipeline.decisions.get(future) == "future_stamp")
    assert pipeline.value("dmc_mapper_node", "skipped_future_stamp") >= 1
    pipeline.check_alive()


@pytest.mark.parametrize(("case", "reason"), [("duplicate", "duplicate_stamp"), ("older", "out_of_order")])
def test_duplicate_and_out_of_order_frames_are_answered(pipeline: FourNodes, case: str, reason: str) -> None:
    pipeline.check_alive()
    last = pipeline.next_stamp_ns
    stamp = last if case == "duplicate" else last - S // 2
    with pipeline.lock:
        pipeline.decisions.pop(stamp, None)
    pipeline.images.publish(pipeline.good_image(stamp))
    assert pipeline.wait(lambda: pipeline.decisions.get(stamp) == reason)
    pipeline.check_alive()


# --- odometry -------------------------------------------------------------------------------------

ODOMETRY_CASES: dict[str, tuple[dict[str, float], str]] = {
    "NaN position": ({"x": float("nan")}, "odom_skipped_non_finite"),
    "infinite orientation": ({"qz": float("inf")}, "odom_skipped_non_finite"),
    "a 1 km jump": ({"x": 1.0e6}, "odom_skipped_jump"),
}


@pytest.mark.parametrize("case", list(ODOMETRY_CASES))
def test_bad_odometry_is_skipped_and_counted(pipeline: FourNodes, case: str) -> None:
    pose, key = ODOMETRY_CASES[case]
    before = pipeline.value("dmc_mapper_node", key)
    stamp = pipeline.stamp()
    pipeline.publish_odometry(stamp, **pose)
    assert pipeline.wait(lambda: pipeline.value("dmc_mapper_node", key) > before)
    pipeline.check_alive()


def test_odometry_an_hour_ahead_of_the_clock_is_skipped(pipeline: FourNodes) -> None:
    before = pipeline.value("dmc_mapper_node", "odom_skipped_future_stamp")
    now = pipeline.nodes["dmc_mapper_node"].get_clock().now().nanoseconds
    pipeline.publish_odometry(now + 3600 * S)
    assert pipeline.wait(lambda: pipeline.value("dmc_mapper_node", "odom_skipped_future_stamp") == before + 1)
    pipeline.check_alive()


def test_one_odometry_sample_from_the_past_is_skipped_as_stale_without_a_restart(pipeline: FourNodes) -> None:
    jumps = pipeline.value("dmc_mapper_node", "time_jumps")
    stale = pipeline.value("dmc_mapper_node", "odom_skipped_stale")
    pipeline.publish_odometry(pipeline.next_stamp_ns - 60 * S)
    pipeline.check_alive()  # its current odometry drops the stale sample
    assert pipeline.value("dmc_mapper_node", "odom_skipped_stale") == stale + 1
    assert pipeline.value("dmc_mapper_node", "time_jumps") == jumps


def test_time_going_back_for_good_restarts_the_join_not_the_node(pipeline: FourNodes) -> None:
    jumps = pipeline.value("dmc_mapper_node", "time_jumps")
    pipeline.next_stamp_ns -= 60 * S  # a bag played again from an earlier point
    for _ in range(3):
        pipeline.publish_odometry(pipeline.stamp())
    assert pipeline.wait(lambda: pipeline.value("dmc_mapper_node", "time_jumps") == jumps + 1)
    pipeline.check_alive()


# --- results --------------------------------------------------------------------------------------

def _result(stamp_ns: int, message: str, values: dict[str, str] | None) -> DiagnosticArray:
    header = Header(stamp=ns_to_stamp(stamp_ns), frame_id="camera")
    if values is None:
        return DiagnosticArray(header=header)
    status = DiagnosticStatus(name="fuzz", message=message, values=[KeyValue(key=k, value=v) for k, v in values.items()])
    return DiagnosticArray(header=header, status=[status])


#: the distances the fuzz classifier sends with every result (its classes: bright, dark)
SCORED = {"distance/bright": "0.1", "distance/dark": "0.9"}
SCENE_CASES: dict[str, tuple[str, dict[str, str] | None]] = {
    "no status": ("", None),
    "a blank label": ("", {"class": "   ", "score": "0.1", "distance/   ": "0.1"}),
    "a class the classifier does not have, without distances": ("", {"class": "volcano", "score": "0.1"}),
    "a class the classifier does not have, with its own distance": ("", {"class": "volcano", "score": "0.1",
                                                                         "distance/volcano": "0.1"}),
    "a class the classifier does not have, among its distances": ("", {"class": "volcano", "score": "0.1",
                                                                       "distance/volcano": "0.1", **SCORED}),
    "a stamp with nanosec 4e9": ("", {"class": "bright", "score": "0.1", **SCORED}),
    "no class": ("", {"score": "0.1"}),
    "a NUL byte in the label (cut in transport)": ("", {"class": "tun\x00nel", "score": "0.1", "distance/tunnel": "0.1"}),
    "a label none of the scored classes": ("", {"class": "station", "score": "0.1", "distance/bright": "0.1"}),
    "a 100 KB label": ("", {"class": "x" * 100_000, "score": "0.1"}),
    "a newline in the label": ("", {"class": "bright\nx", "score": "0.1"}),
    "score abc": ("", {"class": "bright", "score": "abc"}),
    "score nan": ("", {"class": "bright", "score": "nan"}),
    "score inf": ("", {"class": "bright", "score": "inf"}),
    "negative score": ("", {"class": "bright", "score": "-0.5"}),
    "no score": ("", {"class": "bright"}),
}
MEMORABILITY_CASES: dict[str, dict[str, str] | None] = {
    "no status": None,
    "score 5": {"score": "5.0"},
    "score -1e9": {"score": "-1e9"},
    "score nan": {"score": "nan"},
    "no score": {"memorability": "0.5"},
}


@pytest.mark.parametrize("case", list(SCENE_CASES))
def test_a_bad_scene_result_is_refused_at_the_boundary(pipeline: FourNodes, case: str) -> None:
    before = pipeline.value("dmc_mapper_node", "bad_scene_result")
    stored = pipeline.value("dmc_mapper_node", "keyframes")
    message, values = SCENE_CASES[case]
    msg = _result(pipeline.stamp(), message, values)
    if "nanosec" in case:
        msg.header.stamp.nanosec = 4_000_000_000
    pipeline.scene_results.publish(msg)
    assert pipeline.wait(lambda: pipeline.value("dmc_mapper_node", "bad_scene_result") == before + 1)
    pipeline.check_alive()
    if pipeline.value("dmc_mapper_node", "keyframes") > stored:  # a keyframe since: never of the refused class
        with sqlite3.connect(pipeline.map_path) as connection:
            classes = {row[0] for row in connection.execute("SELECT scene_class FROM keyframes")}
        assert classes.isdisjoint({"   ", "volcano"})


@pytest.mark.parametrize("case", list(MEMORABILITY_CASES))
def test_a_bad_memorability_result_is_refused_at_the_boundary(pipeline: FourNodes, case: str) -> None:
    before = pipeline.value("dmc_mapper_node", "bad_memorability_result")
    pipeline.memorability_results.publish(_result(pipeline.stamp(), "", MEMORABILITY_CASES[case]))
    assert pipeline.wait(lambda: pipeline.value("dmc_mapper_node", "bad_memorability_result") == before + 1)
    pipeline.check_alive()


def test_a_flood_of_future_results_is_refused_and_real_results_still_match(pipeline: FourNodes) -> None:
    """Whatever of a burst of 1000 the reader's history keeps, every one is refused, none waits."""
    value = lambda key: pipeline.value("dmc_mapper_node", key)  # noqa: E731
    results, refused = value("join_memorability_results"), value("join_future_result")
    base = pipeline.next_stamp_ns + 3600 * S
    for i in range(1000):
        pipeline.memorability_results.publish(_result(base + i * S, "", {"score": "0.5"}))
    time.sleep(1.0)
    arrived = value("join_memorability_results") - results
    assert arrived > 0 and value("join_future_result") - refused == arrived
    assert pipeline.nodes["dmc_mapper_node"]._join.early_results == 0  # type: ignore[attr-defined]
    latest = pipeline.decision_values[pipeline.check_alive()]
    assert latest["memorability"] != "" and latest["missing"] == ""  # decided with its real result


def test_a_result_for_a_frame_already_decided_is_counted_late(pipeline: FourNodes) -> None:
    decided = pipeline.check_alive()
    before = pipeline.value("dmc_mapper_node", "join_late_result")
    pipeline.scene_results.publish(_result(decided, "bright", {"class": "bright", "score": "0.1", **SCORED}))
    assert pipeline.wait(lambda: pipeline.value("dmc_mapper_node", "join_late_result") == before + 1)
    pipeline.check_alive()


# --- stamps that would poison the join ------------------------------------------------------------


def _good_frames_after(pipeline: FourNodes, count: int = 4) -> list[dict[str, str]]:
    """``count`` good frames after a bad stamp: each decided (never out_of_order), with its results."""
    values = [pipeline.decision_values[pipeline.check_alive()] for _ in range(count)]
    assert [v["reason"] for v in values if v["reason"] in ("out_of_order", "duplicate_stamp")] == []
    return values


def test_an_image_stamped_9_s_ahead_is_refused_and_does_not_spread(pipeline: FourNodes) -> None:
    """Inside max_future_s (10 s), so only the stream's own stamps can tell it is alone."""
    before = pipeline.value("dmc_mapper_node", "skipped_future_stamp")
    stamp = pipeline.stamp()
    pipeline.publish_odometry(stamp)
    ahead = stamp + 9 * S
    pipeline.images.publish(pipeline.good_image(ahead))
    values = _good_frames_after(pipeline)
    assert pipeline.wait(lambda: pipeline.decisions.get(ahead) == "future_stamp")
    assert pipeline.value("dmc_mapper_node", "skipped_future_stamp") == before + 1
    assert all(v["missing"] == "" for v in values[1:])  # their results were not given up on either


def test_an_image_stamp_with_nanosec_4e9_is_refused_as_a_bad_stamp(pipeline: FourNodes) -> None:
    before = pipeline.value("dmc_mapper_node", "skipped_bad_stamp")
    stamp = pipeline.stamp()
    msg = pipeline.good_image(stamp)
    msg.header.stamp.nanosec = 4_000_000_000  # read as sec + nanosec: 4 s ahead
    pipeline.images.publish(msg)
    bogus = stamp_to_ns(msg.header.stamp)
    assert pipeline.wait(lambda: pipeline.decisions.get(bogus) == "bad_stamp")
    assert pipeline.value("dmc_mapper_node", "skipped_bad_stamp") == before + 1
    _good_frames_after(pipeline)


def test_odometry_with_a_bad_or_lone_future_stamp_is_refused_and_counted(pipeline: FourNodes) -> None:
    bad, future = (pipeline.value("dmc_mapper_node", f"odom_skipped_{k}") for k in ("bad_stamp", "future_stamp"))
    stamp = pipeline.stamp()
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(stamp)
    msg.header.stamp.nanosec = 4_000_000_000
    msg.pose.pose.orientation.w = 1.0
    pipeline.odometry.publish(msg)
    pipeline.publish_odometry(stamp + 9 * S)
    _good_frames_after(pipeline)
    assert pipeline.value("dmc_mapper_node", "odom_skipped_bad_stamp") == bad + 1
    assert pipeline.value("dmc_mapper_node", "odom_skipped_future_stamp") == future + 1


def test_a_scene_result_stamped_9_s_ahead_decides_no_frame_without_its_results(pipeline: FourNodes) -> None:
    before = pipeline.value("dmc_mapper_node", "scene_result_skipped_future_stamp")
    overtaken = pipeline.value("dmc_mapper_node", "join_overtaken")
    pipeline.scene_results.publish(_result(pipeline.stamp() + 9 * S, "bright", {"class": "bright", "score": "0.1",
                                                                                 **SCORED}))  # fmt: skip
    values = _good_frames_after(pipeline, 8)
    assert all(v["missing"] == "" for v in values)
    assert pipeline.value("dmc_mapper_node", "scene_result_skipped_future_stamp") == before + 1
    assert pipeline.value("dmc_mapper_node", "join_overtaken") == overtaken


# --- services under load --------------------------------------------------------------------------


@pytest.mark.parametrize("pipeline", ["raw"], indirect=True)
@pytest.mark.parametrize(("service", "srv_type", "count"), [("pause", SetBool, 1000), ("save_map", Trigger, 200)])
def test_a_burst_of_service_requests_is_answered_in_full(pipeline: FourNodes, service: str, srv_type, count: int) -> None:
    """One client, its requests all at once: the service queues up to 1000 (rclpy's default keeps 10
    and drops the rest unanswered). The client keeps every answer too (a default client keeps 10)."""
    client = pipeline.peer.create_client(srv_type, f"/dmc_mapper_node/{service}",
                                         qos_profile=QoSProfile(depth=count))  # fmt: skip
    try:
        assert client.wait_for_service(timeout_sec=10)
        first = client.call_async(srv_type.Request())  # matched both ways before the burst
        assert pipeline.wait(first.done)
        futures = [client.call_async(srv_type.Request()) for _ in range(count)]
        answered = pipeline.wait(lambda: all(f.done() for f in futures), 120.0)
        assert answered, f"{sum(not f.done() for f in futures)} of {count} requests unanswered"
        assert all(f.result().success for f in futures)
    finally:
        pipeline.peer.destroy_client(client)
    pipeline.check_alive()


# --- parameters -----------------------------------------------------------------------------------

PARAMETER_CASES: dict[str, tuple[str, list[Parameter], str]] = {
    "negative threshold_s": ("dmc_mapper_node", [Parameter("threshold_s", value=-1.0)], ""),
    "unknown strategy": ("dmc_mapper_node", [Parameter("strategy", value="random")], "one of"),
    "read-only map_path": ("dmc_mapper_node", [Parameter("map_path", value="/tmp/elsewhere.db")], ""),
    "threshold_mem above 1": ("dmc_mapper_node", [Parameter("threshold_mem", value=1.5)], ""),
    "wrong type": ("dmc_mapper_node", [Parameter("dist_max", value="far")], ""),
    "absent scene_classes_dir": ("scene_classifier_node", [Parameter("scene_classes_dir", value="/nonexistent/classes")],
                                 "does not exist"),
    "torchvision backbone without its checkpoint": (
        "scene_classifier_node", [Parameter("backbone", value="torchvision:resnet18"),
                                  Parameter("checkpoint_path", value="/nonexistent/resnet18.pt")], "cannot build"),
    "unknown backbone": ("scene_classifier_node", [Parameter("backbone", value="vgg16_places")], "backbone must be"),
    "torchvision detector without weights": (
        "memorability_node", [Parameter("w_staticity", value=1.0), Parameter("detector", value="torchvision")],
        "detector_weights"),
    "torchvision detector with missing weights": (
        "memorability_node", [Parameter("w_staticity", value=1.0), Parameter("detector", value="torchvision"),
                              Parameter("detector_weights", value="/nonexistent/detector.pt")], "cannot be built"),
    "every weight zero": ("memorability_node", [Parameter(n, value=0.0) for n in
                                                ("w_memorability", "w_entropy", "w_staticity")], "at least one"),
    "negative max_image_pixels": ("dmc_mapper_node", [Parameter("max_image_pixels", value=-5)], ""),
}  # fmt: skip


@pytest.mark.parametrize("case", list(PARAMETER_CASES))
def test_a_parameter_change_that_would_break_a_node_is_refused_and_changes_nothing(pipeline: FourNodes, case: str) -> None:
    name, change, reason = PARAMETER_CASES[case]
    node = pipeline.nodes[name]
    values = {p.name: node.get_parameter(p.name).value for p in change}
    outcome = node.set_parameters_atomically(change)
    assert not outcome.successful and reason in outcome.reason, outcome.reason
    assert {p.name: node.get_parameter(p.name).value for p in change} == values
    pipeline.check_alive()


# --- the map file ---------------------------------------------------------------------------------

def test_a_map_file_locked_by_another_process_answers_map_busy_and_loses_nothing(pipeline: FourNodes) -> None:
    mapper = pipeline.nodes["dmc_mapper_node"]
    changed = mapper.set_parameters([Parameter("strategy", value="distance"), Parameter("distance_interval", value=0.01)])
    assert all(result.successful for result in changed)
    before = pipeline.value("dmc_mapper_node", "skipped_map_busy")
    blocker = sqlite3.connect(pipeline.map_path, isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")  # holds the write lock, as another writer would
    stamps = []
    try:
        for _ in range(5):
            stamps.append(pipeline.stamp())
            pipeline.publish_odometry(stamps[-1])
            pipeline.images.publish(pipeline.good_image(stamps[-1]))
            pipeline.publish_odometry(stamps[-1] + S // 20)
        assert pipeline.wait(lambda: all(s in pipeline.decisions for s in stamps), 30.0)
    finally:
        blocker.execute("ROLLBACK")
        blocker.close()
        mapper.set_parameters([Parameter("strategy", value="dmc"), Parameter("distance_interval", value=5.0)])
    assert "map_busy" in {pipeline.decisions[s] for s in stamps}
    assert pipeline.value("dmc_mapper_node", "skipped_map_busy") > before
    pipeline.check_alive()


def test_save_map_to_a_path_that_cannot_be_written_fails_and_mapping_goes_on(pipeline: FourNodes, tmp_path: Path) -> None:
    blocked = tmp_path / "a_file"
    blocked.write_text("not a folder")
    mapper = pipeline.nodes["dmc_mapper_node"]
    assert mapper.set_parameters([Parameter("save_path", value=str(blocked / "copy.db"))])[0].successful
    client = pipeline.peer.create_client(Trigger, "/dmc_mapper_node/save_map")
    try:
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        assert pipeline.wait(future.done)
        assert not future.result().success and "a_file" in future.result().message
    finally:
        pipeline.peer.destroy_client(client)
        mapper.set_parameters([Parameter("save_path", value="")])
    pipeline.check_alive()


def test_the_localizer_refuses_a_corrupt_map_and_keeps_the_one_it_has(pipeline: FourNodes, tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.db"
    corrupt.write_bytes(b"SQLite format 3\x00" + bytes(RNG.integers(0, 256, 4000, dtype=np.uint8)))
    localizer = pipeline.nodes["localizer_node"]
    good = localizer.get_parameter("map_path").value
    assert localizer.set_parameters([Parameter("map_path", value=str(corrupt))])[0].successful
    client = pipeline.peer.create_client(Trigger, "/localizer_node/reload_map")
    try:
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        assert pipeline.wait(future.done)
        assert not future.result().success and "corrupt.db" in future.result().message
        pipeline.check_alive()  # still matching against the map it had
    finally:
        pipeline.peer.destroy_client(client)
        localizer.set_parameters([Parameter("map_path", value=good)])

# --- lifecycle requests (the managed mapper and localizer, through lifecycle_msgs) -----------------

#: the managed nodes' namespace, apart from the four nodes of the pipeline (alive in this module)
MANAGED_NS = "managed"


@dataclass
class Managed:
    """One managed node on a harness whose own node sends it frames and lifecycle requests."""

    name: str
    harness: RosHarness
    node: Node
    answers: set[int] = field(default_factory=set)  # stamps the node answered (a decision or a match)
    next_stamp_ns: int = 100 * S

    def __post_init__(self) -> None:
        self.lock = threading.Lock()
        peer = self.harness.node
        answer_topic = "visual_map/decisions" if self.name == "dmc_mapper_node" else "localizer/match"
        peer.create_subscription(DiagnosticArray, answer_topic, self._on_answer, RESULT_QOS)
        self.camera = peer.create_publisher(Image, "camera/image_raw", RESULT_QOS)
        self.odometry = peer.create_publisher(Odometry, "odom", RESULT_QOS)

    def _on_answer(self, msg: DiagnosticArray) -> None:
        with self.lock:
            self.answers.add(stamp_to_ns(msg.header.stamp))

    wait = staticmethod(FourNodes.wait)

    def change(self, transition: Transition) -> bool:
        response = self.harness.call(ChangeState, f"/{MANAGED_NS}/{self.name}/change_state",
                                     ChangeState.Request(transition=transition), WAIT_S)  # fmt: skip
        assert response is not None, f"{self.name} did not answer change_state {transition}"
        return bool(response.success)

    def state(self) -> str:
        response = self.harness.call(GetState, f"/{MANAGED_NS}/{self.name}/get_state", GetState.Request(), WAIT_S)
        assert response is not None, f"{self.name} did not answer get_state"
        return str(response.current_state.label)

    def publish_odometry(self, stamp_ns: int) -> None:
        msg = Odometry()
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = "odom"
        msg.pose.pose.position.x = 1.0
        msg.pose.pose.orientation.w = 1.0
        self.odometry.publish(msg)

    def answers_a_frame(self) -> bool:
        """A good frame (a map image, odometry on both sides) gets the node's answer."""
        assert self.wait(lambda: self.camera.get_subscription_count() > 0 and self.odometry.get_subscription_count() > 0)
        self.next_stamp_ns += S
        stamp = self.next_stamp_ns
        self.publish_odometry(stamp - S // 20)
        self.camera.publish(rgb_to_image(FRAME, Header(stamp=ns_to_stamp(stamp), frame_id="camera")))
        self.publish_odometry(stamp + S // 20)
        return self.wait(lambda: stamp in self.answers)


@pytest.fixture(params=["dmc_mapper_node", "localizer_node"])
def managed(request, tmp_path) -> Iterator[Managed]:
    """The managed mapper or localizer, unconfigured, in a harness of its own."""
    harness = RosHarness("lifecycle_peer", node_options={"namespace": MANAGED_NS})
    if request.param == "dmc_mapper_node":
        parameters = {"map_path": str(tmp_path / "map.db"), "strategy": "distance", "join_timeout_s": 1.0}
        node = harness.add_node(DmcMapperLifecycleNode, parameters, namespace=MANAGED_NS)
    else:
        node = harness.add_node(LocalizerLifecycleNode, {"map_path": str(_map(tmp_path / "map.db"))}, namespace=MANAGED_NS)
    yield Managed(request.param, harness, node)
    harness.close()


UNAVAILABLE: dict[str, Transition] = {
    "an unknown id (99)": Transition(id=99),
    "an unknown label": Transition(label="explode"),
    "activate before configure": Transition(id=Transition.TRANSITION_ACTIVATE),
    "deactivate before configure": Transition(id=Transition.TRANSITION_DEACTIVATE),
    "cleanup before configure": Transition(id=Transition.TRANSITION_CLEANUP),
    "the label activate before configure": Transition(label="activate"),
}


@pytest.mark.parametrize("case", list(UNAVAILABLE))
def test_a_transition_the_state_does_not_offer_is_refused_and_logged_not_fatal(managed: Managed, case: str, capfd) -> None:
    assert not managed.change(UNAVAILABLE[case])
    assert "is not available in state 'unconfigured'" in capfd.readouterr().err  # the node's log line
    assert managed.harness.is_spinning and managed.state() == "unconfigured"
    assert managed.change(Transition(id=Transition.TRANSITION_CONFIGURE))
    assert managed.change(Transition(id=Transition.TRANSITION_ACTIVATE)) and managed.state() == "active"
    assert managed.answers_a_frame()


def test_wrong_state_transitions_of_a_configured_node_are_refused(managed: Managed, capfd) -> None:
    assert managed.change(Transition(id=Transition.TRANSITION_CONFIGURE))
    assert not managed.change(Transition(id=Transition.TRANSITION_CONFIGURE))  # already configured
    assert not managed.change(Transition(id=Transition.TRANSITION_DEACTIVATE))  # inactive already
    assert managed.change(Transition(id=Transition.TRANSITION_ACTIVATE))
    assert not managed.change(Transition(id=Transition.TRANSITION_CLEANUP))  # only from inactive
    assert "is not available in state 'active'" in capfd.readouterr().err
    assert managed.state() == "active" and managed.answers_a_frame()


def test_concurrent_transition_requests_are_each_answered_once(managed: Managed) -> None:
    """Eight clients at once (configure four times, activate four times): every request is answered,
    the state machine takes each transition once, and the node works afterwards."""
    peer = managed.harness.node
    clients = [peer.create_client(ChangeState, f"/{MANAGED_NS}/{managed.name}/change_state") for _ in range(8)]
    assert managed.wait(lambda: all(client.service_is_ready() for client in clients))
    ids = [Transition.TRANSITION_CONFIGURE] * 4 + [Transition.TRANSITION_ACTIVATE] * 4
    requests = [ChangeState.Request(transition=Transition(id=i)) for i in ids]
    futures = [client.call_async(request) for client, request in zip(clients, requests, strict=True)]
    assert managed.wait(lambda: all(future.done() for future in futures)), "a transition request was not answered"
    succeeded = [i for i, future in zip(ids, futures, strict=True) if future.result().success]
    assert succeeded.count(Transition.TRANSITION_CONFIGURE) == 1 and succeeded.count(Transition.TRANSITION_ACTIVATE) <= 1
    if managed.state() == "inactive":
        assert managed.change(Transition(id=Transition.TRANSITION_ACTIVATE))
    assert managed.state() == "active" and managed.answers_a_frame()


def test_pause_is_refused_while_the_managed_mapper_is_inactive(tmp_path: Path, capfd) -> None:
    with RosHarness("lifecycle_peer", node_options={"namespace": MANAGED_NS}) as harness:
        parameters = {"map_path": str(tmp_path / "map.db"), "strategy": "distance"}
        node = harness.add_node(DmcMapperLifecycleNode, parameters, namespace=MANAGED_NS)
        mapper = Managed("dmc_mapper_node", harness, node)
        assert mapper.change(Transition(id=Transition.TRANSITION_CONFIGURE))

        def pause(data: bool) -> SetBool.Response:
            response = harness.call(SetBool, f"/{MANAGED_NS}/dmc_mapper_node/pause", SetBool.Request(data=data), WAIT_S)
            assert response is not None, "~/pause did not answer"
            return response

        refused = pause(False)
        assert not refused.success and "inactive" in refused.message
        assert "~/pause false refused: the node is inactive" in capfd.readouterr().err
        assert mapper.answers_a_frame()  # answered paused, not decided
        statistics = node._stats.snapshot()  # type: ignore[attr-defined]
        assert statistics.get("processed", 0) == 0 and statistics.get("skipped_paused", 0) >= 1
        assert mapper.change(Transition(id=Transition.TRANSITION_ACTIVATE))
        assert pause(True).success and pause(False).success
        assert mapper.answers_a_frame()
        assert mapper.wait(lambda: node._stats.snapshot().get("processed", 0) >= 1)  # type: ignore[attr-defined]
