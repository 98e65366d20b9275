"""``evaluate scenes --inference-backend``: the default backend gives torch's accuracy on the sample."""

from __future__ import annotations

import argparse
import json
import pathlib

import pytest

from dmc_mapping.evaluation import scenes as command
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE, TINY_BACKBONE


@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.getbasetemp() / "xdg_cache"))


def _evaluate(repo_root: pathlib.Path, out: pathlib.Path, backbone: str, backend: str) -> dict:
    bag = repo_root / "bags" / "traversal_0"
    if not bag.is_dir():
        pytest.skip(f"sample bag {bag} is absent (make bags)")
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    argv = ["--bag", str(bag), "--backbone", backbone, "--device", "cpu", "--threads", "2", "--inference-backend", backend,
            "--precision", "fp32"]  # the backends alike; BF16 moves outputs within the budget only (test_bf16.py)
    args = parser.parse_args([*argv, "--aggregation", "all", "--json", str(out), "--quiet"])
    assert command.run(args) == 0
    return json.loads(out.read_text())


def _accuracies(report: dict) -> list[tuple]:
    return [(r["rule"], r["average_accuracy"], r["undefined_accuracy"], r["macro_f1"]) for r in report["results"]]


def test_default_backend_gives_torchs_accuracy_on_the_sample_tiny(repo_root, tmp_path) -> None:
    reference = _evaluate(repo_root, tmp_path / "torch.json", TINY_BACKBONE, "torch")
    default = _evaluate(repo_root, tmp_path / "auto.json", TINY_BACKBONE, "auto")
    assert (reference["inference_backend"], default["inference_backend"]) == ("torch", "openvino")
    assert _accuracies(default) == _accuracies(reference)


@pytest.mark.real_weights
@pytest.mark.slow
def test_default_backend_gives_torchs_accuracy_on_the_sample(repo_root, tmp_path) -> None:
    reference = _evaluate(repo_root, tmp_path / "torch.json", DEFAULT_BACKBONE, "torch")
    default = _evaluate(repo_root, tmp_path / "auto.json", DEFAULT_BACKBONE, "auto")
    assert default["inference_backend"] == "openvino"
    assert _accuracies(default) == _accuracies(reference)
    assert [r["confusion"] for r in default["results"]] == [r["confusion"] for r in reference["results"]]
