"""``dmc-mapping run``: the four nodes in one process, started as a user would start them."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from helpers_process import interrupt, start_node_process

from dmc_mapping.ros.harness import RosHarness

pytestmark = [pytest.mark.ros, pytest.mark.slow]

NODES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")


def test_run_starts_all_four_nodes_in_one_process_and_stops_cleanly(repo_root: Path, tmp_path: Path) -> None:
    overrides = [
        "-p", f"scene_classifier_node:scene_classes_dir:={repo_root / 'bags' / 'scene_classes'}",
        "-p", "scene_classifier_node:backbone:=tiny",
        "-p", "memorability_node:w_memorability:=0.0",
        "-p", f"dmc_mapper_node:map_path:={tmp_path / 'run.db'}",
        "-p", f"localizer_node:map_path:={tmp_path / 'absent.db'}",
    ]
    command = [
        sys.executable, "-m", "dmc_mapping.cli", "run",
        "--params-file", str(repo_root / "config" / "dmc_mapping.yaml"), "--ros-args", *overrides,
    ]
    process = start_node_process(command, tmp_path)
    harness = RosHarness("one_process_probe", spin_in_thread=False)
    diagnostics = harness.watch_diagnostics()

    def reporting() -> set[str]:
        with diagnostics.lock:
            return {name.lstrip("/") for name in diagnostics.latest}

    try:
        harness.spin_until(lambda: reporting().issuperset(NODES) or process.poll() is not None, 120.0)
        assert reporting().issuperset(NODES), f"only {sorted(reporting())} reported; process exit {process.poll()}"
    finally:
        output = interrupt(process)
        harness.close()
    assert process.returncode == 0, output[-3000:]
