"""``dmc-mapping scene-classes``: reference examples from a labelled traversal (Algorithm 1, step 1).

The paper defines each scene class by example images selected from the map data. This exports a
``fraction`` of every labelled class's frames (``undefined_fraction`` of the ``undefined`` ones),
spread evenly along the traversal so every instance of a class is represented, as
``OUT/<class>/<class>_<stamp_ns>.png`` — the folder layout the scene classifier reads. The chosen
stamps are listed in ``OUT/selection.csv`` so an evaluation can keep them out of its test frames.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.datasets.bag_io import BagError, iter_images, read_labels_from_bag, remove_output
from dmc_mapping.datasets.labels import LabelError, read_labels

UNDEFINED = "undefined"


@dataclass(frozen=True)
class ExportOptions:
    fraction: float = 0.25
    undefined_fraction: float = 0.1
    max_per_class: int = 0          # 0 = no limit

    def validate(self) -> None:
        for name, value in (("--fraction", self.fraction), ("--undefined-fraction", self.undefined_fraction)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} {value} is not in [0, 1]")
        if self.max_per_class < 0:
            raise ValueError(f"--max-per-class {self.max_per_class} must be >= 0")


def select_evenly(count: int, fraction: float, limit: int = 0) -> list[int]:
    """Indices of ``round(fraction * count)`` items (at least one when fraction > 0) spread evenly."""
    if count == 0 or fraction <= 0.0:
        return []
    n = max(1, round(fraction * count))
    if limit:
        n = min(n, limit)
    return sorted({int(i) for i in np.linspace(0, count - 1, n).round()})


def export_scene_classes(bag: Path, out: Path, labels_csv: Path | None = None, options: ExportOptions | None = None,
                         overwrite: bool = False) -> dict[str, int]:
    """Write the reference folders; returns examples written per class."""
    import cv2

    options = options or ExportOptions()
    options.validate()
    stamps = image_stamps(bag)
    if labels_csv is not None:
        labels = read_labels(labels_csv)
        found = [labels.label_for(index, stamp) for index, stamp in enumerate(stamps)]
    else:
        by_stamp = read_labels_from_bag(bag)
        if not by_stamp:
            raise LabelError(f"bag {bag} has no /ground_truth/scene labels; give --labels CSV")
        found = [by_stamp.get(stamp) for stamp in stamps]
    frames_by_class: dict[str, list[int]] = defaultdict(list)    # class -> stamps in bag order
    for stamp, label in zip(stamps, found, strict=True):
        if label is not None:
            frames_by_class[label].append(stamp)
    if not frames_by_class:
        raise LabelError(f"no image of {bag} has a label")
    chosen: dict[int, str] = {}
    for cls, class_stamps in frames_by_class.items():
        fraction = options.undefined_fraction if cls == UNDEFINED else options.fraction
        for i in select_evenly(len(class_stamps), fraction, options.max_per_class):
            chosen[class_stamps[i]] = cls
    if out.exists() and any(out.iterdir()):
        remove_output(out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, int] = defaultdict(int)
    rows = []
    for stamp, rgb in iter_images(bag):
        cls = chosen.get(stamp)
        if cls is None:
            continue
        folder = out / cls
        folder.mkdir(exist_ok=True)
        name = f"{cls}_{stamp}.png"
        if not cv2.imwrite(str(folder / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write {folder / name}")
        written[cls] += 1
        rows.append((stamp, cls, f"{cls}/{name}"))
    with open(out / "selection.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(["stamp_ns", "class", "file"])
        writer.writerows(rows)
    return dict(sorted(written.items()))


def image_stamps(bag: Path) -> list[int]:
    """Image stamps in bag order without decoding pixels (the selection pass)."""
    from dmc_mapping.datasets.bag_io import iter_messages, summarize

    topic = summarize(bag, require_odom=False).image_topic
    return [stamp_to_ns(msg.header.stamp) for _, _, msg in iter_messages(bag, (topic or "",))]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ExportOptions()
    parser.add_argument("bag", type=Path, help="a labelled traversal (rosbag2)")
    parser.add_argument("--labels", type=Path, help="labels csv (frame,class or stamp_ns,class); default: the bag's "
                                                    "/ground_truth/scene")
    parser.add_argument("--out", type=Path, required=True, help="output folder: OUT/<class>/*.png")
    parser.add_argument("--fraction", type=float, default=d.fraction, help="share of each class's frames (default 0.25)")
    parser.add_argument("--undefined-fraction", type=float, default=d.undefined_fraction,
                        help="share of the undefined frames (default 0.1)")
    parser.add_argument("--max-per-class", type=int, default=0, help="at most this many per class (0 = no limit)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")


def run(args: argparse.Namespace) -> int:
    options = ExportOptions(args.fraction, args.undefined_fraction, args.max_per_class)
    try:
        written = export_scene_classes(args.bag, args.out, args.labels, options, args.overwrite)
    except (ValueError, BagError, LabelError, OSError) as exc:
        print(f"dmc-mapping scene-classes: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: " + ", ".join(f"{cls} {n}" for cls, n in written.items()))
    return 0
