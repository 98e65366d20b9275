"""The local engine of ``evaluate cache``: every frame of the bags scored by this process's producers.

The steps here (a batch's rows, the thumbnails' size, the reference classes, the header's
settings) are the ones the Ray engine (:mod:`dmc_mapping.evaluation.ray_engine`) runs on its
workers too, so both engines write the same cache.
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.evaluation.bag_frames import PosedFrame, bag_frames, bag_labels
from dmc_mapping.evaluation.cache_format import DESCRIPTOR_PREFIX, CacheError, ScoreCache, TraversalInfo
from dmc_mapping.evaluation.cache_producers import CacheSettings, NetworkProducers


def thumbnail(image: np.ndarray, height: int, width: int) -> np.ndarray:
    import cv2

    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def thumbnail_size(image_shape: tuple[int, ...], height: int) -> tuple[int, int]:
    """(height, width) of every thumbnail of a cache, from its first frame's aspect ratio."""
    h, w = image_shape[:2]
    return height, max(8, round(height * w / h))


def scene_distances(producers: NetworkProducers, scene_classes: Path | None) -> tuple[list[str], Any]:
    """The reference classes' names and a classifier over embeddings (None without classes)."""
    if scene_classes is None:
        return [], None
    from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassifier

    references = ReferenceClasses.from_folder(scene_classes, producers.embed)
    for skipped in references.skipped:
        print(f"scene classes: skipped {skipped.path} ({skipped.reason})", file=sys.stderr)
    classifier = SceneClassifier(references)
    return list(classifier.classes), classifier


def build_cache(
    bags: Sequence[Path],
    producers: NetworkProducers,
    scene_classes: Path | None = None,
    labels: Sequence[Path | None] | None = None,
    names: Sequence[str] | None = None,
    progress: bool = True,
) -> ScoreCache:
    """Run the producers once over every frame of ``bags`` (labels csv per bag, optional)."""
    from tqdm import tqdm

    from dmc_mapping.datasets import bag_io

    labels, names = traversal_inputs(bags, labels, names)
    classes, classifier = scene_distances(producers, scene_classes)
    settings = producers.settings
    cache: ScoreCache | None = None
    for bag, labels_csv, name in zip(bags, labels, names, strict=True):
        bag = Path(bag)
        label_of, labels_source = bag_labels(bag, labels_csv)
        total = bag_io.summarize(bag)
        image_count = total.topics[total.image_topic][1]
        skipped: Counter[str] = Counter()
        columns: dict[str, list[np.ndarray]] = {}
        frame_labels: list[str] = []
        thumb_size: tuple[int, int] | None = None if cache is None else cache.arrays["thumbnails"].shape[1:3]
        with tqdm(total=image_count, desc=f"cache {name}", unit="frame", disable=not progress) as bar:
            for batch in batched(bag_frames(bag, skipped, settings.max_jump_m), settings.batch_size):
                if thumb_size is None:
                    thumb_size = thumbnail_size(batch[0].image.shape, settings.thumbnail_height)
                part = score_batch(producers, classifier, classes, batch, thumb_size)
                for key, value in part.items():
                    columns.setdefault(key, []).append(value)
                frame_labels += [label_of(f.index, f.stamp_ns) for f in batch]
                bar.update(batch[-1].index + 1 - bar.n)
        if not frame_labels:
            raise CacheError(f"bag {bag} gave no usable frame (skipped: {dict(skipped) or 'none'})")
        rows = {key: np.concatenate(parts) for key, parts in columns.items()}
        if cache is None:
            cache = ScoreCache.empty(producers.fingerprint(scene_classes), classes, producers.descriptor_metrics(),
                                     settings_header(settings, producers.notes, scene_classes),
                                     rows["scene_embedding"].shape[1], thumb_size)  # type: ignore[arg-type]
        info = TraversalInfo(name, str(bag), len(frame_labels), dict(skipped), labels_source)
        cache.add_traversal(info, rows, frame_labels)
    assert cache is not None
    return cache


def traversal_inputs(bags: Sequence[Path], labels: Sequence[Path | None] | None,
                     names: Sequence[str] | None) -> tuple[list[Path | None], list[str]]:
    """One labels csv (or None) and one distinct traversal name per bag (default: the bag's folder name)."""
    labels = list(labels) if labels is not None else [None] * len(bags)
    names = list(names) if names is not None else [Path(b).name for b in bags]
    if len(labels) != len(bags) or len(names) != len(bags):
        raise ValueError("give one labels csv (or none at all) and one name per bag")
    if len(set(names)) != len(names):
        raise ValueError(f"traversal names repeat: {names} (name the bags apart)")
    return labels, names


def score_batch(producers: NetworkProducers, classifier: Any, classes: Sequence[str], batch: Sequence[PosedFrame],
                thumb_size: tuple[int, int]) -> dict[str, np.ndarray]:
    """A batch's rows of every per-frame array but the labels (the one scoring step of every engine)."""
    scores = producers.score([f.image for f in batch])
    results = classifier.classify_batch(scores.embedding) if classifier is not None else []
    distances = np.asarray([[r.distances[c] for c in classes] for r in results]).reshape(len(batch), -1)
    return {
        "stamp_ns": np.asarray([f.stamp_ns for f in batch], np.int64),
        "position": np.asarray([f.position for f in batch], np.float64),
        "path_position": np.asarray([f.path_position for f in batch]),
        "scene_distances": distances.astype(np.float32).reshape(len(batch), len(classes)),
        "scene_embedding": scores.embedding,
        "memorability": scores.memorability,
        "entropy": scores.entropy,
        "staticity": scores.staticity,
        "memorability_score": scores.score,
        "thumbnails": np.stack([thumbnail(f.image, *thumb_size) for f in batch]),
        **{DESCRIPTOR_PREFIX + n: v for n, v in scores.descriptors.items()},
    }


def batched(frames: Iterable[PosedFrame], size: int) -> Iterator[list[PosedFrame]]:
    batch: list[PosedFrame] = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def settings_header(settings: CacheSettings, notes: Sequence[str], scene_classes: Path | None) -> dict[str, Any]:
    """The header's ``settings``: every setting (JSON types), the producers' notes, the class folder."""
    values = {key: list(value) if isinstance(value, tuple) else value for key, value in settings.__dict__.items()}
    return {**values, "notes": list(notes), "scene_classes": str(scene_classes or "")}

