"""Synthetic routes: determinism, bag contents, labels, references, and class separability."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from dmc_mapping.core.trajectory import odometry_to_pose, stamp_to_ns
from dmc_mapping.datasets import synth
from dmc_mapping.datasets.bag_io import (
    COMPRESSED_IMAGE_TOPIC,
    IMAGE_TOPIC,
    LABEL_TOPIC,
    ODOM_TOPIC,
    iter_images,
    iter_messages,
    read_labels_from_bag,
    summarize,
)
from dmc_mapping.datasets.labels import read_labels
from dmc_mapping.datasets.synth_world import ALL_CLASSES, STEP_M, UNDEFINED

SMALL = dict(traversals=2, frames=40, seed=3, size=(96, 72), references_per_class=2)


def _hashes(root: Path) -> dict[str, str]:
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "small"
    synth.generate(synth.SynthConfig(out=out, **SMALL), show_progress=False)
    return out


def test_same_arguments_give_bit_identical_output(small: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    synth.generate(synth.SynthConfig(out=again, **SMALL), show_progress=False)
    assert _hashes(small) == _hashes(again)
    other = tmp_path / "other"
    synth.generate(synth.SynthConfig(out=other, **{**SMALL, "seed": 4}), show_progress=False)
    assert _hashes(other)["traversal_0/traversal_0.mcap"] != _hashes(small)["traversal_0/traversal_0.mcap"]


def test_bag_has_images_odometry_and_labels_at_equal_stamps(small: Path) -> None:
    bag = small / "traversal_0"
    summary = summarize(bag)
    assert summary.image_topic == COMPRESSED_IMAGE_TOPIC
    assert {t: n for t, (_, n) in summary.topics.items()} == {COMPRESSED_IMAGE_TOPIC: 40, ODOM_TOPIC: 40, LABEL_TOPIC: 40}
    order, stamps, positions, yaws = [], [], [], []
    for topic, timestamp, msg in iter_messages(bag, (COMPRESSED_IMAGE_TOPIC, ODOM_TOPIC, LABEL_TOPIC)):
        assert stamp_to_ns(msg.header.stamp) == timestamp  # bag time = header stamp
        order.append(topic)
        if topic == ODOM_TOPIC:
            stamps.append(timestamp)
            pose = odometry_to_pose(msg)
            positions.append(pose.position[:2])
            yaws.append(2 * math.atan2(pose.orientation[2], pose.orientation[3]))
            assert msg.header.frame_id == "map" and msg.child_frame_id == "base_link"
    # odometry and label of a frame come before its image
    assert order[:3] == [ODOM_TOPIC, LABEL_TOPIC, COMPRESSED_IMAGE_TOPIC]
    assert np.all(np.diff(stamps) == synth.FRAME_PERIOD_NS)
    assert stamps[0] == synth.EPOCH_NS
    steps = np.diff(np.array(positions), axis=0)
    assert np.linalg.norm(steps, axis=1) == pytest.approx(STEP_M, rel=0.05)
    motion = np.arctan2(steps[:, 1], steps[:, 0])
    assert np.allclose(np.angle(np.exp(1j * (np.array(yaws[:-1]) - motion))), 0.0, atol=0.05)


def test_labels_csv_matches_ground_truth_topic_and_covers_classes(small: Path) -> None:
    bag = small / "traversal_1"
    labels = read_labels(bag / "labels.csv")
    by_stamp = read_labels_from_bag(bag)
    stamps = [s for s, _ in iter_images(bag)]
    assert [labels.by_key[i] for i in range(len(stamps))] == [by_stamp[s] for s in stamps]
    assert set(labels.classes) <= set(ALL_CLASSES)
    assert UNDEFINED in labels.classes and len(labels.classes) >= 2


def test_traversals_differ_in_appearance_but_not_in_route(small: Path) -> None:
    a = [img for _, img in iter_images(small / "traversal_0")]
    b = [img for _, img in iter_images(small / "traversal_1")]
    assert len(a) == len(b) == 40 and a[0].shape == (72, 96, 3)
    assert np.abs(a[5].astype(int) - b[5].astype(int)).mean() > 3.0
    classes = [read_labels(small / f"traversal_{k}" / "labels.csv").classes for k in range(2)]
    assert classes[0] == classes[1]


def test_scene_class_references_are_held_out_renders(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    synth.generate(synth.SynthConfig(out=out, compressed=False, **SMALL), show_progress=False)
    assert summarize(out / "traversal_0").image_topic == IMAGE_TOPIC
    import cv2

    frames = [img for k in range(2) for _, img in iter_images(out / f"traversal_{k}")]
    for cls in ALL_CLASSES:
        files = sorted((out / "scene_classes" / cls).glob("*.png"))
        assert len(files) == 2, cls
        for f in files:
            ref = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
            assert ref.shape == (72, 96, 3)
            assert all(not np.array_equal(ref, frame) for frame in frames)


def test_existing_output_is_refused_without_overwrite(small: Path, tmp_path: Path, capsys) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    synth.add_arguments(parser)
    out = tmp_path / "o"
    args = ["--out", str(out), "--frames", "20", "--traversals", "1", "--size", "64x48", "--references-per-class", "1",
            "--quiet"]
    assert synth.run(parser.parse_args(args)) == 0
    assert synth.run(parser.parse_args(args)) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert synth.run(parser.parse_args([*args, "--overwrite"])) == 0
    assert synth.run(parser.parse_args([*args[:-1], "--frames", "3", "--overwrite"])) == 2
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "x", "--size", "big"])


@pytest.mark.slow
def test_checked_in_sample_is_what_synth_generates(repo_root: Path, tmp_path: Path) -> None:
    """`make bags` output (the CLI defaults) must equal the committed bags/: regenerate and compare."""
    sample = repo_root / "bags"
    if not (sample / "traversal_0").is_dir():
        pytest.skip("bags/ sample is absent")
    synth.generate(synth.SynthConfig(out=tmp_path / "bags"), show_progress=False)
    assert _hashes(tmp_path / "bags") == _hashes(sample)
    assert sum(p.stat().st_size for p in sample.rglob("*") if p.is_file()) < 15 * 1024 * 1024


@pytest.mark.slow
@pytest.mark.real_weights
def test_real_resnet152_separates_the_classes_far_above_chance(repo_root: Path) -> None:
    """Mean-distance rule on L2-normalised pooled ResNet-152 features (resmem preprocessing)."""
    import cv2

    from dmc_mapping.models.engine import get_engine

    sample = repo_root / "bags"
    if not (sample / "traversal_0").is_dir():
        pytest.skip("bags/ sample is absent")
    engine = get_engine(preprocessing="resmem", device="cpu", threads=2)

    def embed(images: list[np.ndarray]) -> np.ndarray:
        f = np.asarray(engine.pooled_features(images), dtype=np.float64)
        return f / np.linalg.norm(f, axis=1, keepdims=True)

    refs = {}
    for cls in ALL_CLASSES:
        files = sorted((sample / "scene_classes" / cls).glob("*.png"))
        refs[cls] = embed([cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in files])
    bag = sample / "traversal_1"
    truth = read_labels_from_bag(bag)
    # every second frame: 75 queries keep every class instance and halve the CPU cost
    stamps, images = zip(*list(iter_images(bag))[::2], strict=True)
    query = embed(list(images))
    scores = np.stack([np.linalg.norm(query[:, None] - refs[c][None], axis=2).mean(axis=1) for c in ALL_CLASSES],
                      axis=1)
    predicted = [ALL_CLASSES[i] for i in scores.argmin(axis=1)]
    actual = [truth[s] for s in stamps]
    per_class = [np.mean([p == c for p, a in zip(predicted, actual, strict=True) if a == c]) for c in ALL_CLASSES]
    balanced = float(np.mean(per_class))
    print(f"balanced accuracy {balanced:.3f}, per class "
          + ", ".join(f"{c} {float(a):.2f}" for c, a in zip(ALL_CLASSES, per_class, strict=True)))
    assert balanced >= 0.5          # chance is 0.2 with five classes
    assert balanced < 0.98          # and the task is not trivial
