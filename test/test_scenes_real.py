"""Scene retrieval with the real ResNet-152 (resmem's weights) on real pixels from ../shared/data.

Skips cleanly when the data folder or the resmem package is absent.
"""

from __future__ import annotations

import csv
import pathlib

import numpy as np
import pytest

from dmc_mapping.core.scene_retrieval import ReferenceClasses, RetrievalParams, SceneClassifier, read_rgb
from dmc_mapping.evaluation.scenes import LabelledEmbeddings, evaluate, evenly_spaced
from dmc_mapping.models.backbones import BackboneSpec, CheckpointError, resmem_checkpoint_path
from dmc_mapping.models.heads import SceneEmbedder

pytestmark = [pytest.mark.real_weights, pytest.mark.slow]

PER_CLASS = 8  # frames per class and traversal: 4 sections of 2


def _engine(preprocessing: str):
    import torch

    from dmc_mapping.models.engine import get_engine

    try:
        resmem_checkpoint_path()
    except CheckpointError as exc:
        pytest.skip(str(exc))
    # one thread: on a shared, oversubscribed CPU OpenMP's 2-thread barriers cost 10x (see docs)
    torch.set_num_threads(1)
    # get_engine caches per process: every test (and file) asking for it shares one loaded ResNet-152
    return get_engine(BackboneSpec(), preprocessing, "cpu")


def _embed(engine, images: list[np.ndarray]) -> np.ndarray:
    return SceneEmbedder()(engine.trunk(images, batch_size=8).pooled)


def _read(paths: list[pathlib.Path]) -> list[np.ndarray]:
    images = [read_rgb(p) for p in paths]
    assert all(im is not None for im in images), "a real data file could not be read"
    return images  # type: ignore[return-value]


def _railway_and_corridor(shared_data: pathlib.Path) -> tuple[list[np.ndarray], list[str]]:
    """Nordland daylight, Nordland tunnel (near-black) and corridor frames, each in traversal order."""
    images: list[np.ndarray] = []
    labels: list[str] = []
    per_season = PER_CLASS // 2
    tunnel: list[np.ndarray] = []
    daylight: list[np.ndarray] = []
    for season in ("summer", "winter"):
        paths = sorted((shared_data / "nordland_thumbs" / season).glob("images-*.png"))
        frames = _read(paths)
        brightness = np.array([im.mean() for im in frames])
        dark = np.flatnonzero(brightness < 10.0)
        bright = np.flatnonzero(brightness > 90.0)
        tunnel += [frames[i] for i in evenly_spaced(dark, per_season)]
        daylight += [frames[i] for i in evenly_spaced(bright, per_season)]
    corridor_paths = sorted((shared_data / "vprbench_corridor" / "ref").glob("*.jpg"))
    corridor = _read([corridor_paths[i] for i in evenly_spaced(np.arange(len(corridor_paths)), PER_CLASS)])
    for name, group in (("railway", daylight), ("tunnel", tunnel), ("corridor", corridor)):
        assert len(group) == PER_CLASS
        images += group
        labels += [name] * len(group)
    return images, labels


@pytest.fixture(scope="module")
def railway_and_corridor(shared_data: pathlib.Path) -> tuple[list[np.ndarray], list[str]]:
    return _railway_and_corridor(shared_data)


@pytest.mark.parametrize("preprocessing", ["resmem", "imagenet"])
def test_real_classes_defined_at_test_time(railway_and_corridor, preprocessing: str) -> None:
    """The paper's protocol: references from one sequential section, queries from the others."""
    images, labels = railway_and_corridor
    engine = _engine(preprocessing)
    data = LabelledEmbeddings(_embed(engine, images), tuple(labels), tuple(range(len(labels))))
    for rule in ("mean_distance", "prototype", "knn"):
        result = evaluate(data, RetrievalParams(aggregation=rule), sections=4)  # type: ignore[arg-type]
        accuracies = ", ".join(f"{c} {a:.3f}" for c, a in result.per_class_accuracy.items())
        print(f"[{preprocessing}] {rule}: average {result.average_accuracy:.3f} ({accuracies}), "
              f"macro-F1 {result.macro_f1:.3f}")  # fmt: skip
        assert result.confusion.sum() == 3 * len(labels)  # every query is outside its fold's references
        if rule == "mean_distance" and preprocessing == "resmem":
            assert result.average_accuracy >= 0.8


def test_authors_closeups_against_their_full_frames(shared_data: pathlib.Path) -> None:
    """A hard case: one full frame per class as the reference, the close-up as the query.

    The close-ups are crops at another scale (and the frames carry a burned-in red box), so the
    accuracy is recorded, not asserted.
    """
    folder = shared_data / "scene_class_samples"
    with (folder / "labels.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    frames = {f"{r['dataset']}/{r['label']}": folder / r["file"] for r in rows if r["kind"] != "closeup"}
    closeups = {f"{r['dataset']}/{r['label']}": folder / r["file"] for r in rows if r["kind"] == "closeup"}
    assert set(frames) == set(closeups) and len(frames) == 12
    engine = _engine("resmem")
    names = sorted(frames)
    reference = _embed(engine, _read([frames[n] for n in names]))
    query = _embed(engine, _read([closeups[n] for n in names]))
    everything = SceneClassifier(ReferenceClasses({n: reference[i : i + 1] for i, n in enumerate(names)}))
    predicted = [r.label for r in everything.classify_batch(query)]
    accuracy_12 = float(np.mean([p == n for p, n in zip(predicted, names, strict=True)]))
    per_dataset = {}
    for dataset in ("nordland", "oxford", "edinburgh"):
        members = [i for i, n in enumerate(names) if n.startswith(dataset + "/")]
        classifier = SceneClassifier(ReferenceClasses({names[i]: reference[i : i + 1] for i in members}))
        labels = [r.label for r in classifier.classify_batch(query[members])]
        per_dataset[dataset] = float(np.mean([p == names[i] for p, i in zip(labels, members, strict=True)]))
    print(f"close-ups vs full frames: 12-way accuracy {accuracy_12:.3f}; 4-way per dataset {per_dataset}")
    print("  " + ", ".join(f"{n} -> {p}" for n, p in zip(names, predicted, strict=True) if n != p))
    assert 0.0 <= accuracy_12 <= 1.0 and all(0.0 <= a <= 1.0 for a in per_dataset.values())
