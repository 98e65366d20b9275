"""precision auto / bf16: the split graph, the verdict in the export cache, the choice and its refusals.

The tiny network stands in for ResNet-152 (its verdict has no ResMem figure); tests that need a
CPU with BF16 skip elsewhere, and a CPU without BF16 is simulated by what OpenVINO reports.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from dmc_mapping.models import bf16, export_cache, inference_backends
from dmc_mapping.models.accuracy import BUDGET, AccuracyFigures
from dmc_mapping.models.backbones import BackboneSpec
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.exported_graphs import trunk_entry
from dmc_mapping.models.inference_backends import CUT_INPUT, OPENVINO_FILE, check_precision, split_after_convolutions
from dmc_mapping.models.trunk_types import PREPROCESSINGS

TINY = BackboneSpec("tiny")
RESMEM = PREPROCESSINGS["resmem"]
RNG = np.random.default_rng(23)
needs_bf16 = pytest.mark.skipif(not inference_backends.has_bf16(), reason="OpenVINO reports no BF16 on this CPU")
NO_BF16 = {"device": "a CPU without BF16", "capabilities": ["FP32", "INT8"]}


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg_cache"))
    return tmp_path / "xdg_cache" / "dmc_mapping" / "exports"


def _frames(n: int) -> list[np.ndarray]:
    return [RNG.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(n)]


def _tiny_graph():
    import openvino as ov

    return ov.Core().read_model(str(trunk_entry(TINY, RESMEM, "openvino").file(OPENVINO_FILE)))


def test_the_graph_is_cut_after_a_convolution_and_the_two_parts_give_the_whole() -> None:
    import openvino as ov

    first, rest = split_after_convolutions(_tiny_graph(), 1)
    assert [p.get_friendly_name() for p in rest.get_parameters()] == [CUT_INPUT]
    assert [o.get_any_name() for o in rest.outputs] == [o.get_any_name() for o in _tiny_graph().outputs]
    core = ov.Core()
    inputs = RNG.random((2, 3, 227, 227), dtype=np.float32)
    whole = core.compile_model(_tiny_graph(), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})(inputs)
    middle = core.compile_model(first, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})(inputs)[0]
    parts = core.compile_model(rest, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})({CUT_INPUT: middle})
    for a, b in zip(whole.values(), parts.values(), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)
    assert split_after_convolutions(_tiny_graph(), 11) is None  # tiny has three convolutions


def test_precision_names_and_backends() -> None:
    assert check_precision("openvino", " BF16 ") == "bf16"
    assert check_precision("torch", "auto") == "auto"
    with pytest.raises(ValueError, match="bf16 needs the openvino backend"):
        check_precision("onnxruntime", "bf16")
    with pytest.raises(ValueError, match="unknown precision"):
        check_precision("openvino", "fp16")
    torch_engine = get_engine(TINY, "resmem", "cpu", precision="auto")  # torch: auto is the FP32 reference
    assert (torch_engine.backend, torch_engine.precision) == ("torch", "fp32")
    assert get_engine(TINY, "resmem", "cpu", backend="onnxruntime").precision == "fp32"


def test_without_bf16_auto_is_fp32_and_bf16_is_refused_saying_why(monkeypatch) -> None:
    monkeypatch.setattr(inference_backends, "openvino_cpu", lambda: NO_BF16)
    engine = get_engine(TINY, "resmem", "cpu", backend="openvino", precision="auto")
    assert engine.precision == "fp32" and engine is get_engine(TINY, "resmem", "cpu", backend="openvino",
                                                                precision="fp32")  # fmt: skip
    assert "a CPU without BF16 reports no BF16" in bf16.choose(TINY, RESMEM, "auto").detail  # what a new engine logs
    with pytest.raises(ValueError, match=r"needs a CPU whose OpenVINO plugin reports BF16.*FP32, INT8"):
        get_engine(TINY, "resmem", "cpu", backend="openvino", precision="bf16")


@needs_bf16
def test_auto_measures_a_verdict_once_and_runs_bf16_within_budget(private_cache) -> None:
    engine = get_engine(TINY, "resmem", "cpu", backend="openvino", precision="auto")
    assert engine.precision == "bf16" and engine.exported.runner.precision == "bf16"
    assert get_engine(TINY, "resmem", "cpu", backend="openvino", precision="bf16") is engine  # one engine
    (folder,) = private_cache.glob("bf16_budget-openvino-bf16-*")
    manifest = json.loads((folder / export_cache.MANIFEST).read_text())
    assert manifest["fields"]["cpu"] == inference_backends.openvino_cpu()
    meta = manifest["meta"]
    assert meta["chosen"]["name"] == meta["attempts"][-1]["attempt"] and meta["attempts"][-1]["within_budget"]
    assert "probe photographs" in meta["source"] and meta["frames"] == len(bf16.probe_frames())
    assert meta["attempts"][-1]["pooled_cosine_p5"] >= BUDGET.tightened(bf16.PROBE_SHARE).pooled_cosine_p5
    assert meta["chosen"]["name"] in engine.describe()
    frames = _frames(4)
    reference = get_engine(TINY, "resmem", "cpu", backend="openvino", precision="fp32").trunk(frames)
    cosine = torch.nn.functional.cosine_similarity(engine.trunk(frames).pooled, reference.pooled)
    assert cosine.min() > 0.999  # close to FP32, not equal to it
    assert json.loads((folder / bf16.FIGURES_FILE).read_text())["chosen"] == meta["chosen"]


@needs_bf16
def test_a_verdict_over_budget_leaves_auto_on_fp32_and_refuses_bf16(monkeypatch, private_cache) -> None:
    over = AccuracyFigures(0.99, None, None, 32)
    monkeypatch.setattr(bf16, "compare", lambda reference, candidate: over)
    engine = get_engine(TINY, "imagenet", "cpu", backend="openvino", precision="auto")
    assert engine.precision == "fp32"
    assert "BF16 over the accuracy budget" in engine.describe() and "pooled cosine p5 0.99000" in engine.describe()
    with pytest.raises(RuntimeError, match="precision bf16 refused: BF16 over the accuracy budget"):
        get_engine(TINY, "imagenet", "cpu", backend="openvino", precision="bf16")
    meta = json.loads(next(private_cache.glob("bf16_budget-*/manifest.json")).read_text())["meta"]
    applicable = [a for a in meta["attempts"] if a["applicable"]]
    assert meta["chosen"] is None and len(applicable) >= 2 and not any(a["within_budget"] for a in applicable)
    assert any(not a["applicable"] for a in meta["attempts"])  # tiny has no eleventh convolution


@needs_bf16
def test_a_verdict_is_keyed_by_the_cpu(monkeypatch) -> None:
    here = bf16.budget_fields(TINY, RESMEM)
    monkeypatch.setattr(inference_backends, "openvino_cpu", lambda: {**NO_BF16, "capabilities": ["BF16", "FP32"]})
    assert export_cache.entry_name(bf16.budget_fields(TINY, RESMEM)) != export_cache.entry_name(here)


def _export_models(argv: list[str]) -> int:
    from dmc_mapping.apps import export_models

    parser = argparse.ArgumentParser()
    export_models.add_arguments(parser)
    return export_models.run(parser.parse_args(argv))


@needs_bf16
def test_export_models_measures_bf16_on_a_bag_and_replaces_the_probe_verdict(repo_root, private_cache, capsys) -> None:
    get_engine(TINY, "resmem", "cpu", backend="openvino", precision="auto")  # the probe's verdict first
    bag = repo_root / "bags" / "traversal_0"
    argv = ["--backbone", "tiny", "--precision", "bf16", "--calibration", str(bag), "--heldout-frames", "6",
            "--scene-classes", str(repo_root / "bags" / "scene_classes")]  # fmt: skip
    assert _export_models(argv) == 0
    assert "BF16 verdict (" in capsys.readouterr().out
    (folder,) = private_cache.glob("bf16_budget-openvino-bf16-*")
    meta = json.loads((folder / export_cache.MANIFEST).read_text())["meta"]
    assert meta["source"] == f"6 frames of {bag}" and meta["frames"] == 6
    assert meta["scene_classes"] and meta["attempts"][-1]["scene_top1_agreement"] is not None
    assert _export_models(["--backbone", "tiny", "--precision", "bf16"]) == 2  # bf16 needs the bag
