"""bench soak: a live raw stream from another process into the four nodes, its figures written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_a_short_soak_decides_every_received_frame_and_samples_memory(repo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    result = subprocess.run(
        [sys.executable, "-m", "dmc_mapping.cli", "bench", "soak", "--minutes", "0.2", "--modes", "one",
         "--backbone", "tiny", "--rate", "10", "--rss-period", "2", "--json", str(out)],
        cwd=repo_root, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.exists(), result.stderr[-3000:]
    (run,) = json.loads(out.read_text())["runs"]
    assert run["published"] > 50 and run["mapper_received"] > 0
    assert run["every_received_frame_decided"] and sum(run["decision_reasons"].values()) == run["decided"]
    assert len(run["rss"]["all four"]["samples"]) >= 3
    assert set(run["nodes"]) == {"scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node"}
    assert result.returncode in (0, 1)  # 1: frames were lost in transport, which a loaded machine can do
