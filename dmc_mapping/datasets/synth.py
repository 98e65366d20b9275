"""``dmc-mapping synth``: synthetic traversals of one route with known scene classes, as bags.

Each traversal renders the same world (:mod:`~dmc_mapping.datasets.synth_world`, drawn by
:mod:`~dmc_mapping.datasets.synth_render`) under its own lighting, colour balance, haze, sensor
noise and a small viewpoint shift, so a map built from one traversal can be localised against
another with ground truth known exactly. This module writes them: one bag and ``labels.csv`` per
traversal, reference images per class from a held-out world, and the command line. Everything
derives from the seed through fixed-order numpy generators and fixed stamps: the same arguments
give bit-identical bags.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.geodesy import headings_from_track, yaw_to_quaternion
from dmc_mapping.datasets.synth_render import render_frame
from dmc_mapping.datasets.synth_world import (
    ALL_CLASSES,
    SCENE_CLASSES,
    STEP_M,
    Appearance,
    World,
    build_world,
    odometry_track,
    route_length,
    traversal_frames,
)

EPOCH_NS = 1_700_000_000 * 1_000_000_000   # fixed start stamp: bags never depend on the wall clock
TRAVERSAL_SPACING_NS = 86_400 * 1_000_000_000  # traversals are "recorded" a day apart
FRAME_PERIOD_NS = 100_000_000              # 10 Hz camera


@dataclass(frozen=True)
class SynthConfig:
    out: Path
    traversals: int = 3
    frames: int = 150
    seed: int = 7
    size: tuple[int, int] = (320, 240)
    compressed: bool = True
    jpeg_quality: int = 85
    references_per_class: int = 8
    storage: str = "mcap"
    overwrite: bool = False

    def validate(self) -> None:
        if self.traversals < 1:
            raise ValueError("--traversals must be at least 1")
        if self.frames < 10:
            raise ValueError("--frames must be at least 10 (a route shorter than one place)")
        if self.size[0] < 32 or self.size[1] < 24:
            raise ValueError(f"--size {self.size[0]}x{self.size[1]} is too small (at least 32x24)")
        if self.references_per_class < 1:
            raise ValueError("--references-per-class must be at least 1")


def write_traversal(config: SynthConfig, world: World, index: int, progress: Any = None) -> dict[str, int]:
    """One traversal's bag and labels.csv; returns counts per class."""
    from dmc_mapping.datasets.bag_io import BagWriter
    from dmc_mapping.datasets.labels import write_labels

    appearance = Appearance.sample(config.seed, index)
    path = config.out / f"traversal_{index}"
    frames = list(traversal_frames(world, appearance, config.frames))
    positions = np.array([s for _, s, _ in frames])
    track = odometry_track(world, positions, appearance.lateral)
    yaws = headings_from_track(track)
    counts: dict[str, int] = {}
    speed = STEP_M * 1e9 / FRAME_PERIOD_NS
    with BagWriter(path, storage=config.storage, compressed=config.compressed, jpeg_quality=config.jpeg_quality) as bag:
        for (i, s, label), point, yaw in zip(frames, track, yaws, strict=True):
            stamp = EPOCH_NS + index * TRAVERSAL_SPACING_NS + i * FRAME_PERIOD_NS
            rng = np.random.default_rng([config.seed, index, i, 0xF4A3])
            image = render_frame(world, appearance, s, config.size, rng)
            bag.write_odometry(stamp, (float(point[0]), float(point[1]), 0.0), yaw_to_quaternion(float(yaw)), "map", speed)
            bag.write_label(stamp, label)
            bag.write_image(stamp, image)
            counts[label] = counts.get(label, 0) + 1
            if progress is not None:
                progress.update(1)
    write_labels(path / "labels.csv", [(i, label) for i, _, label in frames], key="frame")
    return counts


def write_references(config: SynthConfig, progress: Any = None) -> dict[str, int]:
    """``scene_classes/<class>/*.png`` from a held-out world and appearance (never a bag frame)."""
    import cv2

    ref_frames = max(config.frames, 60 * len(SCENE_CLASSES))
    world = build_world(config.seed, route_length(ref_frames), world_id=1)
    per_class: dict[str, list[float]] = {c: [] for c in ALL_CLASSES}
    s = 0.0
    while s < route_length(ref_frames) - STEP_M:
        per_class[world.label_at(s)].append(s)
        s += STEP_M / 2
    out = config.out / "scene_classes"
    written: dict[str, int] = {}
    for c_index, cls in enumerate(ALL_CLASSES):
        candidates = per_class[cls]
        if not candidates:
            continue
        folder = out / cls
        folder.mkdir(parents=True, exist_ok=True)
        n = min(config.references_per_class, len(candidates))
        picks = np.linspace(0, len(candidates) - 1, n).round().astype(int)
        for k, pick in enumerate(picks):
            # each reference gets its own conditions, all different from the bags' traversals
            appearance = Appearance.sample(config.seed, 1000 + 97 * c_index + k)
            rng = np.random.default_rng([config.seed, 1000, c_index, k])
            image = render_frame(world, appearance, candidates[int(pick)], config.size, rng)
            ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
            if not ok:
                raise RuntimeError("PNG encoding failed")
            (folder / f"{cls}_{k:02d}.png").write_bytes(buf.tobytes())
            if progress is not None:
                progress.update(1)
        written[cls] = n
    return written


def prepare_output(out: Path, overwrite: bool) -> None:
    """Refuse to mix with an earlier run unless ``overwrite``; then remove what synth writes."""
    ours = sorted(out.glob("traversal_*")) + ([out / "scene_classes"] if (out / "scene_classes").exists() else [])
    if ours and not overwrite:
        raise FileExistsError(f"{out} already holds {ours[0].name} (use --overwrite to regenerate)")
    for path in ours:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def generate(config: SynthConfig, show_progress: bool = True) -> dict[str, dict[str, int]]:
    """Write every traversal and the reference classes; returns class counts per output."""
    from tqdm import tqdm

    config.validate()
    prepare_output(config.out, config.overwrite)
    world = build_world(config.seed, route_length(config.frames))
    total = config.traversals * config.frames + config.references_per_class * len(ALL_CLASSES)
    summary: dict[str, dict[str, int]] = {}
    with tqdm(total=total, desc="synth", unit="frame", disable=not show_progress) as bar:
        for k in range(config.traversals):
            summary[f"traversal_{k}"] = write_traversal(config, world, k, bar)
        summary["scene_classes"] = write_references(config, bar)
    return summary


# ------------------------------------------------------------------------------------------ CLI
def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WIDTHxHEIGHT") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size {text!r} must be positive")
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SynthConfig(Path("."))
    parser.add_argument("--out", type=Path, required=True, help="output folder (traversal_<k>/ bags, scene_classes/)")
    parser.add_argument("--traversals", type=int, default=d.traversals, help="traversals of the route (default %(default)s)")
    parser.add_argument("--frames", type=int, default=d.frames,
                        help="frames per traversal (1.5 m apart) (default %(default)s)")
    parser.add_argument("--seed", type=int, default=d.seed, help="route and appearance seed (default %(default)s)")
    parser.add_argument("--size", type=parse_size, default=d.size, help="image WIDTHxHEIGHT (default 320x240)")
    parser.add_argument("--compressed", action=argparse.BooleanOptionalAction, default=d.compressed,
                        help="JPEG CompressedImage on /camera/image_raw/compressed (default) or raw rgb8 Image")
    parser.add_argument("--jpeg-quality", type=int, default=d.jpeg_quality, help="JPEG quality (default %(default)s)")
    parser.add_argument("--references-per-class", type=int, default=d.references_per_class,
                        help="reference examples per class in scene_classes/ (default %(default)s)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default=d.storage, help="rosbag2 storage (default mcap)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier synth output in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dmc_mapping.datasets.bag_io import BagError

    config = SynthConfig(out=args.out, traversals=args.traversals, frames=args.frames, seed=args.seed, size=args.size,
                         compressed=args.compressed, jpeg_quality=args.jpeg_quality,
                         references_per_class=args.references_per_class, storage=args.storage, overwrite=args.overwrite)
    try:
        summary = generate(config, show_progress=not args.quiet)
    except (ValueError, FileExistsError, BagError, OSError) as exc:
        print(f"dmc-mapping synth: {exc}", file=sys.stderr)
        return 2
    for name, counts in summary.items():
        print(f"{name}: " + ", ".join(f"{c} {n}" for c, n in sorted(counts.items())))
    return 0
