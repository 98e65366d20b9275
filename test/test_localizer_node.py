"""localizer_node over real DDS: matches against a map store made here, a missing map that appears
later, a live map from the mapper's latched topics, bad input and parameter changes."""

from __future__ import annotations

import math
import os
import sys
import types
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import METADATA_POSE_FRAME, Keyframe, VisualMap, keyframe_info
from dmc_mapping.nodes.localizer_lifecycle_node import LocalizerLifecycleNode
from dmc_mapping.nodes.localizer_node import LocalizerNode
from dmc_mapping.ros import localizer_outputs
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import result_array, result_values
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_image
from dmc_mapping.ros.qos import RESULT_QOS, SENSOR_QOS, latched_qos

pytestmark = pytest.mark.ros

N_KEYFRAMES = 30
WARN_LEVEL = DiagnosticStatus.WARN
WAIT_S = 20.0  # upper bound for DDS discovery and delivery; never a speed assertion


def place_image(index: int) -> np.ndarray:
    """A distinct textured 48x64 frame per place."""
    rng = np.random.default_rng(1000 + index)
    return rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)


def keyframes(count: int = N_KEYFRAMES) -> list[Keyframe]:
    return [
        Keyframe(
            stamp_ns=1_000_000_000 * (i + 1), frame_id="camera", position=(2.0 * i, 1.0, 0.0),
            orientation=(0.0, 0.0, 0.0, 1.0), scene_class="tunnel" if i < 10 else "station", score=0.1,
            memorability=0.5, reason="distance", distance_since_last=2.0, path_position=2.0 * i, image=place_image(i),
        )
        for i in range(count)
    ]


def make_map(path: Path, count: int = N_KEYFRAMES) -> None:
    with VisualMap.open(path, "create") as store:
        store.set_metadata(METADATA_POSE_FRAME, "world")
        for kf in keyframes(count):
            store.append(kf)


class Harness:
    """The localizer and a test node (camera, odometry, result sinks) on a RosHarness of their own."""

    def __init__(self, **parameters: object) -> None:
        self.ros = RosHarness("localizer_probe", spin_in_thread=False)
        self.probe = self.ros.node
        self.matches: list[DiagnosticArray] = []
        self.poses: list[PoseWithCovarianceStamped] = []
        self.probe.create_subscription(DiagnosticArray, "localizer/match", self.matches.append, RESULT_QOS)
        self.probe.create_subscription(PoseWithCovarianceStamped, "localizer/pose", self.poses.append, RESULT_QOS)
        self.camera = self.probe.create_publisher(Image, "camera/image_raw", SENSOR_QOS)
        self.odom = self.probe.create_publisher(Odometry, "odom", SENSOR_QOS)
        self.node: LocalizerNode | None = None
        self.parameters = parameters

    def start(self) -> LocalizerNode:
        self.node = self.ros.add_node(LocalizerNode, self.parameters)  # type: ignore[assignment]
        raw = self.parameters.get("image_transport", "raw") == "raw"
        self.wait_for(lambda: (not raw or self.camera.get_subscription_count() > 0) and self.matches_connected())
        return self.node

    def matches_connected(self) -> bool:
        return self.probe.count_publishers("localizer/match") > 0

    def wait_for(self, condition: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        return self.ros.spin_until(condition, timeout_s)

    def publish_odometry(self, stamp_ns: int, x: float, frame_id: str = "odom") -> None:
        odom = Odometry()
        odom.header.stamp = ns_to_stamp(stamp_ns)
        odom.header.frame_id = frame_id
        odom.child_frame_id = "base_link"
        odom.pose.pose.position.x = x
        odom.pose.pose.orientation.w = 1.0
        self.odom.publish(odom)
        self.ros.spin_for(0.01)

    def query(self, image: np.ndarray, stamp_ns: int, x: float | None = None) -> dict[str, str] | None:
        """Publish one frame (and odometry at its stamp) and wait for its match."""
        if x is not None:
            self.publish_odometry(stamp_ns, x)
        self.camera.publish(rgb_to_image(image, Header(stamp=ns_to_stamp(stamp_ns), frame_id="camera")))
        found = self.wait_for(lambda: any(stamp_to_ns(m.header.stamp) == stamp_ns for m in self.matches), 10.0)
        if not found:
            return None
        match = next(m for m in self.matches if stamp_to_ns(m.header.stamp) == stamp_ns)
        return result_values(match)[1]

    def close(self) -> None:
        self.ros.close()


@pytest.fixture
def harness_factory():
    made: list[Harness] = []

    def make(**parameters: object) -> Harness:
        harness = Harness(**parameters)
        made.append(harness)
        return harness

    yield make
    for harness in made:
        harness.close()


def noisy(image: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(image.astype(np.int16) + rng.integers(-12, 13, size=image.shape), 0, 255).astype(np.uint8)


def test_matches_a_map_store_with_descriptors_computed_on_load(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path), window=10.0)
    harness.start()
    with VisualMap.open(path) as store:  # the patchnorm descriptors were computed and stored on load
        assert store.descriptor_names() == ["patchnorm-64x32-16-clahe"]
    for step, place in enumerate(range(12, 20)):  # the route filter measures globally until it is sure
        stamp = 50_000_000_000 + step * 100_000_000
        values = harness.query(noisy(place_image(place), step), stamp, x=2.0 * place)
        assert values is not None, f"no match for frame {step}"
        assert int(values["keyframe_id"]) == place + 1  # ids start at 1
        assert values["scene_class"] == "station"
        assert values["descriptor"] == "patchnorm-64x32-16-clahe"
    assert values["window"] != "global"  # the first match was global, then the window narrowed
    first = result_values(harness.matches[0])[1]
    assert first["window"] == "global"
    assert harness.wait_for(lambda: any(stamp_to_ns(p.header.stamp) == stamp for p in harness.poses))
    pose = next(p for p in harness.poses if stamp_to_ns(p.header.stamp) == stamp)
    assert pose.header.frame_id == "map"  # REP 105's map frame, whatever the mapping run called its poses' frame
    assert pose.pose.pose.position.x == pytest.approx(38.0) and pose.pose.pose.position.y == pytest.approx(1.0)
    assert pose.pose.covariance[0] > 0


def test_tracking_pose_covariance_is_the_route_filter_spread(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path), window=10.0, pose_stddev_m=1.0)
    harness.start()
    spreads = []
    for step, place in enumerate(range(10, 18)):
        stamp = 60_000_000_000 + step * 100_000_000
        values = harness.query(noisy(place_image(place), step), stamp, x=2.0 * place)
        assert values is not None and values["prior"] == "tracking"
        spreads.append(float(values["spread_m"]))
    assert int(values["keyframe_id"]) == 18 and values["confident"] == "true"
    assert spreads[-1] < spreads[0]  # one frame leaves the belief wide; a track narrows it
    assert harness.wait_for(lambda: any(stamp_to_ns(p.header.stamp) == stamp for p in harness.poses))
    pose = next(p for p in harness.poses if stamp_to_ns(p.header.stamp) == stamp)
    # a confident pose: along the route (+x here) the keyframe, the spread and the 2 m grid cell; across it the keyframe
    assert pose.pose.covariance[0] == pytest.approx(1.0 + spreads[-1] ** 2 + 4.0 / 12.0, rel=1e-6)
    assert pose.pose.covariance[7] == pytest.approx(1.0) and pose.pose.covariance[1] == pytest.approx(0.0, abs=1e-9)
    assert float(values["cross_track_stddev_m"]) == pytest.approx(1.0) and float(values["track_heading_rad"]) == 0.0


def test_a_confident_pose_s_covariance_lies_along_a_diagonal_route_in_the_map_frame(tmp_path, harness_factory):
    path = tmp_path / "diagonal.db"
    heading = (0.0, 0.0, math.sin(math.pi / 8), math.cos(math.pi / 8))  # the route runs at 45 degrees
    with VisualMap.open(path, "create") as store:
        for kf in keyframes():
            along = kf.path_position / math.sqrt(2.0)
            store.append(replace(kf, position=(along, along, 0.0), orientation=heading))
    harness = harness_factory(map_path=str(path), window=10.0, pose_stddev_m=1.0, odom_drift=0.0)
    harness.start()
    stamp = track(harness, range(10, 18), 80_000_000_000)
    values = next(result_values(m)[1] for m in harness.matches if stamp_to_ns(m.header.stamp) == stamp)
    assert values["confident"] == "true" and float(values["track_heading_rad"]) == pytest.approx(math.pi / 4)
    along, cross = float(values["position_stddev_m"]), float(values["cross_track_stddev_m"])
    assert cross == pytest.approx(1.0)  # the keyframe term: across the route
    assert along == pytest.approx(math.sqrt(1.0 + 4.0 / 12.0 + float(values["spread_m"]) ** 2))  # + the 2 m cell, spread
    covariance = pose_at(harness, stamp).pose.covariance  # row-major 6x6: x-y correlated along the diagonal
    assert covariance[0] == pytest.approx(covariance[7]) and covariance[0] == pytest.approx((along**2 + cross**2) / 2)
    assert covariance[1] == covariance[6] == pytest.approx((along**2 - cross**2) / 2) and covariance[1] > 0.0


def test_a_map_of_another_descriptor_length_is_refused_at_load_in_one_line(tmp_path, harness_factory):
    path = tmp_path / "other.db"
    make_map(path, 6)
    with VisualMap.open(path, "append") as store:  # stored under the name this node asks for, but 16 values long
        for keyframe_id in range(1, 7):
            store.put_descriptor(keyframe_id, "patchnorm-64x32-16-clahe", np.ones(16, dtype=np.float32))
    harness = harness_factory(map_path=str(path), map_poll_s=3600.0)
    node = harness.start()
    ok, message = node._load_map()
    assert not ok and "\n" not in message
    assert "refused" in message and "16 values" in message and "2048" in message
    harness.camera.publish(rgb_to_image(place_image(1), Header(stamp=ns_to_stamp(1_000), frame_id="camera")))
    assert harness.wait_for(lambda: node._stats.get("skipped_no_map") >= 1)  # counted, not a traceback per frame
    assert harness.matches == []


def test_the_known_prior_of_evaluations_is_refused_live(tmp_path, harness_factory):
    harness = harness_factory(map_path=str(tmp_path / "none.db"), map_poll_s=3600.0)
    node = harness.start()
    assert not node.set_parameters([Parameter("prior", value="known")])[0].successful
    assert node.set_parameters([Parameter("prior", value="none")])[0].successful


def test_missing_map_is_survived_and_picked_up_on_reload(tmp_path, harness_factory):
    path = tmp_path / "later.db"
    harness = harness_factory(map_path=str(path), map_source="file", map_poll_s=3600.0)
    node = harness.start()
    harness.camera.publish(rgb_to_image(place_image(3), Header(stamp=ns_to_stamp(1_000), frame_id="camera")))
    assert harness.wait_for(lambda: node._stats.get("skipped_no_map") >= 1)  # counted, no output, no crash
    assert harness.matches == []
    make_map(path, 8)
    succeeded, message = harness.ros.trigger("/localizer_node/reload_map", WAIT_S)
    assert succeeded and "8 keyframes" in message, message
    values = harness.query(place_image(3), 2_000)
    assert values is not None and int(values["keyframe_id"]) == 4


def test_empty_map_then_retry_timer_recovers(tmp_path, harness_factory):
    path = tmp_path / "empty.db"
    VisualMap.open(path, "create").close()
    harness = harness_factory(map_path=str(path), map_poll_s=0.2)
    node = harness.start()
    harness.camera.publish(rgb_to_image(place_image(1), Header(stamp=ns_to_stamp(1_000), frame_id="camera")))
    assert harness.wait_for(lambda: node._stats.get("skipped_no_map") >= 1)
    with VisualMap.open(path, "append") as store:
        for kf in keyframes(5):
            store.append(kf)
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 5)
    values = harness.query(place_image(2), 2_000)
    assert values is not None and int(values["keyframe_id"]) == 3


def test_follows_the_live_map_from_latched_topics(harness_factory):
    harness = harness_factory(map_source="topics", window=0.0)
    # The "mapper" published its keyframes before the localizer existed: transient local delivers them.
    mapper = harness.ros.add_node(Node, node_name="fake_mapper")
    images = mapper.create_publisher(Image, "visual_map/keyframes", latched_qos(100))
    infos = mapper.create_publisher(DiagnosticArray, "visual_map/keyframe_info", latched_qos(100))
    for i, kf in enumerate(keyframes(12)):
        kf.id = 100 + i
        header = Header(stamp=ns_to_stamp(kf.stamp_ns), frame_id=kf.frame_id)
        images.publish(rgb_to_image(kf.image, header))
        infos.publish(result_array(header, "dmc_mapper_node", kf.scene_class,
                                   {**keyframe_info(kf), "path_position": kf.path_position}))
    node = harness.start()
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 12)
    values = harness.query(noisy(place_image(7), 1), 99_000_000_000)
    assert values is not None and int(values["keyframe_id"]) == 107
    assert values["window"] == "global"
    assert harness.wait_for(lambda: len(harness.poses) > 0)
    pose = harness.poses[-1]
    assert pose.pose.pose.position.x == pytest.approx(14.0)
    mapper.destroy_node()


def test_bad_image_is_skipped_and_the_node_keeps_working(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path, 6)
    harness = harness_factory(map_path=str(path))
    node = harness.start()
    broken = rgb_to_image(place_image(0), Header(stamp=ns_to_stamp(5), frame_id="camera"))
    broken.data = bytes(broken.data)[:100]  # truncated payload
    harness.camera.publish(broken)
    assert harness.wait_for(lambda: node._stats.get("skipped_bad_image") >= 1)
    values = harness.query(place_image(4), 10_000)
    assert values is not None and int(values["keyframe_id"]) == 5
    statuses: list[dict[str, str]] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        statuses.extend({kv.key: kv.value for kv in s.values} for s in msg.status if s.name == "/localizer_node")

    harness.probe.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    assert harness.wait_for(lambda: any(int(s.get("processed", 0)) >= 1 for s in statuses))
    latest = statuses[-1]
    assert int(latest["skipped_bad_image"]) == 1 and latest["map_keyframes"] == "6"
    assert latest["descriptor"] == "patchnorm-64x32-16-clahe"


def test_parameter_changes_are_validated_and_applied(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path, 10)
    harness = harness_factory(map_path=str(path))
    node = harness.start()
    refused = node.set_parameters([Parameter("velocity_min", value=3.0)])  # above velocity_max
    assert not refused[0].successful and "velocity" in refused[0].reason
    refused = node.set_parameters([Parameter("patchnorm_width", value=60)])  # not a whole number of patches
    assert not refused[0].successful
    assert node.set_parameters([Parameter("patchnorm_width", value=32), Parameter("patchnorm_height", value=16)])[0]
    values = harness.query(place_image(6), 20_000)
    assert values is not None and values["descriptor"] == "patchnorm-32x16-16-clahe"
    assert int(values["keyframe_id"]) == 7
    assert node.set_parameters([Parameter("sequence_length", value=3)])[0].successful
    with node._state_lock:
        assert node._state.localizer.params.sequence_length == 3


def test_cnn_descriptor_through_the_shared_engine(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path, 8)
    harness = harness_factory(map_path=str(path), descriptor="cnn", cnn_backbone="tiny", device="cpu")
    harness.start()
    values = harness.query(place_image(5), 30_000)
    assert values is not None and int(values["keyframe_id"]) == 6
    assert values["descriptor"] == "cnn-tiny-gem3-layer4"


def test_unusable_backbone_is_logged_and_the_node_stays_up(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path, 4)
    # torchvision:<arch> needs a checkpoint file: nothing is downloaded
    harness = harness_factory(map_path=str(path), descriptor="cnn", cnn_backbone="torchvision:resnet18")
    node = harness.start()
    harness.camera.publish(rgb_to_image(place_image(1), Header(stamp=ns_to_stamp(1_000), frame_id="camera")))
    assert harness.wait_for(lambda: node._stats.get("skipped_no_map") >= 1)
    assert node.set_parameters([Parameter("descriptor", value="patchnorm")])[0].successful
    values = harness.query(place_image(2), 2_000)
    assert values is not None and int(values["keyframe_id"]) == 3


def test_config_file_section_matches_the_declared_parameters(repo_root, tmp_path):
    import yaml

    from dmc_mapping.nodes.localizer_node import DEPRECATED, PARAMETERS

    config = yaml.safe_load((repo_root / "config" / "dmc_mapping.yaml").read_text())
    values = config["/**/localizer_node"]["ros__parameters"]
    # publish_tf is left to the node: its default is whether tf2_ros is installed
    # deprecated names are declared (old files keep working) but not shipped
    deprecated = {old.spec.name for old in DEPRECATED}
    shipped = [spec for spec in PARAMETERS if spec.name != "publish_tf" and spec.name not in deprecated]
    assert values == {spec.name: spec.default for spec in shipped}
    values["map_path"] = str(tmp_path / "none.db")
    with RosHarness("config_probe", spin_in_thread=False) as host:
        node = host.add_node(LocalizerNode, values)
        assert node.get_parameter("cnn_layers").value == ["layer4"]


def test_follows_the_real_mapper_in_one_process(tmp_path, harness_factory):
    from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode

    harness = harness_factory(map_source="topics", prior="none")  # one query: the search, not the track
    harness.ros.add_node(DmcMapperNode, {"map_path": str(tmp_path / "live.db"), "strategy": "distance",
                                         "distance_interval": 1.0})  # fmt: skip
    node = harness.start()
    for i in range(10):  # a 2 m step per frame: every frame is a keyframe
        stamp = 1_000_000_000 * (i + 1)
        odom = Odometry()
        odom.header.stamp, odom.header.frame_id = ns_to_stamp(stamp), "odom"
        odom.pose.pose.position.x = 2.0 * i
        odom.pose.pose.orientation.w = 1.0
        harness.odom.publish(odom)
        odom.header.stamp = ns_to_stamp(stamp + 500_000_000)
        odom.pose.pose.position.x = 2.0 * i + 1.0
        harness.odom.publish(odom)
        harness.ros.spin_for(0.01)
        harness.camera.publish(rgb_to_image(place_image(i), Header(stamp=ns_to_stamp(stamp), frame_id="camera")))
        harness.ros.spin_for(0.1)
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes", 0) >= 8)
    with node._state_lock:
        index = node._state.localizer.index
        indexed = dict(zip(index.ids.tolist(), index.positions[:, 0].tolist(), strict=True))
    place = next(i for i in range(10) if 2.0 * i in indexed.values())
    harness.matches.clear()
    values = harness.query(noisy(place_image(place), 3), 99_000_000_000)
    assert values is not None
    assert indexed[int(values["keyframe_id"])] == pytest.approx(2.0 * place)


def test_compressed_transport(tmp_path, harness_factory):
    from sensor_msgs.msg import CompressedImage

    from dmc_mapping.ros.image_conversion import rgb_to_compressed

    path = tmp_path / "map.db"
    make_map(path, 6)
    harness = harness_factory(map_path=str(path), image_transport="compressed")
    compressed = harness.probe.create_publisher(CompressedImage, "camera/image_raw/compressed", SENSOR_QOS)
    harness.start()
    assert harness.wait_for(lambda: compressed.get_subscription_count() > 0)
    header = Header(stamp=ns_to_stamp(42_000), frame_id="camera")
    compressed.publish(rgb_to_compressed(place_image(2), header, fmt="png"))
    assert harness.wait_for(lambda: any(stamp_to_ns(m.header.stamp) == 42_000 for m in harness.matches))
    assert int(result_values(harness.matches[-1])[1]["keyframe_id"]) == 3


def pose_at(harness: Harness, stamp_ns: int) -> PoseWithCovarianceStamped:
    assert harness.wait_for(lambda: any(stamp_to_ns(p.header.stamp) == stamp_ns for p in harness.poses))
    return next(p for p in harness.poses if stamp_to_ns(p.header.stamp) == stamp_ns)


def track(harness: Harness, places: range, first_stamp: int) -> int:
    """Query each place in turn with odometry at its stamp; the last stamp."""
    for step, place in enumerate(places):
        stamp = first_stamp + step * 100_000_000
        values = harness.query(noisy(place_image(place), step), stamp, x=2.0 * place)
        assert values is not None and int(values["keyframe_id"]) == place + 1
    return stamp


def test_the_pose_is_carried_to_the_newest_odometry_and_map_to_odom_corrects_it(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path), window=10.0, pose_stddev_m=1.0, odom_drift=0.1)
    corrections: list[TransformStamped] = []
    harness.probe.create_subscription(TransformStamped, "localizer/map_to_odom", corrections.append, RESULT_QOS)
    node = harness.start()
    stamp = track(harness, range(10, 18), 70_000_000_000)
    assert harness.wait_for(lambda: corrections)  # tracking is confident by now
    # The robot drives 3 m on between the next frame's exposure and its processing.
    query_stamp, now = stamp + 100_000_000, stamp + 600_000_000
    received = node._stats.get("odom_in")
    harness.publish_odometry(query_stamp, 36.0)
    harness.publish_odometry(now, 39.0)
    assert harness.wait_for(lambda: node._stats.get("odom_in") == received + 2)  # before the frame, not after it
    harness.camera.publish(rgb_to_image(noisy(place_image(18), 99), Header(stamp=ns_to_stamp(query_stamp))))
    pose = pose_at(harness, now)  # stamped with the odometry it was carried to, not the image
    assert pose.header.frame_id == "map"
    assert (pose.pose.pose.position.x, pose.pose.pose.position.y) == pytest.approx((39.0, 1.0))
    assert pose.pose.covariance[0] > 1.0  # 3 m of drift adds to the keyframe's 1 m
    assert harness.wait_for(lambda: any(stamp_to_ns(c.header.stamp) == now for c in corrections))
    correction = next(c for c in corrections if stamp_to_ns(c.header.stamp) == now)
    assert (correction.header.frame_id, correction.child_frame_id) == ("map", "odom")
    t = correction.transform.translation
    assert (t.x, t.y, t.z) == pytest.approx((0.0, 1.0, 0.0))  # keyframe 19 at (36, 1) against odometry at (36, 0)


def test_the_covariance_grows_when_the_match_is_ambiguous(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    # a clear match stands ~5 score std devs clear of its runner-up, an unknown place ~1
    harness = harness_factory(map_path=str(path), prior="none", pose_stddev_m=1.0, odom_drift=0.0, min_margin=3.0)
    harness.start()
    clear = harness.query(place_image(5), 1_000_000_000)
    unknown = np.random.default_rng(7).integers(0, 256, size=(48, 64, 3), dtype=np.uint8)  # no place of the map
    ambiguous = harness.query(unknown, 2_000_000_000)
    assert clear is not None and ambiguous is not None
    assert float(ambiguous["margin"]) < float(clear["margin"])
    # the keyframe term, and the matched keyframe's stretch of route (2 m spacing: a uniform error of std 2 / sqrt 12)
    expected = math.hypot(1.0, 2.0 / math.sqrt(12.0))
    assert float(ambiguous["position_stddev_m"]) > float(clear["position_stddev_m"]) == pytest.approx(expected)
    assert pose_at(harness, 2_000_000_000).pose.covariance[0] > pose_at(harness, 1_000_000_000).pose.covariance[0]


def test_initialpose_restarts_tracking_around_the_keyframe_nearest_it(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path), window=6.0)
    node = harness.start()
    track(harness, range(10, 18), 80_000_000_000)
    initial = harness.probe.create_publisher(PoseWithCovarianceStamped, "initialpose", 1)
    assert harness.wait_for(lambda: initial.get_subscription_count() > 0)
    kidnapped = PoseWithCovarianceStamped()
    kidnapped.header.frame_id = "map"
    kidnapped.pose.pose.position.x, kidnapped.pose.pose.position.y = 50.0, 1.0  # keyframe 26 at (50, 1)
    kidnapped.pose.covariance[0] = kidnapped.pose.covariance[7] = 4.0
    initial.publish(kidnapped)
    assert harness.wait_for(lambda: node._stats.get("initial_poses") == 1)
    values = harness.query(noisy(place_image(25), 5), 90_000_000_000, x=300.0)
    assert values is not None and int(values["keyframe_id"]) == 26
    assert values["window"] != "global"  # searched around the given pose at once
    elsewhere = PoseWithCovarianceStamped()
    elsewhere.header.frame_id = "odom"  # not the map frame: refused, counted
    initial.publish(elsewhere)
    assert harness.wait_for(lambda: node._stats.get("initialpose_refused") == 1)


def test_odometry_in_another_frame_is_counted_not_used(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path, 6)
    harness = harness_factory(map_path=str(path), odom_frame="odom")
    node = harness.start()
    harness.publish_odometry(1_000, 0.0, frame_id="gps")
    assert harness.wait_for(lambda: node._stats.get("odom_other_frame") == 1)
    refused = node.set_parameters([Parameter("map_frame", value="odom")])[0]
    assert not refused.successful and "differ" in refused.reason


class FakeBroadcaster:
    """tf2_ros.TransformBroadcaster's interface, recording what the node sends."""

    sent: ClassVar[list[TransformStamped]] = []

    def __init__(self, node) -> None:
        self.pub_tf = node.create_publisher(TransformStamped, "fake_tf", 10)

    def sendTransform(self, transform: TransformStamped) -> None:  # tf2_ros's spelling
        FakeBroadcaster.sent.append(transform)


def test_map_to_odom_goes_on_tf_where_tf2_ros_is_installed(tmp_path, harness_factory, monkeypatch):
    monkeypatch.setitem(sys.modules, "tf2_ros", types.SimpleNamespace(TransformBroadcaster=FakeBroadcaster))
    monkeypatch.setattr(localizer_outputs, "TF2_AVAILABLE", True)
    FakeBroadcaster.sent.clear()
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path), window=10.0, publish_tf=True, transform_tolerance_s=0.5)
    harness.start()
    stamp = track(harness, range(10, 18), 95_000_000_000)
    assert harness.wait_for(lambda: FakeBroadcaster.sent)
    last = FakeBroadcaster.sent[-1]
    assert (last.header.frame_id, last.child_frame_id) == ("map", "odom")
    assert stamp_to_ns(last.header.stamp) == stamp + 500_000_000  # ahead by the tolerance, as amcl stamps it
    # between two frames (a CNN frame takes longer than the tolerance) the newest odometry re-sends it
    later = stamp + 2_000_000_000
    harness.publish_odometry(later, 36.0)
    assert harness.wait_for(lambda: stamp_to_ns(FakeBroadcaster.sent[-1].header.stamp) == later + 500_000_000)
    assert FakeBroadcaster.sent[-1].transform == last.transform
    # odometry that jumps to a new origin makes the correction meaningless: it is forgotten, not re-sent
    for step in range(1, 4):
        harness.publish_odometry(later + step * 100_000_000, 900.0 + step)
    assert harness.wait_for(lambda: harness.node._stats.get("odom_new_origins") == 1)
    sent, received = len(FakeBroadcaster.sent), harness.node._stats.get("odom_in")
    harness.publish_odometry(later + 2_000_000_000, 904.0)
    assert harness.wait_for(lambda: harness.node._stats.get("odom_in") == received + 1)
    assert len(FakeBroadcaster.sent) == sent


def test_the_managed_localizer_follows_its_lifecycle(tmp_path, harness_factory):
    """configure loads the map, inactive frames are dropped (counted), activate localizes, cleanup
    lets the map go, and map_path may change before the next configure, not while configured."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    make_map(tmp_path / "first.db", 8)
    make_map(tmp_path / "second.db", 12)
    harness = harness_factory(map_path=str(tmp_path / "first.db"), map_poll_s=3600.0)  # closed after the test
    node = harness.node = harness.ros.add_node(LocalizerLifecycleNode, harness.parameters)  # unconfigured: no topics

    def call(service_type, name: str, request):
        response = harness.ros.call(service_type, f"/localizer_node/{name}", request, WAIT_S)
        assert response is not None, f"no answer from {name}"
        return response

    def transition(transition_id: int) -> bool:
        return call(ChangeState, "change_state", ChangeState.Request(transition=Transition(id=transition_id))).success

    def state() -> str:
        return call(GetState, "get_state", GetState.Request()).current_state.label

    assert state() == "unconfigured" and not harness.matches_connected()
    assert transition(Transition.TRANSITION_CONFIGURE) and state() == "inactive"
    assert node._stats.snapshot().get("map_keyframes") == 8
    assert harness.wait_for(lambda: harness.camera.get_subscription_count() > 0 and harness.matches_connected())
    harness.camera.publish(rgb_to_image(place_image(2), Header(stamp=ns_to_stamp(1_000), frame_id="camera")))
    assert harness.wait_for(lambda: node._stats.get("skipped_inactive") >= 1)
    assert transition(Transition.TRANSITION_ACTIVATE) and state() == "active"
    values = harness.query(place_image(2), 2_000)
    assert values is not None and int(values["keyframe_id"]) == 3
    refused = node.set_parameters([Parameter("image_topic", value="other/image_raw")])[0]
    assert not refused.successful and "unconfigured" in refused.reason
    assert transition(Transition.TRANSITION_DEACTIVATE) and transition(Transition.TRANSITION_CLEANUP)
    assert node.set_parameters([Parameter("map_path", value=str(tmp_path / "second.db"))])[0].successful
    assert transition(Transition.TRANSITION_CONFIGURE) and transition(Transition.TRANSITION_ACTIVATE)
    assert node._stats.snapshot().get("map_keyframes") == 12
    assert harness.wait_for(lambda: harness.camera.get_subscription_count() > 0)
    values = harness.query(place_image(10), 3_000)
    assert values is not None and int(values["keyframe_id"]) == 11


# --- a map that follows the mapper, refused input, states --------------------------------------


def test_a_map_file_the_mapper_writes_is_followed_through_growth_reset_and_replacement(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path, 12)
    harness = harness_factory(map_path=str(path), map_poll_s=0.1, window=10.0)
    node = harness.start()
    assert node._source == "file" and node._stats.snapshot()["map_keyframes"] == 12
    with VisualMap.open(path, "append") as store:  # the mapper commits six more keyframes
        for kf in keyframes(18)[12:]:
            store.append(kf)
    assert harness.wait_for(lambda: node._stats.snapshot()["map_keyframes"] == 18)
    values = harness.query(place_image(16), 1_000_000_000)
    assert values is not None and int(values["keyframe_id"]) == 17 and values["map_keyframes"] == "18"
    with VisualMap.open(path, "append") as store:  # the mapper's ~/reset
        store.clear()
    assert harness.wait_for(lambda: node._stats.snapshot()["map_keyframes"] == 0)
    assert node._stats.health().message.startswith("waiting for a map")
    with VisualMap.open(path, "append") as store:
        for kf in keyframes(11):
            store.append(kf)
    assert harness.wait_for(lambda: node._stats.snapshot()["map_keyframes"] == 11)
    make_map(tmp_path / "other.db", 20)
    os.replace(tmp_path / "other.db", path)  # a new map file at the same path
    assert harness.wait_for(lambda: node._stats.snapshot()["map_keyframes"] == 20)


class FakeMapper:
    """The mapper's map topics, published from a node of the test's own."""

    def __init__(self, harness: Harness) -> None:
        self.node = harness.ros.add_node(Node, node_name="fake_mapper")
        self.images = self.node.create_publisher(Image, "visual_map/keyframes", latched_qos(100))
        self.infos = self.node.create_publisher(DiagnosticArray, "visual_map/keyframe_info", latched_qos(100))
        self.path = self.node.create_publisher(PathMsg, "visual_map/path", latched_qos(1))

    def announce(self, kf: Keyframe, **overrides: object) -> None:
        header = Header(stamp=ns_to_stamp(kf.stamp_ns), frame_id=kf.frame_id)
        self.images.publish(rgb_to_image(kf.image, header))
        self.infos.publish(result_array(header, "dmc_mapper_node", kf.scene_class, {**keyframe_info(kf), **overrides}))

    def publish_path(self, announced: list[Keyframe]) -> None:
        self.path.publish(PathMsg(poses=[PoseStamped(header=Header(stamp=ns_to_stamp(kf.stamp_ns)))
                                         for kf in announced]))  # fmt: skip


def test_map_source_topics_drops_the_map_when_the_mapper_is_reset(harness_factory):
    harness = harness_factory(map_source="topics", window=0.0)
    mapper = FakeMapper(harness)
    first = keyframes(12)
    for i, kf in enumerate(first):
        kf.id = 100 + i
        mapper.announce(kf)
    mapper.publish_path(first)
    node = harness.start()
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 12)
    mapper.publish_path([])  # the mapper's ~/reset publishes an empty path
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 0)
    assert node._stats.get("map_resets") == 1
    again = keyframes(14)[11:]
    for i, kf in enumerate(again):
        kf.id = 200 + i  # ids are never reused
        mapper.announce(kf)
    mapper.publish_path(again)
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 3)
    values = harness.query(place_image(12), 5_000_000_000)
    assert values is not None and int(values["keyframe_id"]) == 201


def test_live_keyframes_with_absurd_or_non_finite_poses_are_refused_and_counted(harness_factory):
    harness = harness_factory(map_source="topics")
    mapper = FakeMapper(harness)
    good = keyframes(12)
    for i, kf in enumerate(good):
        kf.id = 100 + i
        mapper.announce(kf)
    bad = keyframes(15)[12:]
    for kf, (key, value) in zip(bad, (("path_position", 1e308), ("x", math.nan), ("qz", "oops")), strict=True):
        kf.id = 300 + bad.index(kf)
        mapper.announce(kf, **{key: value})
    node = harness.start()
    assert harness.wait_for(lambda: node._stats.get("keyframes_refused") == 3)
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 12)
    for step, place in enumerate(range(3, 9)):  # tracking goes on: the refused keyframes never reached the filter
        values = harness.query(noisy(place_image(place), step), 7_000_000_000 + step * 100_000_000, x=2.0 * place)
        assert values is not None and int(values["keyframe_id"]) == 100 + place
    assert node._stats.get("skipped_localize_error") == 0


def test_initialpose_with_a_non_finite_covariance_or_off_the_map_is_refused(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)  # keyframes 2 m apart along y = 1, x 0..58
    harness = harness_factory(map_path=str(path))
    node = harness.start()
    initial = harness.probe.create_publisher(PoseWithCovarianceStamped, "initialpose", 1)
    assert harness.wait_for(lambda: initial.get_subscription_count() > 0)

    def send(x: float, variance: float) -> None:
        pose = PoseWithCovarianceStamped()
        pose.header.frame_id = "map"
        pose.pose.pose.position.x, pose.pose.pose.position.y = x, 1.0
        pose.pose.pose.orientation.w = 1.0
        pose.pose.covariance[0] = pose.pose.covariance[7] = variance
        initial.publish(pose)

    send(20.0, math.nan)
    assert harness.wait_for(lambda: node._stats.get("initialpose_refused") == 1)
    send(220.0, 4.0)  # 162 m past the map's end, with a 2 m sigma
    assert harness.wait_for(lambda: node._stats.get("initialpose_refused") == 2)
    send(63.0, 4.0)  # 5 m past the last keyframe: within its 2 m sigma plus the 2 m spacing? no
    assert harness.wait_for(lambda: node._stats.get("initialpose_refused") == 3)
    send(61.0, 4.0)  # 3 m from the last keyframe: within 2 + 2 m
    assert harness.wait_for(lambda: node._stats.get("initial_poses") == 1)


def test_diagnostics_say_the_node_waits_for_a_map_then_that_the_map_is_too_small(tmp_path, harness_factory):
    path = tmp_path / "later.db"
    harness = harness_factory(map_path=str(path), map_source="file", map_poll_s=0.1)
    node = harness.start()
    health = node._stats.health()
    assert health.level == WARN_LEVEL and health.message.startswith(f"waiting for a map: map {path} does not exist yet")
    make_map(path, 2)
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 2)
    health = node._stats.health()
    assert health.level == WARN_LEVEL and "map too small for a confident match: 2 keyframes, 10 needed" in health.message
    make_map(tmp_path / "bigger.db", 30)
    os.replace(tmp_path / "bigger.db", path)
    assert harness.wait_for(lambda: node._stats.snapshot().get("map_keyframes") == 30)
    assert "within the search window" in node._stats.health().message  # 30 keyframes, window 100: all global


def test_the_deprecated_parameter_names_still_work(tmp_path, harness_factory):
    harness = harness_factory(follow_live_map=True, map_retry_s=0.2)
    node = harness.start()
    assert node._source == "topics" and node._poll_s() == pytest.approx(0.2)
    assert not node.set_parameters([Parameter("map_source", value="file")])[0].successful  # read-only


def test_a_frame_waits_for_odometry_past_its_stamp_and_is_carried_to_it(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path), window=10.0, odom_wait_s=5.0)
    node = harness.start()
    stamp = track(harness, range(10, 16), 40_000_000_000)
    query_stamp = stamp + 100_000_000
    harness.publish_odometry(query_stamp - 50_000_000, 31.0)  # the odometry the node holds is older than the frame
    frames = node._stats.get("frames_in")
    harness.camera.publish(rgb_to_image(noisy(place_image(16), 9), Header(stamp=ns_to_stamp(query_stamp))))
    assert harness.wait_for(lambda: node._stats.get("frames_in") == frames + 1)
    carried = node._stats.get("pose_carried")
    harness.publish_odometry(query_stamp + 30_000_000, 32.3)  # arrives while the frame waits
    pose = pose_at(harness, query_stamp + 30_000_000)  # carried to it
    assert pose.pose.pose.position.x == pytest.approx(32.3 + 0.0, abs=2.1)
    assert node._stats.get("pose_carried") == carried + 1
    values = next(result_values(m)[1] for m in harness.matches if stamp_to_ns(m.header.stamp) == query_stamp)
    assert values["carried"] == "true" and float(values["odom_wait_ms"]) > 0.0


def test_a_pose_the_odometry_cannot_carry_is_counted_with_the_reason(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path), window=10.0, odom_wait_s=0.05)
    node = harness.start()
    stamp = track(harness, range(10, 14), 50_000_000_000)
    before = node._stats.get("pose_not_carried_odometry_late")  # a loaded machine may have delayed one already
    late = stamp + 100_000_000  # no odometry comes at or past it: held from the last sample
    harness.camera.publish(rgb_to_image(noisy(place_image(14), 9), Header(stamp=ns_to_stamp(late))))
    # the match comes after the count: wait for the match itself, never for the counter alone
    assert harness.wait_for(lambda: any(stamp_to_ns(m.header.stamp) == late for m in harness.matches))
    values = next(result_values(m)[1] for m in harness.matches if stamp_to_ns(m.header.stamp) == late)
    assert values["carried"] == "false" and values["not_carried"] == "odometry_late"
    assert node._stats.get("pose_not_carried_odometry_late") >= before + 1


def test_the_pose_covariance_marks_what_the_pose_does_not_estimate(tmp_path, harness_factory):
    path = tmp_path / "map.db"
    make_map(path)
    harness = harness_factory(map_path=str(path))
    harness.start()
    values = harness.query(place_image(5), 1_000_000_000)
    assert values is not None and values["confident"] == "false"  # one frame: the belief is still wide
    covariance = pose_at(harness, 1_000_000_000).pose.covariance  # row-major 6x6: x y z roll pitch yaw
    assert covariance[0] == covariance[7] > 0.0 and covariance[1] == covariance[6] == 0.0  # unconfident: a circle
    assert covariance[14] == covariance[21] == covariance[28] == localizer_outputs.UNKNOWN_VARIANCE
    assert covariance[35] == localizer_outputs.ORIENTATION_VARIANCE  # the keyframe's recorded heading
    assert sum(1 for value in covariance if value) == 6
