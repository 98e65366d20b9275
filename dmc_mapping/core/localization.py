"""Localization against a visual map: the patchnorm descriptor and the place search.

Pure numpy (+ cv2 for the thumbnail resize): no rclpy, no torch. The CNN descriptor lives in
``dmc_mapping.models.descriptors`` and plugs in through the :class:`Describer` protocol.

The search follows the paper's protocol (candidates: about 100 keyframes around the query's
place) and SeqSLAM (optional sequence matching at constant velocity). Where the window sits is the
prior's choice (:class:`Prior`): the query's known place, the peak of a route filter driven by
odometry (``core.route_filter``), or nowhere (global). Every result states the window it searched,
so an evaluation or a user can tell a windowed hit from a global one.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Protocol

import numpy as np

from dmc_mapping.core.parameters import coerce_choices, param, validate_fields
from dmc_mapping.core.route_filter import FilterParams, RouteFilter

#: Keyframe rows inside +-this many rows of the best match are "the same place" when the margin
#: (distance to the runner-up) is measured.
DEFAULT_EXCLUSION = 2
#: faiss index kinds for global search: exhaustive float, or 8-bit scalar-quantised codes
FAISS_INDEXES = ("flat", "sq8")


class Metric(StrEnum):
    MAD = "mad"  # mean absolute difference (patchnorm, SeqSLAM)
    COSINE = "cosine"  # 1 - a.b on L2-normalised vectors
    EUCLIDEAN = "euclidean"


class WindowUnit(StrEnum):
    KEYFRAMES = "keyframes"
    METRES = "metres"


class Describer(Protocol):
    """Turns RGB images into descriptor vectors; ``name`` says the method and its settings."""

    name: str
    metric: Metric

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray: ...  # [N, D] float32

    def describe_frame(self, key: Hashable, image: np.ndarray) -> np.ndarray: ...  # [D]; key lets passes be shared


# --------------------------------------------------------------------------- patchnorm


#: CLAHE settings of ``PatchNormParams.clahe`` (clip limit; tiles per side of the image)
CLAHE_CLIP_LIMIT = 2.0
CLAHE_TILES = 4


@dataclass(frozen=True)
class PatchNormParams:
    """SeqSLAM's descriptor: a grey thumbnail normalised patch by patch (``core.parameters`` fields)."""

    width: int = param(64, "patchnorm thumbnail width (px).", min=8, max=1024)
    height: int = param(32, "patchnorm thumbnail height (px).", min=8, max=1024)
    patch: int = param(8, "patchnorm normalisation patch (px); divides width and height.", min=2, max=128)
    clahe: bool = param(False, "patchnorm: contrast-limited histogram equalisation before the thumbnail.")

    def validate(self) -> None:
        validate_fields(self)
        if self.width % self.patch or self.height % self.patch:
            raise ValueError(
                f"patchnorm thumbnail {self.width}x{self.height} is not a whole number of {self.patch}x{self.patch} patches"
            )

    @property
    def name(self) -> str:
        return f"patchnorm-{self.width}x{self.height}-{self.patch}" + ("-clahe" if self.clahe else "")


def to_grey(image: np.ndarray) -> np.ndarray:
    """HxW or HxWx{1,3,4} uint8/float -> HxW float32 grey (ITU-R 601 luma, like cv2)."""
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        rgb = array[..., :3].astype(np.float32)
        return rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    if array.ndim == 3 and array.shape[2] == 1:
        return array[..., 0].astype(np.float32)
    if array.ndim == 2:
        return array.astype(np.float32)
    raise ValueError(f"expected an HxW or HxWxC image, got shape {array.shape}")


def patch_normalise(grey: np.ndarray, patch: int) -> np.ndarray:
    """Each non-overlapping patch to zero mean and unit variance; a flat patch becomes zeros
    (no information, and no division by zero)."""
    height, width = grey.shape
    blocks = grey.reshape(height // patch, patch, width // patch, patch).astype(np.float64)
    mean = blocks.mean(axis=(1, 3), keepdims=True)
    std = blocks.std(axis=(1, 3), keepdims=True)
    flat = std < 1e-6
    normalised = np.where(flat, 0.0, (blocks - mean) / np.where(flat, 1.0, std))
    return normalised.reshape(height, width).astype(np.float32)


def equalise(grey: np.ndarray) -> np.ndarray:
    """CLAHE on an 8-bit copy of a grey image: winter and night frames get the local contrast that
    summer frames have, before patch normalisation compares them."""
    import cv2

    eight_bit = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    return cv2.createCLAHE(CLAHE_CLIP_LIMIT, (CLAHE_TILES, CLAHE_TILES)).apply(eight_bit).astype(np.float32)


def patchnorm_descriptor(image: np.ndarray, params: PatchNormParams = PatchNormParams()) -> np.ndarray:
    """SeqSLAM's descriptor: grey thumbnail, patch-normalised, flattened ([height*width] float32)."""
    import cv2

    array = np.asarray(image)
    if array.ndim < 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"cannot describe an image of shape {array.shape}")
    grey = to_grey(array)
    if not np.all(np.isfinite(grey)):
        raise ValueError("image contains non-finite pixel values")
    if params.clahe:
        grey = equalise(grey)
    interpolation = cv2.INTER_AREA if grey.shape[1] >= params.width else cv2.INTER_LINEAR
    thumb = cv2.resize(grey, (params.width, params.height), interpolation=interpolation)
    return patch_normalise(thumb, params.patch).reshape(-1)


class PatchNormDescriber:
    """:class:`Describer` for patchnorm; no model, compared by mean absolute difference."""

    metric = Metric.MAD

    def __init__(self, params: PatchNormParams = PatchNormParams()) -> None:
        params.validate()
        self.params = params
        self.name = params.name

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        size = self.params.width * self.params.height
        if len(images) == 0:
            return np.zeros((0, size), dtype=np.float32)
        return np.stack([patchnorm_descriptor(image, self.params) for image in images])

    def describe_frame(self, key: Hashable, image: np.ndarray) -> np.ndarray:
        return patchnorm_descriptor(image, self.params)


# --------------------------------------------------------------------------- distances


def l2_normalise(matrix: np.ndarray) -> np.ndarray:
    """Rows to unit length; an all-zero row stays zero."""
    matrix = np.asarray(matrix, dtype=np.float32)
    norms = np.linalg.norm(matrix, axis=-1, keepdims=True)
    return matrix / np.where(norms > 0, norms, 1.0)


def distances(query: np.ndarray, matrix: np.ndarray, metric: Metric) -> np.ndarray:
    """Distance from one query vector [D] to every row of ``matrix`` [N, D] (lower = more similar).

    Cosine and Euclidean assume L2-normalised inputs (the index normalises them), so both come
    from one matrix-vector product."""
    metric = Metric(metric)
    if matrix.shape[0] == 0:
        return np.zeros(0, dtype=np.float32)
    if metric is Metric.MAD:
        return np.abs(matrix - query).mean(axis=1, dtype=np.float32)
    dot = matrix @ query
    if metric is Metric.COSINE:
        return (1.0 - dot).astype(np.float32)
    return np.sqrt(np.maximum(2.0 - 2.0 * dot, 0.0)).astype(np.float32)


@dataclass
class PcaProjection:
    """PCA fitted on the map's descriptors (optional whitening); output re-normalised to unit length."""

    mean: np.ndarray  # [D]
    components: np.ndarray  # [K, D]
    scale: np.ndarray  # [K] (1 without whitening)

    @classmethod
    def fit(cls, matrix: np.ndarray, dim: int, whiten: bool = False) -> PcaProjection:
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.ndim != 2 or matrix.shape[0] < 2:
            raise ValueError(f"PCA needs at least 2 descriptors, got {matrix.shape[0] if matrix.ndim == 2 else 0}")
        keep = min(dim, matrix.shape[0] - 1, matrix.shape[1])
        if keep < 1:
            raise ValueError(f"PCA dimension must be at least 1, got {dim}")
        mean = matrix.mean(axis=0)
        _, singular, vt = np.linalg.svd(matrix - mean, full_matrices=False)
        variance = singular[:keep] ** 2 / (matrix.shape[0] - 1)
        scale = 1.0 / np.sqrt(variance + 1e-9) if whiten else np.ones(keep)
        return cls(mean.astype(np.float32), vt[:keep].astype(np.float32), scale.astype(np.float32))

    def apply(self, matrix: np.ndarray) -> np.ndarray:
        projected = (np.asarray(matrix, dtype=np.float32) - self.mean) @ self.components.T * self.scale
        return l2_normalise(projected)


def contrast_enhance(values: np.ndarray, radius: int) -> np.ndarray:
    """SeqSLAM's local contrast enhancement along the map: each distance as a z-score against the
    rows within +-radius of it. Without it, a sequence sum is dominated by frames that are far
    from everything (night, tunnels) and sequence matching does worse than single frames."""
    values = np.asarray(values, dtype=np.float64)
    count = values.shape[0]
    if count == 0:
        return values
    padded = np.concatenate([[0.0], np.cumsum(values)])
    padded_sq = np.concatenate([[0.0], np.cumsum(values * values)])
    positions = np.arange(count)
    lo = np.maximum(positions - radius, 0)
    hi = np.minimum(positions + radius + 1, count)
    n = hi - lo
    mean = (padded[hi] - padded[lo]) / n
    variance = np.maximum((padded_sq[hi] - padded_sq[lo]) / n - mean * mean, 0.0)
    std = np.sqrt(variance)
    return np.where(std > 1e-12, (values - mean) / np.where(std > 1e-12, std, 1.0), 0.0)


# --------------------------------------------------------------------------- index


class DescriptorIndex:
    """The map's keyframes as search rows: descriptors plus what a match reports.

    Rows keep map (id) order, so "a window of K keyframes" is a contiguous run of rows. Grows in
    place for a live map (capacity doubling); faiss, when enabled, is fed the same rows."""

    def __init__(self, metric: Metric, dim: int, faiss_threshold: int = 0, faiss_index: str = "flat") -> None:
        if faiss_index not in FAISS_INDEXES:
            raise ValueError(f"faiss_index must be one of {', '.join(FAISS_INDEXES)}, not {faiss_index!r}")
        self.metric = Metric(metric)
        self.dim = dim
        #: map size from which global search uses faiss (0 = never)
        self.faiss_threshold = faiss_threshold
        self.faiss_index = faiss_index
        self._size = 0
        self._matrix = np.zeros((0, dim), dtype=np.float32)
        self._ids = np.zeros(0, dtype=np.int64)
        self._path = np.zeros(0, dtype=np.float64)
        self._positions = np.zeros((0, 3), dtype=np.float64)
        self.scene_classes: list[str] = []
        self._monotonic = True
        self._faiss = None
        self._faiss_rows = 0

    @classmethod
    def build(
        cls,
        metric: Metric,
        ids: Iterable[int],
        matrix: np.ndarray,
        path_positions: Iterable[float],
        positions: Iterable[Sequence[float]] | None = None,
        scene_classes: Iterable[str] | None = None,
        faiss_threshold: int = 0,
        faiss_index: str = "flat",
    ) -> DescriptorIndex:
        matrix = np.asarray(matrix, dtype=np.float32)
        if matrix.ndim != 2:
            raise ValueError(f"descriptor matrix must be 2-D, got shape {matrix.shape}")
        index = cls(metric, matrix.shape[1], faiss_threshold, faiss_index)
        index.extend(ids, matrix, path_positions, positions, scene_classes)
        return index

    def __len__(self) -> int:
        return self._size

    @property
    def matrix(self) -> np.ndarray:
        return self._matrix[: self._size]

    @property
    def ids(self) -> np.ndarray:
        return self._ids[: self._size]

    @property
    def path_positions(self) -> np.ndarray:
        return self._path[: self._size]

    @property
    def positions(self) -> np.ndarray:
        return self._positions[: self._size]

    def memory_bytes(self) -> int:
        """Bytes held for the rows in use (descriptors, ids, path and positions; faiss adds a copy)."""
        per_row = self.dim * 4 + 8 + 8 + 24
        code_bytes = self.dim if self.faiss_index == "sq8" and self.metric is not Metric.MAD else self.dim * 4
        faiss_bytes = self._faiss_rows * code_bytes
        return self._size * per_row + faiss_bytes

    def prepare(self, vectors: np.ndarray) -> np.ndarray:
        """What the index stores/compares for raw descriptor rows (unit length for cosine/euclidean)."""
        vectors = np.asarray(vectors, dtype=np.float32)
        return vectors if self.metric is Metric.MAD else l2_normalise(vectors)

    def extend(
        self,
        ids: Iterable[int],
        matrix: np.ndarray,
        path_positions: Iterable[float],
        positions: Iterable[Sequence[float]] | None = None,
        scene_classes: Iterable[str] | None = None,
    ) -> None:
        matrix = self.prepare(np.asarray(matrix, dtype=np.float32).reshape(-1, self.dim))
        ids_a = np.asarray(list(ids), dtype=np.int64)
        path = np.asarray(list(path_positions), dtype=np.float64)
        count = matrix.shape[0]
        pos = np.zeros((count, 3)) if positions is None else np.asarray(list(positions), dtype=np.float64).reshape(-1, 3)
        classes = [""] * count if scene_classes is None else [str(c) for c in scene_classes]
        if not (len(ids_a) == len(path) == len(pos) == len(classes) == count):
            raise ValueError("ids, descriptors, path positions, positions and classes differ in length")
        if count and not np.all(np.isfinite(matrix)):
            raise ValueError("descriptor rows contain non-finite values")
        if count == 0:
            return
        self._reserve(self._size + count)
        rows = slice(self._size, self._size + count)
        self._matrix[rows] = matrix
        self._ids[rows] = ids_a
        self._path[rows] = path
        self._positions[rows] = pos
        self.scene_classes.extend(classes)
        self._size += count
        self._monotonic = bool(np.all(np.diff(self.path_positions) >= 0))

    def append(
        self, keyframe_id: int, vector: np.ndarray, path_position: float, position=(0.0, 0.0, 0.0), scene_class: str = ""
    ) -> None:
        self.extend([keyframe_id], np.asarray(vector)[None, :], [path_position], [position], [scene_class])

    def _reserve(self, needed: int) -> None:
        capacity = self._matrix.shape[0]
        if needed <= capacity:
            return
        new_capacity = max(needed, 2 * capacity, 64)

        def grow(array: np.ndarray) -> np.ndarray:
            grown = np.zeros((new_capacity, *array.shape[1:]), dtype=array.dtype)
            grown[: self._size] = array[: self._size]
            return grown

        self._matrix, self._ids = grow(self._matrix), grow(self._ids)
        self._path, self._positions = grow(self._path), grow(self._positions)

    def nearest_row_by_path(self, path_position: float) -> int:
        """Row whose path position is closest (searchsorted on a monotonic map, a scan otherwise)."""
        path = self.path_positions
        if not self._monotonic:
            return int(np.argmin(np.abs(path - path_position)))
        right = int(np.searchsorted(path, path_position))
        if right <= 0:
            return 0
        if right >= len(path):
            return len(path) - 1
        return right if path[right] - path_position < path_position - path[right - 1] else right - 1

    def rows_for_paths(self, targets: np.ndarray) -> np.ndarray:
        """Nearest row for each target path position (vectorised; monotonic maps only)."""
        path = self.path_positions
        right = np.clip(np.searchsorted(path, targets), 1, len(path) - 1)
        left = right - 1
        return np.where(np.abs(path[right] - targets) < np.abs(targets - path[left]), right, left)

    @property
    def monotonic(self) -> bool:
        return self._monotonic

    def distances(self, query: np.ndarray, rows: np.ndarray | slice | None = None) -> np.ndarray:
        matrix = self.matrix if rows is None else self.matrix[rows]
        return distances(query, matrix, self.metric)

    # faiss ----------------------------------------------------------------

    def uses_faiss(self) -> bool:
        return self.faiss_threshold > 0 and self._size >= self.faiss_threshold

    def faiss_search(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k rows by exact distance (same scale as :func:`distances`).

        faiss proposes the candidates, the float rows re-rank them exactly: ``flat`` is exhaustive
        (inner product on unit vectors, L1 for mad); ``sq8`` scans 8-bit codes, a quarter of the
        memory traffic, and may miss a near-tie that the exact re-ranking would have ordered."""
        import faiss

        if self._faiss is None:
            if self.metric is Metric.MAD:
                self._faiss = faiss.IndexFlat(self.dim, faiss.METRIC_L1)
            elif self.faiss_index == "sq8":
                self._faiss = faiss.IndexScalarQuantizer(
                    self.dim, faiss.ScalarQuantizer.QT_8bit, faiss.METRIC_INNER_PRODUCT
                )
                self._faiss.train(np.ascontiguousarray(self.matrix))  # per-dimension ranges of the map
            else:
                self._faiss = faiss.IndexFlatIP(self.dim)
            self._faiss_rows = 0
        if self._faiss_rows < self._size:
            self._faiss.add(np.ascontiguousarray(self.matrix[self._faiss_rows :]))
            self._faiss_rows = self._size
        _, rows = self._faiss.search(np.ascontiguousarray(query[None, :], dtype=np.float32), min(k, self._size))
        rows = rows[0][rows[0] >= 0].astype(np.int64)
        exact = self.distances(query, rows)
        order = np.argsort(exact, kind="stable")
        return rows[order], exact[order]


# --------------------------------------------------------------------------- search


class Prior(StrEnum):
    """Where the search window comes from."""

    KNOWN = "known"  # centred on the query's true place (the paper's protocol; evaluations only)
    TRACKING = "tracking"  # centred on the route filter's estimate (a robot without a prior)
    NONE = "none"  # always global


#: tracking is "confident" when this share of the belief lies within the exclusion zone of its peak
CONFIDENT_BELIEF = 0.5


@dataclass(frozen=True)
class SearchParams:
    """Where and how a query is searched for, each field declared once (``core.parameters``): the
    localizer node's parameters and the evaluations' validation come from these fields."""

    prior: Prior = param(
        Prior.TRACKING, "tracking: a route filter driven by odometry centres the window and its spread enters the "
        "pose covariance; none: always global; known: the query's true place (evaluations only).")
    window: float = param(100.0, "Candidates around the prior's place, total width (0 = always global).",
                          min=0.0, max=1.0e9)
    window_unit: WindowUnit = param(WindowUnit.KEYFRAMES, "Unit of window.")
    sequence_length: int = param(1, "Query frames matched as a sequence (1 = single frame).", min=1, max=200)
    velocity_min: float = param(0.8, "Sequence: slowest map advance per query advance (path ratio with odometry, "
                                "rows per frame without).", min=0.0, max=100.0, min_exclusive=True)
    velocity_max: float = param(1.25, "Sequence: fastest map advance per query advance.", min=0.0, max=100.0,
                                min_exclusive=True)
    velocity_steps: int = param(5, "Sequence: velocities tried between velocity_min and velocity_max.", min=1, max=100)
    min_margin: float = param(0.5, "A match is confident when its margin (runner-up gap in score standard "
                              "deviations) reaches this.", min=0.0, max=100.0)
    exclusion: int = param(DEFAULT_EXCLUSION, "Keyframes either side of a match ignored for its margin.",
                           min=0, max=1000)
    faiss_candidates: int = param(64, "Top-k taken from faiss (single-frame global search) for the margin.",
                                  min=2, max=100000)
    contrast_radius: int = param(5, "Sequence: keyframes either side for SeqSLAM contrast enhancement (0 = off).",
                                 min=0, max=1000)
    route_filter: FilterParams = field(default_factory=FilterParams)  # tracking: motion and measurement model

    def __post_init__(self) -> None:
        coerce_choices(self)  # "none", "metres" (ROS parameters, command lines) become the enums

    def validate(self) -> None:
        validate_fields(self)
        if self.velocity_min > self.velocity_max:
            raise ValueError(f"velocity range must satisfy 0 < min <= max, got {self.velocity_min}..{self.velocity_max}")
        self.route_filter.validate()

    def replace(self, **changes) -> SearchParams:
        params = replace(self, **changes)
        params.validate()
        return params


@dataclass(frozen=True)
class MatchResult:
    keyframe_id: int
    row: int
    distance: float  # descriptor distance from the query to the matched keyframe
    score: float  # what was minimised: the distance, or the sequence's mean enhanced distance
    margin: float  # (runner-up outside the exclusion zone - best) / std of the candidates' scores; nan = no runner-up
    confident: bool
    global_search: bool
    window_start_id: int  # first and last keyframe id of the candidates searched
    window_end_id: int
    n_candidates: int
    velocity: float  # sequence velocity of the best alignment (1.0 for single-frame matching)
    scene_class: str
    position: tuple[float, float, float]
    spread_m: float = math.nan  # tracking: the belief's spread around its peak (metres of path); nan otherwise

    @property
    def window_label(self) -> str:
        return "global" if self.global_search else f"{self.window_start_id}..{self.window_end_id}"


@dataclass
class _PastQuery:
    descriptor: np.ndarray
    path_position: float | None
    cache: np.ndarray = field(default_factory=lambda: np.zeros(0))  # row -> distance (nan = not yet computed)


class Localizer:
    """Per-query place search with the state of one query stream.

    The window of candidates is centred by the prior: ``known`` on the query's true place (given
    to :meth:`localize` as ``known_path``), ``tracking`` on the peak of a :class:`RouteFilter`
    driven by the query's odometry (``path_position``: metres along its own path, None when
    unknown), ``none`` nowhere (global). Tracking measures globally while the belief inside the
    window is below ``min_window_mass`` (start-up, lost, kidnapped) and reports the belief's peak,
    not the best-scoring candidate."""

    def __init__(self, index: DescriptorIndex, params: SearchParams = SearchParams()) -> None:
        params.validate()
        self.index = index
        self._params = params
        self._history: deque[_PastQuery] = deque(maxlen=params.sequence_length)
        self._filter: RouteFilter | None = None
        self._last_path: float | None = None  # the previous query's odometry path position
        self._queries = 0

    @property
    def params(self) -> SearchParams:
        return self._params

    @params.setter
    def params(self, params: SearchParams) -> None:
        params.validate()
        if params != self._params:  # cached sequence scores depend on the parameters
            self._history = deque(maxlen=params.sequence_length)
        if params.route_filter != self._params.route_filter:
            self._filter = None
        self._params = params

    @property
    def tracking(self) -> bool:
        """Whether the route filter holds a confident estimate (always False for other priors)."""
        return self._filter is not None and len(self._filter) == len(self.index) and self._belief_confident()

    def reset(self) -> None:
        """Forget the stream's state (map replaced, or a new traversal)."""
        self._history.clear()
        self._filter = None
        self._last_path = None
        self._queries = 0

    def narrow(self, position: Sequence[float], stddev_m: float) -> None:
        """A pose prior (``initialpose``, GPS) in the map frame: the route filter's belief is
        multiplied by a Gaussian around the keyframe nearest ``position``."""
        if len(self.index) == 0:
            return
        row = int(np.argmin(np.linalg.norm(self.index.positions - np.asarray(position, dtype=np.float64), axis=1)))
        self._route_filter().narrow(float(self.index.path_positions[row]), stddev_m)

    def window_rows(self, centre_path: float) -> np.ndarray | None:
        """Rows of the window centred on a map path position; None = global (window 0, a window as
        large as the map, or a window in metres that holds no keyframe)."""
        params = self._params
        if params.window <= 0:
            return None
        size = len(self.index)
        if params.window_unit is WindowUnit.KEYFRAMES:
            width = max(round(params.window), 1)
            if width >= size:
                return None
            centre = self.index.nearest_row_by_path(centre_path)
            start = min(max(centre - width // 2, 0), size - width)
            return np.arange(start, start + width)
        rows = np.flatnonzero(np.abs(self.index.path_positions - centre_path) <= params.window / 2.0)
        return None if rows.size == 0 or rows.size >= size else rows

    def localize(
        self, descriptor: np.ndarray, path_position: float | None = None, known_path: float | None = None
    ) -> MatchResult | None:
        """Best keyframe for this query (None on an empty map). ``known_path``: the map path
        position of the query's true place, required by ``prior: known``."""
        index = self.index
        if len(index) == 0:
            return None
        query = index.prepare(np.asarray(descriptor, dtype=np.float32).reshape(1, -1))[0]
        if query.shape[0] != index.dim:
            raise ValueError(f"query descriptor has {query.shape[0]} values, the map's have {index.dim}")
        if not np.all(np.isfinite(query)):
            raise ValueError("query descriptor contains non-finite values")
        if path_position is not None and not math.isfinite(path_position):
            path_position = None
        params = self._params
        if params.prior is Prior.KNOWN and (known_path is None or not math.isfinite(known_path)):
            raise ValueError("prior 'known' needs the query's true place (known_path)")
        self._history.appendleft(_PastQuery(query, path_position))
        self._queries += 1

        route = self._route_filter() if params.prior is Prior.TRACKING else None
        if route is not None:
            self._predict(route, path_position)
            candidates = self._tracking_window(route)
        elif params.prior is Prior.KNOWN:
            candidates = self.window_rows(float(known_path))  # type: ignore[arg-type]
        else:
            candidates = None
        global_search = candidates is None
        if params.sequence_length == 1 and global_search and index.uses_faiss():
            rows, raw = index.faiss_search(query, max(params.faiss_candidates, 2 * params.exclusion + 2))
            scores, velocities = raw.astype(np.float64), np.ones(len(rows))
        else:
            rows = np.arange(len(index)) if global_search else candidates
            if params.sequence_length == 1:
                raw = index.distances(query, None if global_search else rows)
                scores, velocities = raw.astype(np.float64), np.ones(len(rows))
            else:
                scores, velocities = self._sequence_scores(rows)
                raw = None
        if route is None:
            return self._pick(rows, scores, velocities, raw, global_search, int(np.argmin(scores)))
        route.update(None if global_search and rows.size == len(index) else rows, scores, 1.0 / params.sequence_length)
        peak_row, _, spread = route.estimate()
        hits = np.flatnonzero(rows == peak_row)
        chosen = int(hits[0]) if hits.size else None
        result = self._pick(rows, scores, velocities, raw, global_search, chosen, peak_row)
        return replace(result, confident=self._belief_confident(), spread_m=spread)

    def _route_filter(self) -> RouteFilter:
        """The filter over the current map, rebuilt (belief carried over) when the map has grown."""
        if self._filter is None:
            self._filter = RouteFilter(self.index.path_positions, self._params.route_filter)
        elif len(self._filter) != len(self.index):
            self._filter.resize(self.index.path_positions, keep_belief=True)
        return self._filter

    def _predict(self, route: RouteFilter, path_position: float | None) -> None:
        """Motion update by the odometry distance since the previous query (none without odometry)."""
        if path_position is not None and self._last_path is not None:
            route.predict(path_position - self._last_path)
        if path_position is not None:
            self._last_path = path_position

    def _tracking_window(self, route: RouteFilter) -> np.ndarray | None:
        """The window around the belief's peak, or None (global): every ``global_interval`` queries,
        while the belief in the window is too low, and while the filter suspects it is lost."""
        filter_params = self._params.route_filter
        due = filter_params.global_interval > 0 and self._queries % filter_params.global_interval == 0
        _, peak_path, _ = route.estimate()
        rows = self.window_rows(peak_path)
        if rows is None or due or route.lost_share > 0.0 or route.mass_of_rows(rows) < filter_params.min_window_mass:
            return None
        return rows

    def _belief_confident(self) -> bool:
        assert self._filter is not None
        peak_row, _, _ = self._filter.estimate()
        exclusion = self._params.exclusion
        zone = np.arange(max(peak_row - exclusion, 0), min(peak_row + exclusion, len(self._filter) - 1) + 1)
        return self._filter.mass_of_rows(zone) >= CONFIDENT_BELIEF

    def _sequence_scores(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SeqSLAM: each candidate row scored by the mean (contrast-enhanced) distance along the
        best straight alignment of the last N queries, at constant velocity within the range.

        With odometry on every query, alignment is in path positions (a query that moved 12 m
        back is compared with the keyframe ~12 m back), which holds on maps with uneven keyframe
        spacing; without, it is in rows per query frame, as in SeqSLAM."""
        params = self._params
        history = list(self._history)
        velocities = np.linspace(params.velocity_min, params.velocity_max, params.velocity_steps)
        index = self.index
        now = history[0].path_position
        use_path = index.monotonic and now is not None and all(h.path_position is not None for h in history)
        size = len(index)
        total = np.tile(self._query_scores(history[0], rows), (len(velocities), 1))  # [V, C]
        counts = np.ones_like(total)
        for lag, past in enumerate(history[1:], start=1):
            if use_path:
                back = now - past.path_position  # metres the query moved since that frame
                targets = index.path_positions[rows][None, :] - velocities[:, None] * back
                aligned = index.rows_for_paths(targets.reshape(-1)).reshape(targets.shape)
                valid = targets >= index.path_positions[0] - 1e-9
            else:
                aligned = np.rint(rows[None, :] - velocities[:, None] * lag).astype(np.int64)
                valid = (aligned >= 0) & (aligned < size)
                aligned = np.clip(aligned, 0, size - 1)
            total += np.where(valid, self._query_scores(past, aligned), 0.0)
            counts += valid
        mean = total / counts
        best_v = np.argmin(mean, axis=0)
        return mean[best_v, np.arange(len(rows))], velocities[best_v]

    def _query_scores(self, past: _PastQuery, rows: np.ndarray) -> np.ndarray:
        """One query's (contrast-enhanced) distances to the given rows, computed once per row and
        kept while the query is in the sequence."""
        size = len(self.index)
        if past.cache.shape[0] < size:  # new query, or the live map grew since
            past.cache = np.concatenate([past.cache, np.full(size - past.cache.shape[0], np.nan)])
        flat = rows.reshape(-1)
        missing = flat[np.isnan(past.cache[flat])]
        if missing.size:
            first, last = int(missing.min()), int(missing.max())
            radius = self._params.contrast_radius
            lo, hi = max(first - radius, 0), min(last + radius, size - 1)
            raw = self.index.distances(past.descriptor, slice(lo, hi + 1)).astype(np.float64)
            enhanced = contrast_enhance(raw, radius) if radius > 0 else raw
            past.cache[first : last + 1] = enhanced[first - lo : last - lo + 1]
        return past.cache[flat].reshape(rows.shape)

    def _pick(
        self,
        rows: np.ndarray,
        scores: np.ndarray,
        velocities: np.ndarray,
        raw: np.ndarray | None,
        global_search: bool,
        chosen: int | None,
        chosen_row: int | None = None,
    ) -> MatchResult:
        """The result for candidate ``chosen`` (its position in ``rows``), or for ``chosen_row``
        when the route filter's peak is not among the candidates (a faiss global search)."""
        params = self._params
        best_row = int(rows[chosen]) if chosen is not None else int(chosen_row)  # type: ignore[arg-type]
        outside = np.abs(rows - best_row) > params.exclusion
        spread = float(np.std(scores))
        if chosen is not None and np.any(outside) and spread > 0:
            margin = (float(np.min(scores[outside])) - float(scores[chosen])) / spread
        else:
            margin = float("nan")
        confident = math.isfinite(margin) and margin >= params.min_margin
        if raw is None or chosen is None:
            distance = float(self.index.distances(self._history[0].descriptor, slice(best_row, best_row + 1))[0])
        else:
            distance = float(raw[chosen])
        ids = self.index.ids
        window_rows = (0, len(self.index) - 1) if global_search else (int(rows.min()), int(rows.max()))
        return MatchResult(
            keyframe_id=int(ids[best_row]),
            row=best_row,
            distance=distance,
            score=float(scores[chosen]) if chosen is not None else math.nan,
            margin=margin,
            confident=confident,
            global_search=global_search,
            window_start_id=int(ids[window_rows[0]]),
            window_end_id=int(ids[window_rows[1]]),
            n_candidates=len(rows),
            velocity=float(velocities[chosen]) if chosen is not None else 1.0,
            scene_class=self.index.scene_classes[best_row],
            position=tuple(float(v) for v in self.index.positions[best_row]),
        )


# --------------------------------------------------------------------------- map loading


@dataclass
class MapDescriptors:
    """The rows a map contributes to the search, with the descriptor stored or computed for each."""

    name: str
    ids: np.ndarray  # int64 [N]
    matrix: np.ndarray  # float32 [N, D]
    path_positions: np.ndarray  # float64 [N]
    positions: np.ndarray  # float64 [N, 3]
    scene_classes: list[str]
    orientations: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # float64 [N, 4] x, y, z, w
    computed: int = 0  # descriptors computed now (missing from the map)
    stored: int = 0  # of those, written back to the map
    skipped: list[str] = field(default_factory=list)  # keyframes left out, with the reason

    def __len__(self) -> int:
        return len(self.ids)


def path_positions_from(positions: np.ndarray) -> np.ndarray:
    """Cumulative distance along the keyframe positions: the fallback for a map without path positions."""
    if len(positions) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def load_map_descriptors(
    visual_map,
    describer: Describer,
    batch_size: int = 16,
    progress: bool = True,
    store: bool = True,
) -> MapDescriptors:
    """Every keyframe's ``describer.name`` descriptor: read from the map, or computed from its image
    when missing (with a progress bar) and written back when ``store`` and the map is writable, so a
    map built with one descriptor can be localized with another. A keyframe whose image cannot be
    decoded is left out and reported in ``skipped``, not fatal."""
    from tqdm import tqdm

    keyframes = list(visual_map.iter_keyframes(with_images=False))
    stored_ids, stored_matrix = visual_map.descriptors(describer.name)
    vectors: dict[int, np.ndarray] = dict(zip(stored_ids.tolist(), stored_matrix, strict=True))
    missing = [kf.id for kf in keyframes if kf.id not in vectors]
    writable = store and bool(getattr(visual_map, "writable", False))
    result = MapDescriptors(describer.name, np.zeros(0, np.int64), np.zeros((0, 0), np.float32), np.zeros(0),
                            np.zeros((0, 3)), [])
    quiet = not progress or not missing
    with tqdm(total=len(missing), desc=f"descriptors {describer.name}", unit="kf", disable=quiet) as bar:
        for start in range(0, len(missing), batch_size):
            batch_ids, images = [], []
            for keyframe_id in missing[start : start + batch_size]:
                try:
                    images.append(visual_map.get(keyframe_id).image)
                    batch_ids.append(keyframe_id)
                except (KeyError, RuntimeError) as exc:  # MapStoreError: corrupt image; KeyError: removed meanwhile
                    result.skipped.append(f"keyframe {keyframe_id}: {exc}")
            if images:
                for keyframe_id, vector in _describe_each(describer, batch_ids, images, result.skipped):
                    vectors[keyframe_id] = vector
                    result.computed += 1
                    if writable:
                        visual_map.put_descriptor(keyframe_id, describer.name, vector)
                        result.stored += 1
            bar.update(len(missing[start : start + batch_size]))
    kept = [kf for kf in keyframes if kf.id in vectors]
    dims = {vectors[kf.id].shape[0] for kf in kept}
    if len(dims) > 1:
        raise ValueError(f"descriptor {describer.name!r} has mixed lengths {sorted(dims)} in this map")
    result.ids = np.array([kf.id for kf in kept], dtype=np.int64)
    result.matrix = np.stack([vectors[kf.id] for kf in kept]).astype(np.float32) if kept else np.zeros((0, 0), np.float32)
    result.positions = np.array([kf.position for kf in kept], dtype=np.float64).reshape(-1, 3)
    path = np.array([kf.path_position for kf in kept], dtype=np.float64)
    result.path_positions = path if np.all(np.isfinite(path)) else path_positions_from(result.positions)
    result.scene_classes = [kf.scene_class for kf in kept]
    result.orientations = np.array([kf.orientation for kf in kept], dtype=np.float64).reshape(-1, 4)
    return result


def _describe_each(
    describer: Describer, ids: list[int], images: list[np.ndarray], skipped: list[str]
) -> list[tuple[int, np.ndarray]]:
    """One batch; when it fails (an image the describer refuses), frame by frame, skipping the bad ones."""
    try:
        return list(zip(ids, describer.describe(images), strict=True))
    except ValueError:
        described = []
        for keyframe_id, image in zip(ids, images, strict=True):
            try:
                described.append((keyframe_id, describer.describe([image])[0]))
            except ValueError as exc:
                skipped.append(f"keyframe {keyframe_id}: {exc}")
        return described


def build_index(
    rows: MapDescriptors,
    metric: Metric,
    pca: PcaProjection | None = None,
    faiss_threshold: int = 0,
    faiss_index: str = "flat",
) -> DescriptorIndex:
    """A search index over a map's rows (projected by ``pca`` when given)."""
    if len(rows) == 0:
        return DescriptorIndex(metric, 0, faiss_threshold, faiss_index)
    matrix = pca.apply(rows.matrix) if pca is not None else rows.matrix
    return DescriptorIndex.build(
        metric, rows.ids, matrix, rows.path_positions, rows.positions, rows.scene_classes, faiss_threshold, faiss_index
    )
