"""``dmc-mapping evaluate cache``: run the networks once over traversals and keep every per-frame score.

Every sweep of the experiments (thresholds, strategies, map shares, descriptors) reads this cache,
so trying a setting never re-runs a network. The file format lives in
:mod:`dmc_mapping.evaluation.cache_format` (numpy only, re-exported here); this module holds the
producers (the networks, in torch), the bag reading and the command. ``--engine ray`` shards the
frames over a Ray cluster (:mod:`dmc_mapping.evaluation.ray_engine`) and writes the same cache.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.evaluation.cache_format import (
    CACHE_VERSION,
    DESCRIPTOR_PREFIX,
    FRAME_ARRAYS,
    NO_LABEL,
    CacheError,
    ScoreCache,
    TraversalFrames,
    TraversalInfo,
    file_digest,
    fingerprint_differences,
    folder_digest,
)

__all__ = [
    "CACHE_VERSION", "DESCRIPTOR_PREFIX", "FRAME_ARRAYS", "NO_LABEL", "THUMBNAIL_HEIGHT", "BatchScores", "CacheError",
    "CacheSettings", "NetworkProducers", "ScoreCache", "TraversalFrames", "TraversalInfo", "build_cache", "file_digest",
    "fingerprint_differences", "folder_digest",
]

THUMBNAIL_HEIGHT = 72


# ------------------------------------------------------------------------------------ producers


#: settings the fingerprint names through its own entries (digests of their files, engine details)
FINGERPRINTED_SETTINGS = frozenset({"backbone", "checkpoint_path", "head_path", "preprocessing", "resmem", "staticity",
                                    "descriptors"})
#: settings that change how fast the scores come or which frames are kept, never a frame's scores: the
#: header's ``settings`` records them, and caches that differ in them may still be merged
SETTINGS_OUTSIDE_FINGERPRINT = frozenset({"device", "threads", "batch_size", "thumbnail_height", "max_jump_m"})


@dataclass(frozen=True)
class CacheSettings:
    """What produces the cached scores. Every engine (local, each Ray worker) builds its producers
    from this one object, so a field added here reaches them all; a field in neither set above
    enters the fingerprint as its value."""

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
    inference_backend: str = "auto"  # what runs the trunk (models.inference_backends): the CLI's default too
    precision: str = "fp32"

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
                                 settings.device, settings.threads, settings.inference_backend, settings.precision)
        self.embedder = _embedder(settings, self.engine)
        self.resmem = None
        if settings.resmem:
            from dmc_mapping.models.resmem import ResMemScorer, get_resmem_scorer, load_resmem_head

            torch_resnet = settings.backbone == "resnet152_imagenet" and self.engine.backend == "torch"
            shares_pass = settings.preprocessing == "resmem" and (settings.backbone == "tiny" or torch_resnet)
            if shares_pass:  # the same trunk pass feeds scene embedding and ResMem (tiny: a test-size stand-in)
                self.resmem = ResMemScorer(self.engine, load_resmem_head())
            else:  # an exported resnet152_imagenet engine is the one get_resmem_scorer returns, head exported too
                self.resmem = get_resmem_scorer(settings.device, settings.threads, "", settings.inference_backend,
                                                settings.precision)  # fmt: skip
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
            **{name: str(value) for name, value in sorted(s.__dict__.items())
               if name not in FINGERPRINTED_SETTINGS | SETTINGS_OUTSIDE_FINGERPRINT},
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
class PosedFrame:
    index: int
    stamp_ns: int
    image: np.ndarray
    position: tuple[float, float, float]
    path_position: float


def bag_trajectory(bag: Path, skipped: Counter[str], max_jump_m: float) -> Any:
    """The bag's odometry as a Trajectory (glitches counted in ``skipped`` as ``odometry_<reason>``)."""
    from dmc_mapping.core.trajectory import PoseSample, Trajectory
    from dmc_mapping.datasets import bag_io

    summary = bag_io.summarize(bag)
    trajectory = Trajectory(max_jump_m=max_jump_m, max_samples=max(2, summary.topics[summary.odom_topic][1] + 1))
    for _, _, msg in bag_io.iter_messages(bag, (summary.odom_topic,)):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        trajectory.add(PoseSample(bag_io.stamp_of(msg), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)))
    for reason, count in trajectory.skipped.items():
        skipped[f"odometry_{reason}"] += count
    return trajectory


def _bag_frames(bag: Path, skipped: Counter[str], max_jump_m: float) -> Iterator[PosedFrame]:
    """Every image of a bag with its interpolated pose; frames without one are counted, not yielded."""
    from dmc_mapping.datasets import bag_io

    trajectory = bag_trajectory(bag, skipped, max_jump_m)
    summary = bag_io.summarize(bag)
    for index, (_, _, msg) in enumerate(bag_io.iter_messages(bag, (summary.image_topic,))):
        frame = posed_frame(index, msg, pose_at(trajectory, bag_io.stamp_of(msg)), skipped)
        if frame is not None:
            yield frame


#: a frame's odometry position and path position, or None where the trajectory does not cover it
FramePose = tuple[tuple[float, float, float], float] | None


def pose_at(trajectory: Any, stamp_ns: int) -> FramePose:
    """The pose a frame gets, apart from its pixels, so a Ray driver can compute it for its workers."""
    pose = trajectory.pose_at(stamp_ns)
    path = trajectory.path_position_at(stamp_ns)
    return None if pose is None or path is None else (pose.position, float(path))


def posed_frame(index: int, msg: Any, pose: FramePose, skipped: Counter[str]) -> PosedFrame | None:
    """One image message decoded with its pose, or None counted in ``skipped`` (a bad image first,
    then a missing pose: every engine counts in this order, so their skip counts agree)."""
    from dmc_mapping.datasets import bag_io

    try:
        image = bag_io.decode_image(msg)
    except ValueError:
        skipped["bad_image"] += 1
        return None
    if pose is None:
        skipped["no_pose"] += 1
        return None
    return PosedFrame(index, bag_io.stamp_of(msg), image, pose[0], pose[1])


def bag_labels(bag: Path, labels_csv: Path | None) -> tuple[Any, str]:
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
            for batch in batched(_bag_frames(bag, skipped, settings.max_jump_m), settings.batch_size):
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


# ------------------------------------------------------------------------------------ CLI


#: the options that only ``--engine ray`` reads
RAY_OPTIONS = ("address", "workers", "num_gpus_per_worker", "chunk_frames", "chunks")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dmc_mapping.evaluation.ray_engine import RayOptions
    from dmc_mapping.models.inference_backends import add_inference_arguments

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
    add_inference_arguments(parser)
    parser.add_argument("--max-jump-m", type=float, default=d.max_jump_m,
                        help="odometry steps longer than this are skipped as glitches (default %(default)s m)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true", help="add the traversals to an existing cache (same settings)")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing cache")
    ray = parser.add_argument_group("Ray (--engine ray; docs/ray.md)")
    ray.add_argument("--engine", default="local", choices=("local", "ray"),
                     help="local: this process (default); ray: chunks of frames scored by the workers of a Ray cluster")
    ray.add_argument("--address", help="the Ray cluster to join (ray://host:10001, host:6379 or auto; "
                     "default: a Ray instance on this machine, for this run)")
    ray.add_argument("--workers", type=int, help="Ray workers, each with its own networks (default: as many as fit)")
    ray.add_argument("--num-gpus-per-worker", type=float, help="GPUs per Ray worker (fractions share one; default 0)")
    ray.add_argument("--chunk-frames", type=int, help=f"images per chunk (default {RayOptions().chunk_frames}, "
                     "rounded up to whole batches)")
    ray.add_argument("--chunks", type=Path, help="folder of the finished chunks, kept until the cache is written "
                     "so a killed run resumes (default: <out>.chunks)")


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
        max_jump_m=args.max_jump_m, inference_backend=args.inference_backend, precision=args.precision,
    )
    if args.engine == "local":
        given = [f"--{name.replace('_', '-')}" for name in RAY_OPTIONS if getattr(args, name) is not None]
        if given:
            print(f"evaluate cache: {', '.join(given)} only apply with --engine ray", file=sys.stderr)
            return 2
    try:
        existing = ScoreCache.load(args.out) if args.append and args.out.exists() else None
        if args.engine == "ray":
            cache = _build_on_ray(args, settings, existing)
        else:
            producers = NetworkProducers(settings)
            if existing is not None:  # refuse before spending minutes on the networks
                existing.check_fingerprint(producers.fingerprint(args.scene_classes))
            cache = build_cache(args.bags, producers, args.scene_classes, args.labels)
        notes = cache.settings["notes"]
        if existing is not None:
            cache = existing.merge(cache)
        cache.save(args.out)
    except (CacheError, BagError, LabelError, SceneClassesError, CheckpointError, ValueError, RuntimeError) as exc:
        print(f"evaluate cache: {exc}", file=sys.stderr)
        return 2
    if args.engine == "ray":
        from dmc_mapping.evaluation.ray_engine import RayOptions, chunks_folder

        shutil.rmtree(chunks_folder(args.out, RayOptions(chunks_dir=args.chunks)), ignore_errors=True)
    for note in notes:
        print(f"note: {note}")
    for name in cache.traversal_names:
        info = cache.traversal_info(name)
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(info["skipped"].items())) or "none"
        print(f"{name}: {info['frames']} frames (skipped: {skipped}; labels: {info['labels_source'] or 'none'})")
    print(f"wrote {args.out} ({len(cache)} frames, classes: {', '.join(cache.classes) or 'none'})")
    return 0


def _build_on_ray(args: argparse.Namespace, settings: CacheSettings, existing: ScoreCache | None) -> ScoreCache:
    from dmc_mapping.evaluation.ray_engine import RayOptions, build_cache_on_ray, chunks_folder

    defaults = RayOptions()
    options = RayOptions(
        address=args.address or "", workers=args.workers if args.workers is not None else defaults.workers,
        num_gpus_per_worker=args.num_gpus_per_worker if args.num_gpus_per_worker is not None
        else defaults.num_gpus_per_worker,
        chunk_frames=args.chunk_frames or defaults.chunk_frames, chunks_dir=args.chunks,
    )
    cache, stats = build_cache_on_ray(args.bags, settings, args.out, args.scene_classes, args.labels,
                                      options=options, existing=existing)
    print(f"ray: {stats.chunks} chunks, {stats.computed} scored by {stats.workers} workers, {stats.resumed} resumed "
          f"from {chunks_folder(args.out, options)}")
    return cache
