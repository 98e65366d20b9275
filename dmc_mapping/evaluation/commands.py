"""``dmc-mapping evaluate <experiment>``: the paper's experiments."""

from __future__ import annotations

import argparse

from dmc_mapping.subcommands import add_group_arguments, run_group

EXPERIMENTS = {
    "scenes": ("dmc_mapping.evaluation.scenes", "scene retrieval accuracy (paper Tables II/III protocol)"),
    "localization": ("dmc_mapping.evaluation.localization", "localize a traversal against a map (Tables IV/V)"),
    "cache": ("dmc_mapping.evaluation.cache", "run the networks once over traversals and cache per-frame scores"),
    "mapping": ("dmc_mapping.evaluation.mapping", "scene-class inclusion against map share (Figures 7/8)"),
    "localization-sweep": ("dmc_mapping.evaluation.localization_sweep", "localization change against distance maps"),
    "live-localization": ("dmc_mapping.evaluation.live_localization",
                          "the mapper and the localizer nodes on two traversals at real rate: R@1, error, calibration"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_group_arguments(parser, EXPERIMENTS, "experiment")


def run(args: argparse.Namespace) -> int:
    return run_group(args, EXPERIMENTS, "experiment", "dmc-mapping evaluate")
