"""Frame sources for the converters: a video file, or a folder of numbered images.

A source yields ``(frame_number, rgb or None)``; None marks a frame that exists but cannot be
decoded, or that the nodes' limits refuse (``core.image_decoding``: larger than ``max_pixels``, or
a JPEG that costs too much to decode), so the converter counts it instead of stopping. Folder frames are numbered by the last
integer in their file name (``images-00010.png`` is frame 10), which keeps the numbering of
datasets published as every N-th frame of an extraction.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmc_mapping.core.image_decoding import DEFAULT_MAX_IMAGE_PIXELS, ImageDecodeError, read_rgb

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")
_NUMBER = re.compile(r"(\d+)")


class FrameSourceError(ValueError):
    """A video or folder that cannot be read (missing, empty, not a video)."""


def numbered_frames(folder: Path | str) -> list[tuple[int, Path]]:
    """Image files of ``folder`` as (frame number, path), in frame order.

    The number is the last integer in the file name; when some names have none, or two files
    share one, the sorted position is used instead (the folder is still converted, in name order).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FrameSourceError(f"frame folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FrameSourceError(f"frame folder {folder} has no images ({', '.join(IMAGE_SUFFIXES)})")
    found = [_NUMBER.findall(path.stem) for path in files]
    if not all(found):
        return list(enumerate(files))
    numbers = [int(f[-1]) for f in found]
    if len(set(numbers)) != len(numbers):
        return list(enumerate(files))
    return sorted(zip(numbers, files, strict=True))


def iter_folder(
    frames: list[tuple[int, Path]],
    every: int = 1,
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
    unreadable: list[str] | None = None,
) -> Iterator[tuple[int, np.ndarray | None]]:
    """Every ``every``-th frame decoded; a frame that cannot be is None, its file and the reason
    appended to ``unreadable``."""
    for position, (number, path) in enumerate(frames):
        if position % every:
            continue
        try:
            yield number, read_rgb(path, max_pixels)
        except ImageDecodeError as error:
            if unreadable is not None:
                unreadable.append(f"{path.name}: {error}")
            yield number, None


@dataclass
class VideoSource:
    """A video opened with OpenCV; ``frame_count`` is the container's claim (may be 0 or wrong)."""

    path: Path
    fps: float
    frame_count: int
    width: int
    height: int

    @classmethod
    def open(cls, path: Path | str) -> VideoSource:
        import cv2

        path = Path(path)
        if not path.is_file():
            raise FrameSourceError(f"video {path} does not exist")
        capture = cv2.VideoCapture(str(path))
        try:
            if not capture.isOpened():
                raise FrameSourceError(f"video {path} cannot be opened (not a video OpenCV can decode)")
            ok, _ = capture.read()
            if not ok:
                raise FrameSourceError(f"video {path} has no decodable frame")
            return cls(path, float(capture.get(cv2.CAP_PROP_FPS) or 0.0), int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0),
                       int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        finally:
            capture.release()

    def frames(self, every: int = 1, limit: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """(frame index, RGB) for every ``every``-th frame, stopping after index ``limit`` - 1."""
        import cv2

        capture = cv2.VideoCapture(str(self.path))
        try:
            index = 0
            while limit is None or index < limit:
                if index % every == 0:
                    ok, bgr = capture.read()
                    if not ok:
                        return
                    yield index, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                elif not capture.grab():
                    return
                index += 1
        finally:
            capture.release()

    def count_frames(self) -> int:
        """Frames actually decodable (grabs the whole file: the header's count can be wrong)."""
        import cv2

        capture = cv2.VideoCapture(str(self.path))
        try:
            n = 0
            while capture.grab():
                n += 1
            return n
        finally:
            capture.release()
