"""The consumer's keyframe record, the pairing of its three parts by stamp, and map-file reading.

Pure Python (no rclpy): the listener feeds the assembler with parts already converted from their
messages, and ``read_map`` gives the same records from a map store without ROS at all.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from dmc_mapping.core.visual_map import METADATA_POSE_FRAME, MapStoreError, open_map

#: the frame of a map's poses when its metadata does not name one (the mapper's default)
DEFAULT_POSE_FRAME = "odom"


@dataclass(frozen=True)
class Keyframe:
    """One keyframe of the map, complete: what a robot stack stores to localize against later."""

    id: int
    stamp_ns: int  # the camera image's header stamp
    frame_id: str  # the camera's frame
    pose_frame_id: str  # the frame of ``position``/``orientation`` (odom, or map for GPS routes)
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # quaternion x, y, z, w
    scene_class: str
    score: float  # scene score, lower = more confident (nan when no scene result)
    memorability: float  # 0..1 (nan when none)
    reason: str  # why Algorithm 1 took it: context, memorability, distance, ...
    distance_since_last: float  # metres travelled since the previous keyframe
    path_position: float  # metres travelled since the start of the map
    image: np.ndarray  # HxWx3 uint8 RGB


@dataclass(frozen=True)
class ImagePart:
    frame_id: str
    image: np.ndarray


@dataclass(frozen=True)
class PosePart:
    frame_id: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]


@dataclass(frozen=True)
class InfoPart:
    id: int
    scene_class: str
    score: float
    memorability: float
    reason: str
    distance_since_last: float
    path_position: float


class Part(StrEnum):
    IMAGE = "image"
    POSE = "pose"
    INFO = "info"


class InfoError(ValueError):
    """A keyframe_info status that lacks a key or has a value that does not parse."""


def _number(values: Mapping[str, str], key: str) -> float:
    """A float value (``nan`` allowed: the mapper writes it for a missing score)."""
    try:
        return float(values[key])
    except KeyError:
        raise InfoError(f"keyframe_info has no {key!r}") from None
    except ValueError:
        raise InfoError(f"keyframe_info {key}={values[key]!r} is not a number") from None


def parse_info(values: Mapping[str, str]) -> InfoPart:
    """The record fields of a ``visual_map/keyframe_info`` status (its key -> value strings)."""
    try:
        keyframe_id = int(values["id"])
        scene_class, reason = values["scene_class"], values["reason"]
    except KeyError as exc:
        raise InfoError(f"keyframe_info has no {exc.args[0]!r}") from None
    except ValueError:
        raise InfoError(f"keyframe_info id={values['id']!r} is not an integer") from None
    return InfoPart(
        id=keyframe_id,
        scene_class=scene_class,
        score=_number(values, "score"),
        memorability=_number(values, "memorability"),
        reason=reason,
        distance_since_last=_number(values, "distance_since_last"),
        path_position=_number(values, "path_position"),
    )


def build_keyframe(stamp_ns: int, image: ImagePart, pose: PosePart, info: InfoPart) -> Keyframe:
    return Keyframe(
        id=info.id, stamp_ns=stamp_ns, frame_id=image.frame_id, pose_frame_id=pose.frame_id,
        position=pose.position, orientation=pose.orientation, scene_class=info.scene_class, score=info.score,
        memorability=info.memorability, reason=info.reason, distance_since_last=info.distance_since_last,
        path_position=info.path_position, image=image.image,
    )


class KeyframeAssembler:
    """Pairs image, pose and info by exact header stamp into complete records.

    The three topics are separate DDS readers, so a keyframe's parts arrive in any order, and a
    late joiner first gets up to ``keyframe_history`` of each. Parts wait in a buffer of at most
    ``max_pending`` stamps; when it is full the oldest stamp leaves incomplete. Every part that does
    not end in a record is counted: ``incomplete`` (with ``missing_<part>`` saying what was missing),
    ``duplicate_part`` (a part for a stamp already holding one; the newer replaces it).
    """

    def __init__(self, max_pending: int = 200) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending must be at least 1, got {max_pending}")
        self.max_pending = max_pending
        self._pending: dict[int, dict[Part, object]] = {}
        self.counts: Counter[str] = Counter()

    @property
    def pending(self) -> int:
        """Stamps holding some parts but not all three yet."""
        return len(self._pending)

    def add(self, part: Part, stamp_ns: int, payload: ImagePart | PosePart | InfoPart) -> Keyframe | None:
        """Add one part; the complete record when this was the last of its three, else None."""
        parts = self._pending.get(stamp_ns)
        if parts is None:
            if len(self._pending) >= self.max_pending:
                self._drop(min(self._pending))
            parts = self._pending[stamp_ns] = {}
        elif part in parts:
            self.counts["duplicate_part"] += 1
        parts[part] = payload
        if len(parts) < len(Part):
            return None
        del self._pending[stamp_ns]
        self.counts["complete"] += 1
        return build_keyframe(stamp_ns, parts[Part.IMAGE], parts[Part.POSE], parts[Part.INFO])

    def flush(self) -> int:
        """Give up on every pending stamp (counted as incomplete); returns how many."""
        stamps = list(self._pending)
        for stamp in stamps:
            self._drop(stamp)
        return len(stamps)

    def _drop(self, stamp_ns: int) -> None:
        parts = self._pending.pop(stamp_ns)
        self.counts["incomplete"] += 1
        for part in Part:
            if part not in parts:
                self.counts[f"missing_{part}"] += 1


def rgb_of_stored(image: np.ndarray) -> np.ndarray:
    """A stored keyframe image as HxWx3 uint8 RGB, the way the live topic's image converts
    (mono repeated to three channels, 16-bit mono scaled by its top byte)."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image, dtype=np.uint8)


def read_map(path: str | Path, errors: list[str] | None = None) -> Iterator[Keyframe]:
    """Every keyframe of a map store (a file, or a ``postgresql://...?map=NAME`` URL), in id order, as
    the records a live listener yields.

    Raises ``dmc_mapping.core.visual_map.MapStoreError`` when the store is not a readable map, or a
    keyframe's image does not decode; with ``errors`` given, such a keyframe is skipped instead and
    its error appended there.
    """
    with open_map(path, "read") as store:
        pose_frame = str(store.metadata().get(METADATA_POSE_FRAME) or DEFAULT_POSE_FRAME)
        for header in store.iter_keyframes(with_images=False):
            try:
                kf = store.get(int(header.id))
            except MapStoreError as exc:
                if errors is None:
                    raise
                errors.append(str(exc))
                continue
            yield Keyframe(
                id=int(kf.id), stamp_ns=int(kf.stamp_ns), frame_id=kf.frame_id, pose_frame_id=pose_frame,
                position=tuple(map(float, kf.position)), orientation=tuple(map(float, kf.orientation)),
                scene_class=kf.scene_class, score=kf.score, memorability=kf.memorability, reason=kf.reason,
                distance_since_last=kf.distance_since_last, path_position=kf.path_position,
                image=rgb_of_stored(kf.image),
            )
