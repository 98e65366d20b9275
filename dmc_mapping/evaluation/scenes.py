"""``dmc-mapping evaluate scenes``: scene retrieval accuracy with the paper's Table II/III protocol.

For one traversal (a bag, or a folder of frames) with a scene label per frame, each class's
labelled frames are split, in traversal order, into ``--sections`` (4) equal sequential sections.
Each section index in turn supplies the references (that section of every class); every other
labelled frame of the traversal is a query, so references and queries never overlap. Results are
summed over the folds: per-class accuracy, the average over the defined classes (the paper's
"4-class average"), the accuracy on ``undefined`` frames (an evenly spaced sample of them, as the
paper sampled its undefined frames), macro-F1, and a confusion matrix (PNG). Every frame is
embedded once, so several aggregation rules are compared on the same embeddings in one run.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tqdm import tqdm

from dmc_mapping.core.image_decoding import DEFAULT_MAX_IMAGE_PIXELS, ImageDecodeError
from dmc_mapping.core.sampling import UNDEFINED_CLASS
from dmc_mapping.core.scene_retrieval import (
    IMAGE_SUFFIXES,
    Aggregation,
    ReferenceClasses,
    Rejection,
    RetrievalParams,
    SceneClassifier,
    read_rgb,
)
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.datasets.bag_io import (
    IMAGE_TOPIC,
    LABEL_TOPIC,
    BagError,
    decode_image,
    iter_messages,
    read_labels_from_bag,
    summarize,
)
from dmc_mapping.datasets.labels import LabelError, Labels, read_labels
from dmc_mapping.models.backbone_spec import CheckpointError
from dmc_mapping.models.engine import InferenceEngine, get_engine
from dmc_mapping.models.heads import SceneEmbedder, load_head
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments

#: a function from a batch of RGB frames to their [N, D] embeddings
Embed = Callable[[list[np.ndarray]], np.ndarray]


@dataclass(frozen=True)
class LabelledEmbeddings:
    """One traversal's labelled frames, embedded: rows in traversal order."""

    embeddings: np.ndarray  # [N, D]
    labels: tuple[str, ...]  # [N]
    frames: tuple[int, ...]  # [N] frame index (or stamp) of each row, for reports


@dataclass
class SceneEvaluation:
    """Scores of one classification rule, summed over the folds."""

    rule: str
    classes: tuple[str, ...]  # true classes evaluated (rows of the confusion matrix)
    predicted_labels: tuple[str, ...]  # columns (the classes, plus undefined when rejection can produce it)
    confusion: np.ndarray  # [len(classes), len(predicted_labels)] counts
    excluded: dict[str, str] = field(default_factory=dict)  # class -> why it was left out
    sampled: dict[str, str] = field(default_factory=dict)  # class -> how many of its frames were used

    def accuracy(self, name: str) -> float:
        row = self.confusion[self.classes.index(name)]
        total = row.sum()
        return float(row[self.predicted_labels.index(name)] / total) if total else math.nan

    @property
    def per_class_accuracy(self) -> dict[str, float]:
        return {c: self.accuracy(c) for c in self.classes}

    @property
    def average_accuracy(self) -> float:
        """Mean per-class accuracy over the defined classes (the paper's 4-class average)."""
        values = [a for c, a in self.per_class_accuracy.items() if c != UNDEFINED_CLASS and not math.isnan(a)]
        return float(np.mean(values)) if values else math.nan

    @property
    def undefined_accuracy(self) -> float | None:
        return self.accuracy(UNDEFINED_CLASS) if UNDEFINED_CLASS in self.classes else None

    @property
    def overall_accuracy(self) -> float:
        correct = sum(self.confusion[i, self.predicted_labels.index(c)] for i, c in enumerate(self.classes))
        total = self.confusion.sum()
        return float(correct / total) if total else math.nan

    @property
    def macro_f1(self) -> float:
        """Mean F1 over the true classes (a predicted label with no true frames only costs precision)."""
        scores = []
        for i, name in enumerate(self.classes):
            j = self.predicted_labels.index(name)
            tp = self.confusion[i, j]
            predicted = self.confusion[:, j].sum()
            actual = self.confusion[i].sum()
            precision = tp / predicted if predicted else 0.0
            recall = tp / actual if actual else 0.0
            scores.append(2 * precision * recall / (precision + recall) if precision + recall else 0.0)
        return float(np.mean(scores)) if scores else math.nan

    def as_dict(self) -> dict[str, object]:
        return {
            "rule": self.rule,
            "per_class_accuracy": self.per_class_accuracy,
            "average_accuracy": self.average_accuracy,
            "undefined_accuracy": self.undefined_accuracy,
            "overall_accuracy": self.overall_accuracy,
            "macro_f1": self.macro_f1,
            "confusion": {
                "true": list(self.classes),
                "predicted": list(self.predicted_labels),
                "counts": self.confusion.astype(int).tolist(),
            },
            "excluded_classes": self.excluded,
            "sampled_classes": self.sampled,
        }


def sequential_sections(labels: Sequence[str], sections: int) -> dict[str, list[np.ndarray]]:
    """Row indices of each class split, in traversal order, into ``sections`` near-equal parts."""
    labels_array = np.asarray(labels)
    return {
        str(name): np.array_split(np.flatnonzero(labels_array == name), sections)
        for name in sorted(set(labels_array.tolist()))
    }


def evenly_spaced(indices: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` of ``indices``, spread over the whole traversal (0 = keep all)."""
    if limit <= 0 or indices.size <= limit:
        return indices
    return indices[np.linspace(0, indices.size - 1, limit).round().astype(int)]


def evaluate(
    data: LabelledEmbeddings,
    params: RetrievalParams,
    sections: int = 4,
    undefined_max: int = 0,
    rule: str | None = None,
) -> SceneEvaluation:
    """The section protocol for one rule; classes with fewer frames than sections are excluded."""
    if sections < 2:
        raise ValueError(f"sections must be >= 2 (one is the references, the rest are queries), got {sections}")
    labels = np.asarray(data.labels)
    keep = np.ones(labels.size, dtype=bool)
    undefined_rows = np.flatnonzero(labels == UNDEFINED_CLASS)
    sampled: dict[str, str] = {}
    if undefined_rows.size:
        keep[undefined_rows] = False
        used = evenly_spaced(undefined_rows, undefined_max)
        keep[used] = True
        if used.size < undefined_rows.size:
            sampled[UNDEFINED_CLASS] = f"{used.size} of {undefined_rows.size} frames, evenly spaced (undefined_max)"
    excluded: dict[str, str] = {}
    for name in sorted(set(labels.tolist())):
        count = int((keep & (labels == name)).sum())
        if count < sections:
            excluded[name] = f"{count} labelled frames, fewer than the {sections} sections"
            keep[labels == name] = False
    rows = np.flatnonzero(keep)
    if rows.size == 0:
        raise ValueError(f"no class has at least {sections} labelled frames")
    kept_labels = labels[rows]
    classes = tuple(sorted(set(kept_labels.tolist())))
    if len(classes) < 2:
        raise ValueError(f"scene retrieval needs at least two classes with {sections}+ frames, got {list(classes)}")
    rejects = Rejection(params.rejection) != Rejection.NONE
    predicted_labels = classes if (UNDEFINED_CLASS in classes or not rejects) else (*classes, UNDEFINED_CLASS)
    confusion = np.zeros((len(classes), len(predicted_labels)), dtype=np.int64)
    parts = sequential_sections(kept_labels.tolist(), sections)
    for fold in range(sections):
        reference_rows = np.concatenate([parts[c][fold] for c in classes])
        is_reference = np.zeros(rows.size, dtype=bool)
        is_reference[reference_rows] = True
        references = ReferenceClasses({c: data.embeddings[rows[parts[c][fold]]] for c in classes})
        classifier = SceneClassifier(references, params)
        queries = np.flatnonzero(~is_reference)
        for q, result in zip(queries, classifier.classify_batch(data.embeddings[rows[queries]]), strict=True):
            confusion[classes.index(kept_labels[q]), predicted_labels.index(result.label)] += 1
    return SceneEvaluation(rule or str(params.aggregation), classes, predicted_labels, confusion, excluded, sampled)


def plot_confusion(evaluation: SceneEvaluation, path: pathlib.Path, title: str) -> None:
    """Row-normalised confusion matrix with counts, as a PNG (matplotlib's Agg canvas, no pyplot state)."""
    counts = evaluation.confusion
    rates = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)
    size = 1.2 + 0.7 * max(len(evaluation.predicted_labels), 3)
    fig = Figure(figsize=(size + 1.5, size))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    image = ax.imshow(rates, cmap="Blues", vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(evaluation.predicted_labels)), evaluation.predicted_labels, rotation=45, ha="right")
    ax.set_yticks(range(len(evaluation.classes)), evaluation.classes)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(counts.shape[0]):
        for j in range(counts.shape[1]):
            colour = "white" if rates[i, j] > 0.5 else "black"
            ax.text(j, i, f"{rates[i, j]:.2f}\n({counts[i, j]})", ha="center", va="center", fontsize=8, color=colour)
    ax.set_title(title)
    fig.colorbar(image, ax=ax, fraction=0.046)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


# --- reading a traversal ---------------------------------------------------------------------

#: unreadable frames named one by one on stderr; the rest are counted
MAX_UNREADABLE_LINES = 10


def _frame_files(folder: pathlib.Path) -> list[pathlib.Path]:
    if not folder.is_dir():
        raise ValueError(f"frames folder {folder} does not exist")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


#: a labelled frame: (frame index or stamp, label, RGB, or the reason it could not be read)
LabelledFrame = tuple[int, str, np.ndarray | str]


def labelled_frames_from_folder(
    folder: pathlib.Path, labels: Labels, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> Iterator[LabelledFrame]:
    """A folder's labelled frames; the frame index is the position in sorted file-name order, as a
    converted bag numbers them. A frame the limits refuse (``core.image_decoding``) is not decoded."""
    if labels.key != "frame":
        raise ValueError(f"{labels.source}: a frames folder is labelled by frame,class (it has no stamps)")
    for index, path in enumerate(_frame_files(folder)):
        label = labels.label_for(index, -1)
        if label is None:
            continue
        try:
            yield index, label, read_rgb(path, max_pixels)
        except ImageDecodeError as error:
            yield index, label, f"{path.name}: {error}"


def labelled_frames_from_bag(
    bag: pathlib.Path, labels: Labels, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> Iterator[LabelledFrame]:
    """A bag's labelled images, keyed by frame index or stamp as the labels are."""
    image_topic = summarize(bag, require_odom=False).image_topic or IMAGE_TOPIC
    for index, (_, _, msg) in enumerate(iter_messages(bag, (image_topic,))):
        stamp_ns = stamp_to_ns(msg.header.stamp)
        label = labels.label_for(index, stamp_ns)
        if label is None:
            continue
        key = index if labels.key == "frame" else stamp_ns
        try:
            yield key, label, decode_image(msg, max_pixels)
        except ValueError as error:
            yield key, label, str(error)


def embed_labelled(
    frames: Iterator[LabelledFrame],
    embed: Embed,
    batch_size: int = 8,
    progress: bool = True,
    total: int | None = None,
) -> tuple[LabelledEmbeddings, list[tuple[int, str]]]:
    """Embed labelled frames in batches; the embeddings, and (key, why) of each unreadable frame."""
    vectors, labels, keys, unreadable = [], [], [], []
    batch: list[np.ndarray] = []

    def flush() -> None:
        if batch:
            vectors.append(np.asarray(embed(batch)))
            batch.clear()

    for key, label, rgb in tqdm(frames, desc="embedding frames", unit="frame", total=total, disable=not progress):
        if isinstance(rgb, str):
            unreadable.append((key, rgb))
            continue
        batch.append(rgb)
        labels.append(label)
        keys.append(key)
        if len(batch) >= batch_size:
            flush()
    flush()
    if not vectors:
        raise ValueError("no labelled frame could be read" + (f" (first: {unreadable[0][1]})" if unreadable else ""))
    return LabelledEmbeddings(np.concatenate(vectors), tuple(labels), tuple(keys)), unreadable


# --- command ------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--bag", type=pathlib.Path, help="rosbag2 traversal (Image or CompressedImage)")
    source.add_argument("--frames", type=pathlib.Path, help="folder of frames (sorted file names = frame order)")
    parser.add_argument(
        "--labels",
        type=pathlib.Path,
        help="csv frame,class or stamp_ns,class (a bag without it: its /ground_truth/scene topic)",
    )
    add_model_arguments(parser, ModelOption.ALL)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--max-image-pixels", type=int, default=DEFAULT_MAX_IMAGE_PIXELS,
                        help="frames of more pixels (width x height, read before decoding) are left out as unreadable "
                             f"(default {DEFAULT_MAX_IMAGE_PIXELS}, 4096x2160, the nodes' max_image_pixels)")
    parser.add_argument(
        "--aggregation",
        default="mean_distance",
        help="comma-separated rules to compare: mean_distance (the paper), prototype, knn, or all",
    )
    parser.add_argument("--knn-k", type=int, default=3)
    parser.add_argument("--rejection", default="none", choices=[r.value for r in Rejection])
    parser.add_argument("--rejection-threshold", type=float, default=1.0)
    parser.add_argument("--rejection-percentile", type=float, default=95.0)
    parser.add_argument("--sections", type=int, default=4, help="sequential sections per class (the paper: 4)")
    parser.add_argument(
        "--undefined-max", type=int, default=200, help="evenly spaced sample of undefined frames used (0: all)"
    )
    parser.add_argument("--json", type=pathlib.Path, help="write the results as JSON")
    parser.add_argument("--plot", type=pathlib.Path, help="confusion matrix PNG (one per rule: _<rule> suffix)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _rules(text: str) -> list[Aggregation]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == ["all"]:
        return list(Aggregation)
    return [Aggregation(n) for n in names]


def _plot_path(base: pathlib.Path, rule: str, several: bool) -> pathlib.Path:
    return base.with_name(f"{base.stem}_{rule}{base.suffix or '.png'}") if several else base


def _print_table(evaluation: SceneEvaluation) -> None:
    print(f"\n{evaluation.rule}:")
    for name, accuracy in evaluation.per_class_accuracy.items():
        print(f"  {name:<24} {accuracy:6.3f}  ({int(evaluation.confusion[evaluation.classes.index(name)].sum())} queries)")
    print(f"  {'average (defined classes)':<24} {evaluation.average_accuracy:6.3f}")
    if evaluation.undefined_accuracy is not None:
        print(f"  {'undefined':<24} {evaluation.undefined_accuracy:6.3f}")
    print(f"  {'macro-F1':<24} {evaluation.macro_f1:6.3f}")
    for name, why in evaluation.excluded.items():
        print(f"  excluded {name}: {why}")
    for name, used in evaluation.sampled.items():
        print(f"  sampled {name}: {used}")


def traversal_labels(labels_csv: pathlib.Path | None, bag: pathlib.Path | None) -> Labels:
    """The labels csv, or the ground-truth label topic of a bag converted or generated by the package."""
    if labels_csv is not None:
        return read_labels(labels_csv)
    if bag is None:
        raise ValueError("--frames needs --labels (a csv frame,class)")
    by_stamp = read_labels_from_bag(bag)
    if not by_stamp:
        raise ValueError(f"bag {bag} has no labels on {LABEL_TOPIC}: pass --labels")
    return Labels(key="stamp_ns", by_key=by_stamp, source=f"{bag}:{LABEL_TOPIC}")


def scene_embedding(model: ModelSettings, batch_size: int = 8) -> tuple[InferenceEngine, Embed]:
    """The engine ``model`` names and the embedding the scene classifier takes from it (through the
    head when ``model.head_path`` is set)."""
    engine = get_engine(model.backbone_spec, model.preprocessing, model.device, model.threads,
                        model.inference_backend, model.precision)  # fmt: skip
    head = None
    if model.head_path:
        head = load_head(model.head_path, backbone=model.backbone, feature_dim=engine.feature_dim)[0]
    embedder = SceneEmbedder(head, engine.device)

    def embed(images: list[np.ndarray]) -> np.ndarray:
        return embedder(engine.trunk(images, batch_size=batch_size).pooled)

    return engine, embed


def run(args: argparse.Namespace) -> int:
    model = ModelSettings.from_args(args)
    try:
        rules = _rules(args.aggregation)
        params = [
            RetrievalParams(rule, args.knn_k, Rejection(args.rejection), args.rejection_threshold, args.rejection_percentile)
            for rule in rules
        ]
        for p in params:
            p.validate()
        labels = traversal_labels(args.labels, args.bag)
        engine, embed = scene_embedding(model, args.batch_size)
        source = args.bag if args.bag is not None else args.frames
        frames = (
            labelled_frames_from_bag(args.bag, labels, args.max_image_pixels)
            if args.bag is not None
            else labelled_frames_from_folder(args.frames, labels, args.max_image_pixels)
        )
        data, unreadable = embed_labelled(frames, embed, args.batch_size, not args.quiet, total=len(labels.by_key))
        evaluations = [evaluate(data, p, args.sections, args.undefined_max, str(p.aggregation)) for p in params]
    except (ValueError, RuntimeError, LabelError, BagError, CheckpointError, OSError) as exc:
        print(f"evaluate scenes: {exc}", file=sys.stderr)
        return 2
    for reason, count in labels.skipped.items():
        print(f"labels: skipped {count} rows ({reason})", file=sys.stderr)
    if unreadable:
        print(f"skipped {len(unreadable)} unreadable labelled frames:", file=sys.stderr)
        for key, why in unreadable[:MAX_UNREADABLE_LINES]:
            print(f"  {key}: {why}", file=sys.stderr)
        if len(unreadable) > MAX_UNREADABLE_LINES:
            print(f"  ... and {len(unreadable) - MAX_UNREADABLE_LINES} more", file=sys.stderr)
    missing = len(labels.by_key) - len(data.labels) - len(unreadable)
    if missing:
        print(f"{missing} labelled frames are not in {source}", file=sys.stderr)
    counts = {c: data.labels.count(c) for c in sorted(set(data.labels))}
    print(f"{source}: {len(data.labels)} labelled frames {counts}; {model.backbone_spec.describe()}, "
          f"{model.preprocessing}, {engine.backend} {engine.precision}, head {model.head_path or 'none'}; "
          f"{args.sections} sequential sections")  # fmt: skip
    for evaluation in evaluations:
        _print_table(evaluation)
    if args.plot is not None:
        for evaluation in evaluations:
            path = _plot_path(args.plot, evaluation.rule, len(evaluations) > 1)
            plot_confusion(evaluation, path, f"{source.name}: {evaluation.rule}")
            print(f"confusion matrix: {path}")
    if args.json is not None:
        report = {
            "source": str(source),
            "labels": labels.source,
            "backbone": model.backbone,
            "checkpoint_path": model.checkpoint_path,
            "head": model.head_path,
            "preprocessing": model.preprocessing,
            "inference_backend": engine.backend,
            "precision": engine.precision,
            "sections": args.sections,
            "undefined_max": args.undefined_max,
            "rejection": args.rejection,
            "frames": counts,
            "unreadable_frames": len(unreadable),
            "results": [e.as_dict() for e in evaluations],
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, allow_nan=True))
        print(f"results: {args.json}")
    return 0
