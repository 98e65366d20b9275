"""The rclpy glue on a real node: parameters, statistics, the latest-only worker, image input."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from dmc_mapping.core.sampling import SamplerParams, Strategy
from dmc_mapping.ros.diagnostics import Health, NodeStatistics, parse_float, result_array, result_values
from dmc_mapping.ros.frame_worker import LatestFrameWorker
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import ImageConversionError, rgb_to_compressed, rgb_to_image
from dmc_mapping.ros.image_input import DecodedFrames, create_image_subscription, image_topic_for
from dmc_mapping.ros.odometry_input import OdometryTracker
from dmc_mapping.ros.parameters import DataclassParameters, ParameterSet, ParamSpec, StartUpParameters
from dmc_mapping.ros.qos import RESULT_QOS

pytestmark = pytest.mark.ros

#: a bound on a hang, never an assertion about speed
SPIN_S = 10.0


@pytest.fixture
def ros() -> Iterator[RosHarness]:
    """A private context whose executor spins only inside ``spin_until``: the glue runs on a real node,
    and nothing is delivered to it behind the test's back."""
    with RosHarness("glue_test", spin_in_thread=False) as harness:
        yield harness


@pytest.fixture
def node(ros: RosHarness) -> Node:
    return ros.node


SPECS = [
    ParamSpec("threshold", 0.5, "a threshold", min=0.0, max=1.0),
    ParamSpec("count", 3, "a count", min=1, max=10),
    ParamSpec("mode", "fast", "a mode", choices=("fast", "slow")),
    ParamSpec("names", [], "a list"),
    ParamSpec("low", 0.1, "must stay below high"),
    ParamSpec("high", 0.9, "must stay above low"),
]


def _low_below_high(values) -> str | None:
    return None if values["low"] < values["high"] else "low must be below high"


def test_parameters_declared_with_ranges_and_choices(node: Node) -> None:
    params = ParameterSet(node, SPECS, validate=_low_below_high)
    assert params["threshold"] == 0.5 and params["names"] == []
    descriptor = node.describe_parameter("threshold")
    assert descriptor.floating_point_range[0].to_value == 1.0
    assert "fast, slow" in node.describe_parameter("mode").additional_constraints


def test_parameter_change_applies_and_invalid_values_are_refused(node: Node) -> None:
    applied: list[dict] = []
    params = ParameterSet(node, SPECS, on_change=applied.append, validate=_low_below_high)
    assert node.set_parameters([Parameter("threshold", value=0.25)])[0].successful
    assert params["threshold"] == 0.25 and applied == [{"threshold": 0.25}]
    refused = [
        Parameter("threshold", value=1.5),
        Parameter("mode", value="warp"),
        Parameter("count", value=0),
        Parameter("low", value=0.95),
    ]
    for parameter in refused:
        result = node.set_parameters([parameter])[0]
        assert not result.successful, parameter.name
        assert result.reason
    assert params["mode"] == "fast" and params["low"] == 0.1 and len(applied) == 1


def test_invalid_initial_parameters_fail_construction_with_reason(ros: RosHarness) -> None:
    node = ros.add_node(Node, {"mode": "warp"}, node_name="bad")
    with pytest.raises(ValueError, match="mode must be one of fast, slow"):
        ParameterSet(node, SPECS)


def test_dataclass_parameters_are_the_fields_declarations(node: Node) -> None:
    sampler = DataclassParameters(SamplerParams, prefix="sampler_", names={"b_mem": "bias"},
                                  fields=("strategy", "b_mem", "distance_interval"),
                                  overrides={"strategy": {"choices": ("dmc", "distance")}})  # fmt: skip
    specs = {spec.name: spec for spec in sampler.specs()}
    assert list(specs) == ["sampler_strategy", "bias", "sampler_distance_interval"] == sorted(
        sampler.parameter_names, key=list(specs).index
    )
    assert specs["sampler_strategy"].default == "dmc" and type(specs["sampler_strategy"].default) is str
    assert specs["sampler_strategy"].choices == ("dmc", "distance")  # the node's narrower choice
    assert (specs["bias"].default, specs["bias"].min, specs["bias"].max) == (-0.5, -1.0, 1.0)
    params = ParameterSet(node, sampler.specs(), validate=_refusal_of(sampler))
    assert node.describe_parameter("bias").floating_point_range[0].from_value == -1.0
    assert "greater than 0.0" in node.describe_parameter("sampler_distance_interval").additional_constraints
    refused = node.set_parameters([Parameter("sampler_distance_interval", value=0.0)])[0]
    assert not refused.successful and "sampler_distance_interval must be > 0.0" in refused.reason
    assert node.set_parameters([Parameter("sampler_strategy", value="distance")])[0].successful
    built = sampler.build(params.values)
    assert built == SamplerParams(strategy=Strategy.DISTANCE) and built.strategy is Strategy.DISTANCE
    with pytest.raises(ValueError, match=r"bias: 2\.0 must lie in"):  # the node's name for the field
        sampler.build({**params.values, "bias": 2.0})
    with pytest.raises(TypeError, match="no param\\(\\) field speed"):
        DataclassParameters(SamplerParams, fields=("speed",))


def _refusal_of(parameters: DataclassParameters):
    def refusal(values) -> str | None:
        try:
            parameters.build(values)
        except ValueError as error:
            return str(error)
        return None

    return refusal


def test_result_array_round_trip_keeps_float_precision() -> None:
    array = result_array(Header(frame_id="cam"), "scene", "roundabout", {"score": 0.1 + 0.2, "n": 3, "ok": True})
    message, values = result_values(array)
    assert message == "roundabout" and values["n"] == "3" and values["ok"] == "true"
    assert parse_float(values, "score") == 0.1 + 0.2
    assert parse_float(values, "missing") is None
    assert parse_float({"x": "nan"}, "x") is None
    with pytest.raises(ValueError):
        result_values(DiagnosticArray())


def test_statistics_are_published_on_diagnostics(ros: RosHarness) -> None:
    node = ros.node
    stats = NodeStatistics(node, period_s=0.1)
    stats.count("processed", 4)
    stats.record_latency(0.02)
    received: list[DiagnosticArray] = []
    node.create_subscription(DiagnosticArray, "/diagnostics", received.append, 10)
    assert ros.spin_until(lambda: bool(received), SPIN_S)
    _, values = result_values(received[0])
    assert values["processed"] == "4"
    assert received[0].status[0].name == "/glue_test"


def _wait_for(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_latest_only_worker_drops_waiting_frames_and_survives_errors(node: Node) -> None:
    stats = NodeStatistics(node)
    started, release = threading.Event(), threading.Event()
    seen: list[int] = []

    def process(item: int) -> None:
        if item == 0:
            started.set()
            release.wait(5)
        if item == 2:
            raise RuntimeError("bad frame")
        seen.append(item)

    worker = LatestFrameWorker(process, stats, "test-worker")
    worker.submit(0)
    assert started.wait(5)
    for item in (1, 2, 3):  # 1 and 2 are replaced while 0 is being processed
        worker.submit(item)
    release.set()
    assert _wait_for(lambda: seen == [0, 3] and worker.idle())
    worker.submit(2)  # raises inside the worker
    assert _wait_for(lambda: stats.get("errors") == 1 and worker.idle())
    worker.submit(5)
    assert _wait_for(lambda: seen == [0, 3, 5])
    worker.stop()
    assert stats.get("dropped_by_queue") == 2


@pytest.mark.parametrize("transport", ["raw", "compressed"])
def test_image_subscription_converts_and_counts_bad_frames(ros: RosHarness, transport: str) -> None:
    node = ros.node
    stats = NodeStatistics(node)
    frames: list[tuple[Header, np.ndarray]] = []
    create_image_subscription(node, "/cam", transport, lambda h, rgb: frames.append((h, rgb)), stats)
    topic = image_topic_for("/cam", transport)
    rgb = np.full((8, 8, 3), (10, 200, 30), np.uint8)
    if transport == "raw":
        good = rgb_to_image(rgb, Header(frame_id="cam"))
        bad = Image(height=8, width=8, encoding="rgb8", step=24, data=bytes(5))
        publisher = node.create_publisher(Image, topic, RESULT_QOS)
    else:
        from sensor_msgs.msg import CompressedImage

        good = rgb_to_compressed(rgb, Header(frame_id="cam"), fmt="png")
        bad = CompressedImage(format="jpeg", data=b"garbage")
        publisher = node.create_publisher(CompressedImage, topic, RESULT_QOS)
    assert ros.spin_until(lambda: publisher.get_subscription_count() > 0, SPIN_S)
    publisher.publish(bad)
    publisher.publish(good)
    assert ros.spin_until(lambda: bool(frames), SPIN_S)
    header, received = frames[0]
    assert header.frame_id == "cam"
    np.testing.assert_array_equal(received, rgb)
    assert stats.get("skipped_bad_image") == 1 and stats.get("frames_in") == 2


def test_compressed_frames_are_decoded_once_per_process_and_shared_read_only() -> None:
    from sensor_msgs.msg import CompressedImage

    from dmc_mapping.ros.conversions import ns_to_stamp

    frames = DecodedFrames(size=2)
    rgb = np.full((8, 8, 3), (10, 200, 30), np.uint8)
    first = rgb_to_compressed(rgb, Header(frame_id="cam", stamp=ns_to_stamp(1_000)), fmt="png")
    # a second node's copy of the message (each subscription deserialises its own)
    again = CompressedImage(header=first.header, format=first.format, data=bytes(first.data))
    decoded = frames.to_rgb(first)
    assert frames.to_rgb(again) is decoded and (frames.decoded, frames.shared) == (1, 1)
    np.testing.assert_array_equal(decoded, rgb)
    with pytest.raises(ValueError, match="read-only"):
        decoded[0, 0, 0] = 0
    # same stamp and camera, other pixels (a second replay): decoded on its own, never mixed up
    other = rgb_to_compressed(rgb // 2, Header(frame_id="cam", stamp=ns_to_stamp(1_000)), fmt="png")
    np.testing.assert_array_equal(frames.to_rgb(other), rgb // 2)
    # a failed decode is not cached: every node that receives it counts its own skip
    bad = CompressedImage(header=first.header, format="jpeg", data=b"garbage")
    for _ in range(2):
        with pytest.raises(ImageConversionError):
            frames.to_rgb(bad)
    assert frames.decoded == 2
    # raw images are converted each time, into arrays the caller owns
    raw = rgb_to_image(rgb, Header(frame_id="cam"))
    assert frames.to_rgb(raw) is not frames.to_rgb(raw) and frames.to_rgb(raw).flags.writeable


def test_unknown_transport_is_refused() -> None:
    with pytest.raises(ValueError, match="image_transport"):
        image_topic_for("/cam", "theora")


def _odometry(stamp_ns: int, x: float):
    from nav_msgs.msg import Odometry

    from dmc_mapping.ros.conversions import ns_to_stamp

    msg = Odometry()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.pose.pose.position.x = x
    msg.pose.pose.orientation.w = 1.0
    return msg


def _tracker_on_a_line(node: Node) -> tuple[OdometryTracker, NodeStatistics, list[int]]:
    """A tracker (time jumps at 2 s) fed 5 s of odometry along x, 1 m/s from 100 s; its restarts."""
    stats = NodeStatistics(node)
    restarts: list[int] = []
    tracker = OdometryTracker(stats, lambda: 2.0, on_restart=lambda: restarts.append(1))
    for i in range(5):
        tracker.on_odometry(_odometry((100 + i) * 1_000_000_000, float(i)))
    return tracker, stats, restarts


def test_odometry_tracker_gates_by_distance_counts_skips_and_restarts(node: Node) -> None:
    tracker, stats, restarts = _tracker_on_a_line(node)
    second = 1_000_000_000
    tracker.on_odometry(_odometry(104 * second + 1, float("nan")))
    assert stats.get("odom_skipped_non_finite") == 1
    assert tracker.path_position_at(int(101.5 * second)) == pytest.approx(1.5)

    assert tracker.admit(100 * second, 1.5) == (True, 0.0)
    tracker.mark_processed(0.0)
    assert tracker.admit(101 * second, 1.5) == (False, 1.0)
    assert tracker.admit(102 * second, 1.5) == (True, 2.0)
    assert tracker.admit(50 * second, 1.5) == (True, None)  # no pose: processed, counted
    assert stats.get("skipped_distance") == 1 and stats.get("no_pose") == 1

    tracker.on_odometry(_odometry(10 * second, 0.0))  # one stale sample: held, not a restart yet
    assert restarts == [] and tracker.path_position_at(103 * second) == pytest.approx(3.0)
    tracker.on_odometry(_odometry(11 * second, 1.0))
    tracker.on_odometry(_odometry(12 * second, 2.0))  # three in a row: a bag started again
    assert restarts == [1] and stats.get("time_resets") == 1
    assert tracker.path_position_at(100 * second) is None
    assert tracker.path_position_at(11 * second) == pytest.approx(1.0)  # the held samples are kept
    assert tracker.admit(10 * second, 1.5) == (True, 0.0)  # the gate forgot the last processed frame


def test_odometry_that_jumps_to_a_new_origin_is_not_composed_across_the_jump(node: Node) -> None:
    tracker, stats, restarts = _tracker_on_a_line(node)
    second = 1_000_000_000
    then, newest, travelled = tracker.motion_at(101 * second, 0.0).composable
    assert (then.position[0], newest.position[0], travelled) == pytest.approx((1.0, 4.0, 3.0))
    # its publisher reset to a new origin 500 m away: three agreeing samples confirm the jump
    for i in range(5, 8):
        tracker.on_odometry(_odometry(100 * second + i * second, 500.0 + i))
    assert restarts == [1] and stats.get("odom_new_origins") == 1
    assert tracker.motion_at(101 * second, 0.0).composable is None  # a pose before the jump, one after: other frames
    then, newest, _ = tracker.motion_at(107 * second, 0.0).composable
    assert then.position[0] == newest.position[0] == pytest.approx(507.0)


def test_run_node_turns_a_refused_start_up_into_one_line_and_status_1(capsys: pytest.CaptureFixture[str]) -> None:
    from dmc_mapping.ros.node_main import run_node

    def refuse() -> Node:
        raise ValueError("threshold must be >= 0")

    assert run_node(refuse, "some_node", args=[]) == 1
    assert capsys.readouterr().err.strip() == "some_node: cannot start: threshold must be >= 0"
    assert not rclpy.ok()  # rclpy was shut down again


def test_frames_lost_before_the_node_are_counted_from_the_publishers_sequence(ros: RosHarness) -> None:
    """One reliable publisher: every frame arrives and none is counted lost; a gap in its sequence
    numbers (what a lost sample leaves) is counted exactly, whatever the stamps say."""
    from dmc_mapping.ros.image_input import ImageInput

    node = ros.node
    stats = NodeStatistics(node)
    frames: list[Header] = []
    image_input = ImageInput(node, "/seq_cam", "raw", lambda h, rgb: frames.append(h), stats)
    publisher = node.create_publisher(Image, "/seq_cam", RESULT_QOS)
    assert ros.spin_until(lambda: publisher.get_subscription_count() > 0, SPIN_S)
    assert ros.spin_until(lambda: image_input._subscriptions["raw"].publishers == 1, SPIN_S)
    rgb = np.zeros((4, 4, 3), np.uint8)
    for i in range(20):
        publisher.publish(rgb_to_image(rgb, Header(frame_id="cam", stamp=Time(sec=i * 7 % 5))))  # stamps of no use
    assert ros.spin_until(lambda: len(frames) == 20, SPIN_S)
    assert stats.get("lost_in_transport") == 0
    header = Header(frame_id="cam")
    image_input._on_message("raw", rgb_to_image(rgb, header), {"publication_sequence_number": 24})
    assert stats.get("lost_in_transport") == 3  # 21, 22 and 23 never came


def test_health_levels_say_what_the_node_lacks(node: Node) -> None:
    """STALE before any frame, errors are ERROR, OK "working" only when all is well."""
    from dmc_mapping.ros.diagnostics import ERROR, OK, STALE, WARN, transport_health

    stats = NodeStatistics(node, rules=(transport_health,))
    assert stats.health().level == STALE
    stats.count("frames_in")
    assert stats.health() == Health(OK, "working")
    stats.count("errors")
    assert stats.health().level == ERROR
    stats.publish()  # a new period: the error is in the past
    stats.count("frames_in", 10)
    assert stats.health().level == OK
    stats.count("dropped_by_queue", 7)  # a network slower than the camera: expected, said at OK
    assert stats.health() == Health(OK, "processing 3 of 10 frames (latest-only queue: the newest frame while the "
                                        "network is busy)")  # fmt: skip
    stats.count("skipped_bad_image")
    health = stats.health()
    assert health.level == WARN and health.message.startswith("1 bad images skipped; processing 3 of 10 frames")


def test_states_say_what_is_going_on_with_their_level(node: Node) -> None:
    """A note replaces "working" at OK, a worse finding leads the message, a lifecycle state stands alone."""
    from dmc_mapping.ros.diagnostics import (
        CONTEXT_OFF,
        INACTIVE,
        OK,
        PAUSED,
        STALE,
        UNCONFIGURED,
        WARN,
        map_too_small,
        transport_health,
        waiting_for_map,
    )

    stats = NodeStatistics(node, rules=(transport_health,))
    stats.count("frames_in")
    stats.set_state("context", CONTEXT_OFF)
    assert stats.health() == Health(OK, "context off: no scene classes configured")
    stats.set_state("pause", PAUSED)
    assert stats.health().level == OK and stats.health().message == f"{CONTEXT_OFF.message}; {PAUSED.message}"
    stats.set_state("map", map_too_small(2, 201, "a window of 100 keyframes each side"))
    health = stats.health()
    assert health.level == WARN and health.message.startswith("map too small for a window of 100 keyframes each side: "
                                                              "2 keyframes, 201 needed; context off")  # fmt: skip
    stats.set_state("lifecycle", INACTIVE)
    assert stats.health() == INACTIVE  # requested: nothing else is said
    stats.set_state("lifecycle", UNCONFIGURED)
    assert stats.health().message == "unconfigured (lifecycle): waiting for configure"
    for key in ("lifecycle", "map", "pause", "context"):
        stats.set_state(key, None)
    assert stats.health() == Health(OK, "working")
    stats.set_state("map", waiting_for_map("maps/visual_map.db", "no such file"))
    assert stats.health() == Health(WARN, "waiting for a map: maps/visual_map.db (no such file)")
    fresh = NodeStatistics(node, rules=(transport_health,))
    fresh.set_state("context", CONTEXT_OFF)
    assert fresh.health().level == STALE and fresh.health().message == f"no camera frame received yet; {CONTEXT_OFF.message}"


def test_rules_between_parameters_are_refused_with_the_reason_and_described(node: Node) -> None:
    from dmc_mapping.core.parameters import Rule

    rule = Rule("low < high", ("low", "high"), lambda low, high: low < high)
    params = ParameterSet(node, SPECS, rules=(rule,))
    assert node.describe_parameter("low").additional_constraints == "low < high"
    assert "low < high" in node.describe_parameter("high").additional_constraints
    refused = node.set_parameters([Parameter("low", value=0.95)])[0]
    assert not refused.successful and refused.reason == "low < high (got low 0.95, high 0.9)"
    assert node.set_parameters_atomically([Parameter("low", value=0.95), Parameter("high", value=1.5)]).successful
    assert (params["low"], params["high"]) == (0.95, 1.5)
    with pytest.raises(TypeError, match="does not declare: speed"):
        ParameterSet(node, SPECS[:1], rules=(Rule("speed > 0", ("speed",), lambda speed: speed > 0),))


def test_a_dataclass_rule_speaks_the_node_names_of_its_fields(node: Node) -> None:
    from dmc_mapping.core.place_descriptors import PatchNormParams

    patchnorm = DataclassParameters(PatchNormParams, prefix="patchnorm_")
    assert [rule.names for rule in patchnorm.rules] == [("patchnorm_width", "patchnorm_height", "patchnorm_patch")]
    ParameterSet(node, patchnorm.specs(), validate=_refusal_of(patchnorm))
    assert node.describe_parameter("patchnorm_patch").additional_constraints == (
        "patchnorm_patch divides patchnorm_width and patchnorm_height (the thumbnail is a whole number of patches)"
    )
    refused = node.set_parameters([Parameter("patchnorm_width", value=60)])[0]
    assert not refused.successful
    assert refused.reason.endswith("(got patchnorm_width 60, patchnorm_height 32, patchnorm_patch 8)")


def test_overrides_a_node_does_not_declare_are_named(ros: RosHarness) -> None:
    from dmc_mapping.ros.parameters import unknown_overrides

    node = ros.add_node(Node, {"threshold": 0.25, "no_such_param": 3, "thresold": 0.3}, node_name="typo")
    ParameterSet(node, SPECS)
    assert unknown_overrides(node) == ["no_such_param", "thresold"]
    assert node.get_parameter("threshold").value == 0.25


def test_start_up_parameters_are_writable_only_for_a_managed_node_and_refused_while_it_runs() -> None:
    specs = (ParamSpec("image_topic", "camera/image_raw", "t", read_only=True), ParamSpec("rate", 1.0, "r"))
    start_up = StartUpParameters(specs)
    assert start_up.names == ("image_topic",)
    assert start_up.specs(managed=False) == specs
    assert [spec.read_only for spec in start_up.specs(managed=True)] == [False, False]
    current = {"image_topic": "camera/image_raw", "rate": 1.0}
    assert start_up.refusal({**current, "rate": 2.0}, current) is None
    reason = start_up.refusal({**current, "image_topic": "other"}, current)
    assert reason is not None and reason.startswith("image_topic can change only while the node is unconfigured")


def test_the_reliability_gauge_follows_a_best_effort_camera_whatever_the_transport(ros: RosHarness) -> None:
    """Most camera drivers publish sensor-data QoS: the subscription turns best effort, and says so."""
    from rclpy.qos import qos_profile_sensor_data

    from dmc_mapping.ros.image_input import ImageInput

    node = ros.node
    stats = NodeStatistics(node)
    frames: list[Header] = []
    ImageInput(node, "/best_effort_cam", "raw", lambda header, rgb: frames.append(header), stats)
    assert stats.snapshot()["image_reliability"] == "reliable"  # while no publisher is found
    publisher = node.create_publisher(Image, "/best_effort_cam", qos_profile_sensor_data)
    assert ros.spin_until(lambda: stats.snapshot()["image_reliability"] == "best effort", SPIN_S)
    assert ros.spin_until(lambda: publisher.get_subscription_count() == 1, SPIN_S)
    rgb = np.zeros((4, 4, 3), np.uint8)
    assert ros.spin_until(lambda: publisher.publish(rgb_to_image(rgb, Header(frame_id="cam"))) or frames, SPIN_S)
