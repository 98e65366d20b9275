"""Following a map store that another process (or node) is writing: what changed since the last look.

A localizer that loaded the mapper's file once localizes against a stale map and says it is sure
(measured: 2 keyframes indexed while the map grew to 37). :class:`MapStoreFollower` looks at the
store every poll and says what to do: load it whole (first look, or the map is no longer the one
indexed: the file replaced or re-created, or cleared by the mapper's ``~/reset``), append the
keyframes after the last id seen, or nothing. It asks the store for two things only, its
``identity()`` and its keyframes after an id (``load_map_descriptors(after_id=...)``).

A map on a store server is followed by its commit notifications instead (:class:`ServerMapFollower`,
``follower_for`` chooses): nothing is read between commits, and each commit heard is fetched by its
id, whichever writer took it.

Pure Python (no rclpy): the node runs :meth:`MapStoreFollower.wait` and :meth:`MapStoreFollower.poll`
on a thread of its own.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path

import numpy as np

from dmc_mapping.core.descriptor_index import MapDescriptors, load_map_descriptors
from dmc_mapping.core.place_descriptors import Describer
from dmc_mapping.core.postgres_map import MapFollower, StoreUrl, display_url
from dmc_mapping.core.visual_map import Keyframe, MapStore, MapStoreError, is_store_url, open_map

#: a server follower waits on its listening connection this long at a time (how soon it notices a stop)
LISTEN_SLICE_S = 0.25
#: reads of a server follower give up after this long with the server unreachable (the look is repeated)
SERVER_READ_TIMEOUT_S = 2.0
#: the follow latency figures cover this many of the keyframes followed last
FOLLOW_LATENCY_WINDOW = 100_000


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
    #: per row of an APPENDED update: the wall clock (time.time()) its writer committed it at (nan: unknown)
    committed_at: np.ndarray | None = None
    reconnects: int = 0  # the store's connections re-opened since the last poll


def writable(path: Path) -> bool:
    """Whether this process may write the file (a map on a read-only medium is only read)."""
    try:
        with path.open("r+b"):
            return True
    except OSError:
        return False


class MapStoreFollower:
    """Polls one map file for ``describer``'s descriptors (computed where missing); a server map is
    followed by :class:`ServerMapFollower`, which shares the whole load.

    ``store_descriptors``: descriptors computed for a whole load are written back (the next load
    is instant) when the file is writable; keyframes appended while following are read only, so
    the follower never takes the write lock from the mapper that is writing the file."""

    def __init__(self, path: str | Path, describer: Describer, store_descriptors: bool = True,
                 progress: bool = False) -> None:  # fmt: skip
        """``path``: a map file (a map store server's URL for ``ServerMapFollower``)."""
        self.path = path if is_store_url(path) else Path(path).expanduser()
        self.location = display_url(str(path)) if is_store_url(path) else str(self.path)  # for messages
        self.describer = describer
        self.store_descriptors = store_descriptors
        self.progress = progress
        self._identity: tuple | None = None  # the store's identity when it was loaded whole
        self._last_id = 0  # the newest keyframe id looked at
        self._last: tuple[np.ndarray, float] | None = None  # last indexed (position, path position)

    @property
    def loaded(self) -> bool:
        return self._identity is not None

    def wait(self, timeout_s: float, wake: threading.Event) -> None:
        """Until the next look: ``timeout_s`` (``map_poll_s``), or sooner when ``wake`` is set (a reload,
        the node stopping); ``wake`` is cleared."""
        wake.wait(timeout_s)
        wake.clear()

    def close(self) -> None:
        """Let the store's connections go (a file is opened per poll: nothing to do)."""

    def forget(self) -> None:
        """The next poll loads the map whole (``~/reload_map``, descriptor settings changed)."""
        self._identity = None

    def poll(self) -> Update:
        if not Path(self.path).is_file():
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
            return Update(Change.FAILED, message=f"cannot read map {self.location}: {error}")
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


class _Fetched:
    """Keyframes fetched by id (without images), read by ``load_map_descriptors`` as a store would be:
    their stored descriptors, and an image fetched from the store only where one is to be computed."""

    writable = False

    def __init__(self, store: MapStore, keyframes: list[Keyframe]) -> None:
        self._store = store
        self._keyframes = sorted(keyframes, key=lambda kf: int(kf.id))  # type: ignore[arg-type]

    def iter_keyframes(self, with_images: bool = False, after_id: int = 0) -> Iterator[Keyframe]:
        return (kf for kf in self._keyframes if int(kf.id) > after_id)  # type: ignore[arg-type]

    def descriptors(self, name: str, after_id: int = 0) -> tuple[np.ndarray, np.ndarray]:
        having = [kf for kf in self.iter_keyframes(after_id=after_id) if name in kf.descriptors]
        if not having:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        return (np.array([kf.id for kf in having], np.int64),
                np.stack([kf.descriptors[name] for kf in having]).astype(np.float32))  # fmt: skip

    def get(self, keyframe_id: int) -> Keyframe:
        return self._store.get(keyframe_id)


class ServerMapFollower(MapStoreFollower):
    """Follows a map on a store server by its commit notifications (``PostgresMap.follow``: LISTEN/NOTIFY).

    Between commits nothing is read. A commit heard is fetched by its id (``get_many``): concurrent
    writers commit their ids out of order, so "keyframes after the last id seen" would miss a lower
    id committed later. The listener is started before the map is loaded whole, so a commit during
    the load is heard (and not indexed twice). After the listener reconnects (a dropped connection,
    a server restart) the map's ids are compared with those looked at (an index-only read): the
    keyframes committed meanwhile are fetched, and indexed ones that are gone (a reset missed) or a
    re-created map load it whole again. A clear (``~/reset``) is heard and loads it whole."""

    def __init__(self, url: str, describer: Describer, store_descriptors: bool = True,
                 progress: bool = False) -> None:  # fmt: skip
        super().__init__(url, describer, store_descriptors, progress)
        self._listener = None  # postgres_map.MapFollower, started at the first poll
        self._reader: MapStore | None = None  # kept open; it reconnects by itself
        self._lock = threading.Lock()  # guards what was heard: _heard, _cleared, _resync
        self._heard: dict[int, float] = {}  # id -> the writer's wall clock at its commit (nan: unknown)
        self._cleared = False
        self._resync = False
        self._seen: set[int] = set()  # ids looked at (indexed or left out) since the last whole load
        self._failed = False
        self._closed = False
        self._reported_reconnects = 0

    @property
    def reconnects(self) -> int:
        """Connections re-opened: the listener's and the reader's."""
        listener = 0 if self._listener is None else self._listener.reconnects
        reader = 0 if self._reader is None else self._reader.counters().get("reconnects", 0)
        return listener + reader

    def wait(self, timeout_s: float, wake: threading.Event) -> None:
        """Until there is something to look at: a commit heard, a reconnect, ``wake`` set. Before the
        map is loaded and after a look that failed, ``timeout_s`` at most (then it is looked at again)."""
        retry = not self.loaded or self._failed
        deadline = time.monotonic() + timeout_s
        while not wake.is_set() and not self._closed:  # closed: the node follows another map now
            if not retry and self._pending():
                break
            left = deadline - time.monotonic()
            if retry and left <= 0:
                break
            slice_s = min(LISTEN_SLICE_S, left) if retry else LISTEN_SLICE_S
            listener = self._listener
            if listener is None:
                wake.wait(slice_s)
                continue
            changes = listener.wait(slice_s)
            self._hear(changes)
            if changes and retry:
                break  # news (a commit, a reconnect): look now
        wake.clear()

    def _hear(self, changes) -> None:
        with self._lock:
            if changes.cleared:
                self._cleared, self._heard = True, {}
            self._resync |= changes.resync
            for keyframe_id, sent_at in zip(changes.ids, changes.sent_at, strict=True):
                self._heard[keyframe_id] = sent_at if sent_at > 0 else math.nan

    def _pending(self) -> bool:
        with self._lock:
            return bool(self._heard or self._cleared or self._resync)

    def _take(self) -> tuple[dict[int, float], bool, bool]:
        with self._lock:
            taken = self._heard, self._cleared, self._resync
            self._heard, self._cleared, self._resync = {}, False, False
        return taken

    def _give_back(self, heard: dict[int, float], cleared: bool, resync: bool) -> None:
        """What a failed look took is looked at again (with what was heard meanwhile)."""
        with self._lock:
            if not self._cleared:
                self._heard = {**heard, **self._heard}
            self._cleared |= cleared
            self._resync |= resync

    def forget(self) -> None:
        super().forget()
        self._seen = set()

    def poll(self) -> Update:
        heard, cleared, resync = self._take()
        try:
            if self._listener is None:
                self._listener = MapFollower(StoreUrl.parse(str(self.path)))
            if self._reader is None:
                self._reader = open_map(self.path, "read", busy_timeout_s=SERVER_READ_TIMEOUT_S)
            update = self._look(heard, cleared, resync)
        except (MapStoreError, OSError, ValueError) as error:
            self._give_back(heard, cleared, resync)
            self._failed = True
            where = "" if isinstance(error, MapStoreError) else f"{self.location}: "  # a store's error names it
            update = Update(Change.FAILED, message=f"cannot read map {where}{error}")
        else:
            self._failed = False
        reconnects, self._reported_reconnects = self.reconnects - self._reported_reconnects, self.reconnects
        return replace(update, reconnects=reconnects)

    def _look(self, heard: dict[int, float], cleared: bool, resync: bool) -> Update:
        reader = self._reader
        assert reader is not None
        why, wanted = None, set(heard)
        if not self.loaded:
            why = "loaded"
        elif cleared:
            why = "the map was reset (its keyframes were removed): reloaded"
        elif resync:  # the listener reconnected: what was committed (or removed) meanwhile, by the id list
            now = set(reader.keyframe_ids().tolist())
            if reader.identity()[:2] != self._identity[:2]:  # type: ignore[index]
                why = "the map was re-created: reloaded"
            elif self._seen - now:
                why = "the map was reset (its keyframes were removed): reloaded"
            wanted |= now - self._seen
        if why is not None:
            return self._load_server_map(reader, heard, why)
        wanted -= self._seen
        if not wanted:
            return Update(Change.NONE)
        keyframes = reader.get_many(sorted(wanted), with_images=False)
        rows = load_map_descriptors(_Fetched(reader, keyframes), self.describer, progress=False, store=False,
                                    chain_from=self._last)  # fmt: skip
        self._seen |= wanted  # ids gone meanwhile (a reset, heard next) are looked at too
        self._advance(rows)
        if not (len(rows) or rows.skipped):
            return Update(Change.NONE)
        committed_at = np.array([heard.get(int(i), math.nan) for i in rows.ids], np.float64)
        return Update(Change.APPENDED, rows, committed_at=committed_at)

    def _load_server_map(self, reader: MapStore, heard: dict[int, float], why: str) -> Update:
        identity = reader.identity()
        if identity[1] == 0:
            raise MapStoreError(f"{self.location}: the map is gone (dropped from the server)")
        present = set(reader.keyframe_ids().tolist())  # every one of them is in the load below
        rows = self._load_whole()
        self._identity = identity
        self._seen = present | set(rows.ids.tolist())
        if late := {i: t for i, t in heard.items() if i not in self._seen}:
            self._give_back(late, False, False)  # committed during the load, after its pages passed them
        return Update(Change.LOADED, rows, why)

    def close(self) -> None:
        self._closed = True
        for closable in (self._listener, self._reader):
            if closable is not None:
                closable.close()
        self._listener = self._reader = None


def follower_for(path: str | Path, describer: Describer, store_descriptors: bool = True,
                 progress: bool = False) -> MapStoreFollower:  # fmt: skip
    """A file is polled; a map on a store server is followed by its notifications."""
    kind = ServerMapFollower if is_store_url(path) else MapStoreFollower
    return kind(path, describer, store_descriptors, progress)  # type: ignore[arg-type]


@dataclass
class FollowLatency:
    """Commit (the writer's clock) to indexed (this clock), over the last ``window`` keyframes followed:
    p50, p95 and max in milliseconds. Both clocks are wall clocks: across machines they must be synced."""

    window: int = FOLLOW_LATENCY_WINDOW
    _order: deque = field(default_factory=deque)
    _sorted: list[float] = field(default_factory=list)

    def record(self, seconds: Iterable[float]) -> None:
        for value in seconds:
            if not math.isfinite(value):
                continue  # a commit time not heard (a keyframe found by a resync, a copied map)
            bisect.insort(self._sorted, value)
            self._order.append(value)
            if len(self._order) > self.window:
                del self._sorted[bisect.bisect_left(self._sorted, self._order.popleft())]

    def __len__(self) -> int:
        return len(self._sorted)

    def figures(self) -> dict[str, float]:
        """{"p50", "p95", "max"} in ms (np.percentile's linear interpolation); empty before any sample."""
        if not self._sorted:
            return {}
        return {"p50": 1000.0 * self._percentile(50.0), "p95": 1000.0 * self._percentile(95.0),
                "max": 1000.0 * self._sorted[-1]}  # fmt: skip

    def _percentile(self, q: float) -> float:
        rank = (len(self._sorted) - 1) * q / 100.0
        low = math.floor(rank)
        high = min(low + 1, len(self._sorted) - 1)
        return self._sorted[low] + (self._sorted[high] - self._sorted[low]) * (rank - low)
