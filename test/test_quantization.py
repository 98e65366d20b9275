"""The INT8 accuracy budget (pure figures), its refusal, and export-models on the tiny network."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from dmc_mapping.models.accuracy import AccuracyBudget, AccuracyFigures, compare_outputs, cosine_rows
from dmc_mapping.models.backbones import BackboneSpec
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.quantization import load_int8_trunk
from dmc_mapping.models.trunk_types import PREPROCESSINGS

TINY = BackboneSpec("tiny")


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg_cache"))


def test_cosine_rows_handles_scale_sign_and_zero_rows() -> None:
    a = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 0.0], [1.0, 0.0]])
    b = np.array([[3.0, 0.0], [-1.0, -1.0], [0.0, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(cosine_rows(a, b), [1.0, -1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="one shape"):
        cosine_rows(a, b[:2])


def test_compare_outputs_gives_the_three_budget_figures() -> None:
    rng = np.random.default_rng(0)
    reference = rng.normal(size=(100, 16))
    candidate = reference.copy()
    candidate[:10] = rng.normal(size=(10, 16))  # 10 % of the frames far off: the 5th percentile sees them
    memorability = np.linspace(0.7, 0.9, 100)
    shifted = memorability + np.where(np.arange(100) < 3, 0.05, 0.001)  # only 3 % off: p95 ignores them
    labels = ["a"] * 100
    figures = compare_outputs(reference, candidate, memorability, shifted, labels, ["b"] + ["a"] * 99)
    assert figures.pooled_cosine_p5 < 0.9
    assert figures.memorability_abs_delta_p95 == pytest.approx(0.001)
    assert figures.scene_top1_agreement == pytest.approx(0.99)
    assert figures.frames == 100
    assert not figures.within()  # the pooled cosine breaks the budget
    same = compare_outputs(reference, reference, memorability, shifted, labels, labels)
    assert same.within() and same.pooled_cosine_p5 == pytest.approx(1.0)
    with pytest.raises(ValueError, match="labels"):
        compare_outputs(reference, reference, reference_labels=labels, labels=labels[:5])


def test_budget_limits_are_inclusive_and_missing_figures_are_not_judged() -> None:
    budget = AccuracyBudget()
    assert (budget.pooled_cosine_p5, budget.memorability_abs_delta_p95, budget.scene_top1_agreement) == (0.999, 0.005, 0.99)
    at_limits = AccuracyFigures(0.999, 0.005, 0.99, 40)
    assert at_limits.within(budget)
    assert not AccuracyFigures(0.9989, 0.005, 0.99, 40).within(budget)
    assert not AccuracyFigures(0.999, 0.0051, 0.99, 40).within(budget)
    assert not AccuracyFigures(0.999, 0.005, 0.985, 40).within(budget)
    assert AccuracyFigures(0.9995, None, None, 40).within(budget)  # no classifier, no scene classes
    assert "ResMem |delta| p95 0.0050" in at_limits.describe()


def test_int8_without_a_cached_model_refuses_and_says_how_to_build_one() -> None:
    with pytest.raises(RuntimeError, match="export-models --precision int8 --calibration BAG"):
        load_int8_trunk(TINY, PREPROCESSINGS["resmem"])
    with pytest.raises(RuntimeError, match="within the accuracy budget"):
        get_engine(TINY, "resmem", "cpu", backend="openvino", precision="int8")


def _export_models(argv: list[str]) -> int:
    from dmc_mapping.apps import export_models

    parser = argparse.ArgumentParser()
    export_models.add_arguments(parser)
    return export_models.run(parser.parse_args(argv))


def test_export_models_builds_every_backend_and_prints_where(tmp_path, capsys) -> None:
    assert _export_models(["--backbone", "tiny"]) == 0
    out = capsys.readouterr().out
    exports = tmp_path / "xdg_cache" / "dmc_mapping" / "exports"
    assert f"export cache: {exports}" in out
    for backend in ("openvino", "onnxruntime"):
        (folder,) = exports.glob(f"trunk-{backend}-fp32-*")
        assert str(folder) in out and (folder / "manifest.json").is_file()
    assert _export_models(["--backbone", "tiny", "--inference-backend", "onnxruntime"]) == 0
    assert "exporting" not in capsys.readouterr().err  # the second run finds verified entries


def test_export_models_int8_needs_a_calibration_bag(capsys) -> None:
    assert _export_models(["--backbone", "tiny", "--precision", "int8"]) == 2
    assert "--calibration BAG" in capsys.readouterr().err
