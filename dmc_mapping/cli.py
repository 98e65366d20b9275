"""The ``dmc-mapping`` command.

Subcommands are resolved lazily from ``COMMANDS`` so that ``dmc-mapping map info`` does not
import torch or rclpy. Each target module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from contextlib import nullcontext

from dmc_mapping.stop_signals import stop_signals_taken

#: name -> (module implementing it, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("dmc_mapping.apps.demo", "build a map from the sample bag and localize a second traversal"),
    "run": ("dmc_mapping.nodes.one_process", "run the four nodes in one process with one shared inference engine"),
    "map": ("dmc_mapping.apps.map_commands", "inspect or export a map store (info, export)"),
    "convert": ("dmc_mapping.datasets.convert", "convert St. Lucia, Nordland or frame folders to rosbag2"),
    "synth": ("dmc_mapping.datasets.synth", "generate synthetic traversals of a route with known scene classes"),
    "replay": ("dmc_mapping.datasets.replay", "replay a bag (raw CDR, /clock, optional lock-step)"),
    "scene-classes": ("dmc_mapping.datasets.scene_classes", "export reference examples from a labelled traversal"),
    "train-scene": ("dmc_mapping.models.training", "train the triplet embedding head on labelled images"),
    "export-models": ("dmc_mapping.apps.export_models", "export the networks for OpenVINO / ONNX Runtime ahead of time"),
    "evaluate": ("dmc_mapping.evaluation.commands", "the paper's experiments (scenes, localization, cache, mapping, ...)"),
    "report": ("dmc_mapping.evaluation.report", "write the HTML report with plots"),
    "bench": ("dmc_mapping.benchmarks.commands", "stage and pipeline benchmarks"),
}

#: commands that run ROS nodes until Ctrl-C or SIGTERM: the stop signals are taken before their
#: module is imported, so a signal during the imports is a clean stop too (ros.node_main)
NODE_COMMANDS = frozenset({"run"})


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: dmc-mapping <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "dmc-mapping <command> --help for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"dmc-mapping: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, help_ = COMMANDS[name]
    with stop_signals_taken() if name in NODE_COMMANDS else nullcontext():
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"dmc-mapping {name}", description=help_)
        module.add_arguments(parser)
        rest, ros_args = split_ros_args(rest)
        args = parser.parse_args(rest)
        args.ros_args = ros_args
        return int(module.run(args) or 0)


def split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """Split at ``--ros-args``: what follows belongs to rclpy (``-p x:=y``, ``-r a:=b``), not argparse."""
    if "--ros-args" not in argv:
        return argv, []
    index = argv.index("--ros-args")
    return argv[:index], argv[index:]


if __name__ == "__main__":
    sys.exit(main())
