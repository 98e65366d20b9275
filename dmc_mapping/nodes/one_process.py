"""``dmc-mapping run``: the four nodes in one process, one executor, one shared inference engine.

This is the launch-file equivalent for a plain pip environment. Because the nodes obtain their
networks through ``models.engine.get_engine``, the scene classifier, the memorability node and the
localizer in this process share one engine, and a frame's backbone pass runs once for all of them.

The executor is single-threaded on purpose: the networks run in each node's own worker thread, so
executor callbacks are short, and rclpy's MultiThreadedExecutor measured about 0.9 s of dispatch
latency per frame in a lock-step replay against 24 ms for the single-threaded one (same nodes).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from importlib import import_module

from dmc_mapping.models.inference_backends import BACKENDS

#: node name -> "module:class"; imported only when chosen, so a subset does not pay for torch
NODE_CLASSES: dict[str, str] = {
    "scene_classifier_node": "dmc_mapping.nodes.scene_classifier_node:SceneClassifierNode",
    "memorability_node": "dmc_mapping.nodes.memorability_node:MemorabilityNode",
    "dmc_mapper_node": "dmc_mapping.nodes.dmc_mapper_node:DmcMapperNode",
    "localizer_node": "dmc_mapping.nodes.localizer_node:LocalizerNode",
}


def node_class(name: str) -> Callable[..., object]:
    module_name, _, class_name = NODE_CLASSES[name].partition(":")
    return getattr(import_module(module_name), class_name)


def ros_arguments(params_file: str | None, ros_args: Sequence[str]) -> list[str]:
    """rclpy init arguments: a params file applies to every node by its name, as with ``ros2 run``."""
    arguments = (["--params-file", params_file] if params_file else []) + list(ros_args)
    return ["--ros-args", *arguments] if arguments else []


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params-file", help="ROS 2 parameters YAML (e.g. config/dmc_mapping.yaml)")
    parser.add_argument(
        "--nodes", default=",".join(NODE_CLASSES),
        help=f"comma-separated subset of {', '.join(NODE_CLASSES)} (default: all four)",
    )
    parser.add_argument("--inference-backend", choices=BACKENDS,
                        help="sets every node's inference_backend (default: the parameters'; docs/inference.md)")
    parser.epilog = "ROS arguments go last: ... --ros-args -p dmc_mapper_node:map_path:=maps/run.db"


def run(args: argparse.Namespace) -> int:
    names = [n.strip() for n in args.nodes.split(",") if n.strip()]
    unknown = [n for n in names if n not in NODE_CLASSES]
    if unknown or not names:
        print(f"dmc-mapping run: unknown nodes {unknown}; choose from {', '.join(NODE_CLASSES)}")
        return 2
    extra = [a for a in args.ros_args if a != "--ros-args"]
    if args.inference_backend:  # a global override: the nodes that run a network declare it
        extra = ["-p", f"inference_backend:={args.inference_backend}", *extra]
    return spin_nodes(names, ros_arguments(args.params_file, extra))


def spin_nodes(names: Sequence[str], init_args: list[str]) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=init_args or None)
    nodes = []
    try:
        nodes = [node_class(name)() for name in names]
        executor = SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
