"""Shared inference engine: ResMem-exact preprocessing, batching, one pass per frame, devices."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from dmc_mapping.models.backbones import BackboneSpec, CheckpointError, resmem_checkpoint_path
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.inference_engine import IMAGENET_MEAN, IMAGENET_STD, InferenceEngine, resolve_device
from dmc_mapping.models.trunk_types import PREPROCESSINGS

TINY = BackboneSpec("tiny")


def _engine(preprocessing: str = "resmem", cache: int = 16) -> InferenceEngine:
    return InferenceEngine(TINY, torch.device("cpu"), PREPROCESSINGS[preprocessing], frame_cache_size=cache)


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    shapes = [(216, 384), (480, 640), (32, 64), (120, 160), (300, 227)]
    return [rng.integers(0, 256, (*shapes[i % len(shapes)], 3), dtype=np.uint8) for i in range(n)]


def test_resmem_preprocessing_reproduces_resmems_own_transform_exactly() -> None:
    """Tolerance 0: the same PIL resize, the same crop offsets, the same /255."""
    from PIL import Image
    from torchvision import transforms

    resmem_transform = transforms.Compose((transforms.Resize((256, 256)), transforms.CenterCrop(227), transforms.ToTensor()))
    engine = _engine()
    frames = _frames(5)
    batch = engine.preprocess(frames)
    assert batch.shape == (5, 3, 227, 227)
    for frame, row in zip(frames, batch, strict=True):
        assert torch.equal(row, resmem_transform(Image.fromarray(frame)))


def test_imagenet_preprocessing_normalises() -> None:
    from PIL import Image
    from torchvision import transforms

    reference = transforms.Compose(
        (
            transforms.Resize((256, 256)),
            transforms.CenterCrop(224),
            transforms.ToTensor(),
            transforms.Normalize(IMAGENET_MEAN, IMAGENET_STD),
        )
    )
    frame = _frames(1)[0]
    row = _engine("imagenet").preprocess([frame])[0]
    assert row.shape == (3, 224, 224)
    assert torch.allclose(row, reference(Image.fromarray(frame)), atol=1e-6)


def test_mono_frames_are_replicated_to_rgb() -> None:
    engine = _engine()
    grey = np.random.default_rng(1).integers(0, 256, (40, 60), dtype=np.uint8)
    as_rgb = np.repeat(grey[:, :, None], 3, axis=2)
    assert torch.equal(engine.preprocess([grey]), engine.preprocess([as_rgb]))
    assert torch.equal(engine.preprocess([grey[:, :, None]]), engine.preprocess([as_rgb]))


@pytest.mark.parametrize(
    ("image", "reason"),
    [
        (np.zeros((10, 10, 3), np.float32), "uint8"),
        (np.zeros((10, 10, 4), np.uint8), "shape"),
        (np.zeros((0, 10, 3), np.uint8), "empty"),
        (np.zeros((2, 10, 10, 3), np.uint8), "shape"),
        ("not an image", "numpy"),
    ],
)
def test_bad_frames_raise_value_errors(image: object, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        _engine().preprocess([image])  # type: ignore[list-item]


def test_empty_batches_and_bad_batch_sizes_are_refused() -> None:
    engine = _engine()
    with pytest.raises(ValueError, match="no images"):
        engine.trunk([])
    with pytest.raises(ValueError, match="batch_size"):
        engine.trunk(_frames(1), batch_size=0)


def test_trunk_shapes_and_rows() -> None:
    engine = _engine()
    out = engine.trunk(_frames(3))
    assert len(out) == 3
    assert out.inputs.shape == (3, 3, 227, 227)
    assert out.pooled.shape == (3, engine.feature_dim)
    assert out.logits is not None and out.logits.shape == (3, 1000)
    assert set(out.feature_maps) == {"layer3", "layer4"}
    row = out.row(1)
    assert row.pooled.shape == (1, engine.feature_dim)
    assert torch.equal(row.feature_maps["layer4"][0], out.feature_maps["layer4"][1])
    assert not out.pooled.requires_grad


def test_batching_equals_single_frames_and_counts_passes() -> None:
    engine = _engine()
    frames = _frames(7)
    batched = engine.trunk(frames, batch_size=3)
    assert engine.pass_count == 3  # ceil(7 / 3)
    singles = torch.cat([engine.trunk([f], batch_size=1).pooled for f in frames])
    assert engine.pass_count == 10
    assert torch.allclose(batched.pooled, singles, atol=1e-5)
    features = engine.pooled_features(frames)
    assert features.dtype == np.float32 and features.shape == (7, engine.feature_dim)


def test_trunk_for_frame_runs_one_pass_for_two_threads() -> None:
    engine = _engine()
    frame = _frames(1)[0]
    second_started = threading.Event()
    original_trunk = engine.trunk

    def slow_trunk(images, batch_size=8):
        # hold the first caller inside its pass until the second caller is on its way in
        second_started.wait(timeout=10)
        return original_trunk(images, batch_size)

    engine.trunk = slow_trunk  # type: ignore[method-assign]
    results: list[object] = [None, None]

    def ask(slot: int) -> None:
        if slot == 1:
            second_started.set()
        results[slot] = engine.trunk_for_frame((1_000, "camera"), frame)

    first = threading.Thread(target=ask, args=(0,))
    first.start()
    second = threading.Thread(target=ask, args=(1,))
    second.start()
    first.join(timeout=30)
    second.join(timeout=30)
    assert engine.pass_count == 1
    assert results[0] is results[1] is not None
    # a third ask for the same key is served from the cache, another key computes
    engine.trunk_for_frame((1_000, "camera"), frame)
    assert engine.pass_count == 1
    engine.trunk_for_frame((1_001, "camera"), frame)
    assert engine.pass_count == 2


def test_frame_cache_is_bounded_lru() -> None:
    engine = _engine(cache=2)
    frame = _frames(1)[0]
    for key in (1, 2, 1, 3):  # 1 is refreshed by its second ask, so 2 is the one evicted
        engine.trunk_for_frame(key, frame)
    assert engine.pass_count == 3
    engine.trunk_for_frame(1, frame)
    assert engine.pass_count == 3
    engine.trunk_for_frame(2, frame)
    assert engine.pass_count == 4


def test_a_key_reused_for_other_pixels_is_recomputed() -> None:
    """Two replays sharing stamps must not get each other's trunk."""
    engine = _engine()
    first, second = _frames(2)
    a = engine.trunk_for_frame((5, "camera"), first)
    b = engine.trunk_for_frame((5, "camera"), second[: first.shape[0], : first.shape[1]].copy())
    assert engine.pass_count == 2 and engine.key_collisions == 1
    assert not torch.equal(a.pooled, b.pooled)
    assert engine.trunk_for_frame((5, "camera"), first.copy()) is not a  # the entry now holds the second frame
    assert engine.pass_count == 3


def test_failures_reach_the_caller_and_are_not_cached() -> None:
    engine = _engine()
    bad = np.zeros((5, 5, 3), np.float64)
    for _ in range(2):
        with pytest.raises(ValueError, match="uint8"):
            engine.trunk_for_frame("bad", bad)
    engine.trunk_for_frame("bad", _frames(1)[0])  # the key is usable once the frame is valid
    assert engine.pass_count == 1


def test_resolve_device() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("AUTO").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA GPU"):
            resolve_device("cuda")


def test_get_engine_shares_one_engine_per_configuration() -> None:
    resmem_engine = get_engine(TINY, "resmem", "cpu")
    assert get_engine(TINY, "resmem", "cpu") is resmem_engine
    imagenet_engine = get_engine(TINY, "imagenet", "cpu")
    assert imagenet_engine is not resmem_engine
    assert imagenet_engine.backbone is resmem_engine.backbone  # same weights, loaded once
    with pytest.raises(ValueError, match="unknown preprocessing"):
        get_engine(TINY, "caffe", "cpu")
    with pytest.raises(ValueError, match="threads"):
        get_engine(TINY, "resmem", "cpu", threads=-1)


def test_get_engine_is_thread_safe() -> None:
    spec = BackboneSpec("tiny", checkpoint_path="")  # equal to TINY: same key
    engines: list[InferenceEngine] = []
    threads = [threading.Thread(target=lambda: engines.append(get_engine(spec, "resmem", "cpu"))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert len(engines) == 4 and all(e is engines[0] for e in engines)


@pytest.mark.real_weights
@pytest.mark.slow
def test_resnet152_engine_on_real_weights() -> None:
    try:
        resmem_checkpoint_path()
    except CheckpointError as exc:
        pytest.skip(str(exc))
    engine = get_engine(BackboneSpec(), "resmem", "cpu", threads=2)
    assert engine.feature_dim == 2048
    out = engine.trunk(_frames(2), batch_size=2)
    assert out.pooled.shape == (2, 2048)
    assert out.logits is not None and out.logits.shape == (2, 1000)
    assert out.feature_maps["layer3"].shape[1:] == (1024, 15, 15)
    assert out.feature_maps["layer4"].shape[1:] == (2048, 8, 8)
    with torch.inference_mode():  # engine outputs are inference tensors
        assert torch.allclose(engine.backbone.network.fc(out.pooled), out.logits, atol=1e-4)
    assert torch.isfinite(out.pooled).all()


def test_bench_scenes_runs_and_writes_its_figures(tmp_path) -> None:
    import argparse
    import json

    from dmc_mapping.benchmarks import scenes as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "bench.json"
    args = parser.parse_args(
        ["--backbone", "tiny", "--devices", "cpu", "--repeats", "1", "--references", "10", "--json", str(out)]
    )
    assert bench.run(args) == 0
    report = json.loads(out.read_text())
    cpu = report["embedding"]["cpu (cpu)"]
    assert cpu["embed_ms_per_frame_batch1"] > 0 and cpu["embed_ms_per_frame_batch8"] > 0
    assert report["classification"]["classify_ms_mean_distance_d64"] > 0


def test_bench_scenes_runs_on_an_exported_backend(tmp_path, monkeypatch) -> None:
    import argparse
    import json

    from dmc_mapping.benchmarks import scenes as bench

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg_cache"))
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "bench.json"
    argv = ["--backbone", "tiny", "--devices", "cpu", "--repeats", "1", "--references", "10", "--json", str(out)]
    assert bench.run(parser.parse_args([*argv, "--inference-backend", "openvino"])) == 0
    report = json.loads(out.read_text())
    # the default precision is auto: BF16 where this CPU has it and the tiny trunk stays within budget
    expected = get_engine(TINY, "resmem", "cpu", backend="openvino", precision="auto").precision
    assert report["inference_backend"] == {"cpu": f"openvino {expected}"}
    assert report["embedding"]["cpu (cpu)"]["embed_ms_per_frame_batch8"] > 0
