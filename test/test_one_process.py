"""``dmc-mapping run``: the four nodes in one process, started as a user would start them, and
stopped by Ctrl-C or SIGTERM at any moment of their start-up or their spinning."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest
from helpers_process import interrupt, start_node_process, takes_stop_signals

from dmc_mapping.ros.harness import RosHarness

pytestmark = [pytest.mark.ros, pytest.mark.slow]

NODES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")


def _run_command(repo_root: Path, folder: Path) -> list[str]:
    overrides = [
        "-p", f"scene_classifier_node:scene_classes_dir:={repo_root / 'bags' / 'scene_classes'}",
        "-p", "scene_classifier_node:backbone:=tiny",
        "-p", "memorability_node:w_memorability:=0.0",
        "-p", f"dmc_mapper_node:map_path:={folder / 'run.db'}",
        "-p", f"localizer_node:map_path:={folder / 'absent.db'}",
    ]
    return [
        sys.executable, "-m", "dmc_mapping.cli", "run",
        "--params-file", str(repo_root / "config" / "dmc_mapping.yaml"), "--ros-args", *overrides,
    ]


def _stopped_cleanly(process, output: str) -> None:
    assert process.returncode == 0, f"exit {process.returncode}:\n{output[-3000:]}"
    for trace in ("Traceback", "terminate called", "Aborted", "RCLError"):
        assert trace not in output, output[-3000:]


def _run_until_all_four_report_then_stop(repo_root: Path, folder: Path, signum: int) -> None:
    """Start ``dmc-mapping run``, wait until the four nodes report on /diagnostics, stop it with ``signum``."""
    process = start_node_process(_run_command(repo_root, folder), folder)
    harness = RosHarness("one_process_probe", spin_in_thread=False)
    diagnostics = harness.watch_diagnostics()

    def reporting() -> set[str]:
        with diagnostics.lock:
            return {name.lstrip("/") for name in diagnostics.latest}

    try:
        harness.spin_until(lambda: reporting().issuperset(NODES) or process.poll() is not None, 120.0)
        assert reporting().issuperset(NODES), f"only {sorted(reporting())} reported; process exit {process.poll()}"
    finally:
        output = interrupt(process, signum)
        harness.close()
    _stopped_cleanly(process, output)


def test_run_starts_all_four_nodes_in_one_process_and_stops_cleanly(repo_root: Path, tmp_path: Path) -> None:
    _run_until_all_four_report_then_stop(repo_root, tmp_path, signal.SIGINT)


#: seconds after the run took the stop signals (while it imports its nodes, builds the networks,
#: opens the map, spins) at which it is interrupted: 20 moments from its first to its start-up's end
DELAYS_S = [0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7, 0.9, 1.1, 1.4, 1.7, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.5, 8.0]


def test_ctrl_c_at_any_moment_of_the_start_up_or_the_spinning_exits_0(repo_root: Path, tmp_path: Path) -> None:
    """20 runs, each interrupted once at its own moment: no traceback, no abort, status 0. The delay
    counts from when the process handles the stop signals (before that Python is still starting)."""
    failures = []
    for index, delay_s in enumerate(DELAYS_S):
        folder = tmp_path / f"run{index}"
        folder.mkdir()
        process = start_node_process(_run_command(repo_root, folder), folder)
        if not takes_stop_signals(process):
            failures.append(f"{delay_s} s: the process never took SIGTERM (exit {process.poll()})")
        time.sleep(delay_s)  # the moment of the interruption is what varies, not a wait for a condition
        output = interrupt(process)
        try:
            _stopped_cleanly(process, output)
        except AssertionError as failure:
            failures.append(f"{delay_s} s: {failure}")
    assert not failures, "\n".join(failures)


def test_sigterm_while_the_nodes_spin_exits_0(repo_root: Path, tmp_path: Path) -> None:
    """What ros2 launch, systemd and docker stop a process with."""
    _run_until_all_four_report_then_stop(repo_root, tmp_path, signal.SIGTERM)


#: moments after a console script took the stop signals, while it still imports its node's module
#: (rclpy, numpy, OpenCV: about half a second) and then constructs the node
CONSOLE_DELAYS_S = [0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.8]


def test_a_console_script_interrupted_while_it_imports_its_node_exits_0(tmp_path: Path) -> None:
    """The console scripts take the signals before the node's imports (nodes.console_scripts): no
    KeyboardInterrupt traceback from inside an import."""
    executable = str(Path(sys.executable).with_name("dmc_mapper_node"))
    failures = []
    for index, delay_s in enumerate(CONSOLE_DELAYS_S):
        folder = tmp_path / f"run{index}"
        folder.mkdir()
        process = start_node_process([executable, "--ros-args", "-p", f"map_path:={folder / 'map.db'}"], folder)
        if not takes_stop_signals(process):
            failures.append(f"{delay_s} s: the process never took SIGTERM (exit {process.poll()})")
        time.sleep(delay_s)  # the moment of the interruption is what varies, not a wait for a condition
        output = interrupt(process)
        try:
            _stopped_cleanly(process, output)
        except AssertionError as failure:
            failures.append(f"{delay_s} s: {failure}")
    assert not failures, "\n".join(failures)
