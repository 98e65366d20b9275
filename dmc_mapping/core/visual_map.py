"""The map store: one SQLite file of keyframes (pose, scene class, scores, encoded image, descriptors).

Durability: the file is in WAL mode and every keyframe is one transaction, committed before
``append`` returns. With ``synchronous=NORMAL`` (the default) a committed keyframe survives the
process being killed (SIGKILL, a crash): the WAL is in the operating system's page cache and
SQLite replays it on the next open. It does not survive a power loss or kernel crash in the
moments after the commit; ``synchronous="FULL"`` adds an fsync per keyframe for that.

Concurrency: one ``VisualMap`` may be shared by one writer thread and reader threads (a lock
serialises them on the connection); other processes may read the file while it is written.
"""

from __future__ import annotations

import json
import math
import numbers
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Literal

import cv2
import numpy as np

SCHEMA_VERSION = 1
#: "DMC1" in ASCII: tells a map from any other SQLite file
APPLICATION_ID = 0x444D4331
#: metadata key the mapper stores the odometry/world frame of the keyframe poses under
METADATA_POSE_FRAME = "pose_frame_id"
#: the values of a ``/visual_map/keyframe_info`` status, in this order
KEYFRAME_INFO_KEYS = (
    "id", "scene_class", "score", "memorability", "reason", "distance_since_last", "x", "y", "z",
    "qx", "qy", "qz", "qw", "path_position",
)

IMAGE_FORMATS: tuple[str, ...] = ("png", "jpeg", "zstd")
OpenMode = Literal["read", "append", "create"]

#: zlib level of PNG keyframes; with the "up" filter and RLE strategy (see ``encode_image``) this was
#: the fastest and smallest lossless PNG setting for 640x480 camera frames (``dmc-mapping bench mapper``)
PNG_COMPRESSION_LEVEL = 1
JPEG_QUALITY = 95
ZSTD_LEVEL = 1
_PAGE = 64  # keyframes fetched per query while iterating

_SCHEMA = f"""
CREATE TABLE keyframes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stamp_ns INTEGER NOT NULL,
    frame_id TEXT NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL, qw REAL NOT NULL,
    scene_class TEXT NOT NULL,
    score REAL,
    memorability REAL,
    reason TEXT NOT NULL,
    distance_since_last REAL,
    path_position REAL,
    image_format TEXT NOT NULL,
    image_height INTEGER NOT NULL,
    image_width INTEGER NOT NULL,
    image_channels INTEGER NOT NULL,
    image_dtype TEXT NOT NULL,
    image BLOB NOT NULL
);
CREATE INDEX keyframes_stamp ON keyframes (stamp_ns);
CREATE TABLE descriptors (
    keyframe_id INTEGER NOT NULL REFERENCES keyframes (id) ON DELETE CASCADE,
    name TEXT NOT NULL,
    dim INTEGER NOT NULL,
    vector BLOB NOT NULL,
    PRIMARY KEY (name, keyframe_id)
) WITHOUT ROWID;
CREATE TABLE metadata (key TEXT PRIMARY KEY, value TEXT NOT NULL) WITHOUT ROWID;
PRAGMA application_id = {APPLICATION_ID};
PRAGMA user_version = {SCHEMA_VERSION};
"""
_TABLES = {"keyframes", "descriptors", "metadata"}
_COLUMNS = (
    "id, stamp_ns, frame_id, x, y, z, qx, qy, qz, qw, scene_class, score, memorability, reason, "
    "distance_since_last, path_position, image_format, image_height, image_width, image_channels, image_dtype"
)

_INSERT_KEYFRAME = (
    f"INSERT INTO keyframes ({_COLUMNS.removeprefix('id, ')}, image) VALUES ({', '.join('?' * 21)})"
)


class MapStoreError(RuntimeError):
    """The map file cannot be opened, read or written; the message names the file."""


class MapBusyError(MapStoreError):
    """Another connection held the file's lock for longer than the busy timeout; nothing was written."""


#: seconds a write waits for another connection's lock before it gives up (MapBusyError)
DEFAULT_BUSY_TIMEOUT_S = 10.0


@dataclass
class Keyframe:
    stamp_ns: int
    frame_id: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # x, y, z, w
    scene_class: str
    score: float  # scene score (nan if none)
    memorability: float  # (nan if none)
    reason: str
    distance_since_last: float
    path_position: float
    image: np.ndarray  # HxWx3 uint8 RGB or HxW mono (uint8, or uint16 for png/zstd); (0, 0) when not loaded
    descriptors: dict[str, np.ndarray] = field(default_factory=dict)
    id: int | None = None  # assigned by the store


def keyframe_info(kf: Keyframe) -> dict[str, object]:
    """The ``/visual_map/keyframe_info`` values of a keyframe, shared by the mapper and the exporter."""
    values = (kf.id, kf.scene_class, kf.score, kf.memorability, kf.reason, kf.distance_since_last,
              *kf.position, *kf.orientation, kf.path_position)
    return dict(zip(KEYFRAME_INFO_KEYS, values, strict=True))


# --- images ------------------------------------------------------------------------------------


def _zstd():
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        try:
            from backports import zstd  # installed with rosbags
        except ImportError as exc:
            raise MapStoreError("image format 'zstd' needs Python >= 3.14 or the backports.zstd package") from exc
    return zstd


def _image_layout(image: np.ndarray, image_format: str) -> tuple[np.ndarray, int]:
    """The image as HxW or HxWx3 and its channel count; ValueError for anything the store cannot keep."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"keyframe image must be a numpy array, not {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"keyframe image must be HxW or HxWx3, got shape {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"keyframe image is empty (shape {image.shape})")
    if image.dtype == np.uint16 and image.ndim == 2 and image_format in ("png", "zstd"):
        return image, 1
    if image.dtype != np.uint8:
        raise ValueError(
            f"keyframe image must be uint8 (or uint16 mono for png/zstd), got {image.dtype} shape {image.shape}"
        )
    return image, 1 if image.ndim == 2 else 3


def encode_image(image: np.ndarray, image_format: str) -> tuple[bytes, int, int, int, str]:
    """Encoded bytes and the (height, width, channels, dtype) needed to check the decode."""
    image, channels = _image_layout(image, image_format)
    height, width = image.shape[:2]
    if image_format == "zstd":
        # PNG's "up" filter (each row minus the one above, wrapping) then zstd: PNG-sized, much faster.
        rows = np.array(image, copy=True, order="C")
        rows[1:] -= image[:-1]
        data = _zstd().compress(rows.astype(rows.dtype.newbyteorder("<"), copy=False).tobytes(), ZSTD_LEVEL)
        return data, height, width, channels, image.dtype.name

    pixels = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if channels == 3 else image
    if image_format == "png":
        params = [
            cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION_LEVEL,
            cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP,
            cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
        ]
        ok, buffer = cv2.imencode(".png", pixels, params)
    elif image_format == "jpeg":
        ok, buffer = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    else:
        raise ValueError(f"image_format: {image_format!r} is not one of {', '.join(IMAGE_FORMATS)}")
    if not ok:
        raise ValueError(f"could not encode a {image.shape} {image.dtype} image as {image_format}")
    return buffer.tobytes(), height, width, channels, image.dtype.name


def decode_image(data: bytes, image_format: str, height: int, width: int, channels: int, dtype: str) -> np.ndarray:
    """Decoded pixels (RGB or mono); ValueError when the bytes do not decode to the recorded layout."""
    shape = (height, width) if channels == 1 else (height, width, channels)
    if image_format == "zstd":
        try:
            raw = _zstd().decompress(data)
            rows = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)
        except (ValueError, TypeError, _zstd().ZstdError) as exc:
            raise ValueError(f"corrupt zstd image ({exc})") from exc
        return np.cumsum(rows, axis=0, dtype=np.dtype(dtype))  # undo the "up" filter (wrapping sum)

    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if decoded is None:
        raise ValueError(f"corrupt {image_format} image")
    if channels == 3 and decoded.ndim == 3:
        decoded = cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)
    if decoded.shape != shape or decoded.dtype.name != dtype:
        raise ValueError(f"{image_format} image decodes to {decoded.shape} {decoded.dtype}, expected {shape} {dtype}")
    return decoded


# --- rows --------------------------------------------------------------------------------------


def _is_busy(error: sqlite3.OperationalError) -> bool:
    code = getattr(error, "sqlite_errorcode", None)
    if code is not None:
        return code & 0xFF in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED)
    return "locked" in str(error) or "busy" in str(error)


def _to_db_float(value: float, name: str) -> float | None:
    """SQLite has no NaN: a missing score is NULL."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"keyframe {name} must be a number, got {value!r}")
    number = float(value)
    if math.isinf(number):
        raise ValueError(f"keyframe {name} must not be infinite")
    return None if math.isnan(number) else number


def _from_db_float(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _finite_tuple(values: Sequence[float], length: int, name: str) -> tuple[float, ...]:
    try:
        numbers_ = tuple(float(v) for v in values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"keyframe {name} must be {length} numbers, got {values!r}") from exc
    if len(numbers_) != length or not all(math.isfinite(v) for v in numbers_):
        raise ValueError(f"keyframe {name} must be {length} finite numbers, got {values!r}")
    return numbers_


def _descriptor_vector(vector: np.ndarray, name: str) -> np.ndarray:
    if not isinstance(name, str) or not name:
        raise ValueError(f"descriptor name must be a non-empty string, got {name!r}")
    array = np.asarray(vector, dtype=np.float32)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"descriptor {name!r} must be a non-empty 1-D vector, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"descriptor {name!r} has non-finite values")
    return array.astype("<f4", copy=False)


def _keyframe_row(kf: Keyframe, image_format: str) -> tuple:
    if isinstance(kf.stamp_ns, bool) or not isinstance(kf.stamp_ns, numbers.Integral):
        raise ValueError(f"keyframe stamp_ns must be an integer, got {kf.stamp_ns!r}")
    if not 0 <= int(kf.stamp_ns) < 2**63:
        raise ValueError(f"keyframe stamp_ns {kf.stamp_ns} is out of range")
    for name in ("frame_id", "scene_class", "reason"):
        if not isinstance(getattr(kf, name), str):
            raise ValueError(f"keyframe {name} must be a string, got {getattr(kf, name)!r}")
    position = _finite_tuple(kf.position, 3, "position")
    orientation = _finite_tuple(kf.orientation, 4, "orientation")
    scalars = [
        _to_db_float(getattr(kf, name), name) for name in ("score", "memorability", "distance_since_last", "path_position")
    ]
    data, height, width, channels, dtype = encode_image(kf.image, image_format)
    return (
        int(kf.stamp_ns), kf.frame_id, *position, *orientation, kf.scene_class, scalars[0], scalars[1], kf.reason,
        scalars[2], scalars[3], image_format, height, width, channels, dtype, sqlite3.Binary(data),
    )


class VisualMap:
    """A map store file. Use ``VisualMap.open(path, mode)``; close it (or use ``with``)."""

    def __init__(self, connection: sqlite3.Connection, path: Path, writable: bool, image_format: str) -> None:
        self._conn: sqlite3.Connection | None = connection
        self._lock = threading.RLock()
        self.path = path
        self.writable = writable
        self.image_format = image_format

    # --- opening -----------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        path: str | Path,
        mode: OpenMode = "read",
        image_format: str = "png",
        synchronous: Literal["NORMAL", "FULL"] = "NORMAL",
        busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
    ) -> VisualMap:
        """Open a map: "read" an existing one, "append" to one (created if missing), or "create" a new one
        ("create" refuses a map that already holds keyframes). A write waits ``busy_timeout_s`` for
        another connection's lock, then raises MapBusyError."""
        if mode not in ("read", "append", "create"):
            raise ValueError(f"mode: {mode!r} is not one of read, append, create")
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format: {image_format!r} is not one of {', '.join(IMAGE_FORMATS)}")
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous: {synchronous!r} is not NORMAL or FULL")
        path = Path(path).expanduser()
        if path.is_dir():
            raise MapStoreError(f"{path}: is a directory, not a map file")
        exists = path.is_file() and path.stat().st_size > 0
        if mode == "read" and not exists:
            raise MapStoreError(f"{path}: no such map" if not path.exists() else f"{path}: empty file, not a map")
        try:
            if not exists:
                path.parent.mkdir(parents=True, exist_ok=True)
            conn = cls._connect(path, writable=mode != "read", busy_timeout_s=busy_timeout_s)
        except (OSError, sqlite3.Error) as exc:
            raise MapStoreError(f"{path}: cannot open ({exc})") from exc
        try:
            if exists:
                cls._check_schema(conn, path)
            if mode != "read":
                conn.execute("PRAGMA journal_mode = WAL")
                conn.execute(f"PRAGMA synchronous = {synchronous}")
                if not exists:
                    conn.executescript(_SCHEMA)
            if mode == "create":
                (count,) = conn.execute("SELECT COUNT(*) FROM keyframes").fetchone()
                if count:
                    raise MapStoreError(
                        f"{path}: already holds {count} keyframes; refusing to overwrite it "
                        "(open it in append mode or choose another path)"
                    )
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise MapStoreError(f"{path}: not a readable map ({exc})") from exc
        except MapStoreError:
            conn.close()
            raise
        return cls(conn, path, writable=mode != "read", image_format=image_format)

    @staticmethod
    def _connect(path: Path, writable: bool, busy_timeout_s: float) -> sqlite3.Connection:
        # Autocommit mode: transactions are explicit, one per keyframe.
        kwargs = {"check_same_thread": False, "isolation_level": None, "timeout": float(busy_timeout_s)}
        if writable:
            conn = sqlite3.connect(path, **kwargs)
        else:
            # Read-write handle kept query-only: it can replay the WAL a killed writer left behind,
            # which a read-only handle cannot always do. Falls back to read-only on a read-only file.
            try:
                conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=rw", uri=True, **kwargs)
            except sqlite3.OperationalError:
                conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, **kwargs)
            conn.execute("PRAGMA query_only = ON")
        conn.execute("PRAGMA foreign_keys = ON")
        return conn

    @staticmethod
    def _check_schema(conn: sqlite3.Connection, path: Path) -> None:
        (application_id,) = conn.execute("PRAGMA application_id").fetchone()
        (version,) = conn.execute("PRAGMA user_version").fetchone()
        tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if application_id != APPLICATION_ID or not tables >= _TABLES:
            raise MapStoreError(f"{path}: an SQLite file, but not a dmc_mapping map")
        if version != SCHEMA_VERSION:
            raise MapStoreError(f"{path}: map schema version {version}, this dmc_mapping reads version {SCHEMA_VERSION}")

    # --- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> VisualMap:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise MapStoreError(f"{self.path}: map is closed")
        return self._conn

    @contextmanager
    def _transaction(self, action: str) -> Iterator[sqlite3.Connection]:
        """One write transaction under the lock; any SQLite failure is a MapStoreError naming the file."""
        with self._lock:
            conn = self._connection()
            if not self.writable:
                raise MapStoreError(f"{self.path}: opened read-only, cannot {action}")
            try:
                conn.execute("BEGIN IMMEDIATE")
                yield conn
                conn.execute("COMMIT")
            except BaseException as exc:
                if conn.in_transaction:
                    with suppress(sqlite3.Error):
                        conn.execute("ROLLBACK")
                if isinstance(exc, sqlite3.OperationalError) and _is_busy(exc):
                    raise MapBusyError(f"{self.path}: cannot {action}: another process holds the lock ({exc})") from exc
                if isinstance(exc, sqlite3.Error):
                    raise MapStoreError(f"{self.path}: cannot {action} ({exc})") from exc
                raise

    @contextmanager
    def _reading(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            conn = self._connection()
            try:
                yield conn
            except sqlite3.Error as exc:
                raise MapStoreError(f"{self.path}: cannot read ({exc})") from exc

    # --- keyframes ---------------------------------------------------------------------------

    def append(self, kf: Keyframe) -> int:
        """Store one keyframe (and its descriptors) in one transaction; durable when this returns.

        Sets ``kf.id`` and returns it. Raises ValueError for a keyframe the store cannot hold and
        MapStoreError when the file cannot be written.
        """
        row = _keyframe_row(kf, self.image_format)  # encoding happens outside the lock
        vectors = [(name, _descriptor_vector(v, name)) for name, v in kf.descriptors.items()]
        with self._transaction("append a keyframe") as conn:
            cursor = conn.execute(_INSERT_KEYFRAME, row)
            keyframe_id = int(cursor.lastrowid)
            for name, vector in vectors:
                self._check_dim(conn, name, vector.size)
                conn.execute(
                    "INSERT INTO descriptors (keyframe_id, name, dim, vector) VALUES (?, ?, ?, ?)",
                    (keyframe_id, name, vector.size, vector.tobytes()),
                )
        kf.id = keyframe_id
        return keyframe_id

    def __len__(self) -> int:
        with self._reading() as conn:
            return int(conn.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0])

    def __iter__(self) -> Iterator[Keyframe]:
        return self.iter_keyframes()

    def iter_keyframes(self, with_images: bool = True) -> Iterator[Keyframe]:
        """Keyframes present when iteration starts, in id order, fetched a page at a time so writers
        are never blocked for long. Without images, ``image`` is an empty (0, 0) array."""
        with self._reading() as conn:
            (last_id,) = conn.execute("SELECT COALESCE(MAX(id), 0) FROM keyframes").fetchone()
        after = 0
        while True:
            with self._reading() as conn:
                rows = conn.execute(
                    f"SELECT {_COLUMNS}{', image' if with_images else ''} FROM keyframes "
                    "WHERE id > ? AND id <= ? ORDER BY id LIMIT ?",
                    (after, last_id, _PAGE),
                ).fetchall()
                if not rows:
                    return
                descriptors = self._descriptors_between(conn, rows[0][0], rows[-1][0])
            for row in rows:
                yield self._keyframe(row, with_images, descriptors.get(row[0], {}))
            after = rows[-1][0]

    def get(self, keyframe_id: int) -> Keyframe:
        """One keyframe with its image; KeyError when there is none with that id."""
        with self._reading() as conn:
            row = conn.execute(f"SELECT {_COLUMNS}, image FROM keyframes WHERE id = ?", (int(keyframe_id),)).fetchone()
            if row is None:
                raise KeyError(f"{self.path}: no keyframe with id {keyframe_id}")
            descriptors = self._descriptors_between(conn, row[0], row[0])
        return self._keyframe(row, True, descriptors.get(row[0], {}))

    def last_keyframe(self) -> Keyframe | None:
        """The most recent keyframe (without image): where an appended map left off."""
        with self._reading() as conn:
            row = conn.execute(f"SELECT {_COLUMNS} FROM keyframes ORDER BY id DESC LIMIT 1").fetchone()
        return None if row is None else self._keyframe(row, False, {})

    def _keyframe(self, row: tuple, with_image: bool, descriptors: dict[str, np.ndarray]) -> Keyframe:
        (kid, stamp, frame_id, x, y, z, qx, qy, qz, qw, scene_class, score, mem, reason, dist, path_position,
         image_format, height, width, channels, dtype) = row[:21]
        image = np.empty((0, 0), np.uint8)
        if with_image:
            try:
                image = decode_image(bytes(row[21]), image_format, height, width, channels, dtype)
            except (ValueError, TypeError) as exc:
                raise MapStoreError(f"{self.path}: keyframe {kid}: {exc}") from exc
        return Keyframe(
            stamp_ns=int(stamp), frame_id=frame_id, position=(x, y, z), orientation=(qx, qy, qz, qw),
            scene_class=scene_class, score=_from_db_float(score), memorability=_from_db_float(mem), reason=reason,
            distance_since_last=_from_db_float(dist), path_position=_from_db_float(path_position), image=image,
            descriptors=descriptors, id=int(kid),
        )

    def clear(self) -> None:
        """Remove every keyframe and descriptor (the mapper's ~/reset); metadata stays. Ids are not reused."""
        with self._transaction("clear the map") as conn:
            conn.execute("DELETE FROM descriptors")
            conn.execute("DELETE FROM keyframes")

    def checkpoint(self) -> None:
        """Fold the WAL into the main file (the mapper's ~/save_map): a plain file copy is then complete."""
        with self._lock:
            if not self.writable:
                raise MapStoreError(f"{self.path}: opened read-only, cannot checkpoint")
            try:
                self._connection().execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
            except sqlite3.Error as exc:
                raise MapStoreError(f"{self.path}: cannot checkpoint ({exc})") from exc

    def backup_to(self, target: Path) -> None:
        """A consistent copy of the whole map at ``target`` (SQLite's online backup: writers may go on)."""
        target = Path(target)
        if target.resolve() == self.path.resolve():
            raise MapStoreError(f"{target}: cannot back a map up onto itself")
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(target.name + ".partial")
        with self._lock:
            try:
                copy = sqlite3.connect(partial)
                try:
                    self._connection().backup(copy)
                finally:
                    copy.close()
                partial.replace(target)
            except sqlite3.Error as exc:
                partial.unlink(missing_ok=True)
                raise MapStoreError(f"{self.path}: cannot back up to {target} ({exc})") from exc

    # --- descriptors -------------------------------------------------------------------------

    def put_descriptor(self, keyframe_id: int, name: str, vector: np.ndarray) -> None:
        """Store (or replace) one keyframe's descriptor; every vector of a name has the same length."""
        array = _descriptor_vector(vector, name)
        with self._transaction(f"store descriptor {name!r}") as conn:
            if conn.execute("SELECT 1 FROM keyframes WHERE id = ?", (int(keyframe_id),)).fetchone() is None:
                raise KeyError(f"{self.path}: no keyframe with id {keyframe_id}")
            self._check_dim(conn, name, array.size, replacing=int(keyframe_id))
            conn.execute(
                "INSERT OR REPLACE INTO descriptors (keyframe_id, name, dim, vector) VALUES (?, ?, ?, ?)",
                (int(keyframe_id), name, array.size, array.tobytes()),
            )

    def descriptors(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(ids int64 [N], matrix float32 [N, D]) of every keyframe that has descriptor ``name``, id order."""
        with self._reading() as conn:
            rows = conn.execute(
                "SELECT keyframe_id, dim, vector FROM descriptors WHERE name = ? ORDER BY keyframe_id", (name,)
            ).fetchall()
        if not rows:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        dim = rows[0][1]
        matrix = np.empty((len(rows), dim), np.float32)
        for i, (kid, row_dim, blob) in enumerate(rows):
            if row_dim != dim or len(blob) != 4 * dim:
                raise MapStoreError(f"{self.path}: descriptor {name!r} of keyframe {kid} is corrupt")
            matrix[i] = np.frombuffer(blob, "<f4")
        return np.array([r[0] for r in rows], np.int64), matrix

    def descriptor_names(self) -> list[str]:
        with self._reading() as conn:
            return [row[0] for row in conn.execute("SELECT DISTINCT name FROM descriptors ORDER BY name")]

    def _check_dim(self, conn: sqlite3.Connection, name: str, dim: int, replacing: int | None = None) -> None:
        row = conn.execute(
            "SELECT dim FROM descriptors WHERE name = ? AND keyframe_id != ? LIMIT 1", (name, replacing or -1)
        ).fetchone()
        if row is not None and row[0] != dim:
            raise ValueError(f"descriptor {name!r} has length {row[0]} in this map, got {dim}")

    def _descriptors_between(self, conn: sqlite3.Connection, first: int, last: int) -> dict[int, dict[str, np.ndarray]]:
        found: dict[int, dict[str, np.ndarray]] = {}
        for kid, name, blob in conn.execute(
            "SELECT keyframe_id, name, vector FROM descriptors WHERE keyframe_id BETWEEN ? AND ?", (first, last)
        ):
            found.setdefault(kid, {})[name] = np.frombuffer(blob, "<f4").astype(np.float32)
        return found

    # --- metadata ----------------------------------------------------------------------------

    def set_metadata(self, key: str, value: object) -> None:
        """Store a JSON-serialisable value (the parameters and class list the map was built with)."""
        try:
            text = json.dumps(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"metadata {key!r}: value is not JSON-serialisable ({exc})") from exc
        with self._transaction(f"set metadata {key!r}") as conn:
            conn.execute("INSERT OR REPLACE INTO metadata (key, value) VALUES (?, ?)", (str(key), text))

    def metadata(self) -> dict[str, object]:
        with self._reading() as conn:
            rows = conn.execute("SELECT key, value FROM metadata ORDER BY key").fetchall()
        try:
            return {key: json.loads(text) for key, text in rows}
        except json.JSONDecodeError as exc:
            raise MapStoreError(f"{self.path}: corrupt metadata ({exc})") from exc
