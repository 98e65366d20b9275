"""The score cache's file format (numpy only): what ``dmc-mapping evaluate cache`` writes.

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

import datetime
import functools
import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CACHE_VERSION = 1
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
