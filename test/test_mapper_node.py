"""dmc_mapper_node over real DDS: the keyframes it publishes and stores are the ones Algorithm 1
takes for the inputs the test plays, in-process and as its own console-script process."""

from __future__ import annotations

import copy
import math
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from helpers_mapper import (
    WAIT_S,
    Received,
    RoutePlayer,
    accepted,
    assert_matches,
    expected_decisions,
    make_route,
    malformed_image,
    memorability_msg,
    observation,
    odometry_for,
    odometry_msg,
    odometry_samples,
    per_frame,
)
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from std_srvs.srv import SetBool

from dmc_mapping.core.map_views import class_colour
from dmc_mapping.core.sampling import KeyframeSampler, Reason, SamplerParams, Strategy
from dmc_mapping.core.trajectory import PoseSample, Trajectory, stamp_to_ns
from dmc_mapping.core.visual_map import Keyframe, MapStoreError, VisualMap
from dmc_mapping.nodes.dmc_mapper_node import PARAMETERS, SAMPLER, DmcMapperNode
from dmc_mapping.ros.diagnostics import WARN
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import image_to_rgb

pytestmark = pytest.mark.ros

MS = 1_000_000
IDENTITY = (0.0, 0.0, 0.0, 1.0)
#: Thresholds under which the test route exercises every branch of Algorithm 1.
DMC_PARAMS = SamplerParams(threshold_s=0.45, threshold_mem=0.75, dist_min=2.0, dist_max=6.0)


def mapper_parameters(map_path: Path, params: SamplerParams = DMC_PARAMS, **extra: object) -> dict[str, object]:
    return {
        "map_path": str(map_path),
        "strategy": str(params.strategy),
        "undefined_policy": str(params.undefined_policy),
        "b_mem": params.b_mem,
        "threshold_s": params.threshold_s,
        "threshold_mem": params.threshold_mem,
        "dist_min": params.dist_min,
        "dist_max": params.dist_max,
        "distance_interval": params.distance_interval,
        **extra,
    }


@pytest.fixture
def ros() -> Iterator[RosHarness]:
    """A private context for the player (and any node a test hosts beside it), closed after the test;
    the player spins it while it waits."""
    with RosHarness("route_player", spin_in_thread=False) as harness:
        yield harness


class InProcess:
    """The mapper and the player in this process, on one RosHarness."""

    def __init__(self, ros: RosHarness, map_path: Path, params: SamplerParams = DMC_PARAMS, **extra: object) -> None:
        self.ros = ros
        self.map_path = map_path
        self.mapper = ros.add_node(DmcMapperNode, mapper_parameters(map_path, params, **extra))
        self.player = RoutePlayer(ros, transport=str(extra.get("image_transport", "raw")))
        self.player.wait_connected()

    def call(self, service_type: Any, name: str, request: Any) -> Any:
        return self.player.call(service_type, f"/dmc_mapper_node/{name}", request)

    def trigger(self, name: str) -> tuple[bool, str]:
        """A Trigger service of the mapper: (success, message)."""
        return self.ros.trigger(f"/dmc_mapper_node/{name}", timeout_s=WAIT_S)

    def set_parameters(self, **values: object):
        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return self.call(SetParameters, "set_parameters", request).results

    def play(self, route: list, odometry: list | None = None) -> list[dict[str, str]]:
        """Play a stretch of a route with its share of ``odometry`` (default: the stretch's own)."""
        samples = odometry_samples(route) if odometry is None else odometry_for(route, odometry)
        return self.player.play(route, samples)

    def close(self) -> None:
        self.ros.close()


@pytest.fixture
def in_process(tmp_path):
    """Each call: a mapper on a RosHarness of its own, with its player connected."""
    made: list[RosHarness] = []

    def start(params: SamplerParams = DMC_PARAMS, map_name: str = "map.db", **extra: object) -> InProcess:
        made.append(RosHarness("route_player", spin_in_thread=False))
        return InProcess(made[-1], tmp_path / map_name, params, **extra)

    yield start
    for harness in made:
        harness.close()


def stored(map_path: Path) -> list:
    with VisualMap.open(map_path, "read") as store:
        return list(store)


def test_route_exercises_every_branch() -> None:
    """Guard for the tests below: the route really reaches each reason under DMC_PARAMS."""
    reasons = {d.reason for d in expected_decisions(make_route(40), DMC_PARAMS)}
    assert reasons == set(Reason)


def test_keyframes_are_the_ones_algorithm_1_accepts(in_process, tmp_path) -> None:
    run = in_process()
    route = make_route(40)
    want = expected_decisions(route, DMC_PARAMS)

    got = run.play(route)

    assert_matches(route, got, want)
    accepted_frames = [route[i] for i in accepted(want)]
    received = run.player.received
    run.player.spin_until(
        lambda: len(received.keyframes) == len(received.keyframe_info) == len(accepted_frames),
        "every keyframe and keyframe_info message",
    )
    assert [stamp_to_ns(kf.header.stamp) for kf in received.keyframes] == [
        f.stamp_ns for f in accepted_frames
    ]
    for message, frame in zip(received.keyframes, accepted_frames, strict=True):
        assert message.header.frame_id == "camera"
        assert np.array_equal(image_to_rgb(message), frame.image())
    ids = [int(values["id"]) for values in received.keyframe_info]
    assert ids == [int(got[i]["keyframe_id"]) for i in accepted(want)]

    run.player.spin_until(
        lambda: any(
            d.get("accepted") == str(len(accepted_frames)) and d.get("processed") == str(len(route))
            for d in received.diagnostics
        ),
        "the mapper's counters on /diagnostics",
    )
    assert any("latency_ms_p50" in d and "join_ready" in d for d in received.diagnostics)

    keyframes = stored(tmp_path / "map.db")
    assert [kf.stamp_ns for kf in keyframes] == [f.stamp_ns for f in accepted_frames]
    for keyframe, frame, decision in zip(keyframes, accepted_frames, [want[i] for i in accepted(want)], strict=True):
        assert np.array_equal(keyframe.image, frame.image())
        assert keyframe.scene_class == frame.scene_class
        assert keyframe.score == frame.scene_score and keyframe.memorability == frame.memorability
        assert keyframe.reason == str(decision.reason)
        assert keyframe.position == pytest.approx((frame.x, 0.0, 0.0))


def test_late_subscriber_receives_keyframes_path_and_markers(in_process) -> None:
    run = in_process()
    route = make_route(25)
    n_keyframes = len(accepted(expected_decisions(route, DMC_PARAMS)))
    run.play(route)

    def spheres():
        return next(m for m in late.markers[-1].markers if m.ns == "keyframes")

    late = Received()
    run.player.subscribe_map_topics(late)
    # Path and markers are whole-map messages republished at most once a second: wait for the last.
    run.player.spin_until(
        lambda: len(late.keyframes) == len(late.keyframe_info) == n_keyframes
        and late.paths and len(late.paths[-1].poses) == n_keyframes
        and late.markers and len(spheres().points) == n_keyframes,
        "the latched map topics on a late subscription",
    )  # fmt: skip
    assert len(spheres().colors) == n_keyframes
    labels = [m.text for m in late.markers[-1].markers if m.ns == "labels"]
    assert labels and set(labels) <= {f.scene_class for f in route}
    # the picture map export draws too (core.map_views): one colour per class
    classes = [kf.scene_class for kf in stored(run.map_path)]
    live = np.array([(c.r, c.g, c.b, c.a) for c in spheres().colors])
    np.testing.assert_allclose(live, [class_colour(c) for c in classes], atol=1e-6)


def test_the_mapper_wakes_for_deadlines_only_and_the_views_catch_up(in_process) -> None:
    """No polling: once every frame is decided and the views are out, the mapper's timer is off;
    a view update held back by the 1 s throttle is still published without any further input."""
    run = in_process()
    route = make_route(12)
    n_keyframes = len(accepted(expected_decisions(route, DMC_PARAMS)))
    run.play(route)
    late = Received()
    run.player.subscribe_map_topics(late)
    run.player.spin_until(lambda: late.paths and len(late.paths[-1].poses) == n_keyframes, "the throttled path update")
    run.player.spin_until(lambda: run.mapper._deadline_timer.is_canceled(), "the idle mapper's timer to stop")


def test_runtime_parameter_change_applies_from_the_next_frame(in_process) -> None:
    run = in_process()
    route = make_route(40)
    odometry = odometry_samples(route)
    distance = DMC_PARAMS.replace(strategy=Strategy.DISTANCE, distance_interval=3.0)
    want = expected_decisions(route, DMC_PARAMS, odometry, changes={20: distance})

    first = run.play(route[:20], odometry)
    results = run.set_parameters(strategy="distance", distance_interval=3.0)
    assert all(r.successful for r in results), results
    second = run.play(route[20:], odometry)

    assert_matches(route, first + second, want)
    assert {d["strategy"] for d in second} == {"distance"}


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("threshold_mem", 1.5, "threshold_mem"),
        ("dist_max", -1.0, "dist_max"),
        ("strategy", "random", "strategy must be one of"),
        ("map_path", "/elsewhere.db", "read-only"),
    ],
)
def test_invalid_parameter_is_refused_with_a_reason(in_process, name, value, why) -> None:
    run = in_process()
    (result,) = run.set_parameters(**{name: value})
    assert not result.successful
    assert why in result.reason
    assert run.mapper.get_parameter(name).value != value


def test_set_parameters_with_a_wrong_type_is_refused(in_process) -> None:
    run = in_process()
    wrong = ParameterMsg(name="dist_min", value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="far"))
    (result,) = run.call(SetParameters, "set_parameters", SetParameters.Request(parameters=[wrong])).results
    assert not result.successful
    assert run.mapper.get_parameter("dist_min").value == DMC_PARAMS.dist_min


def test_pause_save_and_reset_services(in_process, tmp_path) -> None:
    run = in_process()
    route = make_route(30)
    want = expected_decisions(route[:10], DMC_PARAMS)
    run.play(route[:10])
    n_before = len(accepted(want))

    pause = run.call(SetBool, "pause", SetBool.Request(data=True))
    assert pause.success
    paused = run.play(route[10:15])
    assert {(d["message"], d["reason"]) for d in paused} == {("skipped", "paused")}
    assert run.call(SetBool, "pause", SetBool.Request(data=False)).success

    saved, message = run.trigger("save_map")
    assert saved
    assert f"{n_before} keyframes" in message and str(tmp_path / "map.db") in message
    assert len(stored(tmp_path / "map.db")) == n_before

    reset, message = run.trigger("reset")
    assert reset
    assert stored(tmp_path / "map.db") == []
    (backup,) = tmp_path.glob("map.*.db")  # the cleared map is kept beside it, named by the time
    assert backup.name in message and len(stored(backup)) == n_before
    after = run.play(route[15:18])
    assert after[0]["accepted"] == "true" and after[0]["reason"] == "distance"  # a new map starts here
    assert stored(tmp_path / "map.db")[0].stamp_ns == route[15].stamp_ns

    copy = tmp_path / "saved" / "copy.db"
    assert all(r.successful for r in run.set_parameters(save_path=str(copy), reset_discards=True))
    saved, message = run.trigger("save_map")
    assert saved and str(copy) in message
    assert [kf.stamp_ns for kf in stored(copy)] == [kf.stamp_ns for kf in stored(tmp_path / "map.db")]
    assert run.trigger("reset")[0]
    assert len(list(tmp_path.glob("map.*.db"))) == 1  # reset_discards: no second backup


def test_without_any_network_result_the_route_is_still_covered_by_distance(in_process) -> None:
    """No scene classifier and no memorability node: after one timeout every frame is decided at once."""
    run = in_process(join_timeout_s=0.5)
    route = make_route(30)
    odometry = odometry_samples(route)
    decisions = []
    for frame, samples in zip(route, per_frame(route, odometry), strict=True):
        for sample in samples:
            run.player.odom_pub.publish(odometry_msg(sample))
        run.player.image_pub.publish(run.player.camera_msg(frame))
        decisions.append(run.player.wait_decision(frame.stamp_ns))
    assert all(d["message"] != "skipped" for d in decisions)
    assert {d["missing"] for d in decisions} == {"memorability,scene"}
    reasons = {d["reason"] for d in decisions if d["accepted"] == "true"}
    assert reasons == {"distance"} and sum(d["accepted"] == "true" for d in decisions) >= 3
    stats = run.mapper._stats
    assert stats.get("decided_without_scene") == stats.get("decided_without_memorability") == 30
    assert stats.health().level == WARN and "without a scene result" in stats.health().message


def test_malformed_image_is_skipped_counted_and_mapping_goes_on(in_process) -> None:
    run = in_process()
    route = make_route(6)
    odometry = odometry_samples(route)
    run.play(route[:3], odometry)

    run.player.publish_frame_inputs(route[3], odometry_for(route[3:4], odometry), malformed_image(route[3].stamp_ns))
    decision = run.player.wait_decision(route[3].stamp_ns)
    assert (decision["message"], decision["reason"]) == ("skipped", "bad_image")

    rest = run.play(route[4:], odometry)
    assert all(d["message"] != "skipped" for d in rest)
    received = run.player.received
    run.player.spin_until(
        lambda: any(int(d.get("skipped_bad_image", 0)) >= run.player.pings_decided() + 1 for d in received.diagnostics),
        "skipped_bad_image on /diagnostics",
    )


def test_bad_odometry_is_skipped_and_frames_without_pose_are_skipped_not_accepted(in_process) -> None:
    run = in_process(join_timeout_s=0.5)
    route = make_route(8)
    odometry = odometry_samples(route)
    # The first frame comes before any odometry: it can only be skipped, never become a keyframe.
    first = route[0]
    run.player.publish_frame_inputs(first, [])
    assert run.player.wait_decision(first.stamp_ns)["reason"] == "no_pose"

    glitches = [
        PoseSample(route[1].stamp_ns - 1, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
        PoseSample(route[1].stamp_ns - 2, (0.0, math.inf, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ]
    decisions = run.player.play(route[1:2], glitches + odometry_for(route[1:2], odometry))
    backwards = PoseSample(route[1].stamp_ns - FRAME_BACK, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    decisions += run.player.play(route[2:], [backwards, *odometry_for(route[2:], odometry)])

    want = expected_decisions(route[1:], DMC_PARAMS, odometry_for(route[1:], odometry))
    assert_matches(route[1:], decisions, want)
    received = run.player.received
    run.player.spin_until(
        lambda: any(
            int(d.get("odom_skipped_non_finite", 0)) == 2 and int(d.get("odom_skipped_time_backwards", 0)) == 1
            for d in received.diagnostics
        ),
        "odometry skip counters on /diagnostics",
    )


FRAME_BACK = 30_000_000  # 30 ms: older than the newest odometry, not a restart of time


def test_lock_step_replay_that_holds_odometry_back_still_maps(in_process) -> None:
    """A lock-step replay publishes the odometry recorded after an image only once the image is
    decided; the frame then takes the last pose held instead of waiting for the (huge) timeout."""
    run = in_process(join_timeout_s=600.0)
    route = make_route(15)
    # (the route starts at the player's ping odometry, x = 0, so it adds no path length)
    before = [PoseSample(f.stamp_ns - 30 * MS, (f.x, 0.0, 0.0), IDENTITY) for f in route]
    after = [PoseSample(f.stamp_ns + 20 * MS, (f.x + 0.1, 0.0, 0.0), IDENTITY) for f in route]
    trajectory, sampler, want, got = Trajectory(), KeyframeSampler(DMC_PARAMS), [], []
    for i, frame in enumerate(route):
        batch = [after[i - 1], before[i]] if i else [before[i]]
        for sample in batch:
            trajectory.add(sample)
        seen = len(run.player.received.decisions)
        run.player.publish_frame_inputs(frame, batch)
        got.append(run.player.wait_decision(frame.stamp_ns, seen))
        want.append(sampler.decide(observation(frame, trajectory.path_length)))  # held: the pose 30 ms before
    assert_matches(route, got, want)
    keyframes = stored(run.map_path)
    assert [kf.position[0] for kf in keyframes] == pytest.approx([before[i].position[0] for i in accepted(want)])


def test_a_failed_map_write_is_never_acknowledged_and_distances_count_from_the_last_stored(in_process) -> None:
    run = in_process()
    route = make_route(30)
    odometry = odometry_samples(route)
    first = run.play(route[:10], odometry)
    run.mapper._map.close()  # the store fails from here on (as a full or vanished disk would)
    rest = run.play(route[10:], odometry)

    trajectory = Trajectory()
    for sample in odometry:
        trajectory.add(sample)
    sampler = KeyframeSampler(DMC_PARAMS)
    for frame, got in zip(route, first + rest, strict=True):
        stored_before = copy.copy(sampler)
        decision = sampler.decide(observation(frame, trajectory.path_position_at(frame.stamp_ns)))
        if decision.accepted and frame.index >= 10:
            sampler = stored_before
            assert (got["message"], got["reason"], got["accepted"]) == ("skipped", "map_write_failed", "false")
        else:
            assert (got["accepted"], got["reason"]) == (str(decision.accepted).lower(), str(decision.reason))
    assert any(got["reason"] == "map_write_failed" for got in rest)
    saved, message = run.trigger("save_map")
    assert not saved and "closed" in message


def test_compressed_transport_maps_the_same(in_process, tmp_path) -> None:
    run = in_process(image_transport="compressed")
    route = make_route(20)
    want = expected_decisions(route, DMC_PARAMS)
    assert_matches(route, run.play(route), want)
    keyframes = stored(tmp_path / "map.db")
    assert [kf.stamp_ns for kf in keyframes] == [route[i].stamp_ns for i in accepted(want)]
    assert all(np.array_equal(kf.image, route[i].image()) for kf, i in zip(keyframes, accepted(want), strict=True))


def test_a_looped_recording_restarts_the_trajectory_and_keeps_mapping(in_process, tmp_path) -> None:
    """Replaying a bag again sends time back: the second lap is mapped like the first, appended."""
    run = in_process()
    route = make_route(40)  # 4 s of stamps, more than time_jump_reset_s
    want = expected_decisions(route, DMC_PARAMS)
    assert_matches(route, run.play(route), want)
    assert_matches(route, run.play(route), want)
    assert len(stored(tmp_path / "map.db")) == 2 * len(accepted(want))


def test_require_all_results_gives_distance_keyframes_their_scene_class(in_process, tmp_path) -> None:
    params = DMC_PARAMS.replace(strategy=Strategy.DISTANCE)
    run = in_process(params, require_all_results=True)
    route = make_route(20)
    want = expected_decisions(route, params)
    assert_matches(route, run.play(route), want)
    keyframes = stored(tmp_path / "map.db")
    assert [(kf.scene_class, kf.memorability) for kf in keyframes] == [
        (route[i].scene_class, route[i].memorability) for i in accepted(want)
    ]


def test_create_mode_refuses_an_existing_map(in_process, tmp_path) -> None:
    run = in_process()
    run.play(make_route(3))
    run.close()
    with RosHarness("create_mode_host", spin_in_thread=False) as host, pytest.raises(MapStoreError, match="refusing"):
        host.add_node(DmcMapperNode, mapper_parameters(tmp_path / "map.db", map_mode="create"))


# --- the node as its own process ----------------------------------------------------------------


def config_params(repo_root: Path) -> SamplerParams:
    config = yaml.safe_load((repo_root / "config" / "dmc_mapping.yaml").read_text())
    return SAMPLER.build(config["/**/dmc_mapper_node"]["ros__parameters"])


def start_mapper_process(repo_root: Path, map_path: Path, log_path: Path) -> subprocess.Popen:
    executable = Path(sys.executable).parent / "dmc_mapper_node"
    assert executable.exists(), f"console script {executable} is not installed (pip install -e .)"
    command = [
        str(executable), "--ros-args",
        "--params-file", str(repo_root / "config" / "dmc_mapping.yaml"),
        "-p", f"map_path:={map_path}",
    ]  # fmt: skip
    log = log_path.open("w")
    return subprocess.Popen(command, cwd=repo_root, env=dict(os.environ), stdout=log, stderr=subprocess.STDOUT)


def test_console_script_process_maps_the_same(ros, repo_root, tmp_path) -> None:
    params = config_params(repo_root)
    route = make_route(30, seed=11)
    want = expected_decisions(route, params)
    assert accepted(want), "the route must produce keyframes under the shipped parameters"
    process = start_mapper_process(repo_root, tmp_path / "map.db", tmp_path / "mapper.log")
    player = RoutePlayer(ros)
    try:
        player.wait_connected()
        got = player.play(route, odometry_samples(route))
        assert_matches(route, got, want)
        player.spin_until(lambda: len(player.received.keyframes) == len(accepted(want)), "every keyframe message")
    finally:
        process.send_signal(signal.SIGINT)
        rc = process.wait(timeout=30)
    assert rc == 0, (tmp_path / "mapper.log").read_text()
    assert [kf.stamp_ns for kf in stored(tmp_path / "map.db")] == [route[i].stamp_ns for i in accepted(want)]


def test_sigkill_loses_no_acknowledged_keyframe(ros, repo_root, tmp_path) -> None:
    params = config_params(repo_root)
    route = make_route(60, seed=5)
    want = expected_decisions(route, params)
    process = start_mapper_process(repo_root, tmp_path / "map.db", tmp_path / "mapper.log")
    player = RoutePlayer(ros)
    try:
        player.wait_connected()
        odometry = odometry_samples(route)
        player.play(route[:40], odometry_for(route[:40], odometry))
        # Mid-run: the next frames are on their way when the process dies.
        for frame, samples in zip(route[40:], per_frame(route[40:], odometry_for(route[40:], odometry)), strict=True):
            player.publish_frame_inputs(frame, samples)
        later = {frame.stamp_ns for frame in route[40:]}
        player.spin_until(
            lambda: any(stamp in later for stamp, _ in player.received.decisions), "a decision beyond the lock-step part"
        )
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
        player.spin_for(0.2)
    finally:
        if process.poll() is None:
            process.kill()
    acknowledged = {
        int(values["keyframe_id"]): stamp for stamp, values in player.received.decisions if values["accepted"] == "true"
    }
    assert len(acknowledged) >= len(accepted(want[:40]))
    with VisualMap.open(tmp_path / "map.db", "read") as store:
        kept = {kf.id: kf.stamp_ns for kf in store.iter_keyframes(with_images=False)}
    assert acknowledged.items() <= kept.items()


@pytest.mark.parametrize(
    ("argument", "why"),
    [
        ("threshold_mem:=1.5", "threshold_mem"),
        ("dist_min:=far", "dist_min"),
        ("strategy:=bogus", "strategy must be one of"),
        ("map_mode:=create", "refusing to overwrite"),
    ],
)
def test_console_script_refuses_a_bad_start_with_one_clear_line(repo_root, tmp_path, argument, why) -> None:
    map_path = tmp_path / "map.db"
    with VisualMap.open(map_path, "create") as store:  # a non-empty map for map_mode:=create to refuse
        store.append(stored_keyframe())
    executable = Path(sys.executable).parent / "dmc_mapper_node"
    result = subprocess.run(
        [str(executable), "--ros-args", "-p", f"map_path:={map_path}", "-p", argument],
        capture_output=True, text=True, timeout=60, env=dict(os.environ),
    )  # fmt: skip
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert "cannot start" in result.stderr and why in result.stderr
    assert len(stored(map_path)) == 1


def stored_keyframe() -> Keyframe:
    return Keyframe(
        stamp_ns=1, frame_id="camera", position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
        scene_class="corridor", score=0.1, memorability=0.5, reason="distance", distance_since_last=0.0,
        path_position=0.0, image=np.zeros((4, 4, 3), np.uint8),
    )  # fmt: skip


def test_config_file_lists_every_parameter_with_its_default(repo_root) -> None:
    config = yaml.safe_load((repo_root / "config" / "dmc_mapping.yaml").read_text())
    listed = config["/**/dmc_mapper_node"]["ros__parameters"]
    assert set(listed) == {spec.name for spec in PARAMETERS}
    for spec in PARAMETERS:
        assert listed[spec.name] == spec.default, spec.name


def test_the_managed_mapper_follows_its_lifecycle(ros, tmp_path) -> None:
    """configure opens the map and subscribes, inactive frames are answered paused, activate maps,
    cleanup closes the map, and map_path may change before the next configure."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    from dmc_mapping.nodes.dmc_mapper_lifecycle_node import DmcMapperLifecycleNode

    mapper = ros.add_node(DmcMapperLifecycleNode, mapper_parameters(tmp_path / "first.db"))
    player = RoutePlayer(ros)

    def transition(transition_id: int) -> bool:
        request = ChangeState.Request(transition=Transition(id=transition_id))
        return player.call(ChangeState, "/dmc_mapper_node/change_state", request).success

    def state() -> str:
        return player.call(GetState, "/dmc_mapper_node/get_state", GetState.Request()).current_state.label

    assert state() == "unconfigured" and not (tmp_path / "first.db").exists()
    assert transition(Transition.TRANSITION_CONFIGURE) and state() == "inactive"
    player.wait_connected()
    route = make_route(12)
    paused = player.play(route[:4], odometry_samples(route[:4]))
    assert {(d["message"], d["reason"]) for d in paused} == {("skipped", "paused")}
    assert transition(Transition.TRANSITION_ACTIVATE) and state() == "active"
    mapped = player.play(route[4:8], odometry_samples(route[4:8]))
    assert mapped[0]["accepted"] == "true" and all(d["message"] != "skipped" for d in mapped)
    refused = mapper.set_parameters([Parameter("map_path", value=str(tmp_path / "second.db"))])[0]
    assert not refused.successful and "unconfigured" in refused.reason
    assert transition(Transition.TRANSITION_DEACTIVATE) and transition(Transition.TRANSITION_CLEANUP)
    first = stored(tmp_path / "first.db")
    assert [kf.stamp_ns for kf in first] == [route[4 + i].stamp_ns for i, d in enumerate(mapped)
                                             if d["accepted"] == "true"]  # fmt: skip
    assert mapper.set_parameters([Parameter("map_path", value=str(tmp_path / "second.db"))])[0].successful
    assert transition(Transition.TRANSITION_CONFIGURE) and transition(Transition.TRANSITION_ACTIVATE)
    player.wait_connected()
    again = player.play(route[8:], odometry_samples(route[8:]))
    assert again[0]["accepted"] == "true"  # a new map starts with its first frame
    assert stored(tmp_path / "second.db")[0].stamp_ns == route[8].stamp_ns
    assert len(stored(tmp_path / "first.db")) == len(first)


# --- what /diagnostics says -----------------------------------------------------------------------


def _classifier_state(run: InProcess, state: str) -> None:
    """Play the scene classifier's latched ``scene_classifier/classes`` (its state as the message)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from std_msgs.msg import Header

    from dmc_mapping.ros.qos import latched_qos

    publisher = run.player.node.create_publisher(DiagnosticArray, "/scene_classifier/classes", latched_qos())
    status = DiagnosticStatus(name="/scene_classifier_node", message=state, values=[KeyValue(key="state", value=state)])
    publisher.publish(DiagnosticArray(header=Header(), status=[status]))


def test_context_off_by_design_is_ok_and_frames_do_not_wait_for_scene_results(in_process) -> None:
    """The classifier says "context off" (no scene classes configured): frames go without a scene result and
    without waiting for one, /diagnostics says so at OK; classes configured again make a missing result count."""
    from dmc_mapping.ros.diagnostics import OK

    run = in_process(join_timeout_s=30.0)  # a frame that waited for its scene result would time out the test
    _classifier_state(run, "context off")
    run.player.spin_until(lambda: run.mapper._context_off, "the classifier's state")
    route = make_route(6)
    odometry = odometry_samples(route)
    decisions = []
    for frame, samples in zip(route, per_frame(route, odometry), strict=True):
        seen = len(run.player.received.decisions)
        for sample in samples:
            run.player.odom_pub.publish(odometry_msg(sample))
        run.player.mem_pub.publish(memorability_msg(frame))
        run.player.image_pub.publish(run.player.camera_msg(frame))
        decisions.append(run.player.wait_decision(frame.stamp_ns, seen))
    assert {d["missing"] for d in decisions} == {""} and all(d["message"] != "skipped" for d in decisions)
    stats = run.mapper._stats
    assert stats.get("decided_without_scene") == 0
    assert (stats.health().level, stats.health().message) == (OK, "context off: no scene classes configured")
    _classifier_state(run, "classifying")
    run.player.spin_until(lambda: not run.mapper._context_off, "the classifier's classes")
    assert "context off" not in stats.health().message


def test_a_mapper_without_result_publishers_says_which_branch_is_off_at_ok(in_process) -> None:
    """``dmc_mapper_node`` run alone (the README's first command): no scene classifier and no memorability
    node publish, so the frames go by distance and /diagnostics says why at OK, not WARN all run."""
    from dmc_mapping.ros.diagnostics import OK

    run = in_process(join_timeout_s=0.5)
    run.player.node.destroy_publisher(run.player.scene_pub)
    run.player.node.destroy_publisher(run.player.mem_pub)
    run.player.spin_until(lambda: run.mapper.count_publishers("/scene_classifier/scene") == 0
                          and run.mapper.count_publishers("/memorability/score") == 0, "the publishers to go")
    route = make_route(5)
    odometry = odometry_samples(route)
    for frame, samples in zip(route, per_frame(route, odometry), strict=True):
        seen = len(run.player.received.decisions)
        for sample in samples:
            run.player.odom_pub.publish(odometry_msg(sample))
        run.player.image_pub.publish(run.player.camera_msg(frame))
        run.player.wait_decision(frame.stamp_ns, seen)
    health = run.mapper._stats.health()
    assert health.level == OK, health.message
    assert health.message == ("context off: nothing publishes /scene_classifier/scene; memorability off: nothing "
                              "publishes /memorability/score")  # fmt: skip


def test_a_paused_mapper_says_it_is_paused(in_process) -> None:
    from dmc_mapping.ros.diagnostics import OK, PAUSED

    run = in_process()
    assert run.call(SetBool, "pause", SetBool.Request(data=True)).success
    health = run.mapper._stats.health()
    assert health.level == OK and PAUSED.message in health.message
    assert run.call(SetBool, "pause", SetBool.Request(data=False)).success
    assert PAUSED.message not in run.mapper._stats.health().message


def test_the_managed_mapper_says_its_lifecycle_state(ros, tmp_path) -> None:
    from dmc_mapping.nodes.dmc_mapper_lifecycle_node import DmcMapperLifecycleNode
    from dmc_mapping.ros.diagnostics import INACTIVE, UNCONFIGURED

    mapper = ros.add_node(DmcMapperLifecycleNode, mapper_parameters(tmp_path / "managed.db"))
    assert mapper._stats.health() == UNCONFIGURED  # not "no camera frame received yet": it has no subscription
    mapper.trigger_configure()
    assert mapper._stats.health() == INACTIVE
    mapper.trigger_activate()
    assert mapper._stats.health().message == "no camera frame received yet"
    mapper.trigger_deactivate()
    assert mapper._stats.health() == INACTIVE
    mapper.trigger_cleanup()
    assert mapper._stats.health() == UNCONFIGURED


def test_results_that_come_for_some_frames_are_a_note_and_results_that_never_come_a_warning(in_process) -> None:
    """A network slower than the camera answers the frames it has time for (its node reports its queue):
    the mapper says how many frames went without at OK; a node that publishes nothing is a WARN."""
    from dmc_mapping.ros.diagnostics import OK, Period

    run = in_process()
    route = make_route(2)
    run.play(route)  # the player publishes a scene and a memorability result for each frame
    assert run.mapper._stats.get("memorability_results") >= 2 and run.mapper._stats.get("scene_results") >= 2

    def health(**deltas: int):
        return run.mapper._inputs_health(Period({}, deltas, 1.0, 0.0))

    partial = health(decided_without_memorability=3)  # results came a moment ago
    assert partial.level == OK and partial.message.startswith("3 frames decided without a memorability result")
    run.mapper._last_result_s.clear()  # none for longer than RESULTS_COME_S
    silent = health(decided_without_memorability=3)
    assert silent.level == WARN and silent.message == "3 frames decided without a memorability result: none came"
    assert health() is None
