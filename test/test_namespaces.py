"""``-r __ns:=/robot1`` moves every topic and service of every node; only the conventional
globals stay (``/diagnostics``, ``/rosout``, ``/parameter_events``, ``/tf``, ``/clock``). Checked
from the graph, as another robot on the same DDS domain sees it, for the four nodes hosted in one
process and for ``dmc-mapping run`` in its own process.

Parameters follow the nodes into the namespace on every path a user takes: a params file keyed
``/**/<node>`` (the shipped one) for ``ros2 run`` / the console scripts, ``-p node:name:=value``
and plain ``<node>:`` keys for ``dmc-mapping run`` (the launch file's: test_launch.py). Read back
through the nodes' parameter services, as ``ros2 param get`` does."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import yaml
from helpers_process import interrupt, start_node_process
from rcl_interfaces.srv import GetParameters
from rclpy.node import NodeNameNonExistentError
from rclpy.parameter import parameter_value_to_python

from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode
from dmc_mapping.nodes.localizer_node import LocalizerNode
from dmc_mapping.nodes.memorability_node import MemorabilityNode
from dmc_mapping.nodes.scene_classifier_node import SceneClassifierNode
from dmc_mapping.ros.harness import RosHarness

pytestmark = pytest.mark.ros

GLOBAL_NAMES = {"/diagnostics", "/rosout", "/parameter_events", "/tf", "/tf_static", "/clock"}
NODE_NAMES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")
#: names every node of the contract must have moved (inputs and outputs), relative to the namespace
EXPECTED = {
    "scene_classifier_node": {"camera/image_raw", "odom", "scene_classifier/scene", "scene_classifier/classes"},
    "memorability_node": {"camera/image_raw", "odom", "memorability/score"},
    "dmc_mapper_node": {"camera/image_raw", "odom", "scene_classifier/scene", "memorability/score",
                        "scene_classifier/classes", "visual_map/keyframes", "visual_map/keyframe_poses",
                        "visual_map/keyframe_info", "visual_map/decisions", "visual_map/path", "visual_map/markers"},
    "localizer_node": {"camera/image_raw", "odom", "initialpose", "localizer/pose", "localizer/match",
                       "localizer/map_to_odom"},
}  # fmt: skip


def graph_names(probe: RosHarness, node: str, namespace: str) -> tuple[set[str], set[str]]:
    """(topics, services) of one node as the graph shows them."""
    graph = probe.node
    try:
        topics = {name for name, _ in graph.get_publisher_names_and_types_by_node(node, namespace)}
        topics |= {name for name, _ in graph.get_subscriber_names_and_types_by_node(node, namespace)}
        services = {name for name, _ in graph.get_service_names_and_types_by_node(node, namespace)}
    except NodeNameNonExistentError:  # not discovered yet
        return set(), set()
    return topics, services


def assert_all_moved(probe: RosHarness, namespace: str) -> None:
    for node in NODE_NAMES:
        expected = {f"{namespace}/{name}" for name in EXPECTED[node]}
        assert probe.spin_until(lambda node=node, expected=expected: expected <= graph_names(probe, node, namespace)[0],
                                60.0), f"{node}: {sorted(graph_names(probe, node, namespace)[0])}"  # fmt: skip
        topics, services = graph_names(probe, node, namespace)
        stray = {name for name in topics | services if not name.startswith(f"{namespace}/")}
        assert stray <= GLOBAL_NAMES, f"{node} left {sorted(stray - GLOBAL_NAMES)} outside {namespace}"
        assert f"{namespace}/{node}/get_parameters" in services  # private services: ~/ under the node


def light_parameters(tmp_path: Path) -> dict[str, dict[str, object]]:
    """Each node as cheap as it gets: no scene classes, the entropy term only, maps in tmp_path."""
    return {
        "scene_classifier_node": {"backbone": "tiny"},
        "memorability_node": {"w_memorability": 0.0, "w_staticity": 0.0},
        "dmc_mapper_node": {"map_path": str(tmp_path / "map.db")},
        "localizer_node": {"map_path": str(tmp_path / "absent.db"), "map_retry_s": 3600.0},
    }


def test_every_name_of_the_four_hosted_nodes_moves_with_the_namespace(tmp_path: Path) -> None:
    classes = (SceneClassifierNode, MemorabilityNode, DmcMapperNode, LocalizerNode)
    with RosHarness("namespace_host") as host, RosHarness("namespace_probe") as probe:
        for node_class, (name, parameters) in zip(classes, light_parameters(tmp_path).items(), strict=True):
            host.add_node(node_class, parameters, cli_args=["--ros-args", "-r", "__ns:=/robot1"])
            assert host.nodes[-1].get_fully_qualified_name() == f"/robot1/{name}"
        assert_all_moved(probe, "/robot1")


@pytest.mark.slow
def test_every_name_of_dmc_mapping_run_moves_with_the_namespace(tmp_path: Path) -> None:
    overrides = [f"{node}:{key}:={value}" for node, values in light_parameters(tmp_path).items()
                 for key, value in values.items()]  # fmt: skip
    command = [sys.executable, "-m", "dmc_mapping.cli", "run", "--ros-args", "-r", "__ns:=/robot2",
               *(arg for override in overrides for arg in ("-p", override))]  # fmt: skip
    process = start_node_process(command, tmp_path)
    try:
        with RosHarness("namespace_probe") as probe:
            assert_all_moved(probe, "/robot2")
    finally:
        output = interrupt(process)
    assert process.returncode == 0, output[-3000:]


# --- parameters in a namespace ----------------------------------------------------------------------


def remote_parameters(probe: RosHarness, node: str, names: list[str]) -> dict[str, object] | None:
    """``ros2 param get`` for a node by its fully qualified name; None until it answers."""
    response = probe.call(GetParameters, f"{node}/get_parameters", GetParameters.Request(names=names), timeout_s=60.0)
    if response is None:
        return None
    return {name: parameter_value_to_python(value) for name, value in zip(names, response.values, strict=True)}


def shipped_config(repo_root: Path, tmp_path: Path, **changes: dict[str, object]) -> Path:
    """A copy of config/dmc_mapping.yaml (its ``/**/<node>`` keys) with some values changed."""
    config = yaml.safe_load((repo_root / "config" / "dmc_mapping.yaml").read_text())
    for node, values in changes.items():
        config[f"/**/{node}"]["ros__parameters"].update(values)
    path = tmp_path / "my.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def test_a_params_file_keyed_for_any_namespace_applies_in_one_and_a_plain_key_does_not(
    repo_root: Path, tmp_path: Path
) -> None:
    """rcl's own rule, for every node of a context (what ``ros2 run`` gets): ``/**/dmc_mapper_node`` matches
    /robot1/dmc_mapper_node, a plain ``dmc_mapper_node`` key only /dmc_mapper_node."""
    params = shipped_config(repo_root, tmp_path, dmc_mapper_node={"dist_max": 7.0})
    document = yaml.safe_load(params.read_text())
    params.write_text(yaml.safe_dump({**document, "dmc_mapper_node": {"ros__parameters": {"keyframe_history": 42}}},
                                     sort_keys=False))  # fmt: skip
    for namespace, keyframe_history in (("/robot1", 100), ("/", 42)):
        with RosHarness("file_host", ros_args=["-r", f"__ns:={namespace}", "--params-file", str(params)]) as host:
            mapper = host.add_node(DmcMapperNode, {"map_path": str(tmp_path / f"map{len(namespace)}.db")})
            assert mapper.get_namespace() == namespace
            assert mapper.get_parameter("dist_max").value == 7.0
            assert mapper.get_parameter("keyframe_history").value == keyframe_history


@pytest.mark.slow
def test_the_console_script_takes_a_params_file_in_a_namespace_and_names_unknown_keys(
    repo_root: Path, tmp_path: Path
) -> None:
    """``dmc_mapper_node --ros-args -r __ns:=/robot1 --params-file my.yaml``: the file's values, and a
    warning for a key the node does not have."""
    params = shipped_config(repo_root, tmp_path, dmc_mapper_node={
        "dist_max": 7.0, "map_path": str(tmp_path / "robot1.db"), "no_such_param": 3})  # fmt: skip
    executable = Path(sys.executable).parent / "dmc_mapper_node"
    process = start_node_process([str(executable), "--ros-args", "-r", "__ns:=/robot1", "--params-file", str(params)],
                                 tmp_path)  # fmt: skip
    try:
        with RosHarness("param_probe") as probe:
            values = remote_parameters(probe, "/robot1/dmc_mapper_node", ["dist_max", "map_path"])
    finally:
        output = interrupt(process)
    assert values == {"dist_max": 7.0, "map_path": str(tmp_path / "robot1.db")}, output[-3000:]
    assert (tmp_path / "robot1.db").is_file()
    assert "ignoring parameters this node does not have: no_such_param" in output
    assert process.returncode == 0, output[-3000:]


@pytest.mark.slow
def test_dmc_mapping_run_applies_node_overrides_and_plain_keys_in_a_namespace(tmp_path: Path) -> None:
    """``dmc-mapping run ... --ros-args -r __ns:=/robot9 -p dmc_mapper_node:map_path:=x1.db`` maps into
    x1.db, and a params file keyed by plain node names applies in /robot9 as the launch file reads it."""
    params = tmp_path / "plain.yaml"
    params.write_text(yaml.safe_dump({
        "dmc_mapper_node": {"ros__parameters": {"dist_max": 7.0}},
        "localizer_node": {"ros__parameters": {"window": 50.0, "map_retry_s": 3600.0,
                                               "map_path": str(tmp_path / "absent.db")}},
    }))  # fmt: skip
    command = [sys.executable, "-m", "dmc_mapping.cli", "run", "--nodes", "dmc_mapper_node,localizer_node",
               "--params-file", str(params), "--ros-args", "-r", "__ns:=/robot9",
               "-p", "dmc_mapper_node:map_path:=x1.db", "-p", "localizer_node:window:=60.0"]  # fmt: skip
    process = start_node_process(command, tmp_path)
    try:
        with RosHarness("param_probe") as probe:
            mapper = remote_parameters(probe, "/robot9/dmc_mapper_node", ["map_path", "dist_max"])
            localizer = remote_parameters(probe, "/robot9/localizer_node", ["window", "map_retry_s"])
    finally:
        output = interrupt(process)
    assert mapper == {"map_path": "x1.db", "dist_max": 7.0}, output[-3000:]
    assert localizer == {"window": 60.0, "map_retry_s": 3600.0}, output[-3000:]  # -p wins over the file
    assert (tmp_path / "x1.db").is_file() and not (tmp_path / "maps").exists()
    assert "ignoring parameters" not in output  # each node got only its own
    assert process.returncode == 0, output[-3000:]

