"""sensor_msgs Image / CompressedImage <-> numpy, the small part of cv_bridge this package needs.

Every consumer downstream works on HxWx3 uint8 RGB, so conversion to RGB happens once, here.
Anything that does not describe a valid image raises ``ImageConversionError`` with the reason,
so a node can count and skip the frame instead of dying on it. Compressed frames are decoded only
once their header allows it (``core.image_decoding``: size and, for a JPEG, scans).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from dmc_mapping.core.image_decoding import (
    DEFAULT_MAX_IMAGE_PIXELS,
    ImageDecodeError,
    as_bytes,
    check_pixels,
    decode_bgr,
    image_kind,
)

#: encoding -> (numpy dtype, channels)
_LAYOUTS: dict[str, tuple[np.dtype, int]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "8UC1": (np.dtype(np.uint8), 1),
    "8UC3": (np.dtype(np.uint8), 3),
}
SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(_LAYOUTS)

#: how each encoding's channels become RGB (8UC3 follows OpenCV's convention: BGR)
_TO_RGB: dict[str, int | None] = {
    "rgb8": None,
    "bgr8": cv2.COLOR_BGR2RGB,
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    "mono8": cv2.COLOR_GRAY2RGB,
    "mono16": cv2.COLOR_GRAY2RGB,
    "8UC1": cv2.COLOR_GRAY2RGB,
    "8UC3": cv2.COLOR_BGR2RGB,
}


#: the message does not describe an image this package can read (or may decode)
ImageConversionError = ImageDecodeError


def image_to_numpy(msg: Image) -> np.ndarray:
    """The image as stored (HxW or HxWxC, the encoding's dtype), honouring ``step`` row padding."""
    layout = _LAYOUTS.get(msg.encoding)
    if layout is None:
        raise ImageConversionError(
            f"unsupported encoding {msg.encoding!r} (supported: {', '.join(SUPPORTED_ENCODINGS)})"
        )
    dtype, channels = layout
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height == 0 or width == 0:
        raise ImageConversionError(f"empty image ({width}x{height})")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise ImageConversionError(f"step {step} is shorter than a row of {width} {msg.encoding} pixels ({row_bytes} bytes)")
    data = as_bytes(msg.data)
    if data.size != step * height:
        raise ImageConversionError(f"data holds {data.size} bytes, step x height = {step} x {height} = {step * height}")
    rows = data.reshape(height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(dtype)
    if dtype.itemsize > 1 and bool(msg.is_bigendian) != (sys.byteorder == "big"):
        pixels = pixels.byteswap()
    shape = (height, width) if channels == 1 else (height, width, channels)
    return pixels.reshape(shape)


def image_to_rgb(msg: Image) -> np.ndarray:
    """HxWx3 uint8 RGB; mono16 is scaled to 8 bits by its top byte."""
    pixels = image_to_numpy(msg)
    if pixels.dtype == np.uint16:
        pixels = (pixels >> 8).astype(np.uint8)
    code = _TO_RGB[msg.encoding]
    return np.ascontiguousarray(pixels) if code is None else cv2.cvtColor(pixels, code)


def _format_kind(fmt: str) -> str | None:
    """What a ``CompressedImage.format`` names: image_transport writes "jpeg", "png" or
    "<encoding>; jpeg compressed <encoding>"; None when it names neither (empty: sniff the data)."""
    text = fmt.lower()
    if "compresseddepth" in text.replace(" ", ""):
        return "depth"
    kinds = [kind for kind, names in (("jpeg", ("jpeg", "jpg")), ("png", ("png",))) if any(n in text for n in names)]
    return kinds[0] if len(kinds) == 1 else None


def compressed_to_rgb(msg: CompressedImage, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """Decode a jpeg/png ``CompressedImage`` to HxWx3 uint8 RGB.

    The ``format`` field must agree with the data, and the header must allow the decode (a 140 KB
    PNG can claim 12000x12000, a 98 kB JPEG can hold 2000 scans of 4096x2160) before anything is
    decoded.
    """
    buffer = as_bytes(msg.data)
    if buffer.size == 0:
        raise ImageConversionError(f"compressed image ({msg.format!r}) has no data")
    kind = image_kind(buffer)
    if kind is None:
        raise ImageConversionError(f"compressed image ({msg.format!r}) is neither JPEG nor PNG data")
    named = _format_kind(msg.format)
    if named == "depth":
        raise ImageConversionError(f"compressed depth images are not supported ({msg.format!r})")
    if msg.format.strip() and named != kind:
        raise ImageConversionError(f"format {msg.format!r} does not match the {kind.upper()} data")
    return cv2.cvtColor(decode_bgr(buffer, max_pixels), cv2.COLOR_BGR2RGB)


def message_to_rgb(msg: Image | CompressedImage, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    if isinstance(msg, CompressedImage):
        return compressed_to_rgb(msg, max_pixels)
    check_pixels(int(msg.width), int(msg.height), max_pixels)
    return image_to_rgb(msg)


def rgb_to_image(rgb: np.ndarray, header: Header | None = None, encoding: str = "rgb8") -> Image:
    """An ``Image`` with tightly packed rows from HxWx3 RGB (or HxW grey for mono encodings)."""
    if encoding not in _LAYOUTS:
        raise ImageConversionError(f"unsupported encoding {encoding!r}")
    dtype, channels = _LAYOUTS[encoding]
    pixels = _from_rgb(np.asarray(rgb), encoding, channels)
    if dtype == np.uint16 and pixels.dtype == np.uint8:
        pixels = pixels.astype(np.uint16) * 257  # 8-bit grey spans the full 16-bit range
    pixels = np.ascontiguousarray(pixels.astype(dtype, copy=False))
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(pixels.shape[0]), int(pixels.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = msg.width * channels * dtype.itemsize
    msg.data = pixels.astype(pixels.dtype.newbyteorder("<"), copy=False).tobytes()  # is_bigendian = 0
    return msg


def rgb_to_compressed(
    rgb: np.ndarray, header: Header | None = None, fmt: str = "jpeg", quality: int = 90
) -> CompressedImage:
    """A ``CompressedImage`` (jpeg or png) from HxWx3 RGB, as cv_bridge's ``cv2_to_compressed_imgmsg``
    makes one: for a client that publishes a compressed camera to the nodes."""
    if fmt not in ("jpeg", "png"):
        raise ImageConversionError(f"unsupported compressed format {fmt!r} (jpeg, png)")
    bgr = cv2.cvtColor(_as_rgb8(np.asarray(rgb)), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, encoded = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", bgr, params)
    if not ok:
        raise ImageConversionError(f"could not encode a {bgr.shape} image as {fmt}")
    msg = CompressedImage()
    if header is not None:
        msg.header = header
    msg.format = fmt
    msg.data = encoded.tobytes()
    return msg


def _as_rgb8(rgb: np.ndarray) -> np.ndarray:
    if rgb.ndim == 2:
        rgb = cv2.cvtColor(rgb, cv2.COLOR_GRAY2RGB)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ImageConversionError(f"expected HxWx3 uint8 RGB, got shape {rgb.shape} dtype {rgb.dtype}")
    return rgb


def _from_rgb(rgb: np.ndarray, encoding: str, channels: int) -> np.ndarray:
    if channels == 1:
        if rgb.ndim == 3:
            rgb = cv2.cvtColor(_as_rgb8(rgb), cv2.COLOR_RGB2GRAY)
        if rgb.ndim != 2:
            raise ImageConversionError(f"cannot make {encoding} from shape {rgb.shape}")
        return rgb
    rgb = _as_rgb8(rgb)
    conversions = {
        "rgb8": None,
        "8UC3": cv2.COLOR_RGB2BGR,
        "bgr8": cv2.COLOR_RGB2BGR,
        "rgba8": cv2.COLOR_RGB2RGBA,
        "bgra8": cv2.COLOR_RGB2BGRA,
    }
    code = conversions[encoding]
    return rgb if code is None else cv2.cvtColor(rgb, code)
