"""The chunks of a sharded ``evaluate cache`` run: their plan, their files, their merge (numpy only).

A traversal's images are cut, in bag order, into contiguous chunks of ``chunk_frames`` images
(a multiple of the batch size, so that a chunk's batches are the local run's batches). Each chunk
is scored apart (``--engine ray``: by a Ray worker) and written to the run's chunk folder as soon
as it is done; a run started again with the same settings finds the finished chunks there and
scores only the others, so a killed run resumes. The merge concatenates the chunks of every
traversal in frame order into the :class:`~dmc_mapping.evaluation.cache_format.ScoreCache` the
local engine would have written: same arrays, same header (its ``created`` time aside).

A chunk file is an ``.npz`` like the cache itself (``allow_pickle=False``): a JSON ``header``
(the chunk's spec, the skipped frames by reason, the identity of the producers that scored it)
and per kept frame ``image_index`` (the frame's index among the bag's images) and every per-frame
array of the cache but the two the merge assigns (``traversal_index``, ``label_index``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import zipfile
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.evaluation.cache_format import (
    CacheError,
    ScoreCache,
    TraversalInfo,
    fingerprint_differences,
)

CHUNK_VERSION = 1
RUN_FILE = "run.json"
#: the array a chunk holds besides the per-frame arrays of the cache it feeds
IMAGE_INDEX = "image_index"


def aligned_chunk_frames(requested: int, batch_size: int) -> int:
    """``requested`` rounded up to a whole number of batches: a chunk then holds exactly the
    batches the local run forms, so even a backbone whose output depended on the batch would agree."""
    if requested < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {requested}")
    return -(-requested // batch_size) * batch_size


@dataclass(frozen=True)
class ChunkSpec:
    """One contiguous run of a traversal's images, ``start`` to ``stop`` (exclusive), in bag order."""

    traversal: int  # the traversal's position in the run
    name: str
    bag: str  # the bag's identity (resolved path, size, modification time): a changed bag invalidates
    chunk: int
    start: int
    stop: int

    @property
    def label(self) -> str:
        return f"{self.name} chunk {self.chunk} (images {self.start}..{self.stop - 1})"

    @property
    def file_name(self) -> str:
        return f"{self.traversal:03d}-{self.chunk:06d}.npz"


def plan_chunks(traversal: int, name: str, bag: str, image_count: int, chunk_frames: int) -> list[ChunkSpec]:
    """A traversal's chunks: ``image_count`` images cut into runs of ``chunk_frames`` (the last shorter)."""
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    return [ChunkSpec(traversal, name, bag, k, start, min(start + chunk_frames, image_count))
            for k, start in enumerate(range(0, image_count, chunk_frames))]


def bag_identity(bag: str | Path) -> str:
    """Resolved path, total size and newest modification time of a bag's files: cheap to take on a
    bag of many gigabytes, and it changes whenever the bag is rewritten."""
    path = Path(bag).resolve()
    files = [p for p in path.rglob("*") if p.is_file()] if path.is_dir() else [path]
    stats = [p.stat() for p in files]
    return f"{path}|{sum(s.st_size for s in stats)}|{max((s.st_mtime_ns for s in stats), default=0)}"


@dataclass
class ChunkResult:
    """A scored chunk: the rows of its kept frames, what it skipped, and who scored it."""

    spec: ChunkSpec
    rows: dict[str, np.ndarray]  # image_index + every per-frame array but traversal_index and label_index
    skipped: dict[str, int]  # frames left out, by reason, in the order met
    identity: dict[str, Any]  # the producers': fingerprint, classes, descriptor_metrics, notes
    seconds: float = 0.0  # the worker's own time on it (figures for the bench)

    def __len__(self) -> int:
        return int(self.rows[IMAGE_INDEX].shape[0])


class ChunkStore:
    """The folder of one run's finished chunks; ``run_key`` (the settings and reference classes of
    the run) must match the folder's, so chunks of other settings are never mixed in."""

    def __init__(self, folder: str | Path, run_key: Mapping[str, Any]) -> None:
        self.folder = Path(folder)
        self.run_key = json.loads(json.dumps(dict(run_key)))
        run_file = self.folder / RUN_FILE
        if run_file.is_file():
            try:
                stored = json.loads(run_file.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise CacheError(f"chunk folder {self.folder}: unreadable {RUN_FILE} ({exc}); delete the folder") from None
            if stored != self.run_key:
                changed = sorted(k for k in set(stored) | set(self.run_key) if stored.get(k) != self.run_key.get(k))
                raise CacheError(f"chunk folder {self.folder} holds chunks of a run with other settings "
                                 f"({', '.join(changed)} differ): delete it, or give this run another --chunks folder")
        else:
            self.folder.mkdir(parents=True, exist_ok=True)
            _write_atomic(run_file, lambda path: path.write_text(json.dumps(self.run_key, indent=2) + "\n"))

    def path(self, spec: ChunkSpec) -> Path:
        return self.folder / spec.file_name

    def load(self, spec: ChunkSpec) -> ChunkResult | None:
        """The finished chunk, or None when it is absent, unreadable (a crash mid-write never
        leaves one, but a disk can) or from another bag or cut: then it is scored again."""
        path = self.path(spec)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
            header = json.loads(str(arrays.pop("header")))
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, json.JSONDecodeError):
            return None
        if header.get("version") != CHUNK_VERSION or header.get("spec") != asdict(spec):
            return None
        return ChunkResult(spec, arrays, header["skipped"], header["identity"], float(header["seconds"]))

    def save(self, result: ChunkResult) -> None:
        header = {"version": CHUNK_VERSION, "spec": asdict(result.spec), "skipped": result.skipped,
                  "identity": result.identity, "seconds": result.seconds}
        _write_atomic(self.path(result.spec),
                      lambda path: np.savez(path, header=np.asarray(json.dumps(header)), **result.rows))

    def remove(self) -> None:
        """Drop the folder once the cache is written: the chunks are in it."""
        shutil.rmtree(self.folder, ignore_errors=True)


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Write through a temporary file renamed over ``path``: a killed run never leaves half a file."""
    handle, temporary = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(handle)
    try:
        write(Path(temporary))
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


@dataclass
class TraversalPlan:
    """What the merge needs of one traversal besides its chunks (all of it read by the driver)."""

    name: str
    source: str  # the bag, as the cache names it
    chunks: list[ChunkSpec]
    odometry_skipped: Counter[str] = field(default_factory=Counter)  # counted while reading the odometry
    label_of: Callable[[int, int], str] = lambda index, stamp_ns: ""
    labels_source: str = ""


def merge_chunks(plans: Sequence[TraversalPlan], results: Mapping[ChunkSpec, ChunkResult],
                 settings: dict[str, Any], thumb_size: tuple[int, int]) -> ScoreCache:
    """One cache of every traversal, its chunks concatenated in frame order, as the local run builds it.

    ``settings`` is the header's settings; its ``notes`` are replaced, in place, by the producers'.
    """
    identity = _common_identity([results[spec] for plan in plans for spec in plan.chunks])
    cache: ScoreCache | None = None
    for plan in plans:
        chunks = [results[spec] for spec in plan.chunks]
        skipped = Counter(plan.odometry_skipped)
        for chunk in chunks:
            skipped.update(chunk.skipped)
        kept = [chunk for chunk in chunks if len(chunk)]
        if not kept:
            raise CacheError(f"bag {plan.source} gave no usable frame (skipped: {dict(skipped) or 'none'})")
        rows = {name: np.concatenate([chunk.rows[name] for chunk in kept]) for name in kept[0].rows}
        image_index = rows.pop(IMAGE_INDEX)
        labels = [plan.label_of(int(i), int(s)) for i, s in zip(image_index, rows["stamp_ns"], strict=True)]
        if cache is None:
            cache = ScoreCache.empty(identity["fingerprint"], identity["classes"], identity["descriptor_metrics"],
                                     {**settings, "notes": list(identity["notes"])}, rows["scene_embedding"].shape[1],
                                     thumb_size)
        cache.add_traversal(TraversalInfo(plan.name, plan.source, len(labels), dict(skipped), plan.labels_source),
                            rows, labels)
    if cache is None:
        raise CacheError("no traversal to merge")
    return cache


def _common_identity(chunks: Sequence[ChunkResult]) -> dict[str, Any]:
    """The producers' identity every chunk shares; CacheError naming the first chunk that differs
    (a worker node with another checkpoint, or without the HOG detector, must not slip in)."""
    if not chunks:
        raise CacheError("no chunk to merge")
    first = chunks[0]
    for chunk in chunks[1:]:
        if chunk.identity != first.identity:
            differences = fingerprint_differences(first.identity["fingerprint"], chunk.identity["fingerprint"])
            others = [key for key in ("classes", "descriptor_metrics", "notes")
                      if chunk.identity.get(key) != first.identity.get(key)]
            raise CacheError(f"{chunk.spec.label} was scored with other producers than {first.spec.label}: "
                             + "; ".join(differences + [f"{key} differ" for key in others]))
    return first.identity

