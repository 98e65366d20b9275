"""``dmc-mapping evaluate localization``: the paper's localization protocol (Tables IV/V).

Every query frame of another traversal is localized against a map; a match is correct when the
matched keyframe lies within the tolerance of the query's true place. Recall@1 is reported over
all queries, over scene-class queries and over undefined queries, with the recall ceiling (the
share of queries that have any keyframe within tolerance: a sparse map cannot beat it) and the
chance rate of the windows searched (what a random pick among the candidates would score).

Two inputs:
- a map store and a query bag (rosbags, no rclpy): truth is the query's odometry position at the
  image stamp against the keyframe positions (traversals share one ENU frame), or, with
  ``--tolerance-frames``, keyframes counted from the one nearest that position;
- index-aligned image folders (``--frames REF --query-frames QUERY``: Nordland, the corridor set):
  query i shows the place of reference i, within ``--tolerance-frames``, or the acceptable
  references of a ground-truth file. Frames stand in for odometry (one frame = one unit of path).

Both odometries are exact, which flatters tracking (the motion model alone then nearly fixes the
place): ``--odom-scale``, ``--odom-noise``, ``--odom-drift`` and ``--odom-drop`` give the queries
the odometry errors of a real robot (``evaluation.odometry_errors``; the truth stays exact).
Intervals come from a block bootstrap over consecutive queries (``evaluation.metrics``; the block
length is printed and stored), because a drive's queries are right or wrong in runs. What could
not be evaluated (a query frame or a map keyframe that does not decode, a query without a pose) is
printed, not dropped silently.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from tqdm import tqdm

from dmc_mapping.core.descriptor_index import (
    FAISS_INDEXES,
    DescriptorIndex,
    MapDescriptors,
    build_index,
    load_map_descriptors,
)
from dmc_mapping.core.localization import Localizer, Prior, SearchParams, WindowUnit
from dmc_mapping.core.map_follow import writable
from dmc_mapping.core.place_descriptors import LOCALIZATION_PATCHNORM, Describer, Metric, PatchNormParams, PcaProjection
from dmc_mapping.core.trajectory import Trajectory, odometry_to_pose, stamp_to_ns
from dmc_mapping.core.visual_map import MapStoreError, is_store_url, map_location, open_map
from dmc_mapping.datasets.bag_io import (
    BagError,
    bag_trajectory,
    decode_image,
    iter_messages,
    read_labels_from_bag,
    summarize,
)
from dmc_mapping.datasets.labels import LabelError, Labels, read_labels
from dmc_mapping.evaluation.metrics import bootstrap_change, bootstrap_recall, default_block_length, significant
from dmc_mapping.evaluation.odometry_errors import (
    OdometryErrors,
    add_odometry_arguments,
    degrade_path,
    degrade_poses,
    odometry_errors_from_args,
)
from dmc_mapping.models.descriptors import DESCRIPTOR_KINDS, CnnDescriptorParams, create_describer
from dmc_mapping.models.model_options import TORCH_REFERENCE, ModelOption, ModelSettings, add_model_arguments

UNDEFINED = "undefined"
#: the paper's window: "a windowed search of approximately 100 nearby frames"
PAPER_WINDOW_FRAMES = 100
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


class EvaluationError(RuntimeError):
    """Inputs that cannot be evaluated; the message says which and why."""


# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class QueryOutcome:
    correct: bool
    label: str | None
    reachable: bool  # some keyframe lies within tolerance of the true place
    chance: float  # share of the searched candidates that would have been correct
    global_search: bool
    confident: bool


def _rate(hits: Sequence[bool]) -> float | None:
    return float(np.mean(hits)) if len(hits) else None


def _interval(hits: Sequence[bool], block: int) -> list[float] | None:
    return list(bootstrap_recall(hits, block=block)) if len(hits) else None


#: the recall of each query subset, and which queries belong to it (labels of the per-query records)
SUBSETS: dict[str, Callable[[str], bool]] = {
    "recall_at_1": lambda label: True,
    "recall_at_1_scene": lambda label: label not in ("", UNDEFINED),
    "recall_at_1_undefined": lambda label: label == UNDEFINED,
}


def change_intervals(records: Sequence[dict[str, object]], baseline: Sequence[dict[str, object]], block: int = 1
                     ) -> dict[str, dict[str, object]]:  # fmt: skip
    """Paired (block) bootstrap 95 % interval of each recall's % change against the baseline map
    (the same query frames, in the same order), and whether it excludes 0."""
    if [r["query"] for r in records] != [r["query"] for r in baseline]:
        raise EvaluationError("the map and the baseline were not evaluated on the same queries")
    intervals: dict[str, dict[str, object]] = {}
    for key, member in SUBSETS.items():
        chosen = [i for i, r in enumerate(records) if member(str(r["label"]))]
        if not chosen:
            continue
        low, high = bootstrap_change([records[i]["correct"] for i in chosen], [baseline[i]["correct"] for i in chosen],
                                     block=block)  # fmt: skip
        intervals[key] = {"ci": [low, high], "significant": significant((low, high))}
    return intervals


def summarise(outcomes: Sequence[QueryOutcome], block: int = 1) -> dict[str, object]:
    """The figures of one map: recalls with their (block) bootstrap 95 % intervals, ceiling, chance, shares."""
    scene = [o for o in outcomes if o.label is not None and o.label != UNDEFINED]
    undefined = [o for o in outcomes if o.label == UNDEFINED]
    return {
        "recall_at_1": _rate([o.correct for o in outcomes]),
        "recall_at_1_ci": _interval([o.correct for o in outcomes], block),
        "recall_at_1_scene_ci": _interval([o.correct for o in scene], block),
        "recall_at_1_undefined_ci": _interval([o.correct for o in undefined], block),
        "bootstrap_block": block,
        "recall_at_1_scene": _rate([o.correct for o in scene]),
        "recall_at_1_undefined": _rate([o.correct for o in undefined]),
        "recall_ceiling": _rate([o.reachable for o in outcomes]),
        "chance_rate": _rate([o.chance for o in outcomes]),
        "n_queries": len(outcomes),
        "n_scene": len(scene),
        "n_undefined": len(undefined),
        "n_unlabelled": sum(o.label is None for o in outcomes),
        "global_share": _rate([o.global_search for o in outcomes]),
        "confident_share": _rate([o.confident for o in outcomes]),
    }


def percent_change(value: float | None, baseline: float | None) -> float | None:
    """The paper's "% change" against a baseline map (None when undefined)."""
    if value is None or baseline is None or baseline == 0:
        return None
    return 100.0 * (value - baseline) / baseline


@dataclass(frozen=True)
class Query:
    descriptor: np.ndarray
    path_position: float | None
    correct_rows: Callable[[], np.ndarray]  # bool [N] over index rows: within tolerance of the truth
    label: str | None
    key: int  # frame index (folders) or image stamp ns (bags), for the per-query table
    true_path: float  # map path position of the query's true place: the window centre of prior "known"


PER_QUERY_COLUMNS = ("query", "label", "keyframe_id", "correct", "reachable", "distance", "margin", "confident",
                     "window")  # fmt: skip


def localize_queries(index: DescriptorIndex, params: SearchParams, queries: Iterator[Query], total: int,
                     progress: bool = True, records: list[dict[str, object]] | None = None,
                     ) -> tuple[list[QueryOutcome], float]:  # fmt: skip
    """Outcomes of the queries in order, and the mean search time per query (ms, descriptor excluded).
    ``records`` collects one :data:`PER_QUERY_COLUMNS` row per query when given."""
    localizer = Localizer(index, params)
    id_to_row = {int(kid): row for row, kid in enumerate(index.ids)}
    outcomes: list[QueryOutcome] = []
    elapsed = 0.0
    for query in tqdm(queries, total=total, desc="localizing", unit="frame", disable=not progress):
        started = time.perf_counter()
        result = localizer.localize(query.descriptor, query.path_position, query.true_path)
        elapsed += time.perf_counter() - started
        if result is None:
            raise EvaluationError("the map has no keyframes to localize against")
        correct = query.correct_rows()
        if result.global_search:
            window = correct
        else:
            window = correct[id_to_row[result.window_start_id] : id_to_row[result.window_end_id] + 1]
        outcomes.append(
            QueryOutcome(
                correct=bool(correct[result.row]),
                label=query.label,
                reachable=bool(correct.any()),
                chance=float(window.mean()) if window.size else 0.0,
                global_search=result.global_search,
                confident=result.confident,
            )
        )
        if records is not None:
            records.append({
                "query": query.key, "label": query.label or "", "keyframe_id": result.keyframe_id,
                "correct": outcomes[-1].correct, "reachable": outcomes[-1].reachable, "distance": result.distance,
                "margin": result.margin, "confident": result.confident, "window": result.window_label,
            })  # fmt: skip
    return outcomes, 1000.0 * elapsed / max(len(outcomes), 1)


# ----------------------------------------------------------------------------- descriptors


@dataclass(frozen=True)
class LocalizationSettings:
    """How ``evaluate localization`` describes, indexes, searches and scores: its options, typed, so
    the evaluation runs without a command line."""

    descriptor: str = "patchnorm"  # one of models.descriptors.DESCRIPTOR_KINDS
    patchnorm: PatchNormParams = LOCALIZATION_PATCHNORM
    cnn_layers: tuple[str, ...] = ("layer4",)
    gem_p: float = 3.0
    metric: Metric = Metric.COSINE  # the cnn descriptor's distance
    #: the network of the cnn descriptor; torch, as before the backend choice existed
    model: ModelSettings = TORCH_REFERENCE
    pca_dim: int = 0  # cnn: PCA fitted on the map (0 = off)
    whiten: bool = False
    faiss_threshold: int = 50000  # map size from which faiss is used
    faiss_index: str = "sq8"
    prior: Prior = Prior.KNOWN
    window: float | None = None  # None: the paper's ~100 frames (see search_params)
    window_unit: WindowUnit | None = None  # None: keyframes
    sequence: int = 1
    min_margin: float = SearchParams().min_margin
    exclusion: int = SearchParams().exclusion
    contrast_radius: int = SearchParams().contrast_radius
    tolerance_m: float | None = None  # bags: correct within this many metres (None: use tolerance_frames)
    tolerance_frames: int | None = None  # folders (default 1) or, on bags, keyframes from the nearest
    labels: str | None = None  # scene labels csv of the queries
    frame_odometry: bool = True  # folders: frames are path steps
    odometry: OdometryErrors = field(default_factory=OdometryErrors)  # errors given to the queries' odometry
    block_length: int | None = None  # block bootstrap; None: metrics.default_block_length of the queries
    batch_size: int = 16
    store: bool = True  # write computed descriptors back into the map
    progress: bool = True


def create_evaluation_describer(settings: LocalizationSettings) -> Describer:
    """The describer ``settings`` name (a network only for the cnn descriptor)."""
    model = settings.model
    cnn = CnnDescriptorParams(
        backbone=model.backbone, checkpoint_path=model.checkpoint_path, layers=settings.cnn_layers,
        gem_p=settings.gem_p, preprocessing=model.preprocessing, metric=settings.metric,
    )  # fmt: skip
    return create_describer(settings.descriptor, patchnorm=settings.patchnorm, cnn=cnn, device=model.device,
                            threads=model.threads, backend=model.inference_backend, precision=model.precision)


def search_params(settings: LocalizationSettings, frame_spacing_m: float | None) -> SearchParams:
    """The search, with an unset window filled in: the paper's ~100 frames, counted in keyframes for
    folders and in metres for bags (100 x the query traversal's mean spacing between frames), so a
    sparse map's window is still ~100 frames of route and not the whole map."""
    unit = settings.window_unit or WindowUnit.KEYFRAMES
    window = settings.window
    if window is None:
        window = float(PAPER_WINDOW_FRAMES)
        if frame_spacing_m is not None and frame_spacing_m > 0:
            window, unit = PAPER_WINDOW_FRAMES * frame_spacing_m, WindowUnit.METRES
    return SearchParams(
        prior=settings.prior, window=float(window), window_unit=unit, sequence_length=settings.sequence,
        min_margin=settings.min_margin, contrast_radius=settings.contrast_radius, exclusion=settings.exclusion,
    ).replace()


class MapEvaluation(NamedTuple):
    """One map's figures and the search that produced them (its window resolved)."""

    summary: dict[str, object]
    search: SearchParams


def _describe_batches(describer: Describer, images: Iterator[np.ndarray], batch_size: int) -> Iterator[np.ndarray]:
    batch: list[np.ndarray] = []
    for image in images:
        batch.append(image)
        if len(batch) == batch_size:
            yield from describer.describe(batch)
            batch = []
    if batch:
        yield from describer.describe(batch)


def _index(
    rows: MapDescriptors, describer: Describer, settings: LocalizationSettings
) -> tuple[DescriptorIndex, PcaProjection | None]:
    pca = None
    if settings.pca_dim > 0 and describer.metric is not Metric.MAD:
        pca = PcaProjection.fit(rows.matrix, settings.pca_dim, settings.whiten)
    return build_index(rows, describer.metric, pca, settings.faiss_threshold, settings.faiss_index), pca


def _project(vector: np.ndarray, pca: PcaProjection | None) -> np.ndarray:
    return vector if pca is None else pca.apply(vector[None, :])[0]


# ----------------------------------------------------------------------------- image folders


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise EvaluationError(f"{folder} is not a folder of images")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise EvaluationError(f"{folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def read_rgb(path: Path) -> np.ndarray | None:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_ground_truth(path: Path, allow_pickle: bool) -> dict[int, set[int]]:
    """VPR-Bench ``ground_truth_new.npy``: rows ``[query_index, [acceptable reference indices]]``.

    It is a pickled object array, and unpickling runs code from the file: only with
    ``allow_pickle`` (``--allow-pickle``), for files you trust."""
    if not allow_pickle:
        raise EvaluationError(f"{path} is a pickled numpy file: pass --allow-pickle if you trust it")
    try:
        rows = np.load(path, allow_pickle=True)
        truth = {int(row[0]): {int(r) for r in np.atleast_1d(row[1])} for row in rows}
    except (OSError, ValueError, TypeError, IndexError) as exc:
        raise EvaluationError(f"{path}: not a [query, [references]] ground-truth array ({exc})") from exc
    return truth


def evaluate_frames(settings: LocalizationSettings, describer: Describer, reference_dir: Path, query_dir: Path,
                    ground_truth: dict[int, set[int]] | None = None,
                    records: list[dict[str, object]] | None = None) -> MapEvaluation:  # fmt: skip
    """Index-aligned folders: query i belongs to reference i (+- tolerance) or to ``ground_truth[i]``."""
    references, queries = list_images(reference_dir), list_images(query_dir)
    ref_ids, ref_images, left_out = [], [], []
    for i, path in enumerate(references):
        image = read_rgb(path)
        if image is not None:
            ref_ids.append(i)
            ref_images.append(image)
        else:
            left_out.append(f"reference {path.name}: does not decode")
    if not ref_images:
        raise EvaluationError(f"no reference image of {reference_dir} decodes")
    matrix = np.stack(list(_describe_batches(describer, iter(ref_images), settings.batch_size)))
    ids = np.asarray(ref_ids, dtype=np.int64)
    rows = MapDescriptors(describer.name, ids, matrix, ids.astype(float), np.zeros((len(ids), 3)), [""] * len(ids))
    index, pca = _index(rows, describer, settings)
    labels = _read_labels(settings.labels) if settings.labels else None
    tolerance = settings.tolerance_frames if settings.tolerance_frames is not None else 1

    kept = []
    for i, path in enumerate(queries):
        image = read_rgb(path)
        if image is None:
            left_out.append(f"query {path.name}: does not decode")
        else:
            kept.append((i, image))
    odometry = degrade_path(np.arange(len(queries), dtype=np.float64), settings.odometry)

    def path_of(i: int) -> float | None:
        return None if not settings.frame_odometry or math.isnan(odometry[i]) else float(odometry[i])

    def true_path(i: int) -> float:
        accepted = sorted(ground_truth.get(i, ())) if ground_truth is not None else []
        return float(accepted[len(accepted) // 2]) if accepted else float(i)

    def correct_for(i: int) -> Callable[[], np.ndarray]:
        if ground_truth is not None:
            accepted = ground_truth.get(i, set())
            return lambda: np.isin(ids, list(accepted))
        return lambda: np.abs(ids - i) <= tolerance

    vectors = _describe_batches(describer, (image for _, image in kept), settings.batch_size)
    stream = (
        Query(_project(v, pca), path_of(i), correct_for(i),
              labels.label_for(i, -1) if labels is not None else None, i, true_path(i))
        for (i, _), v in zip(kept, vectors, strict=True)
    )  # fmt: skip
    search = search_params(settings, None)
    outcomes, search_ms = localize_queries(index, search, stream, len(kept), settings.progress, records)
    summary = summarise(outcomes, block_for(settings, len(outcomes)))
    summary.update(
        map=str(reference_dir), queries=str(query_dir), n_keyframes=len(index), unreadable_images=len(left_out),
        left_out=left_out, tolerance=("ground_truth" if ground_truth is not None else f"{tolerance} frames"),
        search_ms=search_ms,
    )  # fmt: skip
    return MapEvaluation(summary, search)


def block_for(settings: LocalizationSettings, count: int) -> int:
    """The bootstrap's block length: the one asked for, else the default for ``count`` queries."""
    return settings.block_length or default_block_length(count, settings.sequence)


def query_odometry(bag: Path, errors: OdometryErrors, truth: Trajectory) -> Trajectory:
    """The odometry the queries are localized with: the bag's (``truth``), or a copy with ``errors``."""
    if errors.exact:
        return truth
    summary = summarize(bag)
    samples = [odometry_to_pose(msg) for _, _, msg in iter_messages(bag, (summary.odom_topic,))]
    degraded = Trajectory(max_jump_m=truth.max_jump_m, max_samples=max(2, len(samples) + 1))
    for sample in degrade_poses(samples, errors):
        degraded.add(sample)
    return degraded


# ----------------------------------------------------------------------------- bags


def _read_labels(path: str) -> Labels:
    try:
        return read_labels(path)
    except LabelError as exc:
        raise EvaluationError(str(exc)) from exc


def evaluate_bag(settings: LocalizationSettings, describer: Describer, map_path: str | Path, bag: Path,
                 records: list[dict[str, object]] | None = None) -> MapEvaluation:  # fmt: skip
    """A map store against a query bag; truth from the bag's odometry (and labels)."""
    try:
        mode = "append" if settings.store and (is_store_url(map_path) or writable(Path(map_path))) else "read"
        with open_map(map_path, mode) as store:
            rows = load_map_descriptors(store, describer, settings.batch_size, progress=settings.progress,
                                        store=settings.store)  # fmt: skip
    except MapStoreError as exc:
        raise EvaluationError(str(exc)) from exc
    if len(rows) == 0:
        raise EvaluationError(f"map {map_path} has no keyframes")
    left_out = [f"map {reason}" for reason in rows.skipped]
    index, pca = _index(rows, describer, settings)
    try:
        summary_bag = summarize(bag, require_odom=True)
        trajectory = bag_trajectory(bag)
        odometry = query_odometry(bag, settings.odometry, trajectory)
        bag_labels = read_labels_from_bag(bag) if summary_bag.label_topic else {}
    except BagError as exc:
        raise EvaluationError(str(exc)) from exc
    image_count = summary_bag.topics[summary_bag.image_topic][1]
    route_length = trajectory.path_length
    search = search_params(settings, route_length / image_count if image_count else None)
    csv_labels = _read_labels(settings.labels) if settings.labels else None
    positions = index.positions
    keyframe_path = index.path_positions
    skipped = {"no_pose": 0, "bad_image": 0}

    def frames() -> Iterator[tuple[int, int, np.ndarray]]:
        for frame_index, (_, _, msg) in enumerate(iter_messages(bag, (summary_bag.image_topic,))):
            try:
                yield frame_index, stamp_to_ns(msg.header.stamp), decode_image(msg)
            except ValueError as exc:
                skipped["bad_image"] += 1
                left_out.append(f"query frame {frame_index} (stamp {stamp_to_ns(msg.header.stamp)}): {exc}")

    def correct_for(true_position: np.ndarray) -> Callable[[], np.ndarray]:
        def rows_within() -> np.ndarray:
            distances = np.linalg.norm(positions - true_position, axis=1)
            if settings.tolerance_frames is None:
                return distances <= settings.tolerance_m
            nearest = int(np.argmin(distances))
            return np.abs(np.arange(len(positions)) - nearest) <= settings.tolerance_frames

        return rows_within

    def queries() -> Iterator[Query]:
        pending: list[tuple[int, int, np.ndarray]] = []

        def flush() -> Iterator[Query]:
            vectors = describer.describe([image for _, _, image in pending])
            for (frame_index, stamp, _), vector in zip(pending, vectors, strict=True):
                pose = trajectory.pose_at(stamp)
                if pose is None:
                    skipped["no_pose"] += 1
                    left_out.append(f"query frame {frame_index} (stamp {stamp}): no odometry pose at its stamp")
                    continue
                label = csv_labels.label_for(frame_index, stamp) if csv_labels is not None else bag_labels.get(stamp)
                true_row = int(np.argmin(np.linalg.norm(positions - np.asarray(pose.position), axis=1)))
                yield Query(_project(vector, pca), odometry.path_position_at(stamp),
                            correct_for(np.asarray(pose.position)), label, stamp,
                            float(keyframe_path[true_row]))  # fmt: skip
            pending.clear()

        for item in frames():
            pending.append(item)
            if len(pending) == settings.batch_size:
                yield from flush()
        if pending:
            yield from flush()

    try:
        total = summary_bag.topics[summary_bag.image_topic][1]
        outcomes, search_ms = localize_queries(index, search, queries(), total, settings.progress, records)
    except BagError as exc:
        raise EvaluationError(str(exc)) from exc
    summary = summarise(outcomes, block_for(settings, len(outcomes)))
    tolerance = (f"{settings.tolerance_m:g} m" if settings.tolerance_frames is None
                 else f"{settings.tolerance_frames} keyframes")  # fmt: skip
    summary.update(
        map=str(map_path), queries=str(bag), n_keyframes=len(index), descriptors_computed=rows.computed,
        map_path_length=float(keyframe_path[-1] - keyframe_path[0]) if len(keyframe_path) else 0.0,
        skipped_no_pose=skipped["no_pose"], skipped_bad_image=skipped["bad_image"],
        map_keyframes_left_out=len(rows.skipped), left_out=left_out, tolerance=tolerance, search_ms=search_ms,
    )  # fmt: skip
    return MapEvaluation(summary, search)


# ----------------------------------------------------------------------------- command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_argument_group("inputs (a map and a query bag, or two index-aligned image folders)")
    source.add_argument("--map", type=map_location, help="map store to localize against (file or postgresql:// URL)")
    source.add_argument("--queries", type=Path, help="rosbag2 traversal whose frames are localized")
    source.add_argument("--baseline", type=map_location, help="second map: also evaluated, %% change printed")
    source.add_argument("--frames", type=Path, help="reference image folder (index-aligned with --query-frames)")
    source.add_argument("--query-frames", type=Path, help="query image folder")
    source.add_argument("--ground-truth", type=Path, help="VPR-Bench ground_truth_new.npy for --frames")
    source.add_argument("--allow-pickle", action="store_true", help="trust --ground-truth (a pickled numpy file)")
    source.add_argument("--labels", help="scene labels csv (frame,class or stamp_ns,class) of the queries")
    truth = parser.add_mutually_exclusive_group()
    truth.add_argument("--tolerance-m", type=float, default=None, help="correct within this many metres (bags; 5)")
    truth.add_argument("--tolerance-frames", type=int, default=None,
                       help="correct within this many frames (folders; default 1) or keyframes (bags)")
    method = parser.add_argument_group("method")
    d = LocalizationSettings()
    method.add_argument("--descriptor", choices=DESCRIPTOR_KINDS, default=d.descriptor)
    default = d.patchnorm
    method.add_argument("--patchnorm", type=int, nargs=3, default=(default.width, default.height, default.patch),
                        metavar=("W", "H", "PATCH"), help="patchnorm thumbnail and patch (default %(default)s)")
    method.add_argument("--patchnorm-clahe", action=argparse.BooleanOptionalAction, default=default.clahe,
                        help="patchnorm: CLAHE before the thumbnail (default on; --no-patchnorm-clahe: the plain "
                             "SeqSLAM descriptor)")
    add_model_arguments(method, ModelOption.BACKBONE | ModelOption.CHECKPOINT | ModelOption.PREPROCESSING, d.model)
    method.add_argument("--layers", nargs="+", default=list(d.cnn_layers))
    method.add_argument("--gem-p", type=float, default=d.gem_p)
    method.add_argument("--metric", choices=("cosine", "euclidean"), default=d.metric.value, help="cnn distance")
    method.add_argument("--pca-dim", type=int, default=d.pca_dim, help="cnn: PCA fitted on the map (0 = off)")
    method.add_argument("--whiten", action="store_true")
    method.add_argument("--prior", choices=[p.value for p in Prior], default=d.prior.value,
                        help="window centre: the query's true place (known, the paper's protocol), the route "
                             "filter's estimate (tracking: a robot without a prior) or none (global)")
    method.add_argument("--window", type=float, default=None,
                        help="candidates around the prior's place (0 = global; default: the paper's 100 frames, "
                             "in keyframes for folders, in metres at the query's frame spacing for bags)")
    method.add_argument("--window-unit", choices=[u.value for u in WindowUnit], default=None,
                        help="unit of --window (default keyframes)")
    method.add_argument("--sequence", type=int, default=d.sequence, help="sequence length (1 = single frame)")
    method.add_argument("--min-margin", type=float, default=d.min_margin)
    method.add_argument("--exclusion", type=int, default=d.exclusion,
                        help="keyframes either side of a match ignored for its margin")
    method.add_argument("--contrast-radius", type=int, default=d.contrast_radius,
                        help="sequence: SeqSLAM contrast enhancement radius in keyframes (0 = off)")
    method.add_argument("--faiss-threshold", type=int, default=d.faiss_threshold,
                        help="map size from which faiss is used")
    method.add_argument("--faiss-index", choices=FAISS_INDEXES, default=d.faiss_index, help="faiss candidate index")
    method.add_argument("--no-frame-odometry", dest="frame_odometry", action="store_false",
                        help="folders: the queries have no odometry (frames are not path steps): tracking then has "
                             "no motion model and its belief stays put between frames")
    add_odometry_arguments(method)
    method.add_argument("--block-length", type=int, default=None,
                        help="block bootstrap block length in queries (default: the square root of the number of "
                             "queries, at least --sequence)")
    run = parser.add_argument_group("run")
    add_model_arguments(run, ModelOption.DEVICE | ModelOption.THREADS, d.model)
    run.add_argument("--batch-size", type=int, default=d.batch_size)
    run.add_argument("--no-store", dest="store", action="store_false", help="do not write computed descriptors to the map")
    run.add_argument("--json", type=Path, help="write the figures here")
    run.add_argument("--per-query", type=Path, help="write one csv row per query (match, correctness, margin)")
    run.add_argument("--quiet", action="store_true", help="no progress bars")


def settings_from_args(args: argparse.Namespace) -> LocalizationSettings:
    """The command line's settings; ``--tolerance-m`` is 5 when neither tolerance is given."""
    tolerance_m = 5.0 if args.tolerance_m is None and args.tolerance_frames is None else args.tolerance_m
    return LocalizationSettings(
        descriptor=args.descriptor, patchnorm=PatchNormParams(*args.patchnorm, clahe=args.patchnorm_clahe),
        cnn_layers=tuple(args.layers), gem_p=args.gem_p, metric=Metric(args.metric),
        model=ModelSettings.from_args(args, TORCH_REFERENCE), pca_dim=args.pca_dim, whiten=args.whiten,
        faiss_threshold=args.faiss_threshold, faiss_index=args.faiss_index, prior=Prior(args.prior),
        window=args.window, window_unit=WindowUnit(args.window_unit) if args.window_unit else None,
        sequence=args.sequence, min_margin=args.min_margin, exclusion=args.exclusion,
        contrast_radius=args.contrast_radius, tolerance_m=tolerance_m, tolerance_frames=args.tolerance_frames,
        labels=args.labels, frame_odometry=args.frame_odometry, odometry=odometry_errors_from_args(args),
        block_length=args.block_length, batch_size=args.batch_size, store=args.store, progress=not args.quiet,
    )  # fmt: skip


def _format_interval(interval: object) -> str:
    """`` [lo, hi]`` of a recall's 95 % interval in percent; empty when there is none."""
    if not isinstance(interval, list) or not all(math.isfinite(v) for v in interval):
        return ""
    return f" [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def _format(value: object) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.1f}%" if isinstance(value, float) else str(value)


def run(args: argparse.Namespace) -> int:
    folders = args.frames is not None or args.query_frames is not None
    bags = args.map is not None or args.queries is not None
    if folders == bags or (folders and (args.frames is None or args.query_frames is None)) or (
        bags and (args.map is None or args.queries is None)
    ):
        print("evaluate localization: give --map MAP --queries BAG, or --frames REF_DIR --query-frames DIR",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        settings = settings_from_args(args)
    except ValueError as exc:
        print(f"evaluate localization: {exc}", file=sys.stderr)
        return 2
    if settings.block_length is not None and settings.block_length < 1:
        print("evaluate localization: --block-length must be >= 1", file=sys.stderr)
        return 2
    if (settings.tolerance_m is not None and not (math.isfinite(settings.tolerance_m) and settings.tolerance_m >= 0)) or (
        settings.tolerance_frames is not None and settings.tolerance_frames < 0
    ):
        print("evaluate localization: tolerances must be >= 0", file=sys.stderr)
        return 2
    try:
        describer = create_evaluation_describer(settings)
        search_params(settings, None)  # refuse a bad search before the networks run
        results: dict[str, dict[str, object]] = {}
        records: list[dict[str, object]] = []
        if folders:
            truth = load_ground_truth(args.ground_truth, args.allow_pickle) if args.ground_truth else None
            results["map"], search = evaluate_frames(settings, describer, args.frames, args.query_frames, truth,
                                                     records)  # fmt: skip
        else:
            results["map"], search = evaluate_bag(settings, describer, args.map, args.queries, records)
            if args.baseline is not None:
                baseline_records: list[dict[str, object]] = []
                results["baseline"], _ = evaluate_bag(settings, describer, args.baseline, args.queries,
                                                      baseline_records)  # fmt: skip
                changes = change_intervals(records, baseline_records, block_for(settings, len(records)))
    except (EvaluationError, ValueError, RuntimeError) as exc:
        print(f"evaluate localization: {exc}", file=sys.stderr)
        return 2
    output = dict(results["map"])
    output.update(descriptor=describer.name, prior=settings.prior.value, window=search.window,
                  window_unit=search.window_unit.value, sequence=settings.sequence,
                  odometry=settings.odometry.describe() if settings.frame_odometry or not folders else "none")  # fmt: skip
    if "baseline" in results:
        base = results["baseline"]
        output["baseline"] = base
        output["percent_change"] = {
            key: percent_change(output[key], base[key])  # type: ignore[arg-type]
            for key in ("recall_at_1", "recall_at_1_scene", "recall_at_1_undefined")
        }
        output["percent_change_ci"] = {key: value["ci"] for key, value in changes.items()}
        output["percent_change_significant"] = {key: value["significant"] for key, value in changes.items()}
    print(f"descriptor {describer.name}, prior {settings.prior.value}, window {search.window:g} "
          f"{search.window_unit.value}, sequence {settings.sequence}, tolerance {output['tolerance']}")  # fmt: skip
    print(f"  {output['n_queries']} queries against {output['n_keyframes']} keyframes, odometry "
          f"{output['odometry']}, 95 % intervals from a block bootstrap (blocks of {output['bootstrap_block']} "
          "queries)")  # fmt: skip
    for reason in output["left_out"]:  # type: ignore[union-attr]
        print(f"  left out: {reason}")
    for key in ("recall_at_1", "recall_at_1_scene", "recall_at_1_undefined", "recall_ceiling", "chance_rate"):
        line = f"  {key:<22} {_format(output[key])}{_format_interval(output.get(f'{key}_ci'))}"
        if "percent_change" in output:
            base = output["baseline"][key]  # type: ignore[index]
            change = output["percent_change"].get(key)  # type: ignore[union-attr]
            line += f"   baseline {_format(base)}" + (f"   change {change:+.1f}%" if change is not None else "")
            interval = output["percent_change_ci"].get(key)  # type: ignore[union-attr]
            if change is not None and interval is not None and all(math.isfinite(v) for v in interval):
                verdict = "significant" if output["percent_change_significant"][key] else "not significant"  # type: ignore[index]
                line += f" [{interval[0]:+.1f}, {interval[1]:+.1f}] {verdict}"
        print(line)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(output, indent=2, default=str) + "\n")
    if args.per_query is not None:
        args.per_query.parent.mkdir(parents=True, exist_ok=True)
        with args.per_query.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=PER_QUERY_COLUMNS, lineterminator="\n")
            writer.writeheader()
            writer.writerows(records)
    return 0
