"""Following a map store that another process (or node) is writing: what changed since the last look.

A localizer that loaded the mapper's file once localizes against a stale map and says it is sure
(measured: 2 keyframes indexed while the map grew to 37). :class:`MapStoreFollower` looks at the
store every poll and says what to do: load it whole (first look, or the map is no longer the one
indexed: the file replaced or re-created, or cleared by the mapper's ``~/reset``), append the
keyframes after the last id seen, or nothing. It asks the store for two things only, its
``identity()`` and its keyframes after an id (``load_map_descriptors(after_id=...)``), so another
store (a shared database with notifications) can be followed the same way.

Pure Python (no rclpy): the node runs :meth:`MapStoreFollower.poll` on a thread of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from dmc_mapping.core.descriptor_index import MapDescriptors, load_map_descriptors
from dmc_mapping.core.place_descriptors import Describer
from dmc_mapping.core.visual_map import MapStoreError, is_store_url, open_map


class Change(StrEnum):
    """What a poll found."""

    NONE = "none"  # nothing new
    LOADED = "loaded"  # the whole map (``rows``): replace the index
    APPENDED = "appended"  # keyframes after the last seen (``rows``): append them
    MISSING = "missing"  # no map file at the path (yet, or any more): keep what is indexed
    FAILED = "failed"  # the file cannot be read now (``message``): keep what is indexed, look again


@dataclass(frozen=True)
class Update:
    change: Change
    rows: MapDescriptors | None = None
    message: str = ""


def writable(path: Path) -> bool:
    """Whether this process may write the file (a map on a read-only medium is only read)."""
    try:
        with path.open("r+b"):
            return True
    except OSError:
        return False


class MapStoreFollower:
    """Polls one map file for ``describer``'s descriptors (computed where missing).

    ``store_descriptors``: descriptors computed for a whole load are written back (the next load
    is instant) when the file is writable; keyframes appended while following are read only, so
    the follower never takes the write lock from the mapper that is writing the file."""

    def __init__(self, path: str | Path, describer: Describer, store_descriptors: bool = True,
                 progress: bool = False) -> None:  # fmt: skip
        """``path``: a map file, or a map store server's URL (``core.visual_map.open_map``)."""
        self.path = path if is_store_url(path) else Path(path).expanduser()
        self.describer = describer
        self.store_descriptors = store_descriptors
        self.progress = progress
        self._identity: tuple | None = None  # the store's identity when it was loaded whole
        self._last_id = 0  # the newest keyframe id looked at
        self._last: tuple[np.ndarray, float] | None = None  # last indexed (position, path position)

    @property
    def loaded(self) -> bool:
        return self._identity is not None

    def forget(self) -> None:
        """The next poll loads the map whole (``~/reload_map``, descriptor settings changed)."""
        self._identity = None

    def poll(self) -> Update:
        if not is_store_url(self.path) and not Path(self.path).is_file():
            when = "any more" if self.loaded else "yet"
            return Update(Change.MISSING, message=f"map {self.path} does not exist {when}")
        try:
            with open_map(self.path, "read") as store:
                identity = store.identity()
                if self._identity is not None and identity == self._identity:
                    rows = load_map_descriptors(store, self.describer, progress=False, store=False,
                                                after_id=self._last_id, chain_from=self._last)  # fmt: skip
                    self._advance(rows)
                    return Update(Change.APPENDED, rows) if len(rows) or rows.skipped else Update(Change.NONE)
                why = self._why_reload(identity)
            rows = self._load_whole()
        except (MapStoreError, OSError, ValueError) as error:
            return Update(Change.FAILED, message=f"cannot read map {self.path}: {error}")
        self._identity = identity
        return Update(Change.LOADED, rows, why)

    def _why_reload(self, identity: tuple) -> str:
        if self._identity is None:
            return "loaded"
        if identity[:2] != self._identity[:2]:
            return "the map file was replaced: reloaded"
        return "the map was reset (its keyframes were removed): reloaded"

    def _load_whole(self) -> MapDescriptors:
        server = is_store_url(self.path)
        mode = "append" if self.store_descriptors and (server or writable(Path(self.path))) else "read"
        try:
            store = open_map(self.path, mode)
        except MapStoreError:  # e.g. another writer's lock: read it, and compute what is missing
            store = open_map(self.path, "read")
        with store:
            self._last_id, self._last = 0, None
            rows = load_map_descriptors(store, self.describer, progress=self.progress,
                                        store=self.store_descriptors)  # fmt: skip
            self._advance(rows)
        return rows

    def _advance(self, rows: MapDescriptors) -> None:
        """Remember the newest keyframe looked at (indexed or left out: a refused one is not retried)."""
        self._last_id = max(self._last_id, rows.last_id)
        if len(rows):
            self._last = (rows.positions[-1], float(rows.path_positions[-1]))
