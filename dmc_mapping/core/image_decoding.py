"""Image bytes decoded only once their header says the decode is affordable (numpy + OpenCV).

A few hundred bytes can claim a 65500x65500 JPEG, a 140 KB PNG decodes to 12000x12000 (432 MB of
pixels), and pixel count is not decoding cost either: a 98 kB progressive JPEG of 4096x2160 that
repeats one scan 2000 times passes a pixel limit and takes 11 to 40 s to decode, because a
progressive decoder passes over every block of the image once per scan. So every reader of image
bytes it did not make (the nodes' camera input, bags, frame folders, scene-class folders, map
images) reads the size, and for a JPEG the scans, from the header and refuses before decoding:

* ``width x height`` at most ``max_pixels`` (the nodes' ``max_image_pixels``, default 4096x2160);
* at most :data:`MAX_JPEG_SCANS` scans (a progressive JPEG from libjpeg has 10, mozjpeg's searched
  progressions a few more; nvImageCodec refuses beyond 256 for the same reason), and scans x pixels
  at most :data:`MAX_DECODE_PASSES` x ``max_pixels``: no image costs more to decode than that many
  full passes over the largest image allowed.

JPEG and PNG headers are read here exactly; other formats a folder may hold (BMP, PPM, TIFF, WebP)
are sized by Pillow's lazy ``Image.open``, which parses the header and decodes nothing.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np

#: a 4K frame (4096 x 2160) fits, a decompression bomb does not
DEFAULT_MAX_IMAGE_PIXELS = 4096 * 2160
#: scans a JPEG may have
MAX_JPEG_SCANS = 256
#: what one decode may cost, in passes over ``max_pixels`` (a progressive JPEG costs one per scan)
MAX_DECODE_PASSES = 16

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (the ones that carry the frame size): C0-CF except DHT, JPG, DAC
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_SOS = 0xDA
_JPEG_EOI = 0xD9
#: markers without a length: TEM and the restart markers RST0-RST7 (SOI and EOI are handled apart)
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})


class ImageDecodeError(ValueError):
    """The bytes are not an image this package decodes, or decoding them would cost too much."""


def as_bytes(data: object) -> np.ndarray:
    """A uint8 view of image bytes (bytes, bytearray, array.array, numpy, or a list of ints)."""
    try:
        return np.frombuffer(data, dtype=np.uint8)  # type: ignore[call-overload]
    except TypeError:
        return np.asarray(data, dtype=np.uint8)


def image_kind(data: np.ndarray) -> str | None:
    """"jpeg" or "png" from the data's magic bytes, None for anything else."""
    head = data[:8].tobytes()
    if head.startswith(b"\xff\xd8"):
        return "jpeg"
    if head == _PNG_SIGNATURE:
        return "png"
    return None


def check_pixels(width: int, height: int, max_pixels: int) -> None:
    """ImageDecodeError for an empty image or one larger than ``max_pixels``."""
    if width <= 0 or height <= 0:
        raise ImageDecodeError(f"empty image ({width}x{height})")
    if width * height > max_pixels:
        raise ImageDecodeError(f"{width}x{height} = {width * height} pixels is more than max_image_pixels ({max_pixels})")


def check_decodable(data: np.ndarray, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """(width, height) of image bytes whose decode is affordable; ImageDecodeError otherwise."""
    if data.size == 0:
        raise ImageDecodeError("no image data")
    kind = image_kind(data)
    scans = 1
    if kind == "png":
        width, height = _png_size(data)
    elif kind == "jpeg":
        width, height, scans = jpeg_header(data)
    else:
        width, height = _other_size(data, max_pixels)
    check_pixels(width, height, max_pixels)
    if scans > MAX_JPEG_SCANS or scans * width * height > MAX_DECODE_PASSES * max_pixels:
        raise ImageDecodeError(
            f"a {width}x{height} JPEG with {scans} scans costs more to decode than allowed (at most "
            f"{MAX_JPEG_SCANS} scans, and {MAX_DECODE_PASSES} passes over max_image_pixels {max_pixels})"
        )
    return width, height


def decode_bgr(data: object, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """Image bytes decoded by OpenCV (BGR with the default flags) once :func:`check_decodable`
    allows it; ImageDecodeError when refused or undecodable."""
    buffer = as_bytes(data)
    check_decodable(buffer, max_pixels)
    try:
        decoded = cv2.imdecode(buffer, flags)
    except cv2.error as error:
        raise ImageDecodeError(f"could not decode {buffer.size} bytes: {error}") from None
    if decoded is None:
        raise ImageDecodeError(f"could not decode {buffer.size} bytes of {image_kind(buffer) or 'image'} data")
    return decoded


def read_rgb(path: Path | str, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """An image file as HxWx3 uint8 RGB; ImageDecodeError (with the reason) when it cannot be read,
    is refused by the limits, or does not decode. ``np.fromfile`` + ``imdecode`` also reads paths
    that ``cv2.imread`` mangles (non-ASCII names)."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as error:
        raise ImageDecodeError(f"cannot read {path}: {error.strerror or error}") from None
    return cv2.cvtColor(decode_bgr(data, max_pixels), cv2.COLOR_BGR2RGB)


# --- headers -----------------------------------------------------------------------------------


def _png_size(data: np.ndarray) -> tuple[int, int]:
    head = data[:24].tobytes()
    if len(head) < 24 or head[12:16] != b"IHDR":
        raise ImageDecodeError("PNG without an IHDR header")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def jpeg_header(data: np.ndarray) -> tuple[int, int, int]:
    """(width, height, scans) of a JPEG: its segments walked from the start, the entropy-coded data
    after each start-of-scan skipped to the next marker (a 0xFF byte in that data is followed by a
    stuffed 0x00 or a restart marker, so the next other marker ends it)."""
    size = data.size
    # every position where a marker other than a stuffed byte, a restart or fill could start
    candidates = np.flatnonzero(data[:-1] == 0xFF)
    following = data[candidates + 1]
    markers = candidates[(following != 0x00) & (following != 0xFF) & ((following < 0xD0) | (following > 0xD7))]
    width = height = None
    scans = 0
    position = 2
    while position + 2 <= size:
        if data[position] != 0xFF:
            raise ImageDecodeError(f"corrupt JPEG: no segment marker at byte {position}")
        marker = int(data[position + 1])
        if marker == 0xFF:  # fill byte
            position += 1
            continue
        if marker == _JPEG_EOI:
            break
        if marker in _JPEG_STANDALONE:
            position += 2
            continue
        if position + 4 > size:
            raise ImageDecodeError("corrupt JPEG: truncated segment")
        length = (int(data[position + 2]) << 8) | int(data[position + 3])
        if length < 2:
            raise ImageDecodeError(f"corrupt JPEG: segment of length {length}")
        if marker in _JPEG_SOF and width is None:
            if length < 7 or position + 9 > size:
                raise ImageDecodeError("corrupt JPEG: truncated frame header")
            height = (int(data[position + 5]) << 8) | int(data[position + 6])
            width = (int(data[position + 7]) << 8) | int(data[position + 8])
        position += 2 + length
        if marker == _JPEG_SOS:
            scans += 1
            following_marker = np.searchsorted(markers, position)
            position = int(markers[following_marker]) if following_marker < markers.size else size
    if width is None or height is None:
        raise ImageDecodeError("JPEG without a frame header")
    return width, height, scans


def _other_size(data: np.ndarray, max_pixels: int) -> tuple[int, int]:
    """The size Pillow reads from another format's header (nothing is decoded); Pillow's own bomb
    check refuses beyond 2 x 89 million pixels before saying the size."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data.tobytes())) as image:
            return image.size
    except Image.DecompressionBombError as error:
        raise ImageDecodeError(f"more pixels than max_image_pixels ({max_pixels}): {error}") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as error:
        raise ImageDecodeError(f"not an image this package reads ({error})") from None
