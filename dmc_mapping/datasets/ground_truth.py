"""Ground truth of a traversal bag, and a map store built from it (the distance baseline).

Labels come from ``/ground_truth/scene`` (else ``labels.csv``), positions and path length from
the whole odometry, with no glitch filter: ground truth is taken as recorded. Errors are
:class:`~dmc_mapping.datasets.sample_bags.SampleError`: unusable ground truth is an unusable sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmc_mapping.core.sampling import UNDEFINED_CLASS
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import Keyframe, MapStoreError, VisualMap
from dmc_mapping.datasets.bag_io import LABEL_TOPIC, BagError, bag_trajectory, iter_images, iter_messages, summarize
from dmc_mapping.datasets.labels import LabelError, read_labels
from dmc_mapping.datasets.sample_bags import SampleError


@dataclass(frozen=True)
class TraversalTruth:
    """Per image of a traversal, in bag order: stamp, ground-truth class, odometry position, path length."""

    stamps: np.ndarray  # int64 [N]
    labels: list[str]
    positions: np.ndarray  # float [N, 3]; NaN where no odometry covers the stamp
    path: np.ndarray  # float [N]; metres along the odometry path, NaN likewise
    orientations: np.ndarray  # float [N, 4] quaternions x, y, z, w; NaN likewise

    def __len__(self) -> int:
        return int(self.stamps.size)

    @property
    def is_scene(self) -> np.ndarray:
        return np.array([label != UNDEFINED_CLASS for label in self.labels], dtype=bool)

    def index_of(self) -> dict[int, int]:
        return {int(s): i for i, s in enumerate(self.stamps)}


def read_truth(bag: Path) -> TraversalTruth:
    """Ground truth of a bag (see the module docstring); a frame without a label counts as undefined."""
    try:
        summary = summarize(bag)
        trajectory = bag_trajectory(bag, max_jump_m=1.0e9)  # as recorded: no glitch filter
        topics = tuple(t for t in (summary.image_topic, summary.label_topic) if t)
        stamps: list[int] = []
        bag_labels: dict[int, str] = {}
        for topic, _, msg in iter_messages(bag, topics):
            if topic == summary.image_topic:
                stamps.append(stamp_to_ns(msg.header.stamp))
            elif topic == LABEL_TOPIC and msg.status:
                bag_labels[stamp_to_ns(msg.header.stamp)] = msg.status[0].message
    except BagError as exc:
        raise SampleError(str(exc)) from None
    if bag_labels:
        labels = [bag_labels.get(s, UNDEFINED_CLASS) for s in stamps]
    else:
        try:
            csv_labels = read_labels(bag / "labels.csv")
        except LabelError as exc:
            raise SampleError(str(exc)) from None
        labels = [csv_labels.label_for(i, s) or UNDEFINED_CLASS for i, s in enumerate(stamps)]
    positions = np.full((len(stamps), 3), np.nan)
    orientations = np.full((len(stamps), 4), np.nan)
    path = np.full(len(stamps), np.nan)
    for i, stamp in enumerate(stamps):
        pose = trajectory.pose_at(stamp)
        if pose is not None:
            positions[i], orientations[i] = pose.position, pose.orientation
            path[i] = trajectory.path_position_at(stamp)
    return TraversalTruth(np.array(stamps, dtype=np.int64), labels, positions, path, orientations)


def remove_map(path: Path) -> None:
    """Remove a map store and its SQLite side files, so the next run rebuilds it instead of appending."""
    for suffix in ("", "-wal", "-shm", "-journal"):
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file() or candidate.is_symlink():
            candidate.unlink()


def write_truth_map(path: Path, bag: Path, truth: TraversalTruth, chosen: np.ndarray) -> int:
    """A map store holding the ``chosen`` frames of ``bag`` as keyframes (reason ``distance``), with
    their ground-truth poses and classes; returns the number of keyframes written."""
    wanted = {int(truth.stamps[i]): int(i) for i in chosen}
    remove_map(path)
    previous: float | None = None
    try:
        with VisualMap.open(path, "create") as store:
            for stamp, rgb in iter_images(bag):
                i = wanted.get(stamp)
                if i is None:
                    continue
                position, orientation = truth.positions[i], truth.orientations[i]
                store.append(Keyframe(
                    stamp_ns=stamp, frame_id="camera", position=tuple(position), orientation=tuple(orientation),
                    scene_class=truth.labels[i], score=math.nan, memorability=math.nan, reason="distance",
                    distance_since_last=0.0 if previous is None else float(truth.path[i]) - previous,
                    path_position=float(truth.path[i]), image=rgb,
                ))  # fmt: skip
                previous = float(truth.path[i])
            return len(store)
    except (BagError, MapStoreError, ValueError) as exc:
        raise SampleError(f"cannot write the distance-interval map {path}: {exc}") from None
