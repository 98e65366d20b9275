"""Image / CompressedImage <-> numpy for every supported encoding, padding and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers_images import bmp_claiming, png_claiming, repeated_scan_jpeg
from sensor_msgs.msg import CompressedImage, Image

from dmc_mapping.core.image_decoding import (
    MAX_JPEG_SCANS,
    ImageDecodeError,
    as_bytes,
    check_decodable,
    jpeg_header,
    read_rgb,
)
from dmc_mapping.ros.image_conversion import (
    SUPPORTED_ENCODINGS,
    ImageConversionError,
    compressed_to_rgb,
    image_to_numpy,
    image_to_rgb,
    message_to_rgb,
    rgb_to_compressed,
    rgb_to_image,
)

RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)


def _raw(encoding: str, pixels: np.ndarray, pad: int = 0, bigendian: bool = False) -> Image:
    """A message built by hand (not by the code under test), rows padded by ``pad`` bytes."""
    height, width = pixels.shape[:2]
    row = pixels.reshape(height, -1)
    if pixels.dtype == np.uint16:
        row = pixels.astype(">u2" if bigendian else "<u2").reshape(height, -1).view(np.uint8)
    padded = np.zeros((height, row.shape[1] + pad), np.uint8)
    padded[:, : row.shape[1]] = row
    return Image(
        height=height, width=width, encoding=encoding, is_bigendian=int(bigendian),
        step=padded.shape[1], data=padded.tobytes(),
    )


@pytest.mark.parametrize(
    ("encoding", "stored"),
    [
        ("rgb8", RGB),
        ("bgr8", RGB[..., ::-1]),
        ("8UC3", RGB[..., ::-1]),
        ("rgba8", np.dstack([RGB, np.full(RGB.shape[:2], 255, np.uint8)])),
        ("bgra8", np.dstack([RGB[..., ::-1], np.full(RGB.shape[:2], 9, np.uint8)])),
    ],
)
@pytest.mark.parametrize("pad", [0, 3])
def test_colour_encodings_become_rgb(encoding: str, stored: np.ndarray, pad: int) -> None:
    np.testing.assert_array_equal(image_to_rgb(_raw(encoding, np.ascontiguousarray(stored), pad)), RGB)


@pytest.mark.parametrize("encoding", ["mono8", "8UC1"])
def test_mono8_is_replicated_to_three_channels(encoding: str) -> None:
    grey = RGB[..., 0].copy()
    rgb = image_to_rgb(_raw(encoding, grey, pad=1))
    assert rgb.shape == (5, 7, 3)
    for channel in range(3):
        np.testing.assert_array_equal(rgb[..., channel], grey)


@pytest.mark.parametrize("bigendian", [False, True])
def test_mono16_keeps_values_and_scales_to_8_bits(bigendian: bool) -> None:
    grey = RNG.integers(0, 65536, size=(4, 6), dtype=np.uint16)
    msg = _raw("mono16", grey, pad=2, bigendian=bigendian)
    np.testing.assert_array_equal(image_to_numpy(msg), grey)
    np.testing.assert_array_equal(image_to_rgb(msg)[..., 1], (grey >> 8).astype(np.uint8))


@pytest.mark.parametrize("encoding", SUPPORTED_ENCODINGS)
def test_round_trip_through_every_encoding(encoding: str) -> None:
    msg = rgb_to_image(RGB, encoding=encoding)
    back = image_to_rgb(msg)
    if encoding in ("mono8", "8UC1", "mono16"):
        np.testing.assert_array_equal(back[..., 0], cv2.cvtColor(RGB, cv2.COLOR_RGB2GRAY))
    else:
        np.testing.assert_array_equal(back, RGB)


@pytest.mark.parametrize(
    ("msg", "needle"),
    [
        (Image(height=2, width=2, encoding="yuv422", step=4, data=bytes(8)), "unsupported encoding"),
        (Image(height=2, width=2, encoding="rgb8", step=6, data=bytes(11)), "data holds 11 bytes"),
        (Image(height=2, width=2, encoding="rgb8", step=5, data=bytes(10)), "step 5 is shorter"),
        (Image(height=0, width=2, encoding="rgb8", step=6, data=b""), "empty image"),
        (Image(height=2, width=2, encoding="mono16", step=4, data=bytes(9)), "data holds 9 bytes"),
    ],
)
def test_malformed_images_raise_a_clear_error(msg: Image, needle: str) -> None:
    with pytest.raises(ImageConversionError, match=needle):
        image_to_rgb(msg)


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_round_trip(fmt: str) -> None:
    smooth = np.repeat(np.repeat(RGB, 8, axis=0), 8, axis=1)
    msg = rgb_to_compressed(smooth, fmt=fmt, quality=95)
    assert msg.format == fmt
    back = message_to_rgb(msg)
    assert back.shape == smooth.shape
    tolerance = 0 if fmt == "png" else 40
    assert np.abs(back.astype(int) - smooth.astype(int)).mean() <= tolerance


@pytest.mark.parametrize("data", [b"", b"not an image at all"])
def test_undecodable_compressed_image_raises(data: bytes) -> None:
    with pytest.raises(ImageConversionError):
        compressed_to_rgb(CompressedImage(format="jpeg", data=data))


def test_writing_refuses_non_rgb_arrays() -> None:
    with pytest.raises(ImageConversionError):
        rgb_to_image(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ImageConversionError):
        rgb_to_compressed(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ImageConversionError):
        rgb_to_compressed(RGB, fmt="webp")


# --- decoding cost (core.image_decoding, which every reader uses) ------------------------------


def test_a_progressive_jpeg_of_2000_scans_is_refused_before_decoding() -> None:
    """98 kB, 4096x2160: inside max_image_pixels, but its decode passes over the image 2000 times."""
    data = repeated_scan_jpeg(4096, 2160, 2000)
    assert len(data) < 120_000 and jpeg_header(as_bytes(data)) == (4096, 2160, 2000)
    with pytest.raises(ImageConversionError, match="2000 scans costs more to decode"):
        compressed_to_rgb(CompressedImage(format="jpeg", data=data))


def test_an_ordinary_progressive_jpeg_and_a_many_scan_small_one_still_decode() -> None:
    four_k = cv2.imencode(".jpg", np.zeros((2160, 4096, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1]
    assert check_decodable(four_k) == (4096, 2160)  # its 10 scans are within budget
    small = repeated_scan_jpeg(64, 48, MAX_JPEG_SCANS)  # the scan limit, on an image that is cheap per scan
    assert compressed_to_rgb(CompressedImage(format="jpeg", data=small)).shape == (48, 64, 3)
    with pytest.raises(ImageConversionError, match=f"{MAX_JPEG_SCANS + 1} scans"):
        compressed_to_rgb(CompressedImage(format="jpeg", data=repeated_scan_jpeg(64, 48, MAX_JPEG_SCANS + 1)))


def test_the_scan_budget_follows_max_image_pixels() -> None:
    """16 passes over max_image_pixels: 40 scans of 640x480 fit a 4K limit, not a VGA one."""
    data = as_bytes(repeated_scan_jpeg(640, 480, 40))
    assert check_decodable(data) == (640, 480)
    with pytest.raises(ImageDecodeError, match="40 scans"):
        check_decodable(data, max_pixels=640 * 480)


@pytest.mark.parametrize(("data", "needle"), [
    (png_claiming(12000, 12000), "12000x12000 = 144000000 pixels"),
    (bmp_claiming(5000, 5000), "5000x5000 = 25000000 pixels"),
    (bmp_claiming(20000, 20000), "400000000 pixels"),
    (b"BM" + bytes(60), "not an image"),
])  # fmt: skip
def test_image_files_are_sized_from_their_header_and_refused_undecoded(tmp_path, data: bytes, needle: str) -> None:
    path = tmp_path / "frame.png"
    path.write_bytes(data)
    with pytest.raises(ImageDecodeError, match=needle):
        read_rgb(path)


def test_image_files_of_every_folder_format_are_read(tmp_path) -> None:
    for suffix in (".png", ".jpg", ".bmp", ".ppm", ".tiff", ".webp"):
        path = tmp_path / f"frame{suffix}"
        assert cv2.imwrite(str(path), cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR))
        assert read_rgb(path).shape == RGB.shape, suffix
    with pytest.raises(ImageDecodeError, match="cannot read"):
        read_rgb(tmp_path / "absent.png")
