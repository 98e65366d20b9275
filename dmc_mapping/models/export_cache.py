"""Exported graphs cached on disk, keyed by everything that changes them, rebuilt when in doubt.

A robot should not pay an ONNX/OpenVINO export (tens of seconds for ResNet-152) at every start,
nor trust a file it cannot verify. An entry lives in its own folder under
``$XDG_CACHE_HOME/dmc_mapping/exports`` (default ``~/.cache/dmc_mapping``), named by a hash of its
*fields*: what is exported, the weights' SHA-256, the preprocessing (it fixes the input size),
backend, precision, the versions of the libraries that wrote it and of this format. Its
``manifest.json`` repeats the fields and the SHA-256 of every file, and is renamed into place last,
inside a folder that is itself renamed into place: an entry is either complete or absent. An entry
whose manifest does not parse, whose fields differ or whose files do not hash to the manifest is
stale or corrupt and is rebuilt, never loaded.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import Any

#: bump when the layout of an entry or the exported graphs' interface changes
EXPORT_FORMAT = 1
MANIFEST = "manifest.json"
_CHUNK = 1 << 20


def cache_root() -> pathlib.Path:
    """``$XDG_CACHE_HOME/dmc_mapping`` (``~/.cache/dmc_mapping`` when the variable is unset or empty)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(pathlib.Path.home() / ".cache")
    return pathlib.Path(base) / "dmc_mapping"


def exports_dir() -> pathlib.Path:
    return cache_root() / "exports"


def file_sha256(path: str | pathlib.Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        while chunk := stream.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


_FILE_DIGESTS: dict[tuple[str, int, int], str] = {}


def checkpoint_sha256(path: str | pathlib.Path) -> str:
    """SHA-256 of a checkpoint file, hashed once per process per (path, size, mtime)."""
    stat = os.stat(path)
    key = (str(pathlib.Path(path).resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _FILE_DIGESTS:
        _FILE_DIGESTS[key] = file_sha256(path)
    return _FILE_DIGESTS[key]


def library_versions(*distributions: str) -> dict[str, str]:
    """Installed versions of the distributions that write or read an entry ("absent" if missing)."""
    versions = {}
    for name in distributions:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


@dataclass(frozen=True)
class CacheEntry:
    """A verified entry: its folder and the manifest's ``meta`` (what the loader needs to know)."""

    path: pathlib.Path
    meta: dict[str, Any]
    rebuilt: bool  # True when this call exported it (a miss, or a stale or corrupt entry)

    def file(self, name: str) -> pathlib.Path:
        return self.path / name


def entry_name(fields: Mapping[str, Any]) -> str:
    """Folder name: readable kind/backend/precision plus a hash of every field."""
    digest = hashlib.sha256(json.dumps(dict(fields), sort_keys=True).encode()).hexdigest()[:24]
    return f"{fields.get('kind', 'graph')}-{fields.get('backend', 'any')}-{fields.get('precision', 'fp32')}-{digest}"


def verify_entry(path: pathlib.Path, fields: Mapping[str, Any]) -> dict[str, Any] | None:
    """The manifest's ``meta`` when the entry at ``path`` is complete and was built for ``fields``."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
        if manifest.get("fields") != json.loads(json.dumps(dict(fields))):
            return None
        files = manifest["files"]
        if not files:
            return None
        for name, sha in files.items():
            if file_sha256(path / name) != sha:
                return None
        meta = manifest["meta"]
        return meta if isinstance(meta, dict) else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def lookup(fields: Mapping[str, Any], root: pathlib.Path | None = None) -> CacheEntry | None:
    """The verified entry for ``fields``, or None (absent, stale or corrupt)."""
    path = (root or exports_dir()) / entry_name(fields)
    meta = verify_entry(path, fields)
    return None if meta is None else CacheEntry(path, meta, rebuilt=False)


def store(
    fields: Mapping[str, Any],
    build: Callable[[pathlib.Path], dict[str, Any]],
    description: str,
    root: pathlib.Path | None = None,
) -> CacheEntry:
    """Build an entry with ``build(folder) -> meta`` (it writes its files into ``folder``) and move it
    into place atomically, replacing a stale or corrupt one; logs the cost on stderr.

    When another process finished the same entry first, its verified entry is used.
    """
    root = root or exports_dir()
    root.mkdir(parents=True, exist_ok=True)
    final = root / entry_name(fields)
    started = time.perf_counter()
    print(f"dmc_mapping: exporting {description} into {final} (first use; cached afterwards)", file=sys.stderr, flush=True)
    work = pathlib.Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=root))
    try:
        meta = build(work)
        files = {p.name: file_sha256(p) for p in sorted(work.iterdir()) if p.is_file()}
        seconds = time.perf_counter() - started
        manifest = {"fields": dict(fields), "files": files, "meta": meta, "export_seconds": round(seconds, 2),
                    "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}  # fmt: skip
        partial = work / (MANIFEST + ".part")
        partial.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        os.replace(partial, work / MANIFEST)
        if final.exists():
            shutil.rmtree(final, ignore_errors=True)
        try:
            os.rename(work, final)
        except OSError:
            existing = verify_entry(final, fields)  # a concurrent export won the race
            if existing is None:
                raise
            return CacheEntry(final, existing, rebuilt=False)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"dmc_mapping: exported {description} in {seconds:.1f} s: {final}", file=sys.stderr, flush=True)
    return CacheEntry(final, meta, rebuilt=True)


def lookup_or_store(
    fields: Mapping[str, Any],
    build: Callable[[pathlib.Path], dict[str, Any]],
    description: str,
    root: pathlib.Path | None = None,
) -> CacheEntry:
    """The verified entry for ``fields``, exported first when absent, stale or corrupt."""
    return lookup(fields, root) or store(fields, build, description, root)
