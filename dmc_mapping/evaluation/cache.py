"""``dmc-mapping evaluate cache``: run the networks once over traversals and keep every per-frame score.

Every sweep of the experiments (thresholds, strategies, map shares, descriptors) reads this cache,
so trying a setting never re-runs a network. One cache is one ``.npz`` file (numpy's zip of
arrays, loaded with ``allow_pickle=False``, so opening a cache never runs code) holding:

* ``header``: a JSON document: format version, the *fingerprint* of what produced the scores
  (backbone and checkpoint hash, embedding head, preprocessing, reference-class files hash,
  memorability settings, descriptor names), the class list, the traversals (name, source bag,
  frame counts, skipped frames by reason), the label vocabulary and descriptor metrics;
* per frame (rows of every traversal, in bag order): ``traversal_index``, ``stamp_ns``,
  ``position`` [N, 3] (odometry interpolated at the image stamp), ``path_position`` (metres of
  odometry path since the traversal start), ``label_index`` (ground truth, -1 = unknown),
  ``scene_distances`` [N, C] (mean distance to each reference class), ``scene_embedding`` [N, D]
  (what the scene classifier compares, so references can be re-drawn from the traversal itself),
  ``memorability``, ``entropy``, ``staticity``, ``memorability_score`` (the combined score),
  ``descriptor.<name>`` [N, D_k] (localization descriptors) and ``thumbnails`` [N, h, w, 3] for the report.

Caches made with different fingerprints are never mixed: appending or merging one into another
raises :class:`CacheError` naming the fields that differ.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import hashlib
import json
import math
import os
import sys
import tempfile
import zipfile
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CACHE_VERSION = 1
THUMBNAIL_HEIGHT = 72
NO_LABEL = -1

#: per-frame arrays: name -> dtype (the row count of each equals the number of frames)
FRAME_ARRAYS: dict[str, type] = {
    "traversal_index": np.int32,
    "stamp_ns": np.int64,
    "position": np.float64,
    "path_position": np.float64,
    "label_index": np.int32,
    "scene_distances": np.float32,
    "scene_embedding": np.float32,
    "memorability": np.float32,
    "entropy": np.float32,
    "staticity": np.float32,
    "memorability_score": np.float32,
    "thumbnails": np.uint8,
}
DESCRIPTOR_PREFIX = "descriptor."


class CacheError(RuntimeError):
    """A cache that cannot be read, written or combined; the message names the file and the reason."""


# ------------------------------------------------------------------------------------ the cache


@dataclass
class TraversalInfo:
    name: str
    source: str  # the bag it came from
    frames: int  # rows in the cache
    skipped: dict[str, int] = field(default_factory=dict)  # frames left out, by reason
    labels_source: str = ""  # "bag", a csv path, or "" when the traversal has no ground truth


@dataclass
class TraversalFrames:
    """The rows of one traversal (views into the cache's arrays)."""

    name: str
    stamp_ns: np.ndarray
    position: np.ndarray
    path_position: np.ndarray
    labels: np.ndarray  # str per frame, "" = unknown
    scene_distances: np.ndarray
    scene_embedding: np.ndarray
    memorability: np.ndarray
    entropy: np.ndarray
    staticity: np.ndarray
    memorability_score: np.ndarray
    descriptors: dict[str, np.ndarray]
    thumbnails: np.ndarray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


class ScoreCache:
    """Per-frame scores of one or more traversals, with the fingerprint of what produced them."""

    def __init__(self, header: dict[str, Any], arrays: dict[str, np.ndarray], source: str = "<memory>") -> None:
        self.header = header
        self.arrays = arrays
        self.source = source
        self._validate()

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def empty(
        cls,
        fingerprint: dict[str, str],
        classes: Sequence[str],
        descriptor_metrics: dict[str, str],
        settings: dict[str, Any],
        embedding_dim: int,
        thumbnail_size: tuple[int, int],
    ) -> ScoreCache:
        """A cache with no traversal yet; ``thumbnail_size`` is (height, width)."""
        header = {
            "version": CACHE_VERSION,
            "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "fingerprint": dict(fingerprint),
            "classes": list(classes),
            "labels": [],
            "traversals": [],
            "descriptor_metrics": dict(descriptor_metrics),
            "settings": settings,
        }
        height, width = thumbnail_size
        arrays = {
            "traversal_index": np.zeros(0, np.int32),
            "stamp_ns": np.zeros(0, np.int64),
            "position": np.zeros((0, 3)),
            "path_position": np.zeros(0),
            "label_index": np.zeros(0, np.int32),
            "scene_distances": np.zeros((0, len(classes)), np.float32),
            "scene_embedding": np.zeros((0, embedding_dim), np.float32),
            "memorability": np.zeros(0, np.float32),
            "entropy": np.zeros(0, np.float32),
            "staticity": np.zeros(0, np.float32),
            "memorability_score": np.zeros(0, np.float32),
            "thumbnails": np.zeros((0, height, width, 3), np.uint8),
        }
        for name in descriptor_metrics:
            arrays[DESCRIPTOR_PREFIX + name] = np.zeros((0, 0), np.float32)
        return cls(header, arrays)

    def add_traversal(self, info: TraversalInfo, rows: dict[str, np.ndarray], labels: Sequence[str]) -> None:
        """Append one traversal's rows (every per-frame array and descriptor, ``labels`` as strings)."""
        if info.name in self.traversal_names:
            raise CacheError(f"{self.source}: already holds a traversal named {info.name!r}")
        count = len(labels)
        vocabulary: list[str] = self.header["labels"]
        label_index = np.full(count, NO_LABEL, np.int32)
        for i, label in enumerate(labels):
            if label:
                if label not in vocabulary:
                    vocabulary.append(label)
                label_index[i] = vocabulary.index(label)
        new = dict(rows)
        new["label_index"] = label_index
        new["traversal_index"] = np.full(count, len(self.header["traversals"]), np.int32)
        missing = sorted(set(self.arrays) - set(new))
        if missing:
            raise CacheError(f"traversal {info.name!r} lacks {', '.join(missing)}")
        for name, existing in self.arrays.items():
            added = np.asarray(new[name], dtype=existing.dtype)
            if added.shape[0] != count:
                raise CacheError(f"traversal {info.name!r}: {name} has {added.shape[0]} rows for {count} frames")
            if existing.shape[0] == 0 and name.startswith(DESCRIPTOR_PREFIX):
                existing = existing.reshape(0, *added.shape[1:])
            if existing.shape[1:] != added.shape[1:]:
                raise CacheError(
                    f"traversal {info.name!r}: {name} rows are {added.shape[1:]}, the cache's {existing.shape[1:]}"
                )
            self.arrays[name] = np.concatenate([existing, added])
        info.frames = count
        self.header["traversals"].append(_info_dict(info))

    # -- fingerprints -------------------------------------------------------------------------

    @property
    def fingerprint(self) -> dict[str, str]:
        return dict(self.header["fingerprint"])

    def check_fingerprint(self, fingerprint: dict[str, str], other: str = "the requested settings") -> None:
        """CacheError naming every field where this cache and ``fingerprint`` differ."""
        differences = fingerprint_differences(self.fingerprint, fingerprint)
        if differences:
            raise CacheError(
                f"{self.source} was made with other settings than {other} and cannot be mixed with them: "
                + "; ".join(differences)
            )

    def merge(self, other: ScoreCache) -> ScoreCache:
        """A new cache holding this one's traversals then ``other``'s (same fingerprint required)."""
        self.check_fingerprint(other.fingerprint, other.source)
        if self.classes != other.classes:
            raise CacheError(f"{self.source} and {other.source} have different class lists")
        merged = ScoreCache(json.loads(json.dumps(self.header)), dict(self.arrays), self.source)
        for name in other.traversal_names:
            frames = other.traversal(name)
            rows = _rows_of(other, name)
            merged.add_traversal(TraversalInfo(**other.traversal_info(name)), rows, list(frames.labels))
        return merged

    # -- access -------------------------------------------------------------------------------

    @property
    def classes(self) -> list[str]:
        return list(self.header["classes"])

    @property
    def descriptor_metrics(self) -> dict[str, str]:
        return dict(self.header["descriptor_metrics"])

    @property
    def settings(self) -> dict[str, Any]:
        return dict(self.header["settings"])

    @property
    def traversal_names(self) -> list[str]:
        return [t["name"] for t in self.header["traversals"]]

    def traversal_info(self, name: str) -> dict[str, Any]:
        for info in self.header["traversals"]:
            if info["name"] == name:
                return dict(info)
        raise CacheError(f"{self.source} has no traversal {name!r} (it has {', '.join(self.traversal_names) or 'none'})")

    def __len__(self) -> int:
        return int(self.arrays["stamp_ns"].shape[0])

    def traversal(self, name: str) -> TraversalFrames:
        self.traversal_info(name)
        rows = self.arrays["traversal_index"] == self.traversal_names.index(name)
        vocabulary = np.asarray([*self.header["labels"], ""], dtype=str)
        a = self.arrays
        return TraversalFrames(
            name=name,
            stamp_ns=a["stamp_ns"][rows],
            position=a["position"][rows],
            path_position=a["path_position"][rows],
            labels=vocabulary[a["label_index"][rows]],  # NO_LABEL (-1) picks the trailing ""
            scene_distances=a["scene_distances"][rows],
            scene_embedding=a["scene_embedding"][rows],
            memorability=a["memorability"][rows],
            entropy=a["entropy"][rows],
            staticity=a["staticity"][rows],
            memorability_score=a["memorability_score"][rows],
            descriptors={n[len(DESCRIPTOR_PREFIX):]: v[rows] for n, v in a.items() if n.startswith(DESCRIPTOR_PREFIX)},
            thumbnails=a["thumbnails"][rows],
        )

    # -- files --------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write atomically (a temporary file renamed over ``path``): a crash never leaves half a cache."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp.npz", dir=path.parent)
        os.close(handle)
        try:
            np.savez(temporary, header=np.asarray(json.dumps(self.header)), **self.arrays)
            os.replace(temporary, path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
        self.source = str(path)

    @classmethod
    def load(cls, path: str | Path) -> ScoreCache:
        path = Path(path)
        if not path.is_file():
            raise CacheError(f"score cache {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise CacheError(f"score cache {path} cannot be read (not a cache, or truncated): {exc}") from None
        if "header" not in arrays:
            raise CacheError(f"score cache {path} has no header (not a dmc-mapping score cache)")
        try:
            header = json.loads(str(arrays.pop("header")))
        except json.JSONDecodeError as exc:
            raise CacheError(f"score cache {path} has a corrupt header: {exc}") from None
        return cls(header, arrays, str(path))

    def _validate(self) -> None:
        header = self.header
        if not isinstance(header, dict) or header.get("version") != CACHE_VERSION:
            version = header.get("version") if isinstance(header, dict) else None
            raise CacheError(f"{self.source}: cache format version {version!r}, this program reads {CACHE_VERSION}")
        for key in ("fingerprint", "classes", "labels", "traversals", "descriptor_metrics", "settings"):
            if key not in header:
                raise CacheError(f"{self.source}: header lacks {key!r}")
        missing = sorted(set(FRAME_ARRAYS) - set(self.arrays))
        descriptors = [DESCRIPTOR_PREFIX + n for n in header["descriptor_metrics"]]
        missing += sorted(n for n in descriptors if n not in self.arrays)
        if missing:
            raise CacheError(f"{self.source}: arrays missing: {', '.join(missing)}")
        count = self.arrays["stamp_ns"].shape[0]
        for name, array in self.arrays.items():
            if array.shape[0] != count:
                raise CacheError(f"{self.source}: {name} has {array.shape[0]} rows, stamp_ns {count}")
        if self.arrays["scene_distances"].shape[1] != len(header["classes"]):
            raise CacheError(f"{self.source}: scene_distances columns differ from its {len(header['classes'])} classes")
        if sum(int(t["frames"]) for t in header["traversals"]) != count:
            raise CacheError(f"{self.source}: traversal frame counts do not add up to {count} rows")
        label_index = self.arrays["label_index"]
        if label_index.size and (label_index.min() < NO_LABEL or label_index.max() >= len(header["labels"])):
            raise CacheError(f"{self.source}: label_index out of range of its {len(header['labels'])} labels")


def _info_dict(info: TraversalInfo) -> dict[str, Any]:
    return {"name": info.name, "source": info.source, "frames": info.frames,
            "skipped": dict(info.skipped), "labels_source": info.labels_source}


def _rows_of(cache: ScoreCache, name: str) -> dict[str, np.ndarray]:
    rows = cache.arrays["traversal_index"] == cache.traversal_names.index(name)
    return {k: v[rows] for k, v in cache.arrays.items() if k not in ("label_index", "traversal_index")}


def fingerprint_differences(a: dict[str, str], b: dict[str, str]) -> list[str]:
    """``field: x != y`` for every field where two fingerprints differ."""
    return [f"{key}: {a.get(key, '<absent>')!r} != {b.get(key, '<absent>')!r}"
            for key in sorted(set(a) | set(b)) if a.get(key) != b.get(key)]


def file_digest(path: str | Path) -> str:
    """sha256 of a file's bytes; remembered per (path, size, mtime) because checkpoints are large
    (resmem's model.pt is 500 MB and feeds two fingerprint fields)."""
    stat = os.stat(path)
    return _digest(str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _digest(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def folder_digest(root: str | Path) -> str:
    """sha256 over every file of a folder tree: relative path and content, in sorted order."""
    root = Path(root)
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(file_digest(path).encode())
    return digest.hexdigest()


# ------------------------------------------------------------------------------------ producers


@dataclass(frozen=True)
class CacheSettings:
    """What produces the cached scores (every field enters the fingerprint)."""

    backbone: str = "resnet152_imagenet"
    checkpoint_path: str = ""
    head_path: str = ""
    preprocessing: str = "resmem"
    device: str = "auto"
    threads: int = 2
    batch_size: int = 8
    resmem: bool = True  # ResMem memorability (off: the combined score uses entropy and staticity only)
    staticity: str = "hog"  # "hog" | "none"
    descriptors: tuple[str, ...] = ("patchnorm", "cnn")
    thumbnail_height: int = THUMBNAIL_HEIGHT
    max_jump_m: float = 50.0  # odometry steps longer than this are glitches (H1's Trajectory)

    def validate(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.staticity not in ("hog", "none"):
            raise ValueError(f"staticity must be hog or none, got {self.staticity!r}")
        unknown = sorted(set(self.descriptors) - {"patchnorm", "cnn"})
        if unknown:
            raise ValueError(f"unknown descriptors {unknown}: use patchnorm and/or cnn")
        if not (math.isfinite(self.max_jump_m) and self.max_jump_m > 0):
            raise ValueError(f"max_jump_m must be a positive distance, got {self.max_jump_m}")
        if not 8 <= self.thumbnail_height <= 512:
            raise ValueError(f"thumbnail_height must be in 8..512, got {self.thumbnail_height}")


@dataclass
class BatchScores:
    embedding: np.ndarray  # [B, D]
    memorability: np.ndarray  # [B] (NaN when ResMem is off)
    entropy: np.ndarray
    staticity: np.ndarray
    score: np.ndarray
    descriptors: dict[str, np.ndarray]


class NetworkProducers:
    """The networks and scorers of the online nodes, run in batches over cached frames.

    The embedding is what the scene classifier compares: H3's ``SceneEmbedder`` on the pooled
    features (through the projection head when one is given, L2-normalised). Memorability is ResMem on the same trunk
    pass plus H4's entropy and staticity, combined with the memorability node's default weights.
    """

    def __init__(self, settings: CacheSettings) -> None:

        from dmc_mapping.core.localization import PatchNormDescriber
        from dmc_mapping.core.memorability import MemorabilityParams
        from dmc_mapping.models.backbones import BackboneSpec
        from dmc_mapping.models.engine import get_engine
        from dmc_mapping.models.torch_thread import set_torch_threads

        settings.validate()
        self.settings = settings
        set_torch_threads(max(1, settings.threads))
        self.engine = get_engine(BackboneSpec(settings.backbone, settings.checkpoint_path), settings.preprocessing,
                                 settings.device, settings.threads)
        self.embedder = _embedder(settings, self.engine)
        self.resmem = None
        if settings.resmem:
            from dmc_mapping.models.resmem import ResMemScorer, get_resmem_scorer, load_resmem_head

            if settings.preprocessing == "resmem" and settings.backbone in ("resnet152_imagenet", "tiny"):
                # the same trunk pass feeds scene embedding and ResMem (tiny: a test-size stand-in)
                self.resmem = ResMemScorer(self.engine, load_resmem_head())
            else:
                self.resmem = get_resmem_scorer(settings.device, settings.threads)
        self.detector = None
        self.notes: list[str] = []
        if settings.staticity == "hog":
            from dmc_mapping.core.dynamic_objects import DetectorUnavailable, HogPeopleDetector

            try:
                self.detector = HogPeopleDetector()
            except DetectorUnavailable as exc:
                self.notes.append(f"staticity off: {exc}")
        self.memorability_params = MemorabilityParams(
            w_memorability=1.0 if self.resmem is not None else 0.0,
            w_staticity=1.0 if self.detector is not None else 0.0,
        )
        self.memorability_params.validate()
        self.describers: dict[str, Any] = {}
        if "patchnorm" in settings.descriptors:
            patchnorm = PatchNormDescriber()
            self.describers[patchnorm.name] = patchnorm
        self.cnn = None
        if "cnn" in settings.descriptors:
            self.cnn = _cnn_describer(settings, self.engine)

    # -- identity -----------------------------------------------------------------------------

    def fingerprint(self, scene_classes: Path | None) -> dict[str, str]:
        s = self.settings
        checkpoint = s.checkpoint_path or (_resmem_path() if s.backbone == "resnet152_imagenet" else "")
        resmem = "off"
        if self.resmem is not None:
            resmem = f"resmem {file_digest(_resmem_path())[:16]}"
        return {
            "backbone": s.backbone,
            "checkpoint": file_digest(checkpoint)[:16] if checkpoint else "none",
            "head": file_digest(s.head_path)[:16] if s.head_path else "none",
            "preprocessing": f"{s.preprocessing} {self.engine.preprocessing}",
            "reference_classes": folder_digest(scene_classes)[:16] if scene_classes else "none",
            "memorability": f"{resmem}; staticity {'hog' if self.detector else 'off'}; {self.memorability_params}",
            "descriptors": ",".join(self.descriptor_metrics()),
        }

    def descriptor_metrics(self) -> dict[str, str]:
        metrics = {name: str(d.metric) for name, d in self.describers.items()}
        if self.cnn is not None:
            metrics[self.cnn.name] = str(self.cnn.metric)
        return metrics

    # -- scoring ------------------------------------------------------------------------------

    def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Scene embeddings [N, D] (references and frames alike)."""
        return self._embedding(self.engine.trunk(images, batch_size=self.settings.batch_size))

    def _embedding(self, trunk: Any) -> np.ndarray:
        return self.embedder(trunk.pooled)

    def score(self, images: Sequence[np.ndarray]) -> BatchScores:
        from dmc_mapping.core.memorability import score_frame

        trunk = self.engine.trunk(images, batch_size=self.settings.batch_size)
        resmem = self.resmem.score_trunk(trunk) if self.resmem is not None else np.full(len(images), math.nan)
        results = [score_frame(image, self.memorability_params, float(m) if self.resmem is not None else None,
                               self.detector) for image, m in zip(images, resmem, strict=True)]
        descriptors = {name: d.describe(images) for name, d in self.describers.items()}
        if self.cnn is not None:
            descriptors[self.cnn.name] = self.cnn.from_trunk(trunk)
        return BatchScores(
            embedding=self._embedding(trunk),
            memorability=np.asarray([r.memorability for r in results], np.float32),
            entropy=np.asarray([r.entropy for r in results], np.float32),
            staticity=np.asarray([r.staticity for r in results], np.float32),
            score=np.asarray([r.score for r in results], np.float32),
            descriptors=descriptors,
        )


def _resmem_path() -> str:
    from dmc_mapping.models.backbones import resmem_checkpoint_path

    return str(resmem_checkpoint_path())


def _embedder(settings: CacheSettings, engine: Any) -> Any:
    """H3's scene embedder: the projection head when one is given (checked against the backbone)."""
    from dmc_mapping.models.heads import SceneEmbedder, load_head

    head = None
    if settings.head_path:
        head, _ = load_head(settings.head_path, settings.backbone, engine.feature_dim)
    return SceneEmbedder(head, engine.device)


def _cnn_describer(settings: CacheSettings, engine: Any) -> Any:
    """H6's CNN descriptor (GeM of layer4) on this engine, so it reuses the batch's trunk pass."""
    from dmc_mapping.models.descriptors import CnnDescriber, CnnDescriptorParams

    params = CnnDescriptorParams(backbone=settings.backbone, checkpoint_path=settings.checkpoint_path,
                                 preprocessing=settings.preprocessing)
    return CnnDescriber(params, engine=engine)


# ------------------------------------------------------------------------------------ bags


@dataclass
class _Frame:
    index: int
    stamp_ns: int
    image: np.ndarray
    position: tuple[float, float, float]
    path_position: float


def _bag_frames(bag: Path, skipped: Counter[str], max_jump_m: float) -> Iterator[_Frame]:
    """Every image of a bag with its interpolated pose; frames without one are counted, not yielded."""
    from dmc_mapping.core.trajectory import PoseSample, Trajectory
    from dmc_mapping.datasets import bag_io

    summary = bag_io.summarize(bag)
    trajectory = Trajectory(max_jump_m=max_jump_m, max_samples=max(2, summary.topics[summary.odom_topic][1] + 1))
    for _, _, msg in bag_io.iter_messages(bag, (summary.odom_topic,)):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        trajectory.add(PoseSample(bag_io.stamp_of(msg), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)))
    for reason, count in trajectory.skipped.items():
        skipped[f"odometry_{reason}"] += count
    for index, (_, _, msg) in enumerate(bag_io.iter_messages(bag, (summary.image_topic,))):
        stamp = bag_io.stamp_of(msg)
        try:
            image = bag_io.decode_image(msg)
        except ValueError:
            skipped["bad_image"] += 1
            continue
        pose = trajectory.pose_at(stamp)
        path = trajectory.path_position_at(stamp)
        if pose is None or path is None:
            skipped["no_pose"] += 1
            continue
        yield _Frame(index, stamp, image, pose.position, float(path))


def _bag_labels(bag: Path, labels_csv: Path | None) -> tuple[Any, str]:
    """A ``label(frame_index, stamp_ns) -> str`` for a bag, and where the labels came from."""
    from dmc_mapping.datasets import bag_io
    from dmc_mapping.datasets.labels import read_labels

    if labels_csv is not None:
        labels = read_labels(labels_csv)
        return (lambda i, s: labels.label_for(i, s) or ""), str(labels_csv)
    # read the label topic only when the bag has it (asking rosbags for no connection yields them all)
    by_stamp = bag_io.read_labels_from_bag(bag) if bag_io.summarize(bag).label_topic else {}
    if by_stamp:
        return (lambda i, s: by_stamp.get(s, "")), "bag"
    beside = bag / "labels.csv" if bag.is_dir() else None
    if beside is not None and beside.is_file():
        labels = read_labels(beside)
        return (lambda i, s: labels.label_for(i, s) or ""), str(beside)
    return (lambda i, s: ""), ""


def thumbnail(image: np.ndarray, height: int, width: int) -> np.ndarray:
    import cv2

    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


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

    labels = list(labels) if labels is not None else [None] * len(bags)
    names = list(names) if names is not None else [Path(b).name for b in bags]
    if len(labels) != len(bags) or len(names) != len(bags):
        raise ValueError("give one labels csv (or none at all) and one name per bag")
    if len(set(names)) != len(names):
        raise ValueError(f"traversal names repeat: {names} (name the bags apart)")
    classes, classifier = scene_distances(producers, scene_classes)
    settings = producers.settings
    cache: ScoreCache | None = None
    for bag, labels_csv, name in zip(bags, labels, names, strict=True):
        bag = Path(bag)
        label_of, labels_source = _bag_labels(bag, labels_csv)
        total = bag_io.summarize(bag)
        image_count = total.topics[total.image_topic][1]
        skipped: Counter[str] = Counter()
        columns: dict[str, list[np.ndarray]] = {}
        frame_labels: list[str] = []
        thumb_size: tuple[int, int] | None = None if cache is None else cache.arrays["thumbnails"].shape[1:3]
        with tqdm(total=image_count, desc=f"cache {name}", unit="frame", disable=not progress) as bar:
            for batch in _batched(_bag_frames(bag, skipped, settings.max_jump_m), settings.batch_size):
                if thumb_size is None:
                    h, w = batch[0].image.shape[:2]
                    thumb_size = (settings.thumbnail_height, max(8, round(settings.thumbnail_height * w / h)))
                scores = producers.score([f.image for f in batch])
                results = classifier.classify_batch(scores.embedding) if classifier is not None else []
                distances = np.asarray([[r.distances[c] for c in classes] for r in results]).reshape(len(batch), -1)
                part = {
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
                for key, value in part.items():
                    columns.setdefault(key, []).append(value)
                frame_labels += [label_of(f.index, f.stamp_ns) for f in batch]
                bar.update(batch[-1].index + 1 - bar.n)
        if not frame_labels:
            raise CacheError(f"bag {bag} gave no usable frame (skipped: {dict(skipped) or 'none'})")
        rows = {key: np.concatenate(parts) for key, parts in columns.items()}
        if cache is None:
            cache = ScoreCache.empty(producers.fingerprint(scene_classes), classes, producers.descriptor_metrics(),
                                     {**_settings_dict(settings), "notes": producers.notes,
                                      "scene_classes": str(scene_classes or "")},
                                     rows["scene_embedding"].shape[1], thumb_size)  # type: ignore[arg-type]
        info = TraversalInfo(name, str(bag), len(frame_labels), dict(skipped), labels_source)
        cache.add_traversal(info, rows, frame_labels)
    assert cache is not None
    return cache


def _batched(frames: Iterable[_Frame], size: int) -> Iterator[list[_Frame]]:
    batch: list[_Frame] = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _settings_dict(settings: CacheSettings) -> dict[str, Any]:
    return {key: list(value) if isinstance(value, tuple) else value for key, value in settings.__dict__.items()}


# ------------------------------------------------------------------------------------ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = CacheSettings()
    parser.add_argument("bags", nargs="+", type=Path, help="traversal bags (rosbag2 folders)")
    parser.add_argument("--out", type=Path, required=True, help="the cache file to write (.npz)")
    parser.add_argument("--scene-classes", type=Path, help="reference class folders scene_classes/<class>/*.png")
    parser.add_argument("--labels", type=Path, nargs="*", help="one labels csv per bag (default: the bag's "
                        "/ground_truth/scene topic, else labels.csv inside the bag folder)")
    parser.add_argument("--backbone", default=d.backbone, help="resnet152_imagenet | torchvision:<arch> | tiny")
    parser.add_argument("--checkpoint", default="", help="checkpoint for torchvision:<arch> backbones")
    parser.add_argument("--head", default="", help="projection head (dmc-mapping train-scene output)")
    parser.add_argument("--preprocessing", default=d.preprocessing, choices=("resmem", "imagenet"))
    parser.add_argument("--device", default=d.device, help="auto | cpu | cuda")
    parser.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (default %(default)s)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--no-resmem", action="store_true", help="leave ResMem out of the memorability score")
    parser.add_argument("--staticity", default=d.staticity, choices=("hog", "none"))
    parser.add_argument("--descriptors", default=",".join(d.descriptors), help="comma list of patchnorm, cnn")
    parser.add_argument("--max-jump-m", type=float, default=d.max_jump_m,
                        help="odometry steps longer than this are skipped as glitches (default %(default)s m)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true", help="add the traversals to an existing cache (same settings)")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing cache")


def run(args: argparse.Namespace) -> int:
    from dmc_mapping.core.scene_retrieval import SceneClassesError
    from dmc_mapping.datasets.bag_io import BagError
    from dmc_mapping.datasets.labels import LabelError
    from dmc_mapping.models.backbones import CheckpointError

    if args.out.exists() and not (args.append or args.overwrite):
        print(f"evaluate cache: {args.out} exists (use --append to add traversals or --overwrite)", file=sys.stderr)
        return 2
    if args.labels and len(args.labels) != len(args.bags):
        print(f"evaluate cache: {len(args.labels)} labels files for {len(args.bags)} bags", file=sys.stderr)
        return 2
    settings = CacheSettings(
        backbone=args.backbone, checkpoint_path=args.checkpoint, head_path=args.head, preprocessing=args.preprocessing,
        device=args.device, threads=args.threads, batch_size=args.batch_size, resmem=not args.no_resmem,
        staticity=args.staticity, descriptors=tuple(d.strip() for d in args.descriptors.split(",") if d.strip()),
        max_jump_m=args.max_jump_m,
    )
    try:
        existing = ScoreCache.load(args.out) if args.append and args.out.exists() else None
        producers = NetworkProducers(settings)
        if existing is not None:  # refuse before spending minutes on the networks
            existing.check_fingerprint(producers.fingerprint(args.scene_classes))
        cache = build_cache(args.bags, producers, args.scene_classes, args.labels)
        if existing is not None:
            cache = existing.merge(cache)
        cache.save(args.out)
    except (CacheError, BagError, LabelError, SceneClassesError, CheckpointError, ValueError, RuntimeError) as exc:
        print(f"evaluate cache: {exc}", file=sys.stderr)
        return 2
    for note in producers.notes:
        print(f"note: {note}")
    for name in cache.traversal_names:
        info = cache.traversal_info(name)
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(info["skipped"].items())) or "none"
        print(f"{name}: {info['frames']} frames (skipped: {skipped}; labels: {info['labels_source'] or 'none'})")
    print(f"wrote {args.out} ({len(cache)} frames, classes: {', '.join(cache.classes) or 'none'})")
    return 0
