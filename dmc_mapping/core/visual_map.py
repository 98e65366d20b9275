"""The map store: keyframes (pose, scene class, scores, encoded image, descriptors), kept in one SQLite
file (``VisualMap``, the embedded default) or on a PostgreSQL server that a fleet shares
(``core.postgres_map.PostgresMap``). Both implement ``MapStore``; ``open_map`` picks one from the
location (a file path, or a ``postgresql://`` URL).

Durability: the file is in WAL mode and every keyframe is one transaction, committed before
``append`` returns. With ``synchronous=NORMAL`` (the default) a committed keyframe survives the
process being killed (SIGKILL, a crash): the WAL is in the operating system's page cache and
SQLite replays it on the next open. It does not survive a power loss or kernel crash in the
moments after the commit; ``synchronous="FULL"`` adds an fsync per keyframe for that.

Concurrency: one ``VisualMap`` may be shared by one writer thread and reader threads (a lock
serialises them on the connection); other processes may read the file while it is written. One
mapper per file: a store opened with ``writer_lock`` holds an advisory lock (``<map>.lock``
beside it), and a second one is refused with the reason.

Identity: a writable store remembers which file it opened (device and inode of the map and its
write-ahead log). A map deleted, replaced or moved underneath it makes every later write fail
with ``MapFileChangedError``, checked before and after each commit, so nothing is acknowledged
that is not in the file at ``path`` (what was committed to the vanished file stays readable
through the open handle: ``backup_to`` rescues it).
"""

from __future__ import annotations

import fcntl
import json
import math
import numbers
import os
import sqlite3
import stat
import threading
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Literal

import cv2
import numpy as np

from dmc_mapping.core.image_decoding import check_decodable

#: version 2: keyframes record their robot (namespace) and mapping session; version 1 maps are
#: migrated when opened for writing, and read as they are (robot and session empty)
SCHEMA_VERSION = 2
#: "DMC1" in ASCII: tells a map from any other SQLite file
APPLICATION_ID = 0x444D4331
#: metadata key the mapper stores the odometry/world frame of the keyframe poses under
METADATA_POSE_FRAME = "pose_frame_id"
#: the URL schemes of a map store server (``core.postgres_map``)
STORE_URL_SCHEMES = ("postgresql://", "postgres://")
#: the first 16 bytes of every SQLite file
SQLITE_MAGIC = b"SQLite format 3\x00"
_APPLICATION_ID_OFFSET = 68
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
    robot TEXT NOT NULL DEFAULT '',
    session TEXT NOT NULL DEFAULT '',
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
#: schema steps: MIGRATIONS[v] takes a map of version v to v + 1, in the transaction that records it
MIGRATIONS: dict[int, str] = {
    1: "ALTER TABLE keyframes ADD COLUMN robot TEXT NOT NULL DEFAULT '';"
       "ALTER TABLE keyframes ADD COLUMN session TEXT NOT NULL DEFAULT '';",
}
_TABLES = {"keyframes", "descriptors", "metadata"}
#: every column of a keyframe row but the image, in the order of ``StoredKeyframe.values``
ROW_COLUMNS = (
    "id", "stamp_ns", "frame_id", "x", "y", "z", "qx", "qy", "qz", "qw", "robot", "session", "scene_class", "score",
    "memorability", "reason", "distance_since_last", "path_position", "image_format", "image_height",
    "image_width", "image_channels", "image_dtype",
)
_COLUMNS = ", ".join(ROW_COLUMNS)
#: how a version 1 map (no robot, no session) is read without migrating it
_COLUMNS_V1 = _COLUMNS.replace("robot, session", "'' AS robot, '' AS session")

_INSERT_KEYFRAME = (
    f"INSERT INTO keyframes ({_COLUMNS.removeprefix('id, ')}, image) VALUES ({', '.join('?' * (len(ROW_COLUMNS)))})"
)
_INSERT_STORED = f"INSERT INTO keyframes ({_COLUMNS}, image) VALUES ({', '.join('?' * (len(ROW_COLUMNS) + 1))})"


class MapStoreError(RuntimeError):
    """The map file cannot be opened, read or written; the message names the file."""


class MapBusyError(MapStoreError):
    """Another connection held the file's lock for longer than the busy timeout; nothing was written."""


class MapUnavailableError(MapBusyError):
    """The store's server could not be reached within the write's time (reconnects included); nothing
    was acknowledged, and the next write tries again."""


class MapFileChangedError(MapStoreError):
    """The map file was deleted, replaced or moved while the store had it open: nothing more is
    written (see the module docstring for what was committed and how to recover)."""


class MapLockedError(MapStoreError):
    """Another process holds the map's writer lock (a second mapper on the same map)."""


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
    robot: str = ""  # the namespace of the mapper that took it ("" in a single-robot map)
    session: str = ""  # the mapping run that took it (one per mapper start)


@dataclass(frozen=True)
class StoredKeyframe:
    """A keyframe exactly as a store keeps it (``values`` in ``ROW_COLUMNS`` order, the encoded image,
    the descriptors' little-endian float32 bytes): what moves between stores bit for bit."""

    values: tuple
    image: bytes
    descriptors: dict[str, bytes] = field(default_factory=dict)

    @property
    def id(self) -> int:
        return int(self.values[0])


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
        try:  # never more than the recorded layout holds: a small frame can expand to gigabytes
            raw = _zstd().ZstdDecompressor().decompress(data, max_length=int(np.prod(shape)) * np.dtype(dtype).itemsize)
            rows = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)
        except (ValueError, TypeError, _zstd().ZstdError) as exc:
            raise ValueError(f"corrupt zstd image ({exc})") from exc
        return np.cumsum(rows, axis=0, dtype=np.dtype(dtype))  # undo the "up" filter (wrapping sum)

    # the header must claim no more than the recorded layout, and cost no more than the readers allow
    check_decodable(np.frombuffer(data, np.uint8), max(height * width, 1))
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
    for name in ("frame_id", "scene_class", "reason", "robot", "session"):
        if not isinstance(getattr(kf, name), str):
            raise ValueError(f"keyframe {name} must be a string, got {getattr(kf, name)!r}")
    position = _finite_tuple(kf.position, 3, "position")
    orientation = _finite_tuple(kf.orientation, 4, "orientation")
    scalars = [
        _to_db_float(getattr(kf, name), name) for name in ("score", "memorability", "distance_since_last", "path_position")
    ]
    data, height, width, channels, dtype = encode_image(kf.image, image_format)
    return (
        int(kf.stamp_ns), kf.frame_id, *position, *orientation, kf.robot, kf.session, kf.scene_class, scalars[0],
        scalars[1], kf.reason, scalars[2], scalars[3], image_format, height, width, channels, dtype, data,
    )


def keyframe_from_row(row: Sequence, image: bytes | None, descriptors: dict[str, np.ndarray], where: str) -> Keyframe:
    """A ``Keyframe`` of a stored row (``ROW_COLUMNS`` order); ``image`` None leaves the image unloaded.
    ``where`` names the store in the error of an image that does not decode."""
    (kid, stamp, frame_id, x, y, z, qx, qy, qz, qw, robot, session, scene_class, score, mem, reason, dist,
     path_position, image_format, height, width, channels, dtype) = row[: len(ROW_COLUMNS)]
    pixels = np.empty((0, 0), np.uint8)
    if image is not None:
        try:
            pixels = decode_image(bytes(image), image_format, height, width, channels, dtype)
        except (ValueError, TypeError) as exc:
            raise MapStoreError(f"{where}: keyframe {kid}: {exc}") from exc
    return Keyframe(
        stamp_ns=int(stamp), frame_id=frame_id, position=(x, y, z), orientation=(qx, qy, qz, qw),
        scene_class=scene_class, score=_from_db_float(score), memorability=_from_db_float(mem), reason=reason,
        distance_since_last=_from_db_float(dist), path_position=_from_db_float(path_position), image=pixels,
        descriptors=descriptors, id=int(kid), robot=robot, session=session,
    )


def check_dimension(name: str, dim: int, existing: int | None) -> None:
    """Every descriptor of one name has one length in a map."""
    if existing is not None and existing != dim:
        raise ValueError(f"descriptor {name!r} has length {existing} in this map, got {dim}")


def is_store_url(location: str | Path) -> bool:
    """A map store server's URL (``postgresql://...``) rather than a file path."""
    return isinstance(location, str) and location.startswith(STORE_URL_SCHEMES)


def map_location(text: str) -> str | Path:
    """A command line's map argument: a store URL as it is (``Path`` would fold its ``//``), else a path."""
    return text if is_store_url(text) else Path(text).expanduser()


# --- the interface -----------------------------------------------------------------------------


class MapStore(ABC):
    """What every map store guarantees: ``append`` returns only once its keyframe is committed (a
    crash or a lost connection afterwards loses nothing it returned); ids are unique in the map
    and never reused; reading never blocks a writer for longer than one page of keyframes."""

    #: where the store is, for messages (a file path, or a URL without its password)
    location: str
    writable: bool
    image_format: str
    schema_version: int

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> MapStore:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    @abstractmethod
    def append(self, kf: Keyframe) -> int:
        """Store one keyframe and its descriptors in one transaction; durable when this returns.
        Sets ``kf.id`` and returns it. ValueError for a keyframe the store cannot hold,
        MapStoreError (MapBusyError: try again later) when it cannot be written."""

    @abstractmethod
    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Keyframe]:
        return self.iter_keyframes()

    @abstractmethod
    def iter_keyframes(self, with_images: bool = True, after_id: int = 0) -> Iterator[Keyframe]:
        """Keyframes with ids above ``after_id`` present when iteration starts, in id order, a page at
        a time. Without images, ``image`` is an empty (0, 0) array."""

    @abstractmethod
    def identity(self) -> tuple[int, int, int | None]:
        """What changes when the map a follower reads is no longer the one it indexed: which map is at
        the location (a file's device and inode; a server map's creation) and the first keyframe id
        (``clear`` removes every keyframe and ids are never reused). OSError when a file is gone."""

    @abstractmethod
    def keyframe_ids(self) -> np.ndarray:
        """Every keyframe id (int64, ascending): what a follower compares with what it holds."""

    @abstractmethod
    def get(self, keyframe_id: int) -> Keyframe:
        """One keyframe with its image; KeyError when there is none with that id."""

    @abstractmethod
    def last_keyframe(self) -> Keyframe | None:
        """The most recent keyframe (without image)."""

    @abstractmethod
    def clear(self) -> None:
        """Remove every keyframe and descriptor; metadata stays. Ids are not reused."""

    @abstractmethod
    def checkpoint(self) -> None:
        """Make the committed keyframes complete in the store's own files (nothing to do on a server)."""

    @abstractmethod
    def backup_to(self, target: Path, overwrite: bool = False, replace: bool = True) -> None:
        """A consistent copy of the whole map as an SQLite map file at ``target`` (``check_copy_target``
        says which targets are refused); ``replace`` False refuses any existing target."""

    @abstractmethod
    def put_descriptor(self, keyframe_id: int, name: str, vector: np.ndarray) -> None: ...

    @abstractmethod
    def descriptors(self, name: str, after_id: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(ids int64 [N], matrix float32 [N, D]) of every keyframe (with an id above ``after_id``)
        that has descriptor ``name``, id order."""

    @abstractmethod
    def descriptor_names(self) -> list[str]: ...

    @abstractmethod
    def set_metadata(self, key: str, value: object) -> None: ...

    @abstractmethod
    def set_metadata_once(self, key: str, value: object) -> object:
        """Store ``value`` unless ``key`` has one already; the value that holds (the first writer's)."""

    @abstractmethod
    def metadata(self) -> dict[str, object]: ...

    @abstractmethod
    def iter_stored(self, after_id: int = 0) -> Iterator[StoredKeyframe]:
        """Every keyframe as stored (encoded image, raw descriptors), id order: for copying a map."""

    @abstractmethod
    def insert_stored(self, keyframes: Iterable[StoredKeyframe]) -> int:
        """Add keyframes exactly as stored, ids kept, in one transaction; MapStoreError if an id is taken."""

    def counters(self) -> dict[str, int]:
        """Health counters of the store (a server store's reconnects); none for a file."""
        return {}

    def identity_changed(self) -> bool:
        """Whether the store under ``location`` is no longer the one opened (a file deleted or replaced)."""
        return False


class VisualMap(MapStore):
    """A map store file. Use ``VisualMap.open(path, mode)`` (or ``open_map``); close it (or use ``with``)."""

    def __init__(self, connection: sqlite3.Connection, path: Path, writable: bool, image_format: str,
                 version: int = SCHEMA_VERSION, lock_fd: int | None = None) -> None:  # fmt: skip
        self._conn: sqlite3.Connection | None = connection
        self._lock = threading.RLock()
        self.path = path
        self.location = str(path)
        self.writable = writable
        self.image_format = image_format
        self.schema_version = version
        self._columns = _COLUMNS if version >= 2 else _COLUMNS_V1
        self._lock_fd = lock_fd
        self._identity = _file_identities(path) if writable else None

    # --- opening -----------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        path: str | Path,
        mode: OpenMode = "read",
        image_format: str = "png",
        synchronous: Literal["NORMAL", "FULL"] = "NORMAL",
        busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
        writer_lock: bool = False,
    ) -> VisualMap:
        """Open a map: "read" an existing one, "append" to one (created if missing), or "create" a new one
        ("create" refuses a map that already holds keyframes). A write waits ``busy_timeout_s`` for
        another connection's lock, then raises MapBusyError. ``writer_lock``: be the map's one
        mapper (MapLockedError while another process is)."""
        _check_open_arguments(mode, image_format)
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous: {synchronous!r} is not NORMAL or FULL")
        path = Path(path).expanduser()
        if path.is_dir():
            raise MapStoreError(f"{path}: is a directory, not a map file")
        if path.exists() and not path.is_file():
            raise MapStoreError(f"{path}: not a regular file (a device or a pipe), not a map file")
        exists = path.is_file() and path.stat().st_size > 0
        if mode == "read" and not exists:
            raise MapStoreError(f"{path}: no such map" if not path.exists() else f"{path}: empty file, not a map")
        lock_fd = None
        try:
            if not exists:
                path.parent.mkdir(parents=True, exist_ok=True)
            if writer_lock:
                lock_fd = _take_writer_lock(path)
            conn = cls._connect(path, writable=mode != "read", busy_timeout_s=busy_timeout_s)
        except (OSError, sqlite3.Error) as exc:
            _release_writer_lock(lock_fd)
            raise MapStoreError(f"{path}: cannot open ({exc})") from exc
        except MapStoreError:
            _release_writer_lock(lock_fd)
            raise
        version = SCHEMA_VERSION
        try:
            if exists:
                version = cls._check_schema(conn, path)
            if mode != "read":
                conn.execute("PRAGMA journal_mode = WAL")
                conn.execute(f"PRAGMA synchronous = {synchronous}")
                if not exists:
                    conn.executescript(_SCHEMA)
                elif version < SCHEMA_VERSION:
                    cls._migrate(conn, version)
                    version = SCHEMA_VERSION
            if mode == "create":
                (count,) = conn.execute("SELECT COUNT(*) FROM keyframes").fetchone()
                if count:
                    raise MapStoreError(
                        f"{path}: already holds {count} keyframes; refusing to overwrite it "
                        "(open it in append mode or choose another path)"
                    )
        except sqlite3.DatabaseError as exc:
            conn.close()
            _release_writer_lock(lock_fd)
            raise MapStoreError(f"{path}: not a readable map ({exc})") from exc
        except MapStoreError:
            conn.close()
            _release_writer_lock(lock_fd)
            raise
        return cls(conn, path, writable=mode != "read", image_format=image_format, version=version, lock_fd=lock_fd)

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
    def _check_schema(conn: sqlite3.Connection, path: Path) -> int:
        """The map's schema version; MapStoreError for a foreign file or a newer schema."""
        (application_id,) = conn.execute("PRAGMA application_id").fetchone()
        (version,) = conn.execute("PRAGMA user_version").fetchone()
        tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if application_id != APPLICATION_ID or not tables >= _TABLES:
            raise MapStoreError(f"{path}: an SQLite file, but not a dmc_mapping map")
        if not 1 <= version <= SCHEMA_VERSION:
            raise MapStoreError(f"{path}: map schema version {version}, this dmc_mapping reads versions 1 to "
                                f"{SCHEMA_VERSION} (a newer dmc_mapping wrote it)")  # fmt: skip
        return int(version)

    @staticmethod
    def _migrate(conn: sqlite3.Connection, version: int) -> None:
        """Bring an older map to ``SCHEMA_VERSION``, all steps in one transaction."""
        conn.execute("BEGIN IMMEDIATE")
        try:
            for step in range(version, SCHEMA_VERSION):
                for statement in filter(str.strip, MIGRATIONS[step].split(";")):
                    conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    # --- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            _release_writer_lock(self._lock_fd)
            self._lock_fd = None

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise MapStoreError(f"{self.path}: map is closed")
        return self._conn

    def identity_changed(self) -> bool:
        return self._identity is not None and _file_identities(self.path) != self._identity

    def _check_identity(self, action: str) -> None:
        if self.identity_changed():
            raise MapFileChangedError(
                f"{self.path}: cannot {action}: the map file was deleted, replaced or moved while open "
                "(nothing more is written; ~/reset or a restart re-creates it, a backup rescues what was committed)"
            )

    @contextmanager
    def _transaction(self, action: str) -> Iterator[sqlite3.Connection]:
        """One write transaction under the lock; any SQLite failure is a MapStoreError naming the file.
        The file's identity is checked before and after the commit: a commit that went to a file no
        longer at ``path`` is reported as failed."""
        with self._lock:
            conn = self._connection()
            if not self.writable:
                raise MapStoreError(f"{self.path}: opened read-only, cannot {action}")
            self._check_identity(action)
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
            self._check_identity(action)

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

    def iter_keyframes(self, with_images: bool = True, after_id: int = 0) -> Iterator[Keyframe]:
        for rows, descriptors in self._pages(f"{self._columns}{', image' if with_images else ''}", after_id):
            for row in rows:
                image = row[len(ROW_COLUMNS)] if with_images else None
                yield keyframe_from_row(row, image, descriptors.get(row[0], {}), str(self.path))

    def iter_stored(self, after_id: int = 0) -> Iterator[StoredKeyframe]:
        for rows, descriptors in self._pages(f"{self._columns}, image", after_id, raw=True):
            for row in rows:
                yield StoredKeyframe(tuple(row[: len(ROW_COLUMNS)]), bytes(row[-1]), descriptors.get(row[0], {}))

    def _pages(self, columns: str, after_id: int, raw: bool = False) -> Iterator[tuple[list, dict]]:
        """Rows present when iteration starts, a page at a time so writers are never blocked for long."""
        with self._reading() as conn:
            (last_id,) = conn.execute("SELECT COALESCE(MAX(id), 0) FROM keyframes").fetchone()
        after = int(after_id)
        while True:
            with self._reading() as conn:
                rows = conn.execute(
                    f"SELECT {columns} FROM keyframes WHERE id > ? AND id <= ? ORDER BY id LIMIT ?",
                    (after, last_id, _PAGE),
                ).fetchall()
                if not rows:
                    return
                descriptors = self._descriptors_between(conn, rows[0][0], rows[-1][0], raw)
            yield rows, descriptors
            after = rows[-1][0]

    def keyframe_ids(self) -> np.ndarray:
        with self._reading() as conn:
            return np.array([row[0] for row in conn.execute("SELECT id FROM keyframes ORDER BY id")], np.int64)

    def identity(self) -> tuple[int, int, int | None]:
        status = os.stat(self.path)
        with self._reading() as conn:
            (first_id,) = conn.execute("SELECT MIN(id) FROM keyframes").fetchone()
        return status.st_dev, status.st_ino, None if first_id is None else int(first_id)

    def get(self, keyframe_id: int) -> Keyframe:
        with self._reading() as conn:
            row = conn.execute(f"SELECT {self._columns}, image FROM keyframes WHERE id = ?",
                               (int(keyframe_id),)).fetchone()  # fmt: skip
            if row is None:
                raise KeyError(f"{self.path}: no keyframe with id {keyframe_id}")
            descriptors = self._descriptors_between(conn, row[0], row[0])
        return keyframe_from_row(row, row[-1], descriptors.get(row[0], {}), str(self.path))

    def last_keyframe(self) -> Keyframe | None:
        with self._reading() as conn:
            row = conn.execute(f"SELECT {self._columns} FROM keyframes ORDER BY id DESC LIMIT 1").fetchone()
        return None if row is None else keyframe_from_row(row, None, {}, str(self.path))

    def insert_stored(self, keyframes: Iterable[StoredKeyframe]) -> int:
        count = 0
        with self._transaction("copy keyframes in") as conn:
            for stored in keyframes:
                try:
                    conn.execute(_INSERT_STORED, (*stored.values, stored.image))
                except sqlite3.IntegrityError as exc:
                    raise MapStoreError(f"{self.path}: keyframe id {stored.id} is taken ({exc})") from exc
                for name, blob in stored.descriptors.items():
                    self._check_dim(conn, name, len(blob) // 4)
                    conn.execute("INSERT INTO descriptors (keyframe_id, name, dim, vector) VALUES (?, ?, ?, ?)",
                                 (stored.id, name, len(blob) // 4, blob))  # fmt: skip
                count += 1
        return count

    def clear(self) -> None:
        with self._transaction("clear the map") as conn:
            conn.execute("DELETE FROM descriptors")
            conn.execute("DELETE FROM keyframes")

    def checkpoint(self) -> None:
        """Fold the WAL into the main file (the mapper's ~/save_map): a plain file copy is then complete."""
        with self._lock:
            if not self.writable:
                raise MapStoreError(f"{self.path}: opened read-only, cannot checkpoint")
            self._check_identity("checkpoint")
            try:
                self._connection().execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
            except sqlite3.Error as exc:
                raise MapStoreError(f"{self.path}: cannot checkpoint ({exc})") from exc

    def own_files(self) -> tuple[Path, ...]:
        """The files that make up the live map: never a copy's target."""
        return (*sqlite_companions(self.path), writer_lock_path(self.path))

    def backup_to(self, target: Path, overwrite: bool = False, replace: bool = True) -> None:
        """SQLite's online backup (writers may go on), written beside ``target`` and moved into place."""
        target = Path(target).expanduser()
        check_copy_target(target, self.own_files(), overwrite, replace)
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(target.name + ".partial")
        with self._lock:
            try:
                copy = sqlite3.connect(partial)
                try:
                    self._connection().backup(copy)
                finally:
                    copy.close()
                place_file(partial, target, replace)
            except (sqlite3.Error, OSError) as exc:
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

    def descriptors(self, name: str, after_id: int = 0) -> tuple[np.ndarray, np.ndarray]:
        with self._reading() as conn:
            rows = conn.execute(
                "SELECT keyframe_id, dim, vector FROM descriptors WHERE name = ? AND keyframe_id > ? "
                "ORDER BY keyframe_id", (name, int(after_id))
            ).fetchall()
        return descriptor_matrix(rows, name, str(self.path))

    def descriptor_names(self) -> list[str]:
        with self._reading() as conn:
            return [row[0] for row in conn.execute("SELECT DISTINCT name FROM descriptors ORDER BY name")]

    def _check_dim(self, conn: sqlite3.Connection, name: str, dim: int, replacing: int | None = None) -> None:
        row = conn.execute(
            "SELECT dim FROM descriptors WHERE name = ? AND keyframe_id != ? LIMIT 1", (name, replacing or -1)
        ).fetchone()
        check_dimension(name, dim, None if row is None else row[0])

    def _descriptors_between(self, conn: sqlite3.Connection, first: int, last: int, raw: bool = False) -> dict:
        found: dict[int, dict] = {}
        for kid, name, blob in conn.execute(
            "SELECT keyframe_id, name, vector FROM descriptors WHERE keyframe_id BETWEEN ? AND ?", (first, last)
        ):
            found.setdefault(kid, {})[name] = bytes(blob) if raw else np.frombuffer(blob, "<f4").astype(np.float32)
        return found

    # --- metadata ----------------------------------------------------------------------------

    def set_metadata(self, key: str, value: object) -> None:
        """Store a JSON-serialisable value (the parameters and class list the map was built with)."""
        text = metadata_text(key, value)
        with self._transaction(f"set metadata {key!r}") as conn:
            conn.execute("INSERT OR REPLACE INTO metadata (key, value) VALUES (?, ?)", (str(key), text))

    def set_metadata_once(self, key: str, value: object) -> object:
        text = metadata_text(key, value)
        with self._transaction(f"set metadata {key!r}") as conn:
            conn.execute("INSERT OR IGNORE INTO metadata (key, value) VALUES (?, ?)", (str(key), text))
            (held,) = conn.execute("SELECT value FROM metadata WHERE key = ?", (str(key),)).fetchone()
        return json.loads(held)

    def metadata(self) -> dict[str, object]:
        with self._reading() as conn:
            rows = conn.execute("SELECT key, value FROM metadata ORDER BY key").fetchall()
        return parse_metadata(rows, str(self.path))


# --- helpers shared by the stores ---------------------------------------------------------------


def _check_open_arguments(mode: str, image_format: str) -> None:
    if mode not in ("read", "append", "create"):
        raise ValueError(f"mode: {mode!r} is not one of read, append, create")
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image_format: {image_format!r} is not one of {', '.join(IMAGE_FORMATS)}")


def descriptor_matrix(rows: Sequence[tuple[int, int, bytes]], name: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(ids, matrix) of (keyframe_id, dim, vector bytes) rows in id order."""
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
    dim = rows[0][1]
    matrix = np.empty((len(rows), dim), np.float32)
    for i, (kid, row_dim, blob) in enumerate(rows):
        if row_dim != dim or len(blob) != 4 * dim:
            raise MapStoreError(f"{where}: descriptor {name!r} of keyframe {kid} is corrupt")
        matrix[i] = np.frombuffer(bytes(blob), "<f4")
    return np.array([r[0] for r in rows], np.int64), matrix


def metadata_text(key: str, value: object) -> str:
    try:
        return json.dumps(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"metadata {key!r}: value is not JSON-serialisable ({exc})") from exc


def parse_metadata(rows: Iterable[tuple[str, str]], where: str) -> dict[str, object]:
    try:
        return {key: json.loads(text) for key, text in rows}
    except json.JSONDecodeError as exc:
        raise MapStoreError(f"{where}: corrupt metadata ({exc})") from exc


def sqlite_companions(path: Path) -> tuple[Path, ...]:
    """A map file and the files SQLite keeps beside it."""
    return (path, *(path.with_name(path.name + suffix) for suffix in ("-wal", "-shm", "-journal")))


def _file_identities(path: Path) -> tuple[tuple[int, int] | None, ...]:
    """(device, inode) of the map file and of its write-ahead log; None for one that is missing."""
    identities = []
    for file in sqlite_companions(path)[:2]:
        try:
            info = file.stat()
        except OSError:
            identities.append(None)
        else:
            identities.append((info.st_dev, info.st_ino))
    return tuple(identities)


def writer_lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


def _take_writer_lock(path: Path) -> int:
    """An exclusive advisory lock on ``<map>.lock`` (a file of its own: locking the map file itself
    would drop SQLite's locks when it is closed), held until the store closes or the process dies."""
    fd = os.open(writer_lock_path(path), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise MapLockedError(
            f"{path}: another mapper writes this map ({holder} holds {writer_lock_path(path).name}); "
            "one mapper per map file: stop it or choose another map_path"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"process {os.getpid()}\n".encode(), 0)
    return fd


def _release_writer_lock(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)  # closing the descriptor releases the flock


def is_map_file(path: Path) -> bool:
    """An SQLite file whose application id is the map's (read from the header, without opening it)."""
    try:
        with path.open("rb") as file:
            header = file.read(100)
    except OSError:
        return False
    return header[:16] == SQLITE_MAGIC and int.from_bytes(header[68:72], "big") == APPLICATION_ID


def check_copy_target(target: Path, own_files: Iterable[Path] = (), overwrite: bool = False,
                      replace: bool = True) -> None:  # fmt: skip
    """Refuse a copy's target that is one of the live map's own files, not a regular file (a device,
    a directory, a pipe), an existing file that is not a map (unless ``overwrite``), or, with
    ``replace`` False, anything that exists."""
    resolved = target.resolve()
    if any(resolved == Path(own).resolve() for own in own_files):
        raise MapStoreError(f"{target}: is one of the live map's own files; choose another path")
    if not os.path.lexists(target):
        return
    mode = resolved.stat().st_mode if resolved.exists() else 0
    if not stat.S_ISREG(mode):
        kind = "a directory" if stat.S_ISDIR(mode) else "not a regular file (a device, a pipe or a broken link)"
        raise MapStoreError(f"{target}: is {kind}; a map copy is written to a regular file")
    if not replace:
        raise MapStoreError(f"{target}: exists already; refusing to replace it")
    if resolved.stat().st_size > 0 and not is_map_file(resolved) and not overwrite:
        raise MapStoreError(f"{target}: exists and is not a map; refusing to overwrite it (set the overwrite flag)")


def place_file(partial: Path, target: Path, replace: bool) -> None:
    """Move a finished copy into place: atomically replacing ``target``, or never replacing one."""
    if replace:
        partial.replace(target)
        return
    try:
        os.link(partial, target)  # fails if target exists, even when created since the check
    finally:
        partial.unlink(missing_ok=True)


def open_map(
    location: str | Path,
    mode: OpenMode = "read",
    image_format: str = "png",
    busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
    writer_lock: bool = False,
) -> MapStore:
    """The map at ``location``: a ``postgresql://user@host:port/db?map=NAME`` URL (a map on a server,
    shared by a fleet; needs the ``fleet`` extra) or a map file path (``VisualMap``). ``writer_lock``
    only applies to a file: a server map takes any number of writers."""
    if is_store_url(location):
        from dmc_mapping.core.postgres_map import PostgresMap

        return PostgresMap.open(str(location), mode, image_format=image_format, busy_timeout_s=busy_timeout_s)
    return VisualMap.open(location, mode, image_format=image_format, busy_timeout_s=busy_timeout_s,
                          writer_lock=writer_lock)  # fmt: skip


def copy_map(source: MapStore, target: MapStore, batch: int = 256, progress=None) -> int:
    """Every keyframe, descriptor and metadata entry of ``source`` into the empty map ``target``, exactly
    as stored (ids, encoded images, descriptor bytes): ``map push``/``map pull``. ``progress(n)`` is
    called after each batch. Returns the keyframes copied."""
    if len(target):
        raise MapStoreError(f"{target.location}: already holds {len(target)} keyframes; a copy goes into an empty map")
    copied, pending = 0, []
    for stored in source.iter_stored():
        pending.append(stored)
        if len(pending) >= batch:
            copied += target.insert_stored(pending)
            pending = []
            if progress is not None:
                progress(copied)
    if pending:
        copied += target.insert_stored(pending)
        if progress is not None:
            progress(copied)
    for key, value in source.metadata().items():
        target.set_metadata(key, value)
    return copied
