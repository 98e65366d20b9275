"""Scene retrieval (paper Section III-B): classify a frame against classes defined by example images.

Reference classes are folders ``scene_classes/<class>/*.png|jpg``; ``undefined`` is an ordinary
class whose examples mean "none of these". Every reference is embedded once, by a function the
caller injects (so this module needs neither torch nor a model). A query's distance to a class is

* ``mean_distance`` (the paper): mean Euclidean distance to the class's reference embeddings;
* ``prototype``: distance to the mean of the class's reference embeddings;
* ``knn``: mean distance to the class's ``k`` nearest references; the label is the majority
  class among the ``k`` nearest references overall (ties: the class nearest on that distance).

The label is the class with the smallest distance (for ``knn``: the vote), and its distance is the
score (lower = more confident). Open-set rejection turns a frame far from every class into
``undefined``: a global distance threshold, or per-class thresholds calibrated from the
references themselves by leave-one-out (the given percentile of each reference's distance to the
rest of its class).
"""

from __future__ import annotations

import math
import pathlib
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from dmc_mapping.core import image_decoding
from dmc_mapping.core.image_decoding import DEFAULT_MAX_IMAGE_PIXELS, ImageDecodeError
from dmc_mapping.core.parameters import coerce_choices, param, validate_fields
from dmc_mapping.core.sampling import UNDEFINED_CLASS

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp"})

#: images (HxWx3 uint8 RGB) -> embeddings [N, D]
EmbedFunction = Callable[[Sequence[np.ndarray]], np.ndarray]


class SceneClassesError(ValueError):
    """The reference classes cannot be built: the message names the folder or class."""


class Aggregation(StrEnum):
    MEAN_DISTANCE = "mean_distance"
    PROTOTYPE = "prototype"
    KNN = "knn"


class Rejection(StrEnum):
    NONE = "none"
    GLOBAL = "global"
    PER_CLASS = "per_class"


@dataclass(frozen=True)
class RetrievalParams:
    """How distances are aggregated per class and when a frame is rejected as ``undefined``, each
    setting declared once (``core.parameters``): the scene classifier node's parameters come from here."""

    aggregation: Aggregation = param(
        Aggregation.MEAN_DISTANCE, "mean_distance (the paper: mean distance to the class's references), prototype "
        "(distance to their mean) or knn (vote of the knn_k nearest).")
    knn_k: int = param(3, "k of the knn aggregation.", min=1)
    rejection: Rejection = param(
        Rejection.NONE, "Open-set rejection to 'undefined': none, global (score above rejection_threshold) or "
        "per_class (thresholds calibrated by leave-one-out).")
    rejection_threshold: float = param(1.0, "Distance above which a frame is undefined (rejection: global).",
                                       min=0.0, min_exclusive=True)
    rejection_percentile: float = param(95.0, "Percentile of the references' leave-one-out distances that bounds a "
                                        "class (rejection: per_class).", min=0.0, max=100.0, min_exclusive=True)

    def __post_init__(self) -> None:
        coerce_choices(self)

    def validate(self) -> None:
        """Raise ValueError naming the field that is out of range."""
        validate_fields(self)


@dataclass(frozen=True)
class SceneResult:
    label: str  # the class, or "undefined" when rejected
    score: float  # distance to the label's class (to the nearest class when rejected); lower = more confident
    distances: dict[str, float]  # every class's aggregated distance
    rejected: bool = False  # True when open-set rejection turned the nearest class into "undefined"
    nearest: str = ""  # the class chosen before rejection


@dataclass(frozen=True)
class SkippedFile:
    path: pathlib.Path
    reason: str


def read_rgb(path: pathlib.Path, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """HxWx3 uint8 RGB of an image file; ImageDecodeError (with the reason) when it cannot be read
    or decoded, or the nodes' limits refuse it (more than ``max_pixels``, a JPEG too costly to decode)."""
    return image_decoding.read_rgb(path, max_pixels)


@dataclass
class ClassImages:
    """Decoded reference images per class, and the files that were skipped (with why)."""

    images: dict[str, list[np.ndarray]]
    sources: dict[str, list[pathlib.Path]]
    skipped: list[SkippedFile] = field(default_factory=list)


#: an image file as RGB; None or ImageDecodeError (its message the reason) when it cannot be used
ImageReader = Callable[[pathlib.Path], np.ndarray | None]


def read_class_folders(root: str | pathlib.Path, read: ImageReader = read_rgb) -> ClassImages:
    """Read ``root/<class>/*``; a folder without any class that has a usable image is an error.

    Non-image and unreadable files, and class folders left without a usable image, are skipped and
    listed in ``skipped`` (with the reason) for the caller to warn about in its own log (the node's
    logger, the command's stderr): one empty folder must not switch every other class off.
    """
    root = pathlib.Path(root)
    if not root.is_dir():
        raise SceneClassesError(f"scene classes folder {root} does not exist")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not folders:
        raise SceneClassesError(f"scene classes folder {root} has no class sub-folders (expected {root}/<class>/*.png)")
    result = ClassImages({}, {})
    for folder in folders:
        images, sources = [], []
        for path in sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")):
            if path.suffix.lower() not in IMAGE_SUFFIXES:
                result.skipped.append(SkippedFile(path, "not an image file"))
                continue
            try:
                image = read(path)
            except ImageDecodeError as error:
                result.skipped.append(SkippedFile(path, f"unreadable image ({error})"))
                continue
            if image is None:
                result.skipped.append(SkippedFile(path, "unreadable image"))
                continue
            images.append(image)
            sources.append(path)
        if not images:
            result.skipped.append(SkippedFile(folder, f"class {folder.name!r} skipped: no usable image"))
            continue
        result.images[folder.name] = images
        result.sources[folder.name] = sources
    if not result.images:
        raise SceneClassesError(f"no scene class in {root} has a usable image")
    return result


def _as_matrix(vectors: np.ndarray, what: str) -> np.ndarray:
    matrix = np.asarray(vectors, dtype=np.float64)
    if matrix.ndim == 1:
        matrix = matrix[None, :]
    if matrix.ndim != 2 or matrix.shape[1] == 0:
        raise ValueError(f"{what}: expected [N, D] embeddings, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise ValueError(f"{what}: embeddings contain NaN or inf")
    return matrix


def pairwise_distances(a: np.ndarray, b: np.ndarray, b_squared: np.ndarray | None = None) -> np.ndarray:
    """Euclidean distances [len(a), len(b)], via the Gram matrix (clipped at 0 against rounding).

    ``b_squared`` (the squared norms of ``b``'s rows) can be passed in when ``b`` is fixed.
    """
    if b_squared is None:
        b_squared = np.einsum("ij,ij->i", b, b)
    squared = np.einsum("ij,ij->i", a, a)[:, None] + b_squared[None, :] - 2.0 * (a @ b.T)
    return np.sqrt(np.maximum(squared, 0.0))


@dataclass
class ReferenceClasses:
    """Reference embeddings per class, in a stable (sorted) class order."""

    embeddings: dict[str, np.ndarray]  # class -> [n_c, D] float64
    skipped: list[SkippedFile] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.embeddings:
            raise SceneClassesError("no scene classes")
        self.embeddings = {name: _as_matrix(e, f"class {name!r}") for name, e in sorted(self.embeddings.items())}
        dims = {e.shape[1] for e in self.embeddings.values()}
        if len(dims) != 1:
            raise SceneClassesError(f"classes have embeddings of different sizes: {sorted(dims)}")

    @classmethod
    def from_images(cls, images: Mapping[str, Sequence[np.ndarray]], embed: EmbedFunction) -> ReferenceClasses:
        embeddings = {}
        for name, class_images in images.items():
            if not class_images:
                raise SceneClassesError(f"scene class {name!r} has no usable image")
            vectors = np.asarray(embed(list(class_images)))
            if vectors.ndim != 2 or vectors.shape[0] != len(class_images):
                raise SceneClassesError(
                    f"scene class {name!r}: the embed function returned shape {vectors.shape} for {len(class_images)} images"
                )
            embeddings[name] = vectors
        return cls(embeddings)

    @classmethod
    def from_folder(cls, root: str | pathlib.Path, embed: EmbedFunction, read: ImageReader = read_rgb) -> ReferenceClasses:
        """Read and embed ``root/<class>/*`` (see :func:`read_class_folders` for the skipping rules)."""
        folders = read_class_folders(root, read)
        references = cls.from_images(folders.images, embed)
        references.skipped = folders.skipped
        return references

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(self.embeddings)

    @property
    def dim(self) -> int:
        return next(iter(self.embeddings.values())).shape[1]

    def counts(self) -> dict[str, int]:
        return {name: int(e.shape[0]) for name, e in self.embeddings.items()}


class SceneClassifier:
    """Classifies embeddings against reference classes with one aggregation and rejection rule."""

    def __init__(self, references: ReferenceClasses, params: RetrievalParams = RetrievalParams()) -> None:
        params.validate()
        self.references = references
        self.params = params
        self._classes = references.classes
        self._stacked = np.concatenate([references.embeddings[c] for c in self._classes])
        self._owner = np.concatenate([np.full(references.embeddings[c].shape[0], i) for i, c in enumerate(self._classes)])
        self._stacked_squared = np.einsum("ij,ij->i", self._stacked, self._stacked)
        self._columns = [np.flatnonzero(self._owner == ci) for ci in range(len(self._classes))]
        self._prototypes = np.stack([references.embeddings[c].mean(0) for c in self._classes])
        self.thresholds: dict[str, float] = {}
        #: classes with a single reference, which leave-one-out cannot calibrate (never rejected)
        self.uncalibrated: tuple[str, ...] = ()
        if params.rejection == Rejection.PER_CLASS:
            self._calibrate()

    @property
    def classes(self) -> tuple[str, ...]:
        return self._classes

    def _reference_distances(self, queries: np.ndarray) -> np.ndarray:
        """[N, n_references] distances from each query to every reference (stacked class order)."""
        return pairwise_distances(queries, self._stacked, self._stacked_squared)

    def _class_distances(
        self, queries: np.ndarray, full: np.ndarray | None = None, exclude_self: bool = False
    ) -> np.ndarray:
        """[N, n_classes] aggregated distances; ``exclude_self`` drops each query's own reference."""
        aggregation = Aggregation(self.params.aggregation)
        if aggregation == Aggregation.PROTOTYPE and not exclude_self:
            return pairwise_distances(queries, self._prototypes)
        if full is None:
            full = self._reference_distances(queries)
        if exclude_self:
            # queries are the stacked references themselves, in order
            full = full.copy()
            np.fill_diagonal(full, np.nan)
        out = np.empty((queries.shape[0], len(self._classes)))
        for ci, cols in enumerate(self._columns):
            block = full[:, cols]
            if aggregation == Aggregation.MEAN_DISTANCE:
                out[:, ci] = _nanmean_rows(block)
            elif aggregation == Aggregation.PROTOTYPE:  # leave-one-out prototype: the mean of the others
                refs = self._stacked[cols]
                n = refs.shape[0]
                total = refs.sum(0)
                for qi in range(queries.shape[0]):
                    own = self._owner[qi] == ci
                    if own and n < 2:
                        out[qi, ci] = np.nan
                        continue
                    proto = (total - queries[qi]) / (n - 1) if own else total / n
                    out[qi, ci] = float(np.linalg.norm(queries[qi] - proto))
            else:
                out[:, ci] = _mean_of_k_smallest(block, self.params.knn_k)
        return out

    def _labels(self, full: np.ndarray | None, distances: np.ndarray) -> np.ndarray:
        """Class index per query: argmin of the aggregated distance, or the k-NN vote over ``full``."""
        if Aggregation(self.params.aggregation) != Aggregation.KNN or full is None:
            return np.argmin(distances, axis=1)
        k = min(self.params.knn_k, full.shape[1])
        nearest = np.argsort(full, axis=1, kind="stable")[:, :k]
        labels = np.empty(full.shape[0], dtype=np.int64)
        for qi, row in enumerate(nearest):
            votes = Counter(self._owner[row].tolist())
            top = max(votes.values())
            tied = [ci for ci, v in votes.items() if v == top]
            labels[qi] = min(tied, key=lambda ci: distances[qi, ci])
        return labels

    def _calibrate(self) -> None:
        loo = self._class_distances(self._stacked, exclude_self=True)
        uncalibrated = []
        for ci, name in enumerate(self._classes):
            own = loo[self._owner == ci, ci]
            own = own[np.isfinite(own)]
            if own.size == 0:
                uncalibrated.append(name)
                self.thresholds[name] = math.inf
            else:
                self.thresholds[name] = float(np.percentile(own, self.params.rejection_percentile))
        self.uncalibrated = tuple(uncalibrated)

    def _threshold(self, label: str) -> float:
        rejection = Rejection(self.params.rejection)
        if rejection == Rejection.GLOBAL:
            return self.params.rejection_threshold
        if rejection == Rejection.PER_CLASS:
            return self.thresholds[label]
        return math.inf

    def classify_batch(self, embeddings: np.ndarray) -> list[SceneResult]:
        """One result per row of ``embeddings`` [N, D]."""
        queries = _as_matrix(embeddings, "query")
        if queries.shape[1] != self.references.dim:
            raise ValueError(f"query embeddings have {queries.shape[1]} dimensions, the references {self.references.dim}")
        needs_full = Aggregation(self.params.aggregation) != Aggregation.PROTOTYPE
        full = self._reference_distances(queries) if needs_full else None
        distances = self._class_distances(queries, full)
        labels = self._labels(full, distances)
        results = []
        for qi, ci in enumerate(labels):
            nearest = self._classes[int(ci)]
            score = float(distances[qi, ci])
            rejected = nearest != UNDEFINED_CLASS and score > self._threshold(nearest)
            results.append(
                SceneResult(
                    label=UNDEFINED_CLASS if rejected else nearest,
                    score=score,
                    distances={c: float(d) for c, d in zip(self._classes, distances[qi], strict=True)},
                    rejected=rejected,
                    nearest=nearest,
                )
            )
        return results

    def classify(self, embedding: np.ndarray) -> SceneResult:
        """The scene class of one embedding [D]."""
        vector = np.asarray(embedding)
        if vector.ndim != 1:
            raise ValueError(f"classify takes one embedding [D], got shape {vector.shape}; use classify_batch")
        return self.classify_batch(vector[None, :])[0]


def _nanmean_rows(block: np.ndarray) -> np.ndarray:
    counts = np.isfinite(block).sum(1)
    sums = np.where(np.isfinite(block), block, 0.0).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def _mean_of_k_smallest(block: np.ndarray, k: int) -> np.ndarray:
    """Mean of each row's k smallest finite values (fewer when the row has fewer)."""
    ordered = np.sort(np.where(np.isfinite(block), block, np.inf), axis=1)[:, :k]
    return _nanmean_rows(np.where(np.isinf(ordered), np.nan, ordered))
