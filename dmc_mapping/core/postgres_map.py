"""The map store on a PostgreSQL server: one map that a fleet of mappers writes and localizers follow.

``postgresql://user@host:port/db?map=NAME`` names a map in a database; one database holds any
number of maps. Needs psycopg 3 (``pip install dmc_mapping[fleet]``), imported only when a URL is
opened, so SQLite users need nothing more.

Guarantees (those of ``MapStore``, plus what several writers need):

- ``append`` returns once its transaction has committed. Its id is drawn from the database's one
  sequence inside that transaction (unique without any coordination between writers; never reused,
  gaps allowed; a map pushed in keeps its ids and moves the sequence past them), so
  when a connection drops while the commit is in flight, the store reconnects, looks the id up and
  knows whether it committed: nothing is acknowledged twice, nothing committed is lost.
- A lost connection is re-opened with back-off (50 ms doubling to 2 s) until the write's deadline
  (``busy_timeout_s``); then ``MapUnavailableError`` (nothing acknowledged; the next write tries
  again). ``counters()`` says how often (``connections_lost``, ``reconnects``).
- Writers insert rows of their own: concurrent mappers never wait on each other for longer than
  one transaction (the schema migration at open takes an advisory lock, once).
- Each committed keyframe is announced with ``NOTIFY`` (delivered only after the commit), which a
  ``MapFollower`` receives without reading the table: the live map of every localizer.
- A server that refuses (authentication, a missing database, a schema newer than this code) is one
  ``MapStoreError`` line naming the URL (its password left out).

Schema: tables prefixed ``dmc_``, versioned in ``dmc_schema`` (``MIGRATIONS`` runs at open for writing).
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import numpy as np

from dmc_mapping.core.visual_map import (
    DEFAULT_BUSY_TIMEOUT_S,
    ROW_COLUMNS,
    Keyframe,
    MapStore,
    MapStoreError,
    MapUnavailableError,
    OpenMode,
    StoredKeyframe,
    VisualMap,
    _check_open_arguments,
    _descriptor_vector,
    _keyframe_row,
    check_dimension,
    copy_map,
    descriptor_matrix,
    keyframe_from_row,
    metadata_text,
    parse_metadata,
)

POSTGRES_SCHEMA_VERSION = 1
#: the NOTIFY channel of every map in a database; the payload names the map
CHANNEL = "dmc_map_changes"
#: pg_advisory_xact_lock key of schema migrations ("DMC1")
_MIGRATION_LOCK = 0x444D4331
_MAP_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,200}")
_PAGE = 64
#: back-off between reconnection attempts: first delay, factor, longest delay
BACKOFF_FIRST_S, BACKOFF_FACTOR, BACKOFF_MAX_S = 0.05, 2.0, 2.0
_CONNECT_TIMEOUT_S = 5
#: application_name of the connections (pg_stat_activity tells a store's from a follower's) unless the URL sets one
APPLICATION_NAME, FOLLOWER_APPLICATION_NAME = "dmc_mapping", "dmc_mapping follower"

MIGRATIONS: dict[int, str] = {
    0: """
CREATE TABLE dmc_schema (version INTEGER NOT NULL);
INSERT INTO dmc_schema VALUES (0);
CREATE TABLE dmc_maps (name TEXT PRIMARY KEY, created_at TIMESTAMPTZ NOT NULL DEFAULT now());
CREATE SEQUENCE dmc_keyframe_ids;
CREATE TABLE dmc_keyframes (
    map TEXT NOT NULL REFERENCES dmc_maps (name) ON DELETE CASCADE,
    id BIGINT NOT NULL,
    stamp_ns BIGINT NOT NULL,
    frame_id TEXT NOT NULL,
    x DOUBLE PRECISION NOT NULL, y DOUBLE PRECISION NOT NULL, z DOUBLE PRECISION NOT NULL,
    qx DOUBLE PRECISION NOT NULL, qy DOUBLE PRECISION NOT NULL, qz DOUBLE PRECISION NOT NULL,
    qw DOUBLE PRECISION NOT NULL,
    robot TEXT NOT NULL,
    session TEXT NOT NULL,
    scene_class TEXT NOT NULL,
    score DOUBLE PRECISION,
    memorability DOUBLE PRECISION,
    reason TEXT NOT NULL,
    distance_since_last DOUBLE PRECISION,
    path_position DOUBLE PRECISION,
    image_format TEXT NOT NULL,
    image_height INTEGER NOT NULL,
    image_width INTEGER NOT NULL,
    image_channels INTEGER NOT NULL,
    image_dtype TEXT NOT NULL,
    image BYTEA NOT NULL,
    PRIMARY KEY (map, id)
);
CREATE TABLE dmc_descriptors (
    map TEXT NOT NULL,
    keyframe_id BIGINT NOT NULL,
    name TEXT NOT NULL,
    dim INTEGER NOT NULL,
    vector BYTEA NOT NULL,
    PRIMARY KEY (map, name, keyframe_id),
    FOREIGN KEY (map, keyframe_id) REFERENCES dmc_keyframes (map, id) ON DELETE CASCADE
);
CREATE INDEX dmc_descriptors_keyframe ON dmc_descriptors (map, keyframe_id);
CREATE TABLE dmc_metadata (
    map TEXT NOT NULL REFERENCES dmc_maps (name) ON DELETE CASCADE,
    key TEXT NOT NULL,
    value TEXT NOT NULL,
    PRIMARY KEY (map, key)
);
""",
}

_COLUMNS = ", ".join(ROW_COLUMNS)
_INSERT = (
    f"INSERT INTO dmc_keyframes (map, {_COLUMNS}, image) VALUES (%s, {', '.join(['%s'] * (len(ROW_COLUMNS) + 1))})"
)


def _psycopg():
    try:
        import psycopg
    except ImportError as exc:
        raise MapStoreError(
            "a postgresql:// map store needs psycopg 3: pip install 'dmc_mapping[fleet]' (or psycopg[binary])"
        ) from exc
    return psycopg


@dataclass(frozen=True)
class StoreUrl:
    """A map store URL split into what libpq connects with and the map's name."""

    conninfo: str
    map_name: str
    display: str  # the URL without its password, for messages

    @classmethod
    def parse(cls, url: str) -> StoreUrl:
        parts = urlsplit(url)
        display = display_url(url)
        query = parse_qsl(parts.query, keep_blank_values=True)
        names = [value for key, value in query if key == "map"]
        if len(names) != 1 or not _MAP_NAME.fullmatch(names[0]):
            raise MapStoreError(f"{display}: a map store URL names one map, ?map=NAME (letters, digits, _ . -)")
        rest = [(key, value) for key, value in query if key != "map"]
        if not any(key == "connect_timeout" for key, _ in rest):
            rest.append(("connect_timeout", str(_CONNECT_TIMEOUT_S)))
        return cls(urlunsplit(parts._replace(query=urlencode(rest))), names[0], display)


def display_url(url: str) -> str:
    """The URL with its password left out, for messages and /diagnostics."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    return urlunsplit(parts._replace(netloc=parts.netloc.replace(f":{parts.password}@", ":***@", 1)))


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _connection_broken(conn: Any) -> bool:
    return conn is None or conn.closed or conn.broken


def _backoff_delays() -> Iterator[float]:
    delay = BACKOFF_FIRST_S
    while True:
        yield delay
        delay = min(delay * BACKOFF_FACTOR, BACKOFF_MAX_S)


class PostgresMap(MapStore):
    """A map on a PostgreSQL server. Use ``PostgresMap.open(url, mode)`` (or ``open_map``)."""

    def __init__(self, url: StoreUrl, conn: Any, writable: bool, image_format: str, busy_timeout_s: float) -> None:
        self.url = url
        self.location = url.display
        self.map_name = url.map_name
        self.writable = writable
        self.image_format = image_format
        self.schema_version = POSTGRES_SCHEMA_VERSION
        self.busy_timeout_s = float(busy_timeout_s)
        self._conn = conn
        self._closed = False
        self._lock = threading.RLock()
        self._counters: Counter[str] = Counter()

    # --- opening -----------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        url: str,
        mode: OpenMode = "read",
        image_format: str = "png",
        busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
    ) -> PostgresMap:
        """Open map ``?map=NAME`` on the server: "read" an existing one, "append" (created if
        missing, the schema migrated), or "create" (refuses a map that holds keyframes)."""
        _check_open_arguments(mode, image_format)
        parsed = StoreUrl.parse(url)
        conn = cls._connect(parsed)
        try:
            cls._prepare(conn, parsed, mode)
        except BaseException:
            conn.close()
            raise
        return cls(parsed, conn, mode != "read", image_format, busy_timeout_s)

    @staticmethod
    def _connect(url: StoreUrl, application_name: str = APPLICATION_NAME) -> Any:
        psycopg = _psycopg()
        named = {} if "application_name=" in url.conninfo else {"application_name": application_name}
        try:
            return psycopg.connect(url.conninfo, autocommit=True, **named)
        except psycopg.Error as exc:
            raise MapStoreError(f"{url.display}: cannot connect ({_one_line(exc)})") from exc

    @staticmethod
    def _prepare(conn: Any, url: StoreUrl, mode: OpenMode) -> None:
        """Check (and for writing, migrate) the schema; make sure the map exists."""
        psycopg = _psycopg()
        try:
            with conn.transaction():
                if mode != "read":
                    conn.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
                version = 0
                if conn.execute("SELECT to_regclass('dmc_schema')").fetchone()[0] is not None:
                    version = int(conn.execute("SELECT version FROM dmc_schema").fetchone()[0])
                if version > POSTGRES_SCHEMA_VERSION:
                    raise MapStoreError(
                        f"{url.display}: map store schema version {version}, this dmc_mapping knows up to "
                        f"{POSTGRES_SCHEMA_VERSION} (a newer dmc_mapping migrated it)"
                    )
                if mode == "read":
                    if version < POSTGRES_SCHEMA_VERSION:
                        raise MapStoreError(f"{url.display}: no map store here (schema version {version}; "
                                            "a mapper creates it)")  # fmt: skip
                    if conn.execute("SELECT 1 FROM dmc_maps WHERE name = %s", (url.map_name,)).fetchone() is None:
                        raise MapStoreError(f"{url.display}: no such map {url.map_name!r}")
                    return
                for step in range(version, POSTGRES_SCHEMA_VERSION):
                    conn.execute(MIGRATIONS[step])
                    conn.execute("UPDATE dmc_schema SET version = %s", (step + 1,))
                conn.execute("INSERT INTO dmc_maps (name) VALUES (%s) ON CONFLICT DO NOTHING", (url.map_name,))
                if mode == "create":
                    count = conn.execute("SELECT COUNT(*) FROM dmc_keyframes WHERE map = %s", (url.map_name,))
                    (held,) = count.fetchone()
                    if held:
                        raise MapStoreError(f"{url.display}: already holds {held} keyframes; refusing to overwrite "
                                            "it (open it in append mode or name another map)")  # fmt: skip
        except psycopg.Error as exc:
            raise MapStoreError(f"{url.display}: cannot open the map ({_one_line(exc)})") from exc

    # --- connection --------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    def _run(self, action: str, work: Callable[[Any], Any], write: bool = False) -> Any:
        """``work(connection)`` under the lock; a lost connection is re-opened with back-off and the
        work run again until ``busy_timeout_s`` has passed (``work`` must be safe to repeat)."""
        psycopg = _psycopg()
        if write and not self.writable:
            raise MapStoreError(f"{self.location}: opened read-only, cannot {action}")
        deadline = time.monotonic() + self.busy_timeout_s
        delays = _backoff_delays()
        with self._lock:
            while True:
                if self._closed:
                    raise MapStoreError(f"{self.location}: map is closed")
                try:
                    if _connection_broken(self._conn):
                        self._reconnect()
                    return work(self._conn)
                except (psycopg.Error, MapStoreError) as exc:
                    lost = isinstance(exc, psycopg.Error) and _connection_broken(self._conn)
                    unreachable = isinstance(exc, MapStoreError) and isinstance(exc.__cause__, psycopg.OperationalError)
                    if not (lost or unreachable):
                        if isinstance(exc, MapStoreError):
                            raise
                        raise MapStoreError(f"{self.location}: cannot {action} ({_one_line(exc)})") from exc
                    delay = next(delays)
                    if time.monotonic() + delay > deadline:
                        raise MapUnavailableError(
                            f"{self.location}: cannot {action}: the server is unreachable ({_one_line(exc)}); "
                            "the next write tries again"
                        ) from exc
                    time.sleep(delay)

    def _reconnect(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._counters["connections_lost"] += 1
        self._conn = None
        self._conn = self._connect(self.url)
        self._counters["reconnects"] += 1

    def _fetch(self, sql: str, params: tuple = (), one: bool = False) -> Any:
        """One read query, reconnecting as ``_run`` does: all rows, or the first (None if none)."""
        def read(conn: Any) -> Any:
            cursor = conn.execute(sql, params)
            return cursor.fetchone() if one else cursor.fetchall()

        return self._run("read", read)

    def _notify(self, conn: Any, **payload: object) -> None:
        conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, json.dumps({"map": self.map_name, **payload})))

    # --- keyframes ---------------------------------------------------------------------------

    def append(self, kf: Keyframe) -> int:
        row = _keyframe_row(kf, self.image_format)
        vectors = [(name, _descriptor_vector(v, name)) for name, v in kf.descriptors.items()]
        reserved: list[int] = []

        def write(conn: Any) -> int:
            if reserved and conn.execute("SELECT 1 FROM dmc_keyframes WHERE map = %s AND id = %s",
                                         (self.map_name, reserved[-1])).fetchone():
                return reserved[-1]  # the commit went through before the connection dropped
            with conn.transaction():
                (keyframe_id,) = conn.execute("SELECT nextval('dmc_keyframe_ids')").fetchone()
                reserved.append(int(keyframe_id))
                conn.execute(_INSERT, (self.map_name, keyframe_id, *row))
                for name, vector in vectors:
                    self._check_dim(conn, name, vector.size)
                    conn.execute("INSERT INTO dmc_descriptors (map, keyframe_id, name, dim, vector) "
                                 "VALUES (%s, %s, %s, %s, %s)",
                                 (self.map_name, keyframe_id, name, vector.size, vector.tobytes()))  # fmt: skip
                self._notify(conn, id=int(keyframe_id), t=time.time())
            return int(keyframe_id)

        keyframe_id = self._run("append a keyframe", write, write=True)
        kf.id = keyframe_id
        return keyframe_id

    def _check_dim(self, conn: Any, name: str, dim: int, replacing: int = -1) -> None:
        row = conn.execute(
            "SELECT dim FROM dmc_descriptors WHERE map = %s AND name = %s AND keyframe_id != %s LIMIT 1",
            (self.map_name, name, replacing),
        ).fetchone()
        check_dimension(name, dim, None if row is None else row[0])

    def __len__(self) -> int:
        return int(self._fetch("SELECT COUNT(*) FROM dmc_keyframes WHERE map = %s", (self.map_name,), one=True)[0])

    def _pages(self, columns: str, after_id: int, raw: bool = False) -> Iterator[tuple[list, dict]]:
        (last_id,) = self._fetch("SELECT COALESCE(MAX(id), 0) FROM dmc_keyframes WHERE map = %s", (self.map_name,), True)
        after = int(after_id)
        while True:
            def page(conn: Any, after: int = after) -> tuple[list, dict]:
                rows = conn.execute(
                    f"SELECT {columns} FROM dmc_keyframes WHERE map = %s AND id > %s AND id <= %s ORDER BY id LIMIT %s",
                    (self.map_name, after, last_id, _PAGE),
                ).fetchall()
                return rows, (self._descriptors_of(conn, [r[0] for r in rows], raw) if rows else {})

            rows, descriptors = self._run("read", page)
            if not rows:
                return
            yield rows, descriptors
            after = rows[-1][0]

    def _descriptors_of(self, conn: Any, ids: list[int], raw: bool = False) -> dict[int, dict]:
        found: dict[int, dict] = {}
        for kid, name, blob in conn.execute(
            "SELECT keyframe_id, name, vector FROM dmc_descriptors WHERE map = %s AND keyframe_id = ANY(%s)",
            (self.map_name, ids),
        ):
            found.setdefault(kid, {})[name] = bytes(blob) if raw else np.frombuffer(blob, "<f4").astype(np.float32)
        return found

    def iter_keyframes(self, with_images: bool = True, after_id: int = 0) -> Iterator[Keyframe]:
        for rows, descriptors in self._pages(f"{_COLUMNS}{', image' if with_images else ''}", after_id):
            for row in rows:
                image = row[len(ROW_COLUMNS)] if with_images else None
                yield keyframe_from_row(row, image, descriptors.get(row[0], {}), self.location)

    def get_many(self, ids: Iterable[int], with_images: bool = True) -> list[Keyframe]:
        """The keyframes of these ids that exist, id order: what a follower fetches. Without images,
        ``image`` is an empty (0, 0) array (``get`` one when its descriptor has to be computed)."""
        wanted = sorted({int(i) for i in ids})
        columns = f"{_COLUMNS}, image" if with_images else _COLUMNS

        def fetch(conn: Any) -> tuple[list, dict]:
            rows = conn.execute(f"SELECT {columns} FROM dmc_keyframes WHERE map = %s AND id = ANY(%s) "
                                "ORDER BY id", (self.map_name, wanted)).fetchall()  # fmt: skip
            return rows, self._descriptors_of(conn, wanted)

        rows, descriptors = self._run("read", fetch)
        return [keyframe_from_row(row, row[-1] if with_images else None, descriptors.get(row[0], {}), self.location)
                for row in rows]  # fmt: skip

    def keyframe_ids(self) -> np.ndarray:
        rows = self._fetch("SELECT id FROM dmc_keyframes WHERE map = %s ORDER BY id", (self.map_name,))
        return np.array([r[0] for r in rows], np.int64)

    def identity(self) -> tuple[int, int, int | None]:
        """(0, the map's creation in microseconds since the epoch, the first keyframe id)."""
        row = self._fetch(
            "SELECT (EXTRACT(EPOCH FROM created_at) * 1000000)::BIGINT, (SELECT MIN(id) FROM dmc_keyframes "
            "WHERE map = %s) FROM dmc_maps WHERE name = %s", (self.map_name, self.map_name), one=True)
        created, first_id = row if row is not None else (0, None)  # the map was dropped
        return 0, int(created), None if first_id is None else int(first_id)

    def get(self, keyframe_id: int) -> Keyframe:
        found = self.get_many([keyframe_id])
        if not found:
            raise KeyError(f"{self.location}: no keyframe with id {keyframe_id}")
        return found[0]

    def last_keyframe(self) -> Keyframe | None:
        row = self._fetch(f"SELECT {_COLUMNS} FROM dmc_keyframes WHERE map = %s ORDER BY id DESC LIMIT 1",
                          (self.map_name,), one=True)
        return None if row is None else keyframe_from_row(row, None, {}, self.location)

    def iter_stored(self, after_id: int = 0) -> Iterator[StoredKeyframe]:
        for rows, descriptors in self._pages(f"{_COLUMNS}, image", after_id, raw=True):
            for row in rows:
                yield StoredKeyframe(tuple(row[: len(ROW_COLUMNS)]), bytes(row[-1]), descriptors.get(row[0], {}))

    def insert_stored(self, keyframes: Iterable[StoredKeyframe]) -> int:
        batch = list(keyframes)
        psycopg = _psycopg()

        def write(conn: Any) -> int:
            try:
                with conn.transaction(), conn.cursor() as cursor:
                    cursor.executemany(_INSERT, [(self.map_name, *stored.values, stored.image) for stored in batch])
                    vectors = [(self.map_name, stored.id, name, len(blob) // 4, blob)
                               for stored in batch for name, blob in stored.descriptors.items()]  # fmt: skip
                    for name, dim in {(row[2], row[3]) for row in vectors}:
                        self._check_dim(conn, name, dim)
                    cursor.executemany("INSERT INTO dmc_descriptors (map, keyframe_id, name, dim, vector) "
                                       "VALUES (%s, %s, %s, %s, %s)", vectors)  # fmt: skip
                    if batch:  # the sequence moves past every copied id: later appends never take one
                        conn.execute("SELECT setval('dmc_keyframe_ids', GREATEST(%s, (SELECT last_value FROM "
                                     "dmc_keyframe_ids)))", (max(s.id for s in batch),))  # fmt: skip
                    self._notify(conn, event="copied", ids=[s.id for s in batch])
            except psycopg.errors.UniqueViolation as exc:
                raise MapStoreError(f"{self.location}: a keyframe id is taken ({_one_line(exc)})") from exc
            return len(batch)

        return self._run("copy keyframes in", write, write=True)

    def clear(self) -> None:
        def write(conn: Any) -> None:
            with conn.transaction():
                conn.execute("DELETE FROM dmc_keyframes WHERE map = %s", (self.map_name,))
                self._notify(conn, event="clear")

        self._run("clear the map", write, write=True)

    def checkpoint(self) -> None:
        """Nothing to fold: every committed keyframe is in the server's tables already."""
        if not self.writable:
            raise MapStoreError(f"{self.location}: opened read-only, cannot checkpoint")

    def backup_to(self, target: Path, overwrite: bool = False, replace: bool = True) -> None:
        """The map pulled into an SQLite map file (``map pull``), written beside ``target`` and moved into place."""
        from dmc_mapping.core.visual_map import check_copy_target, place_file

        target = Path(target).expanduser()
        check_copy_target(target, (), overwrite, replace)
        partial = target.with_name(target.name + ".partial")
        partial.unlink(missing_ok=True)
        try:
            with VisualMap.open(partial, "create", image_format=self.image_format) as copy:
                copy_map(self, copy)
            place_file(partial, target, replace)
        except (MapStoreError, OSError) as exc:
            partial.unlink(missing_ok=True)
            raise MapStoreError(f"{self.location}: cannot copy to {target} ({exc})") from exc

    # --- descriptors -------------------------------------------------------------------------

    def put_descriptor(self, keyframe_id: int, name: str, vector: np.ndarray) -> None:
        array = _descriptor_vector(vector, name)

        def write(conn: Any) -> None:
            with conn.transaction():
                found = conn.execute("SELECT 1 FROM dmc_keyframes WHERE map = %s AND id = %s",
                                     (self.map_name, int(keyframe_id))).fetchone()  # fmt: skip
                if found is None:
                    raise KeyError(f"{self.location}: no keyframe with id {keyframe_id}")
                self._check_dim(conn, name, array.size, int(keyframe_id))
                conn.execute(
                    "INSERT INTO dmc_descriptors (map, keyframe_id, name, dim, vector) VALUES (%s, %s, %s, %s, %s) "
                    "ON CONFLICT (map, name, keyframe_id) DO UPDATE SET dim = EXCLUDED.dim, vector = EXCLUDED.vector",
                    (self.map_name, int(keyframe_id), name, array.size, array.tobytes()),
                )

        self._run(f"store descriptor {name!r}", write, write=True)

    def descriptors(self, name: str, after_id: int = 0) -> tuple[np.ndarray, np.ndarray]:
        rows = self._fetch("SELECT keyframe_id, dim, vector FROM dmc_descriptors WHERE map = %s AND name = %s "
                           "AND keyframe_id > %s ORDER BY keyframe_id", (self.map_name, name, int(after_id)))
        return descriptor_matrix(rows, name, self.location)

    def descriptor_names(self) -> list[str]:
        rows = self._fetch("SELECT DISTINCT name FROM dmc_descriptors WHERE map = %s ORDER BY name", (self.map_name,))
        return [r[0] for r in rows]

    # --- metadata ----------------------------------------------------------------------------

    def set_metadata(self, key: str, value: object) -> None:
        text = metadata_text(key, value)

        def write(conn: Any) -> None:
            conn.execute(
                "INSERT INTO dmc_metadata (map, key, value) VALUES (%s, %s, %s) "
                "ON CONFLICT (map, key) DO UPDATE SET value = EXCLUDED.value", (self.map_name, str(key), text))  # fmt: skip

        self._run(f"set metadata {key!r}", write, write=True)

    def set_metadata_once(self, key: str, value: object) -> object:
        text = metadata_text(key, value)

        def write(conn: Any) -> str:
            conn.execute("INSERT INTO dmc_metadata (map, key, value) VALUES (%s, %s, %s) ON CONFLICT DO NOTHING",
                         (self.map_name, str(key), text))  # fmt: skip
            return conn.execute("SELECT value FROM dmc_metadata WHERE map = %s AND key = %s",
                                (self.map_name, str(key))).fetchone()[0]  # fmt: skip

        return json.loads(self._run(f"set metadata {key!r}", write, write=True))

    def metadata(self) -> dict[str, object]:
        rows = self._fetch("SELECT key, value FROM dmc_metadata WHERE map = %s ORDER BY key", (self.map_name,))
        return parse_metadata(rows, self.location)

    # --- following -----------------------------------------------------------------------------

    def follow(self) -> MapFollower:
        """A listener for this map's changes on a connection of its own."""
        return MapFollower(self.url)


@dataclass
class MapChanges:
    """What a follower heard: new keyframe ids (with the writer's wall clock at commit, for latency),
    a clear, or ``resync`` (the listener reconnected and may have missed changes: compare
    ``keyframe_ids()`` with what you hold)."""

    ids: list[int] = field(default_factory=list)
    sent_at: list[float] = field(default_factory=list)
    cleared: bool = False
    resync: bool = False

    def __bool__(self) -> bool:
        return bool(self.ids or self.cleared or self.resync)


class MapFollower:
    """``LISTEN`` for one map's commits: ``wait(timeout_s)`` returns what was committed since the last call."""

    def __init__(self, url: StoreUrl) -> None:
        self.url = url
        self.reconnects = 0
        self._conn: Any = None
        self._delays = _backoff_delays()
        self._retry_at = 0.0
        self._listen()

    def _listen(self) -> None:
        self._conn = PostgresMap._connect(self.url, FOLLOWER_APPLICATION_NAME)
        self._conn.execute(f"LISTEN {CHANNEL}")

    def wait(self, timeout_s: float) -> MapChanges:
        """Block until a change arrives or ``timeout_s`` passes, then take every change waiting."""
        psycopg = _psycopg()
        changes = MapChanges()
        if _connection_broken(self._conn):
            if time.monotonic() < self._retry_at:
                time.sleep(min(timeout_s, self._retry_at - time.monotonic()))
                return changes
            try:
                self._listen()
            except MapStoreError:
                self._retry_at = time.monotonic() + next(self._delays)
                return changes
            self.reconnects += 1
            self._delays = _backoff_delays()
            changes.resync = True
            return changes
        try:
            for stop_after, timeout in ((1, timeout_s), (None, 0.0)):
                for notify in self._conn.notifies(timeout=timeout, stop_after=stop_after):
                    self._take(notify.payload, changes)
        except psycopg.Error:
            self._retry_at = 0.0  # the next wait reconnects and says resync: what came meanwhile is found then
        return changes

    def _take(self, payload: str, changes: MapChanges) -> None:
        try:
            change = json.loads(payload)
        except json.JSONDecodeError:
            return
        if change.get("map") != self.url.map_name:
            return
        if "id" in change:
            changes.ids.append(int(change["id"]))
            changes.sent_at.append(float(change.get("t", 0.0)))
        elif change.get("event") == "clear":
            changes.cleared, changes.ids, changes.sent_at = True, [], []
        elif change.get("event") == "copied":
            changes.ids.extend(int(i) for i in change.get("ids", ()))
            changes.sent_at.extend([0.0] * len(change.get("ids", ())))

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
