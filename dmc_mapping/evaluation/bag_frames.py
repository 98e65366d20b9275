"""A traversal bag as the experiments read it: its trajectory, its images with their poses, its labels.

Poses come from :func:`dmc_mapping.datasets.bag_io.bag_trajectory`, the one reader of a bag's
odometry (ground truth reads it too, so it sits in the datasets layer): the score cache's engines
(local and Ray) take their poses and path positions from it, so a frame's pose is the same in
every experiment. Bags are read with :mod:`dmc_mapping.datasets.bag_io` (imported when a bag is
read, so a command's ``--help`` stays light).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.trajectory import Trajectory, stamp_to_ns


@dataclass
class PosedFrame:
    index: int
    stamp_ns: int
    image: np.ndarray
    position: tuple[float, float, float]
    path_position: float


def bag_frames(bag: Path, skipped: Counter[str], max_jump_m: float) -> Iterator[PosedFrame]:
    """Every image of a bag with its interpolated pose; frames without one are counted, not yielded."""
    from dmc_mapping.datasets import bag_io

    trajectory = bag_io.bag_trajectory(bag, max_jump_m, skipped)
    summary = bag_io.summarize(bag)
    for index, (_, _, msg) in enumerate(bag_io.iter_messages(bag, (summary.image_topic,))):
        frame = posed_frame(index, msg, pose_at(trajectory, stamp_to_ns(msg.header.stamp)), skipped)
        if frame is not None:
            yield frame


#: a frame's odometry position and path position, or None where the trajectory does not cover it
FramePose = tuple[tuple[float, float, float], float] | None


def pose_at(trajectory: Trajectory, stamp_ns: int) -> FramePose:
    """The pose a frame gets, apart from its pixels, so a Ray driver can compute it for its workers."""
    pose = trajectory.pose_at(stamp_ns)
    path = trajectory.path_position_at(stamp_ns)
    return None if pose is None or path is None else (pose.position, float(path))


def posed_frame(index: int, msg: Any, pose: FramePose, skipped: Counter[str]) -> PosedFrame | None:
    """One image message decoded with its pose, or None counted in ``skipped`` (a bad image first,
    then a missing pose: every engine counts in this order, so their skip counts agree)."""
    from dmc_mapping.datasets import bag_io

    try:
        image = bag_io.decode_image(msg)
    except ValueError:
        skipped["bad_image"] += 1
        return None
    if pose is None:
        skipped["no_pose"] += 1
        return None
    return PosedFrame(index, stamp_to_ns(msg.header.stamp), image, pose[0], pose[1])


def bag_labels(bag: Path, labels_csv: Path | None) -> tuple[Any, str]:
    """A ``label(frame_index, stamp_ns) -> str`` for a bag, and where the labels came from."""
    from dmc_mapping.datasets import bag_io
    from dmc_mapping.datasets.labels import read_labels

    if labels_csv is not None:
        labels = read_labels(labels_csv)
        return (lambda i, s: labels.label_for(i, s) or ""), str(labels_csv)
    # read the label topic only when the bag has it (asking rosbags for no connection yields them all)
    by_stamp = bag_io.read_labels_from_bag(bag) if bag_io.summarize(bag).label_topic else {}
    if by_stamp:
        return (lambda i, s: by_stamp.get(s, "")), "bag"
    beside = bag / "labels.csv" if bag.is_dir() else None
    if beside is not None and beside.is_file():
        labels = read_labels(beside)
        return (lambda i, s: labels.label_for(i, s) or ""), str(beside)
    return (lambda i, s: ""), ""

