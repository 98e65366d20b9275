"""The mapping experiment on small synthetic caches whose answers are known in advance.

``synthetic_cache`` (also used by the localization-sweep and report tests) builds a straight route
of frames 1.5 m apart with four scene-class blocks of 10 frames in plain road. Its scene embeddings
are one-hot per class (plus a little noise), so classification with references drawn from the
traversal is perfect; its descriptors vary smoothly with position, so the nearest keyframe in
descriptor space is the nearest in metres.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dmc_mapping.cli import main
from dmc_mapping.core.sampling import Reason, Strategy
from dmc_mapping.evaluation.cache import ScoreCache, TraversalInfo
from dmc_mapping.evaluation.mapping import (
    MappingExperiment,
    MappingSettings,
    draw_references,
    scene_frames,
)

CLASSES = ("four_way_junction", "pedestrian_crossing", "roundabout", "t_junction", "undefined")
BLOCK_STARTS = (20, 60, 100, 140)
BLOCK = 10
STEP_M = 1.5
FINGERPRINT = {"backbone": "synthetic", "reference_classes": "none", "descriptors": "place"}


def route_labels(frames: int = 200) -> list[str]:
    labels = ["undefined"] * frames
    for cls, start in zip(CLASSES[:4], BLOCK_STARTS, strict=True):
        for i in range(start, min(start + BLOCK, frames)):
            labels[i] = cls
    return labels


def place_descriptor(x: np.ndarray) -> np.ndarray:
    """Random Fourier features of the position: smooth in x, so descriptor and metric neighbours agree."""
    rng = np.random.default_rng(1234)
    wavelengths = rng.uniform(6.0, 60.0, 32)
    phases = rng.uniform(0, 2 * np.pi, 32)
    features = np.cos(2 * np.pi * x[:, None] / wavelengths[None, :] + phases[None, :])
    return (features / np.linalg.norm(features, axis=1, keepdims=True)).astype(np.float32)


def traversal_rows(labels: list[str], seed: int, memorability: np.ndarray | None = None, noise: float = 0.01,
                   ) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = len(labels)
    x = np.arange(n) * STEP_M
    onehot = np.zeros((n, len(CLASSES)), np.float32)
    onehot[np.arange(n), [CLASSES.index(label) for label in labels]] = 1.0
    embedding = onehot + noise * rng.standard_normal(onehot.shape).astype(np.float32)
    mem = np.full(n, 0.5, np.float32) if memorability is None else np.asarray(memorability, np.float32)
    distances = np.linalg.norm(embedding[:, None, :] - np.eye(len(CLASSES))[None], axis=2).astype(np.float32)
    thumbs = np.zeros((n, 12, 16, 3), np.uint8)
    thumbs[..., 0] = (np.arange(n) % 256)[:, None, None]
    return {
        "stamp_ns": 1_000_000_000 * (seed + 1) * 1000 + np.arange(n, dtype=np.int64) * 100_000_000,
        "position": np.stack([x, np.zeros(n), np.zeros(n)], axis=1),
        "path_position": x.copy(),
        "scene_distances": distances,
        "scene_embedding": embedding,
        "memorability": mem,
        "entropy": np.full(n, 0.5, np.float32),
        "staticity": np.ones(n, np.float32),
        "memorability_score": mem,
        "thumbnails": thumbs,
        "descriptor.place": place_descriptor(x) + 0.002 * rng.standard_normal((n, 32)).astype(np.float32),
    }


def synthetic_cache(traversals: int = 1, frames: int = 200, memorability: np.ndarray | None = None,
                    fingerprint: dict[str, str] | None = None) -> ScoreCache:
    cache = ScoreCache.empty(fingerprint or FINGERPRINT, CLASSES, {"place": "cosine"}, {"backbone": "synthetic"},
                             len(CLASSES), (12, 16))
    labels = route_labels(frames)
    for t in range(traversals):
        cache.add_traversal(TraversalInfo(f"t{t}", "synthetic", frames, {}, "synthetic"),
                            traversal_rows(labels, seed=t, memorability=memorability), labels)
    return cache


@pytest.fixture(scope="module")
def frames():
    return synthetic_cache().traversal("t0")


def experiment(frames, **settings) -> MappingExperiment:
    return MappingExperiment(frames, CLASSES, MappingSettings(**settings))


def test_draw_references_takes_the_fractions_per_class_and_is_seeded():
    labels = np.asarray(route_labels())
    a = draw_references(labels, np.random.default_rng(3), 0.25, 0.1)
    b = draw_references(labels, np.random.default_rng(3), 0.25, 0.1)
    assert np.array_equal(a, b)
    for cls in CLASSES[:4]:
        assert np.count_nonzero(a & (labels == cls)) == round(0.25 * BLOCK)
    assert np.count_nonzero(a & (labels == "undefined")) == round(0.1 * 160)
    assert not np.array_equal(a, draw_references(labels, np.random.default_rng(4), 0.25, 0.1))


def test_perfect_classifier_context_includes_every_scene_frame_the_map_allows(frames):
    exp = experiment(frames)
    for seed in range(3):
        selection = exp.select(Strategy.CONTEXT, 1.0, seed)
        assert exp.inclusion(selection) == pytest.approx(100.0)
        # the map holds every pool scene frame, taken for context
        in_pool = selection.pool & scene_frames(frames.labels)
        assert set(selection.reasons[in_pool]) == {Reason.CONTEXT.value}


def test_a_small_map_limits_context_inclusion_to_its_size(frames):
    exp = experiment(frames, map_fraction=0.1)
    selection = exp.select(Strategy.CONTEXT, 1.0, 0)
    pool_scene = int(np.count_nonzero(selection.pool & scene_frames(frames.labels)))
    target = round(0.1 * int(selection.pool.sum()))
    assert selection.size == target
    # the start-of-route rule takes the first (undefined) frame; every other keyframe is a scene frame
    assert exp.inclusion(selection) == pytest.approx(100.0 * (target - 1) / pool_scene)


def test_distance_mapping_includes_about_the_map_fraction(frames):
    exp = experiment(frames, map_fraction=0.5)
    selection = exp.select(Strategy.DISTANCE, 0.0, None)
    assert selection.size == 100
    assert 40.0 <= exp.inclusion(selection) <= 60.0
    assert set(selection.reasons[selection.accepted]) == {Reason.DISTANCE.value}


def test_memorability_mapping_follows_a_perfect_memorability_ranking():
    labels = route_labels()
    memorability = np.where(scene_frames(np.asarray(labels)), 0.9, 0.2)
    frames = synthetic_cache(memorability=memorability).traversal("t0")
    exp = experiment(frames)
    assert exp.inclusion(exp.select(Strategy.MEMORABILITY, 0.4, None)) == pytest.approx(100.0)
    assert exp.inclusion(exp.select(Strategy.MEMORABILITY, 0.0, None)) < 70.0


def test_share_zero_is_distance_mapping(frames):
    exp = experiment(frames)
    for strategy in (Strategy.MEMORABILITY, Strategy.CONTEXT, Strategy.DMC):
        selection = exp.select(strategy, 0.0, 0)
        assert selection.achieved_share == 0.0
        assert set(selection.reasons[selection.accepted]) == {Reason.DISTANCE.value}


def test_every_map_has_exactly_the_target_size(frames):
    exp = experiment(frames)
    for strategy in Strategy:
        for share in (0.0, 0.3, 0.7, 1.0):
            selection = exp.select(strategy, share, 1)
            assert selection.size == selection.target_size


def test_the_reported_thresholds_reproduce_the_map_with_the_online_sampler():
    memorability = np.random.default_rng(5).uniform(0.0, 1.0, 200)
    exp = experiment(synthetic_cache(memorability=memorability).traversal("t0"))
    for strategy in (Strategy.CONTEXT, Strategy.DMC, Strategy.MEMORABILITY):
        selection = exp.select(strategy, 0.3, 2)
        inputs = exp.inputs(2 if strategy is not Strategy.MEMORABILITY else None)
        accepted, reasons = exp.replay(selection.params, inputs)
        # only the size correction after the replay may differ, and only on distance keyframes
        differ = accepted != selection.accepted
        assert np.count_nonzero(differ) == abs(selection.size_correction)
        own = np.isin(reasons, [Reason.CONTEXT.value, Reason.MEMORABILITY.value])
        assert np.array_equal(own, np.isin(selection.reasons, [Reason.CONTEXT.value, Reason.MEMORABILITY.value]))
        assert 0.25 <= selection.achieved_share <= 0.35


def test_run_gives_every_strategy_a_row_per_share(frames):
    exp = experiment(frames, steps=(0.0, 0.5, 1.0), seeds=2)
    result = exp.run(progress=False)
    for strategy in ("distance", "memorability", "context", "dmc"):
        rows = result[strategy]
        assert [r["share"] for r in rows] == [0.0, 0.5, 1.0]
        for row in rows:
            assert {"share", "inclusion_mean", "inclusion_std"} <= set(row)
            assert math.isfinite(row["inclusion_mean"])
    assert all(r["inclusion_std"] == 0.0 for r in result["distance"])
    assert len({r["inclusion_mean"] for r in result["distance"]}) == 1
    assert all({"threshold_s", "threshold_mem", "dist_max", "b_mem"} <= set(r) for r in result["dmc"])
    assert all("threshold_s_per_seed" in r and len(r["threshold_s_per_seed"]) == 2 for r in result["context"])
    # every reported setting is one the mapper node accepts (its parameter ranges)
    for row in result["context"] + result["dmc"] + result["memorability"]:
        assert 0.0 <= row.get("threshold_s", 0.0) <= 100.0
        assert 0.0 <= row.get("threshold_mem", 0.0) <= 1.0
        assert row["dist_max"] >= 0.0
    # with a perfect classifier, context at 100 % beats distance mapping
    assert result["context"][-1]["inclusion_mean"] > result["distance"][-1]["inclusion_mean"] + 30.0


def test_references_from_the_cache_classes_draw_nothing(frames):
    exp = experiment(frames, references="classes")
    selection = exp.select(Strategy.CONTEXT, 1.0, 0)
    assert selection.pool.all()
    assert exp.inclusion(selection) == pytest.approx(100.0)


def test_invalid_settings_are_refused(frames):
    with pytest.raises(ValueError, match="map_fraction"):
        experiment(frames, map_fraction=0.0)
    with pytest.raises(ValueError, match="steps"):
        experiment(frames, steps=(1.5,))
    unlabelled = synthetic_cache().traversal("t0")
    unlabelled.labels = np.full(len(unlabelled), "", dtype=str)
    with pytest.raises(ValueError, match="no labelled scene-class frame"):
        MappingExperiment(unlabelled, CLASSES)


def test_cli_writes_the_json_and_reports_bad_input(tmp_path, capsys):
    path = tmp_path / "cache.npz"
    synthetic_cache().save(path)
    out = tmp_path / "mapping.json"
    assert main(["evaluate", "mapping", str(path), "--steps", "0,1", "--seeds", "2", "--json", str(out),
                 "--no-progress"]) == 0
    result = json.loads(out.read_text())
    assert set(result) == {"distance", "memorability", "context", "dmc", "settings"}
    assert "inclusion" in capsys.readouterr().out
    assert main(["evaluate", "mapping", str(tmp_path / "absent.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["evaluate", "mapping", str(path), "--traversal", "nope", "--no-progress"]) == 2
    assert "no traversal 'nope'" in capsys.readouterr().err


def test_metric_helpers_say_nan_instead_of_inventing_numbers():
    from dmc_mapping.evaluation.metrics import (
        confusion_matrix,
        format_number,
        inclusion,
        mean_std,
        recall_at_1,
        relative_change,
    )

    scene = np.array([True, True, False, True])
    assert inclusion([True, False, False, True], scene) == pytest.approx(200 / 3)
    assert inclusion([True, False, False, True], scene, pool=[False, True, True, True]) == pytest.approx(50.0)
    assert math.isnan(inclusion([True] * 4, np.zeros(4, bool)))
    assert relative_change(60.0, 50.0) == pytest.approx(20.0)
    assert math.isnan(relative_change(10.0, 0.0))
    assert recall_at_1([True, False, True, True], [True, True, False, False]) == pytest.approx(50.0)
    assert math.isnan(recall_at_1([True], [False]))
    assert mean_std([1.0, float("nan"), 3.0]) == (2.0, 1.0)
    assert confusion_matrix(["a", "b", "x"], ["a", "a", "a"], ["a", "b"]).tolist() == [[1, 0], [1, 0]]
    assert format_number(float("nan")) == "n/a" and format_number(-0.01, signed=True) == "+0.0"
