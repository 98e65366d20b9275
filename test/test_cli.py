"""The dmc-mapping command: lazy resolution, every listed command importable, ROS argument split."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys

import pytest

from dmc_mapping.benchmarks.commands import BENCHMARKS
from dmc_mapping.cli import COMMANDS, main, split_ros_args
from dmc_mapping.evaluation.commands import EXPERIMENTS
from dmc_mapping.nodes.one_process import NODE_CLASSES, ros_arguments


def test_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_no_command_and_unknown_command_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "module_name", sorted({m for table in (COMMANDS, EXPERIMENTS, BENCHMARKS) for m, _ in table.values()})
)
def test_every_listed_module_implements_the_command_protocol(module_name: str) -> None:
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    assert callable(module.run)


def test_help_does_not_import_torch_or_rclpy() -> None:
    code = (
        "import sys; from dmc_mapping.cli import main; main(['--help']); "
        "print('torch' in sys.modules, 'rclpy' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().endswith("False False")


def test_ros_arguments_are_split_off_before_argparse() -> None:
    assert split_ros_args(["--nodes", "a", "--ros-args", "-p", "x:=1"]) == (["--nodes", "a"], ["--ros-args", "-p", "x:=1"])
    assert split_ros_args(["--nodes", "a"]) == (["--nodes", "a"], [])
    assert ros_arguments("p.yaml", ["-p", "x:=1"]) == ["--ros-args", "--params-file", "p.yaml", "-p", "x:=1"]
    assert ros_arguments(None, []) == []


def test_run_refuses_unknown_nodes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--nodes", "dmc_mapper_node,teleporter_node"]) == 2
    assert "teleporter_node" in capsys.readouterr().out
    assert set(NODE_CLASSES) == {"scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node"}


def test_bench_without_a_stage_runs_every_stage_and_gathers_their_json(
    monkeypatch: pytest.MonkeyPatch, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from dmc_mapping.benchmarks import commands

    monkeypatch.setattr(commands, "BENCHMARKS", {"mapper": BENCHMARKS["mapper"]})
    out = tmp_path / "bench.json"
    assert main(["bench", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert set(figures["stages"]) == {"mapper"}
    assert "=== bench mapper ===" in capsys.readouterr().out
    assert figures["stages"]["mapper"]  # the stage's own JSON, not an exit code
