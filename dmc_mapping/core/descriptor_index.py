"""The map's descriptors as the search sees them: loaded from the map store (computed and stored
back where missing) into a :class:`DescriptorIndex` (numpy rows, faiss for large global searches,
growable for a live map)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import faiss
import numpy as np
from tqdm import tqdm

from dmc_mapping.core.place_descriptors import Describer, Metric, PcaProjection, distances, l2_normalise
from dmc_mapping.core.visual_map import MapUnavailableError

#: faiss index kinds for global search: exhaustive float, or 8-bit scalar-quantised codes
FAISS_INDEXES = ("flat", "sq8")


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
    last_id: int = 0  # the newest keyframe id looked at, indexed or left out (where a follower goes on)

    def __len__(self) -> int:
        return len(self.ids)


#: keyframe coordinates (positions, path positions) beyond this many metres (10 000 km) belong to no
#: map: such a keyframe is refused where it enters (one at 1e308 m made the route filter's grid unallocatable)
MAX_COORDINATE_M = 1.0e7


def keyframe_refusal(position: Sequence[float], orientation: Sequence[float] | None,
                     path_position: float | None) -> str | None:  # fmt: skip
    """Why a keyframe's pose cannot enter the index (non-finite or absurd values), None when it can.
    ``orientation`` None (an older mapper) and ``path_position`` None (chained from the distances)
    are allowed; a path position that is given must be finite."""
    checks = [("position", v) for v in position] + [("path_position", path_position)] * (path_position is not None)
    for name, value in checks:
        if not math.isfinite(value):
            return f"non-finite {name} {value}"
        if abs(value) > MAX_COORDINATE_M:
            return f"{name} {value:g} m lies beyond {MAX_COORDINATE_M:g} m"
    if orientation is not None and not all(math.isfinite(v) for v in orientation):
        return f"non-finite orientation {tuple(orientation)}"
    return None


def path_positions_from(positions: np.ndarray, start: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """Cumulative distance along the keyframe positions: the fallback for a map without path
    positions; ``start`` (position, path position) continues the keyframes already indexed."""
    if len(positions) == 0:
        return np.zeros(0)
    if start is not None:
        chained = np.vstack([np.asarray(start[0], dtype=np.float64).reshape(1, 3), positions])
        return start[1] + path_positions_from(chained)[1:]
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def load_map_descriptors(
    visual_map,
    describer: Describer,
    batch_size: int = 16,
    progress: bool = True,
    store: bool = True,
    after_id: int = 0,
    chain_from: tuple[np.ndarray, float] | None = None,
) -> MapDescriptors:
    """Every keyframe's ``describer.name`` descriptor: read from the map, or computed from its image
    when missing (with a progress bar) and written back when ``store`` and the map is writable, so a
    map built with one descriptor can be localized with another. A keyframe whose image cannot be
    decoded, or whose pose is non-finite or absurd (:func:`keyframe_refusal`), is left out and
    reported in ``skipped``, not fatal. ``after_id``: only the keyframes a follower has not indexed
    yet; ``chain_from``: the last indexed keyframe's (position, path position), which a map without
    path positions chains on from."""

    keyframes = []
    skipped: list[str] = []
    last_id = int(after_id)
    for kf in visual_map.iter_keyframes(with_images=False, after_id=after_id):
        last_id = max(last_id, int(kf.id))
        path = kf.path_position if math.isfinite(kf.path_position) else None
        if (reason := keyframe_refusal(kf.position, kf.orientation, path)) is not None:
            skipped.append(f"keyframe {kf.id}: {reason}")
        else:
            keyframes.append(kf)
    stored_ids, stored_matrix = visual_map.descriptors(describer.name, after_id=after_id)
    vectors: dict[int, np.ndarray] = dict(zip(stored_ids.tolist(), stored_matrix, strict=True))
    missing = [kf.id for kf in keyframes if kf.id not in vectors]
    writable = store and bool(getattr(visual_map, "writable", False))
    result = MapDescriptors(describer.name, np.zeros(0, np.int64), np.zeros((0, 0), np.float32), np.zeros(0),
                            np.zeros((0, 3)), [], skipped=skipped, last_id=last_id)
    quiet = not progress or not missing
    with tqdm(total=len(missing), desc=f"descriptors {describer.name}", unit="kf", disable=quiet) as bar:
        for start in range(0, len(missing), batch_size):
            batch_ids, images = [], []
            for keyframe_id in missing[start : start + batch_size]:
                try:
                    images.append(visual_map.get(keyframe_id).image)
                    batch_ids.append(keyframe_id)
                except MapUnavailableError:
                    raise  # the store's server is unreachable: the whole load fails (and is repeated), none left out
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
    result.path_positions = path if np.all(np.isfinite(path)) else path_positions_from(result.positions, chain_from)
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
