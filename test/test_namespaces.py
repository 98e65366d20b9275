"""``-r __ns:=/robot1`` moves every topic and service of every node; only the conventional
globals stay (``/diagnostics``, ``/rosout``, ``/parameter_events``, ``/tf``, ``/clock``). Checked
from the graph, as another robot on the same DDS domain sees it, for the four nodes hosted in one
process and for ``dmc-mapping run`` in its own process."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from helpers_process import interrupt, start_node_process
from rclpy.node import NodeNameNonExistentError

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
    "scene_classifier_node": {"camera/image_raw", "odom", "scene_classifier/scene"},
    "memorability_node": {"camera/image_raw", "odom", "memorability/score"},
    "dmc_mapper_node": {"camera/image_raw", "odom", "scene_classifier/scene", "memorability/score",
                        "visual_map/keyframes", "visual_map/keyframe_poses", "visual_map/keyframe_info",
                        "visual_map/decisions", "visual_map/path", "visual_map/markers"},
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
