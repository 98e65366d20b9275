"""Every reader of image files applies the nodes' limits before decoding (core.image_decoding):
frame folders (convert frames, evaluate scenes), scene-class folders, bags and map images refuse a
decompression bomb or a costly progressive JPEG undecoded, say which file and why, and go on."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers_images import png_claiming, repeated_scan_jpeg

from dmc_mapping.cli import main
from dmc_mapping.core.image_decoding import ImageDecodeError
from dmc_mapping.core.scene_retrieval import read_class_folders
from dmc_mapping.core.visual_map import decode_image as decode_map_image
from dmc_mapping.core.visual_map import encode_image
from dmc_mapping.datasets import bag_io
from dmc_mapping.datasets.labels import Labels
from dmc_mapping.evaluation.scenes import embed_labelled, labelled_frames_from_folder

RNG = np.random.default_rng(3)


def _frames(folder: Path, count: int) -> Path:
    folder.mkdir(parents=True)
    for i in range(count):
        cv2.imwrite(str(folder / f"images-{i:05d}.png"), RNG.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    return folder


def test_convert_frames_leaves_out_a_20000_square_png_undecoded_and_names_it(tmp_path: Path, capsys) -> None:
    images = _frames(tmp_path / "imgs", 4)
    (images / "images-00002.png").write_bytes(png_claiming(20000, 20000))
    status = main(["convert", "frames", "--images", str(images), "--fps", "1", "--quiet", "--out", str(tmp_path / "bag")])
    out, err = capsys.readouterr()
    assert status == 1 and "1 of 4 source frames could not be read" in err
    assert "wrote 3 of 4 frames" in out
    assert "unreadable: images-00002.png: 20000x20000 = 400000000 pixels is more than max_image_pixels" in out


def test_a_scene_class_folder_skips_a_bomb_and_a_costly_jpeg_saying_why(tmp_path: Path) -> None:
    bright = tmp_path / "bright"
    bright.mkdir()
    for i in range(2):
        cv2.imwrite(str(bright / f"{i}.png"), np.full((24, 32, 3), 220, np.uint8))
    (bright / "bomb.png").write_bytes(png_claiming(12000, 12000))
    (bright / "scans.jpg").write_bytes(repeated_scan_jpeg(4096, 2160, 2000))
    folders = read_class_folders(tmp_path)
    assert len(folders.images["bright"]) == 2
    reasons = {skipped.path.name: skipped.reason for skipped in folders.skipped}
    assert "12000x12000 = 144000000 pixels" in reasons["bomb.png"]
    assert "2000 scans costs more to decode" in reasons["scans.jpg"]


def test_a_bag_image_beyond_the_limits_is_a_clear_value_error() -> None:
    header = bag_io.header(1, "camera")
    compressed = bag_io.typestore().types["sensor_msgs/msg/CompressedImage"]
    bomb = compressed(header=header, format="png", data=np.frombuffer(png_claiming(12000, 12000), np.uint8))
    with pytest.raises(ImageDecodeError, match="12000x12000"):
        bag_io.decode_image(bomb)
    good = compressed(header=header, format="png", data=cv2.imencode(".png", np.zeros((24, 32, 3), np.uint8))[1])
    assert bag_io.decode_image(good).shape == (24, 32, 3)
    assert bag_io.decode_image(good, max_pixels=24 * 32).shape == (24, 32, 3)
    with pytest.raises(ImageDecodeError, match="more than max_image_pixels"):
        bag_io.decode_image(good, max_pixels=24 * 32 - 1)


def test_evaluate_scenes_names_the_frames_it_left_out(tmp_path: Path) -> None:
    images = _frames(tmp_path / "frames", 3)
    (images / "images-00001.png").write_bytes(png_claiming(12000, 12000))
    labels = Labels(key="frame", by_key={0: "a", 1: "a", 2: "b"}, source="test")
    data, unreadable = embed_labelled(labelled_frames_from_folder(images, labels),
                                      lambda batch: np.ones((len(batch), 4)), progress=False)  # fmt: skip
    assert data.frames == (0, 2)
    ((key, why),) = unreadable
    assert key == 1 and why.startswith("images-00001.png: 12000x12000")


def test_a_map_image_whose_header_claims_more_than_its_row_is_refused_undecoded() -> None:
    data, height, width, channels, dtype = encode_image(np.zeros((48, 64, 3), np.uint8), "png")
    assert decode_map_image(data, "png", height, width, channels, dtype).shape == (48, 64, 3)
    with pytest.raises(ValueError, match="12000x12000"):
        decode_map_image(png_claiming(12000, 12000), "png", height, width, channels, dtype)
