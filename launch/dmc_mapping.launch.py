"""Start the four dmc_mapping nodes with the package's parameter file (full ROS 2 installs).

    ros2 launch dmc_mapping dmc_mapping.launch.py
    ros2 launch dmc_mapping dmc_mapping.launch.py params_file:=/path/to/my.yaml use_sim_time:=true
    ros2 launch dmc_mapping dmc_mapping.launch.py map_path:=maps/run2.db image_topic:=/front/image_raw

Each node runs in its own process, so each computes its own backbone pass; `dmc-mapping run`
puts them in one process with one shared inference engine instead.
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.launch_description import LaunchDescription
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

PACKAGE = "dmc_mapping"
NODES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory(PACKAGE), "config", "dmc_mapping.yaml")
    arguments = [
        DeclareLaunchArgument("params_file", default_value=default_params, description="node parameters (YAML)"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="follow /clock (bag replay)"),
        DeclareLaunchArgument("image_topic", default_value="/camera/image_raw", description="camera topic"),
        DeclareLaunchArgument("odom_topic", default_value="/odom", description="odometry topic"),
        DeclareLaunchArgument("map_path", default_value="maps/visual_map.db", description="map store the mapper writes"),
    ]
    # Every node reads the camera and odometry itself (DDS fans the topics out).
    common = {
        "use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool),
        "image_topic": LaunchConfiguration("image_topic"),
        "odom_topic": LaunchConfiguration("odom_topic"),
    }
    nodes = []
    for name in NODES:
        overrides = dict(common)
        if name == "dmc_mapper_node":
            overrides["map_path"] = LaunchConfiguration("map_path")
        nodes.append(
            Node(
                package=PACKAGE,
                executable=name,
                name=name,
                output="screen",
                emulate_tty=True,
                parameters=[LaunchConfiguration("params_file"), overrides],
            )
        )
    return LaunchDescription([*arguments, *nodes])
