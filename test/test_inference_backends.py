"""Exported inference backends: torch's outputs within FP32 tolerance, the export cache, the options."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dmc_mapping.models import export_cache
from dmc_mapping.models.backbones import BackboneSpec, CheckpointError
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.exported_graphs import load_resmem_head_graph, load_trunk
from dmc_mapping.models.inference_backends import (
    EXPORTED_BACKENDS,
    check_precision,
    resolve_backend,
)
from dmc_mapping.models.resmem_head import ResMemHead, ResMemScorer
from dmc_mapping.models.trunk_types import PREPROCESSINGS, TrunkOutput

TINY = BackboneSpec("tiny")
FP32_TOLERANCE = 1e-4
RNG = np.random.default_rng(3)


@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch):
    """Every test exports into one private cache folder, never into the user's."""
    folder = tmp_path_factory.getbasetemp() / "xdg_cache"
    monkeypatch.setenv("XDG_CACHE_HOME", str(folder))
    return folder / "dmc_mapping" / "exports"


def _frames(n: int) -> list[np.ndarray]:
    return [RNG.integers(0, 256, (90 + 10 * i, 120, 3), dtype=np.uint8) for i in range(n)]


def assert_same_trunk(ours: TrunkOutput, reference: TrunkOutput) -> None:
    torch.testing.assert_close(ours.inputs, reference.inputs, atol=0, rtol=0)
    torch.testing.assert_close(ours.pooled, reference.pooled, atol=FP32_TOLERANCE, rtol=0)
    assert (ours.logits is None) == (reference.logits is None)
    if reference.logits is not None:
        torch.testing.assert_close(ours.logits, reference.logits, atol=FP32_TOLERANCE, rtol=0)
    assert sorted(ours.feature_maps) == sorted(reference.feature_maps)
    for layer, expected in reference.feature_maps.items():
        torch.testing.assert_close(ours.feature_maps[layer], expected, atol=FP32_TOLERANCE, rtol=0)


@pytest.mark.parametrize("backend", EXPORTED_BACKENDS)
def test_exported_trunk_gives_torchs_outputs(backend: str) -> None:
    frames = _frames(5)
    reference = get_engine(TINY, "resmem", "cpu").trunk(frames, batch_size=2)
    engine = get_engine(TINY, "resmem", "cpu", backend=backend, precision="fp32")
    assert engine.backend == backend and engine.backbone is None  # no torch weights held
    assert engine.feature_layers == ("layer3", "layer4") and engine.has_classifier
    assert_same_trunk(engine.trunk(frames, batch_size=3), reference)
    assert engine.feature_dim == reference.pooled.shape[1]


def test_one_engine_per_backend_and_auto_is_openvino_on_the_cpu() -> None:
    openvino = get_engine(TINY, "resmem", "cpu", backend="openvino")
    assert get_engine(TINY, "resmem", "cpu", backend="auto") is openvino
    assert get_engine(TINY, "resmem", "cpu") is not openvino  # torch stays the default of get_engine
    assert get_engine(TINY, "resmem", "cpu", backend="onnxruntime") is not openvino


def test_backend_and_precision_choices_are_checked() -> None:
    assert resolve_backend("auto", "cuda") == "torch"
    with pytest.raises(ValueError, match="runs on the CPU"):
        resolve_backend("openvino", "cuda")
    with pytest.raises(ValueError, match="unknown inference backend"):
        resolve_backend("tensorflow", "cpu")
    with pytest.raises(ValueError, match="int8 needs the openvino backend"):
        check_precision("onnxruntime", "int8")
    with pytest.raises(ValueError, match="unknown precision"):
        check_precision("openvino", "fp16")
    with pytest.raises(ValueError, match="unknown inference backend"):
        get_engine(TINY, "resmem", "cpu", backend="tensorrt")


def _entry_folder(private_cache, backend: str):
    (folder,) = [p for p in private_cache.iterdir() if p.name.startswith(f"trunk-{backend}-fp32-")]
    return folder


@pytest.mark.parametrize("backend", EXPORTED_BACKENDS)
def test_cache_reuses_a_good_entry_and_rebuilds_a_corrupt_one(backend: str, private_cache) -> None:
    preprocessing = PREPROCESSINGS["imagenet"]
    _runner, _interface, first = load_trunk(TINY, preprocessing, backend)
    _runner, _interface, again = load_trunk(TINY, preprocessing, backend)
    assert again.path == first.path and not again.rebuilt
    weights = max((p for p in first.path.iterdir() if p.name != export_cache.MANIFEST), key=lambda p: p.stat().st_size)
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the weights
    weights.write_bytes(bytes(data))
    runner, _interface, rebuilt = load_trunk(TINY, preprocessing, backend)
    assert rebuilt.rebuilt and rebuilt.path == first.path
    frame = _frames(1)
    reference = get_engine(TINY, "imagenet", "cpu").trunk(frame)
    outputs = runner.run({"inputs": reference.inputs.numpy()})
    np.testing.assert_allclose(outputs["pooled"], reference.pooled.numpy(), atol=FP32_TOLERANCE, rtol=0)


def test_cache_rebuilds_a_truncated_manifest_and_keys_by_versions(private_cache, monkeypatch) -> None:
    preprocessing = PREPROCESSINGS["resmem"]
    _r, _i, entry = load_trunk(TINY, preprocessing, "onnxruntime")
    manifest = entry.path / export_cache.MANIFEST
    manifest.write_text(manifest.read_text()[:40])
    _r, _i, rebuilt = load_trunk(TINY, preprocessing, "onnxruntime")
    assert rebuilt.rebuilt
    assert json.loads(manifest.read_text())["fields"]["backend"] == "onnxruntime"
    real_versions = export_cache.library_versions
    monkeypatch.setattr(export_cache, "library_versions", lambda *names: {**real_versions(*names), "torch": "0.0"})
    _r, _i, other = load_trunk(TINY, preprocessing, "onnxruntime")
    assert other.rebuilt and other.path != entry.path  # another library version, another entry


def test_a_changed_checkpoint_is_exported_again(tmp_path) -> None:
    from torchvision.models import resnet18

    checkpoint = tmp_path / "r18.pt"
    torch.manual_seed(0)
    torch.save(resnet18(num_classes=10).state_dict(), checkpoint)
    spec = BackboneSpec("torchvision:resnet18", str(checkpoint))
    _r, interface, first = load_trunk(spec, PREPROCESSINGS["resmem"], "onnxruntime")
    assert interface.feature_dim == 512 and interface.feature_layers == ("layer3", "layer4")
    torch.manual_seed(1)
    torch.save(resnet18(num_classes=10).state_dict(), checkpoint)
    _r, _i, second = load_trunk(spec, PREPROCESSINGS["resmem"], "onnxruntime")
    assert second.rebuilt and second.path != first.path
    with pytest.raises(CheckpointError, match="not found"):
        load_trunk(BackboneSpec("torchvision:resnet18", str(tmp_path / "absent.pt")), PREPROCESSINGS["resmem"], "openvino")


def test_exporting_a_shared_backbone_leaves_the_torch_engine_unchanged(tmp_path) -> None:
    from torchvision.models import resnet18

    checkpoint = tmp_path / "r18_bn.pt"
    torch.manual_seed(2)
    torch.save(resnet18(num_classes=10).state_dict(), checkpoint)
    spec = BackboneSpec("torchvision:resnet18", str(checkpoint))
    frames = _frames(2)
    torch_engine = get_engine(spec, "resmem", "cpu")
    before = torch_engine.trunk(frames).pooled.clone()
    exported = get_engine(spec, "resmem", "cpu", backend="onnxruntime")  # exports the torch engine's backbone
    assert torch_engine.backbone is not None and not torch_engine.backbone.training  # batch-norm stays in eval
    torch.testing.assert_close(torch_engine.trunk(frames).pooled, before, atol=0, rtol=0)
    torch.testing.assert_close(exported.trunk(frames).pooled, before, atol=FP32_TOLERANCE, rtol=0)


def test_cnn_descriptor_from_an_exported_trunk_equals_torchs() -> None:
    from dmc_mapping.models.descriptors import CnnDescriber, CnnDescriptorParams

    params = CnnDescriptorParams(backbone="tiny", layers=("layer3", "layer4"))
    frames = _frames(3)
    reference = CnnDescriber(params, device="cpu").describe(frames)
    ours = CnnDescriber(params, device="cpu", backend="openvino", precision="fp32").describe(frames)
    np.testing.assert_allclose(ours, reference, atol=FP32_TOLERANCE, rtol=0)


@pytest.mark.slow
@pytest.mark.parametrize("backend", EXPORTED_BACKENDS)
def test_exported_resmem_head_gives_torchs_scores(backend: str) -> None:
    torch.manual_seed(5)
    head = ResMemHead().eval()
    frames = [RNG.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(3)]
    reference = ResMemScorer(get_engine(TINY, "resmem", "cpu"), head).score_images(frames)
    runner, _entry = load_resmem_head_graph(lambda: head, "random-head-seed-5", 227, backend)
    engine = get_engine(TINY, "resmem", "cpu", backend=backend, precision="fp32")
    ours = ResMemScorer(engine, runner).score_images(frames, batch_size=2)
    np.testing.assert_allclose(ours, reference, atol=FP32_TOLERANCE, rtol=0)


# --- the real ResNet-152 + ResMem weights on real frames -----------------------------------------


@pytest.fixture(scope="module")
def real_frames(shared_data) -> list[np.ndarray]:
    cv2 = pytest.importorskip("cv2")
    paths = sorted((shared_data / "scene_class_samples").glob("*.png"))[:3]
    paths += sorted((shared_data / "nordland_thumbs" / "summer").glob("*.png"))[:2]
    if len(paths) < 3:
        pytest.skip(f"too few real frames under {shared_data}")
    return [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]


@pytest.mark.real_weights
@pytest.mark.slow
def test_every_backend_equals_torch_on_real_frames_with_the_real_weights(real_frames) -> None:
    from dmc_mapping.models.resmem import get_resmem_scorer

    pytest.importorskip("resmem")
    try:
        torch_scorer = get_resmem_scorer(device="cpu")
    except CheckpointError as error:
        pytest.skip(f"resmem weights unusable here: {error}")
    reference = torch_scorer.engine.trunk(real_frames, batch_size=3)
    reference_scores = torch_scorer.score_trunk(reference)
    for backend in EXPORTED_BACKENDS:
        scorer = get_resmem_scorer(device="cpu", backend=backend, precision="fp32")
        assert scorer.engine.backend == backend
        trunk = scorer.engine.trunk(real_frames, batch_size=3)
        assert_same_trunk(trunk, reference)
        np.testing.assert_allclose(scorer.score_trunk(trunk), reference_scores, atol=FP32_TOLERANCE, rtol=0)
