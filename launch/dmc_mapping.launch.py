"""Start the four dmc_mapping nodes (full ROS 2 installs), optionally in a namespace.

    ros2 launch dmc_mapping dmc_mapping.launch.py
    ros2 launch dmc_mapping dmc_mapping.launch.py namespace:=robot1 use_sim_time:=true
    ros2 launch dmc_mapping dmc_mapping.launch.py params_file:=my.yaml map_path:=maps/run2.db managed:=true

Every topic of the nodes is relative, so ``namespace`` moves all of them (``/robot1/camera/image_raw``,
``/robot1/visual_map/keyframes``, ...). ``map_path`` is the one map of the mapper and the localizer.
Every argument but ``managed`` defaults to empty, and an empty argument keeps the params file's
value (the node's own default where the file has none). With ``managed:=true`` the mapper and the
localizer are lifecycle nodes that wait, unconfigured, for a lifecycle manager (nav2's
``lifecycle_manager`` with ``node_names: [dmc_mapper_node, localizer_node]``, or ``ros2 lifecycle
set``) to configure and activate them; the scene classifier and memorability nodes start as usual.

The params file's node sections are read here as rcl reads them (``/**/dmc_mapper_node:`` in any
namespace, ``/robot1/dmc_mapper_node:`` in /robot1, later sections winning) and handed to each node as
its own parameters; a plain ``dmc_mapper_node:`` key is read as ``/**/dmc_mapper_node:``, so a file
keyed by node names also applies inside a namespace.

Each node runs in its own process, so each computes its own backbone pass; ``dmc-mapping run``
puts them in one process with one shared inference engine instead.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, GroupAction, OpaqueFunction
from launch.launch_context import LaunchContext
from launch.launch_description import LaunchDescription
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node, PushRosNamespace
from launch_ros.parameter_descriptions import ParameterValue

from dmc_mapping.ros.parameters import file_parameters, for_any_namespace, read_params_file

PACKAGE = "dmc_mapping"
NODES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")
#: the managed (lifecycle) executables that replace these nodes with managed:=true
LIFECYCLE_EXECUTABLES = {
    "dmc_mapper_node": "dmc_mapper_lifecycle_node",
    "localizer_node": "localizer_lifecycle_node",
}
#: nodes that read or write the map store: all get the same map_path
MAP_NODES = ("dmc_mapper_node", "localizer_node")
DEFAULT_MAP_PATH = "maps/visual_map.db"  # the nodes' own default

#: launch argument -> (default, description)
ARGUMENTS = {
    "namespace": ("", "namespace of every node and topic (empty: none)"),
    "params_file": ("", "node parameters (YAML); empty: the package's config/dmc_mapping.yaml"),
    "map_path": ("", "map store of the mapper and the localizer; empty: the params file's mapper map_path"),
    "scene_classes_dir": ("", "folder of <class>/*.png|jpg reference images; empty: the params file's"),
    "image_topic": ("", "camera topic, relative to the namespace (e.g. camera/image_raw); empty: the params file's"),
    "odom_topic": ("", "odometry topic (e.g. odom); empty: the params file's"),
    "image_transport": ("", "auto (whichever of raw or compressed has publishers) | raw | compressed; empty: the "
                        "params file's (auto by default)"),
    "use_sim_time": ("", "true: follow /clock (bag replay); empty: the params file's (false by default)"),
    "managed": ("false", "true: the mapper and the localizer as lifecycle nodes"),
}
#: parameters set from the launch argument of the same name, when it is not empty, per node
NODE_ARGUMENTS = {
    "scene_classes_dir": ("scene_classifier_node",),
    "image_topic": NODES,
    "odom_topic": NODES,
    "image_transport": NODES,
}


def is_true(value: str) -> bool:
    """A launch argument read as a boolean the way ROS parameters spell it; anything else is refused."""
    lowered = value.strip().lower()
    if lowered not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(f"{value!r} is not a boolean (true or false)")
    return lowered in ("true", "1", "yes")


def fully_qualified_name(node: str, namespace: str) -> str:
    relative_namespace = namespace.strip("/")
    return f"/{relative_namespace}/{node}" if relative_namespace else f"/{node}"


def node_parameters(node: str, values: Mapping[str, str], params: Mapping[str, object]) -> dict[str, object]:
    """One node's parameters: what the params file gives it in the namespace, the non-empty launch
    arguments laid over it."""
    parameters = file_parameters(params, fully_qualified_name(node, values["namespace"]))
    for name, nodes in NODE_ARGUMENTS.items():
        if node in nodes and values[name]:
            parameters[name] = values[name]
    if node in MAP_NODES:
        parameters["map_path"] = shared_map_path(values, params)
    if values["use_sim_time"]:
        parameters["use_sim_time"] = is_true(values["use_sim_time"])
    return parameters


def shared_map_path(values: Mapping[str, str], params: Mapping[str, object]) -> str:
    """The launch argument, else the mapper's map_path in the params file, else the nodes' default."""
    if values["map_path"]:
        return values["map_path"]
    mapper = file_parameters(params, fully_qualified_name("dmc_mapper_node", values["namespace"]))
    return str(mapper.get("map_path") or DEFAULT_MAP_PATH)


def _launch_setup(context: LaunchContext) -> list:
    values = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    params_file = values["params_file"] or os.path.join(
        get_package_share_directory(PACKAGE), "config", "dmc_mapping.yaml"
    )
    params = for_any_namespace(read_params_file(params_file))
    managed = is_true(values["managed"])
    nodes = []
    for name in NODES:
        lifecycle = managed and name in LIFECYCLE_EXECUTABLES
        parameters = {
            # strings stay strings (launch_ros would read "1.0" or "true" as YAML otherwise)
            key: ParameterValue(value, value_type=str) if isinstance(value, str) else value
            for key, value in node_parameters(name, values, params).items()
        }
        node_class = LifecycleNode if lifecycle else Node
        nodes.append(
            node_class(
                package=PACKAGE,
                executable=LIFECYCLE_EXECUTABLES[name] if lifecycle else name,
                name=name,
                namespace="",  # relative: the pushed namespace applies
                output="screen",
                emulate_tty=True,
                parameters=[parameters],
            )
        )
    scope = [PushRosNamespace(values["namespace"])] if values["namespace"] else []
    return [GroupAction([*scope, *nodes])]


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument(name, default_value=default, description=description)
        for name, (default, description) in ARGUMENTS.items()
    ]
    return LaunchDescription([*arguments, OpaqueFunction(function=_launch_setup)])
