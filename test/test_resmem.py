"""ResMem on the shared trunk: equality with the original network, sharing, checkpoint errors."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from dmc_mapping.models.backbones import BackboneSpec, CheckpointError
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.resmem import get_resmem_scorer
from dmc_mapping.models.resmem_head import ResMemHead, ResMemScorer, load_resmem_head

torch.set_num_threads(2)
RNG = np.random.default_rng(11)


def random_head() -> ResMemHead:
    torch.manual_seed(5)
    return ResMemHead().eval()


@pytest.fixture(scope="module")
def tiny_scorer() -> ResMemScorer:
    """ResMem's head (random weights) on the tiny trunk: the sharing logic at toy cost."""
    return ResMemScorer(get_engine(BackboneSpec("tiny"), "resmem", "cpu"), random_head())


def frames(n: int, size: tuple[int, int] = (96, 128)) -> list[np.ndarray]:
    return [RNG.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(n)]


def test_head_scores_lie_in_unit_interval_for_a_batch(tiny_scorer: ResMemScorer) -> None:
    images = [*frames(3), np.zeros((1, 300, 3), np.uint8), np.full((40, 1, 3), 255, np.uint8)]
    scores = tiny_scorer.score_images(images, batch_size=2)
    assert scores.shape == (5,) and np.all((scores > 0) & (scores < 1))


def test_score_frame_runs_the_trunk_once_per_key(tiny_scorer: ResMemScorer) -> None:
    engine = tiny_scorer.engine
    image = frames(1)[0]
    before = engine.pass_count
    first = tiny_scorer.score_frame(("cam", 1), image)
    pooled = engine.trunk_for_frame(("cam", 1), image).pooled  # a second consumer of the same frame
    again = tiny_scorer.score_frame(("cam", 1), image)
    assert engine.pass_count == before + 1
    assert first == again
    assert pooled.shape == (1, engine.feature_dim)


def test_concurrent_consumers_of_a_frame_share_one_pass(tiny_scorer: ResMemScorer) -> None:
    engine = tiny_scorer.engine
    image = frames(1)[0]
    before = engine.pass_count
    results: list[object] = []
    barrier = threading.Barrier(4)

    def consumer(use_resmem: bool) -> None:
        barrier.wait()
        key = ("cam", 99)
        results.append(tiny_scorer.score_frame(key, image) if use_resmem else engine.trunk_for_frame(key, image))

    threads = [threading.Thread(target=consumer, args=(i % 2 == 0,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert len(results) == 4
    assert engine.pass_count == before + 1


def test_scorer_refuses_an_engine_with_other_preprocessing() -> None:
    engine = get_engine(BackboneSpec("tiny"), "imagenet", "cpu")
    with pytest.raises(ValueError, match="resmem"):
        ResMemScorer(engine, random_head())


def test_checkpoint_without_head_is_refused_naming_the_keys(tmp_path) -> None:
    path = tmp_path / "trunk_only.pt"
    torch.save({"features.conv1.weight": torch.zeros(64, 3, 7, 7)}, path)
    with pytest.raises(CheckpointError, match=r"trunk_only\.pt.*missing.*conv1\.weight"):
        load_resmem_head(path)


def test_checkpoint_with_wrong_shapes_is_refused(tmp_path) -> None:
    path = tmp_path / "misshapen.pt"
    torch.save({"fc12.weight": torch.zeros(2, 256), "fc12.bias": torch.zeros(1)}, path)
    with pytest.raises(CheckpointError, match=r"fc12\.weight: \(2, 256\) vs \(1, 256\)"):
        load_resmem_head(path)


def test_corrupt_or_missing_checkpoint_is_a_checkpoint_error(tmp_path) -> None:
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a torch file at all")
    with pytest.raises(CheckpointError, match=r"corrupt\.pt"):
        load_resmem_head(corrupt)
    with pytest.raises(CheckpointError, match=r"absent\.pt"):
        load_resmem_head(tmp_path / "absent.pt")


# --- the real ResMem weights shipped in the resmem package ---------------------------------------


@pytest.fixture(scope="module")
def real_scorer() -> ResMemScorer:
    pytest.importorskip("resmem")
    try:
        return get_resmem_scorer(device="cpu")
    except CheckpointError as error:
        pytest.skip(f"resmem weights unusable here: {error}")


@pytest.fixture(scope="module")
def real_frames(shared_data) -> list[np.ndarray]:
    cv2 = pytest.importorskip("cv2")
    samples = shared_data / "scene_class_samples"
    names = [
        "oxford_pedestrian_crossing_frame_with_annotation_box.png",
        "nordland_tunnel_frame_with_annotation_box.png",
        "edinburgh_roundabout_frame_with_annotation_box.png",
    ]
    images = [cv2.cvtColor(cv2.imread(str(samples / n)), cv2.COLOR_BGR2RGB) for n in names]
    images.append(cv2.imread(str(shared_data / "nordland_thumbs" / "summer" / "images-05000.png"), cv2.IMREAD_COLOR_RGB))
    return images


@pytest.fixture(scope="module")
def original_resmem():
    """The resmem package's own network, built without downloads and loaded with weights_only."""
    resmem = pytest.importorskip("resmem")
    import torchvision

    real_load = torch.load
    patch = pytest.MonkeyPatch()
    # Its constructor asks for resnet152(pretrained=False) (gone from torchvision) and torch.load without
    # weights_only: give it a weight-less ResNet-152 and a weights_only load of the same file.
    patch.setattr(resmem, "resnet152", lambda pretrained: torchvision.models.resnet152())
    patch.setattr(torch, "load", lambda *a, **k: real_load(*a, **{**k, "weights_only": True}))
    try:
        model = resmem.ResMem(pretrained=True).eval()
    finally:
        patch.undo()
    return model


@pytest.mark.real_weights
@pytest.mark.slow
def test_equals_the_original_resmem_forward(real_scorer, real_frames, original_resmem) -> None:
    import resmem
    from PIL import Image

    trunk = real_scorer.engine.trunk(real_frames)
    ours = real_scorer.score_trunk(trunk)
    with torch.inference_mode():
        theirs = original_resmem(trunk.inputs).squeeze(1).double().numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-5, rtol=0)
    # The engine's preprocessing is ResMem's own transform, on the PIL images it was trained with.
    reference = torch.stack([resmem.transformer(Image.fromarray(f)) for f in real_frames])
    torch.testing.assert_close(trunk.inputs, reference, atol=1e-6, rtol=0)


@pytest.mark.real_weights
@pytest.mark.slow
def test_real_scores_are_in_open_unit_interval_and_deterministic(real_scorer, real_frames) -> None:
    first = real_scorer.score_images(real_frames, batch_size=len(real_frames))
    second = np.array([real_scorer.score_frame(("determinism", i), f) for i, f in enumerate(real_frames[:2])])
    assert np.all((first > 0) & (first < 1))
    np.testing.assert_allclose(first[:2], second, atol=1e-6, rtol=0)  # batched or alone, run again: same
    assert len(set(np.round(first, 4))) == len(first)  # a real network tells these scenes apart


@pytest.mark.real_weights
@pytest.mark.slow
def test_shared_trunk_equals_separate_computations(real_scorer, real_frames) -> None:
    """Scene embedding (pooled trunk, L2-normalised) and ResMem from one pass equal what a separate
    engine computes for each of them, and the shared engine ran one pass for both consumers."""
    shared = real_scorer.engine
    frame = real_frames[0]
    before = shared.pass_count
    memorability = real_scorer.score_frame(("shared", 1), frame)
    embedding = torch.nn.functional.normalize(shared.trunk_for_frame(("shared", 1), frame).pooled, dim=1)
    assert shared.pass_count == before + 1

    separate = InferenceEngine(shared.spec, torch.device("cpu"), shared.preprocessing)
    separate_memorability = float(ResMemScorer(separate, real_scorer.head).score_trunk(separate.trunk([frame]))[0])
    separate_embedding = torch.nn.functional.normalize(separate.trunk([frame]).pooled, dim=1)
    assert separate.pass_count == 2
    assert memorability == pytest.approx(separate_memorability, abs=1e-5)
    torch.testing.assert_close(embedding, separate_embedding, atol=1e-5, rtol=0)


@pytest.mark.real_weights
@pytest.mark.slow
def test_bench_memorability_reports_the_shared_pair_ratio(real_scorer, tmp_path) -> None:
    import json

    from dmc_mapping.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "memorability", "--frames", "1", "--width", "160", "--height", "120", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["shared_trunk_passes_per_frame"] == 1.0
    assert {"resmem_torch", "resmem_head_only", "entropy", "pair_shared", "pair_apart"} <= set(figures)
    assert set(figures["ratios"]) >= {"pair_shared_over_resmem", "pair_apart_over_shared"}  # figures, not a timing test
