"""The layer contracts of ``.importlinter`` hold (import-linter, deferred imports included), and
every subpackage of ``dmc_mapping`` is in a layer, so a new one cannot sit outside the contract.
import-linter is a developer tool of the pip environment (``make setup``); a full ROS install that
runs the suite without it skips the first check."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def test_import_contracts_are_kept(repo_root: Path) -> None:
    pytest.importorskip("importlinter", reason="import-linter is not installed (make setup installs it)")
    beside_python = Path(sys.executable).with_name("lint-imports")
    lint_imports = str(beside_python) if beside_python.exists() else shutil.which("lint-imports")
    assert lint_imports, "import-linter is installed but its lint-imports command is not on PATH"
    result = subprocess.run([lint_imports, "--no-cache"], cwd=repo_root, capture_output=True, text=True,
                            timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert "0 broken" in result.stdout


def test_every_subpackage_is_in_a_layer(repo_root: Path) -> None:
    config = configparser.ConfigParser()
    config.read(repo_root / ".importlinter")
    layers = config["importlinter:contract:layers"]["layers"]
    named = {name.strip() for line in layers.splitlines() for name in line.split("|") if name.strip()}
    packages = {p.parent.name for p in (repo_root / "dmc_mapping").glob("*/__init__.py")}
    assert packages <= named, f"subpackages in no layer of .importlinter: {sorted(packages - named)}"
