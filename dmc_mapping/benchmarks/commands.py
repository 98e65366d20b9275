"""``dmc-mapping bench [stage]``: stage benchmarks, or all of them with the pipeline as a whole."""

from __future__ import annotations

import argparse

from dmc_mapping.subcommands import add_group_arguments, run_group

BENCHMARKS = {
    "mapper": ("dmc_mapping.benchmarks.mapper", "per-frame cost of the decision and of the map write"),
    "scenes": ("dmc_mapping.benchmarks.scenes", "embedding and classification cost"),
    "memorability": ("dmc_mapping.benchmarks.memorability", "ResMem, staticity, entropy; shared trunk ratio"),
    "localizer": ("dmc_mapping.benchmarks.localizer", "query latency and memory against map size"),
    "datasets": ("dmc_mapping.benchmarks.datasets", "conversion and replay throughput"),
    "pipeline": ("dmc_mapping.benchmarks.pipeline", "all stages and the four nodes as a whole"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_group_arguments(parser, BENCHMARKS, "stage")


def run(args: argparse.Namespace) -> int:
    return run_group(args, BENCHMARKS, "stage", "dmc-mapping bench")
