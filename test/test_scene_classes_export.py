"""dmc-mapping scene-classes: reference folders exported from a labelled traversal."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import pytest

from dmc_mapping.datasets import scene_classes, synth
from dmc_mapping.datasets.bag_io import iter_images
from dmc_mapping.datasets.labels import LabelError, read_labels, write_labels
from dmc_mapping.datasets.scene_classes import ExportOptions, export_scene_classes, select_evenly


@pytest.fixture(scope="module")
def traversal(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export")
    synth.generate(synth.SynthConfig(out=out, traversals=1, frames=80, size=(64, 48), references_per_class=1,
                                     compressed=False), show_progress=False)
    return out / "traversal_0"


def test_select_evenly() -> None:
    assert select_evenly(8, 0.25) == [0, 7]
    assert len(select_evenly(10, 0.5)) == 5 and select_evenly(10, 0.5)[0] == 0 and select_evenly(10, 0.5)[-1] == 9
    assert select_evenly(3, 0.01) == [0]                      # at least one example per class
    assert select_evenly(0, 0.5) == [] and select_evenly(5, 0.0) == []
    assert len(select_evenly(100, 0.5, limit=3)) == 3


def test_export_takes_fractions_per_class_from_the_bag_labels(traversal: Path, tmp_path: Path) -> None:
    labels = read_labels(traversal / "labels.csv")
    counts = {c: sum(1 for v in labels.by_key.values() if v == c) for c in labels.classes}
    written = export_scene_classes(traversal, tmp_path / "classes", options=ExportOptions(0.25, 0.1))
    assert set(written) == set(counts)
    for cls, n in counts.items():
        expected = max(1, round((0.1 if cls == "undefined" else 0.25) * n))
        assert written[cls] == expected, cls
        assert len(list((tmp_path / "classes" / cls).glob("*.png"))) == expected
    # the exported pixels are the bag's pixels (raw bag: lossless PNG round trip)
    import cv2

    frames = dict(iter_images(traversal))
    with open(tmp_path / "classes" / "selection.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == sum(written.values())
    for row in rows:
        image = cv2.cvtColor(cv2.imread(str(tmp_path / "classes" / row["file"])), cv2.COLOR_BGR2RGB)
        assert np.array_equal(image, frames[int(row["stamp_ns"])])
        assert labels.label_for(list(frames).index(int(row["stamp_ns"])), 0) == row["class"]


def test_labels_csv_overrides_and_output_is_protected(traversal: Path, tmp_path: Path) -> None:
    csv_path = tmp_path / "labels.csv"
    write_labels(csv_path, [(i, "bridge" if i < 10 else "undefined") for i in range(80)], key="frame")
    written = export_scene_classes(traversal, tmp_path / "out", csv_path, ExportOptions(0.5, 0.0))
    assert written == {"bridge": 5}
    parser = argparse.ArgumentParser()
    scene_classes.add_arguments(parser)
    args = parser.parse_args([str(traversal), "--labels", str(csv_path), "--out", str(tmp_path / "out")])
    assert scene_classes.run(args) == 2                                  # exists, no --overwrite
    assert scene_classes.run(parser.parse_args([*map(str, [traversal, "--out", tmp_path / "out"]), "--overwrite",
                                                "--fraction", "2"])) == 2
    assert scene_classes.run(parser.parse_args([str(traversal), "--out", str(tmp_path / "out"), "--overwrite"])) == 0


def test_unlabelled_bag_needs_a_labels_csv(tmp_path: Path) -> None:
    from dmc_mapping.datasets.bag_io import BagWriter

    bag = tmp_path / "bag"
    with BagWriter(bag) as writer:
        writer.write_odometry(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        writer.write_image(1, np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(LabelError, match="--labels"):
        export_scene_classes(bag, tmp_path / "out")
