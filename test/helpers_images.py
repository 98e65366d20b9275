"""Hostile image bytes built by hand for the decoding limits' tests: a progressive JPEG whose last
scan repeats (a few kB per thousand scans), and headers that claim sizes their data does not have."""

from __future__ import annotations

import cv2
import numpy as np


def jpeg_segments(data: bytes) -> list[tuple[int, int, int]]:
    """(marker, start, end) of each segment of a JPEG made by OpenCV; a scan includes its entropy-coded data."""
    segments, position = [], 2
    while position < len(data):
        marker = data[position + 1]
        if marker == 0xD9:
            segments.append((marker, position, position + 2))
            break
        end = position + 2 + int.from_bytes(data[position + 2 : position + 4], "big")
        if marker == 0xDA:
            while not (data[end] == 0xFF and data[end + 1] not in (0x00, *range(0xD0, 0xD8))):
                end += 1
        segments.append((marker, position, end))
        position = end
    return segments


def repeated_scan_jpeg(width: int, height: int, scans: int) -> bytes:
    """A flat progressive JPEG whose last scan is repeated until it has ``scans`` scans: libjpeg
    decodes it (it warns about the progression), passing over the whole image once per scan."""
    flat = np.full((height, width, 3), 128, np.uint8)
    ok, encoded = cv2.imencode(".jpg", flat, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_QUALITY, 50])
    assert ok
    data = encoded.tobytes()
    own = [(start, end) for marker, start, end in jpeg_segments(data) if marker == 0xDA]
    start, end = own[-1]
    return data[:end] + data[start:end] * (scans - len(own)) + data[end:]


def png_claiming(width: int, height: int) -> bytes:
    """A small PNG whose header claims ``width`` x ``height`` (a decompression bomb's header)."""
    data = bytearray(cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    data[16:24] = width.to_bytes(4, "big") + height.to_bytes(4, "big")
    return bytes(data)


def bmp_claiming(width: int, height: int) -> bytes:
    """A small BMP whose header claims ``width`` x ``height``."""
    data = bytearray(cv2.imencode(".bmp", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    data[18:26] = width.to_bytes(4, "little") + height.to_bytes(4, "little", signed=True)
    return bytes(data)
