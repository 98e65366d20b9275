"""``dmc-mapping run``: the four nodes in one process, one executor, one shared inference engine.

This is the launch-file equivalent for a plain pip environment. Because the nodes obtain their
networks through ``models.engine.get_engine``, the scene classifier, the memorability node and the
localizer in this process share one engine, and a frame's backbone pass runs once for all of them.

The executor is single-threaded on purpose: the networks run in each node's own worker thread, so
executor callbacks are short, and rclpy's MultiThreadedExecutor measured about 0.9 s of dispatch
latency per frame in a lock-step replay against 24 ms for the single-threaded one (same nodes).

Parameters reach every node in any namespace, as the launch file gives them: the params file is
read here first (an unreadable one is refused in one line) and its plain ``node:`` keys are read
as ``/**/node:``; a ``-p node:name:=value`` rule goes to that node as its own ``-p name:=value``
(rcl would match the prefix only outside a namespace). A start-up the nodes refuse (a wrong-type
parameter, a directory as ``map_path``) is one line and exit status 1, as for the console scripts.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from importlib import import_module

import yaml

from dmc_mapping.models.inference_backends import BACKENDS
from dmc_mapping.ros.parameters import for_any_namespace, read_params_file, route_parameter_rules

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


def declares(name: str, parameter: str) -> bool:
    """Whether node ``name`` has ``parameter`` (its module's ``PARAMETERS`` table)."""
    module_name = NODE_CLASSES[name].partition(":")[0]
    return any(spec.name == parameter for spec in import_module(module_name).PARAMETERS)


def ros_arguments(params_file: str | None, ros_args: Sequence[str]) -> list[str]:
    """rclpy init arguments: the params file, then the ROS arguments (rcl lets the later ones win)."""
    arguments = (["--params-file", params_file] if params_file else []) + list(ros_args)
    return ["--ros-args", *arguments] if arguments else []


def any_namespace_copy(params_file: str, folder: str) -> str:
    """``params_file`` checked and written to ``folder`` with plain node keys as ``/**/node`` (one-line ValueError)."""
    path = os.path.join(folder, f"params_{len(os.listdir(folder))}.yaml")
    with open(path, "w", encoding="utf-8") as stream:
        yaml.safe_dump(for_any_namespace(read_params_file(params_file)), stream, sort_keys=False)
    return path


def with_params_files_read(ros_args: Sequence[str], folder: str) -> list[str]:
    """``ros_args`` with each ``--params-file PATH`` replaced by its checked ``/**/node`` copy."""
    arguments = list(ros_args)
    for index, argument in enumerate(arguments[:-1]):
        if argument == "--params-file":
            arguments[index + 1] = any_namespace_copy(arguments[index + 1], folder)
    return arguments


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
    extra, own = route_parameter_rules([a for a in args.ros_args if a != "--ros-args"], names)
    if args.inference_backend:  # each node that runs a network declares it
        for name in names:
            if declares(name, "inference_backend"):
                own[name] = ["-p", f"inference_backend:={args.inference_backend}", *own[name]]
    with tempfile.TemporaryDirectory(prefix="dmc_mapping_run_") as folder:
        try:
            params_file = any_namespace_copy(args.params_file, folder) if args.params_file else None
            extra = with_params_files_read(extra, folder)  # one given after --ros-args reads the same
        except ValueError as error:
            print(f"dmc-mapping run: {error}", file=sys.stderr)
            return 1
        return spin_nodes(names, ros_arguments(params_file, extra), own)


def spin_nodes(names: Sequence[str], init_args: list[str], node_args: Mapping[str, Sequence[str]] | None = None) -> int:
    """The chosen nodes on one executor until Ctrl-C or SIGTERM (``ros.node_main``: a clean stop at
    any moment; each node's module is imported when its turn to start comes). ``node_args``: a node's
    own ROS arguments (``-p name:=value``), which win over ``init_args``."""
    from rclpy.impl.implementation_singleton import rclpy_implementation

    from dmc_mapping.core.visual_map import MapStoreError
    from dmc_mapping.ros.node_main import run_nodes

    def factory(name: str) -> Callable[[], object]:
        own = list((node_args or {}).get(name, ()))
        return lambda: node_class(name)(cli_args=["--ros-args", *own] if own else None)

    # not sys.argv: its -p node:name:=value rules went to their nodes; a start-up a node refuses, or
    # a -p rule of its own that rcl cannot parse, is one line
    refused = (MapStoreError, rclpy_implementation.RCLInvalidROSArgsError)
    return run_nodes([factory(name) for name in names], "dmc-mapping run", init_args, refused)  # type: ignore[list-item]
