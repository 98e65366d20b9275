"""``dmc-mapping bench mapper``: per-frame cost of the keyframe decision and of the map write.

Goals on the reference machine: ``decide()`` under 1 ms, decide + ``append()`` of a 640x480 RGB
keyframe under 5 ms. The append is measured with every frame accepted (the worst case) for each
image format, and PNG encoder settings are swept so the default can be the fastest lossless one.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from dmc_mapping.core.sampling import KeyframeSampler, Observation, SamplerParams
from dmc_mapping.core.visual_map import IMAGE_FORMATS, Keyframe, VisualMap

DECIDE_GOAL_MS = 1.0
APPEND_GOAL_MS = 5.0
WIDTH, HEIGHT = 640, 480


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=2000, help="decisions to time (default 2000)")
    parser.add_argument(
        "--append-frames", type=int, default=100, help="keyframes written per image format (default 100)"
    )
    parser.add_argument("--image", type=Path, help="a real image to store (resized to 640x480); default: synthetic")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")


def camera_like_image(seed: int = 0) -> np.ndarray:
    """A deterministic 640x480 RGB frame that compresses like a camera image (smooth regions, edges,
    sensor noise), not like white noise (incompressible) or a flat colour (trivially compressible)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    image = np.stack([120 + 80 * np.sin(xx / 90.0), 100 + 60 * np.cos(yy / 70.0), 90 + 0.2 * xx], axis=-1)
    for _ in range(40):
        x, y = rng.integers(0, WIDTH), rng.integers(0, HEIGHT)
        w, h = rng.integers(10, 160), rng.integers(10, 120)
        image[y : y + h, x : x + w] = rng.uniform(0, 255, 3)
    image += rng.normal(0.0, 4.0, image.shape)
    image = cv2.GaussianBlur(image, (0, 0), 1.2)
    return np.clip(image, 0, 255).astype(np.uint8)


def _load_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(cv2.resize(bgr, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)


def _summary(samples_ns: list[int]) -> dict[str, float]:
    ms = sorted(s / 1e6 for s in samples_ns)
    return {
        "mean_ms": statistics.fmean(ms),
        "p50_ms": ms[len(ms) // 2],
        "p99_ms": ms[min(len(ms) - 1, int(0.99 * len(ms)))],
        "n": len(ms),
    }


def _observations(n: int, seed: int = 1) -> list[Observation]:
    rng = np.random.default_rng(seed)
    positions = np.cumsum(rng.uniform(0.0, 1.0, n))
    classes = ["tunnel", "station", "bridge", "undefined"]
    return [
        Observation(float(p), float(m), classes[int(c)], float(s))
        for p, m, c, s in zip(positions, rng.uniform(0, 1, n), rng.integers(0, 4, n), rng.uniform(0, 1.5, n), strict=True)
    ]


def bench_decide(frames: int) -> dict[str, float]:
    sampler = KeyframeSampler(SamplerParams())
    observations = _observations(frames)
    samples = []
    for obs in observations:
        start = time.perf_counter_ns()
        sampler.decide(obs)
        samples.append(time.perf_counter_ns() - start)
    return _summary(samples)


def bench_append(image: np.ndarray, image_format: str, frames: int, folder: Path, progress: bool) -> dict[str, float]:
    sampler = KeyframeSampler(SamplerParams())
    observations = _observations(frames, seed=2)
    samples = []
    with VisualMap.open(folder / f"bench_{image_format}.db", "create", image_format=image_format) as store:
        for i, obs in enumerate(tqdm(observations, desc=f"append {image_format}", unit="kf", disable=not progress)):
            pixels = np.roll(image, i, axis=1)  # a different frame each time, same content statistics
            start = time.perf_counter_ns()
            decision = sampler.decide(obs)
            store.append(
                Keyframe(
                    stamp_ns=i * 66_666_667, frame_id="camera", position=(obs.path_position, 0.0, 0.0),
                    orientation=(0.0, 0.0, 0.0, 1.0), scene_class=obs.scene_class or "", score=obs.scene_score or 0.0,
                    memorability=obs.memorability or 0.0, reason=decision.reason.value,
                    distance_since_last=decision.distance_since_last, path_position=obs.path_position, image=pixels,
                )
            )
            samples.append(time.perf_counter_ns() - start)
    size = (folder / f"bench_{image_format}.db").stat().st_size  # closed: the WAL is folded in
    result = _summary(samples)
    result["bytes_per_keyframe"] = size / frames
    return result


def bench_png_settings(image: np.ndarray, repeats: int = 20) -> list[dict[str, object]]:
    """Encode-only cost and size of PNG settings, to choose the store's default."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    settings = {
        "level 1 (adaptive filters)": [cv2.IMWRITE_PNG_COMPRESSION, 1],
        "level 3 (adaptive filters)": [cv2.IMWRITE_PNG_COMPRESSION, 3],
        "level 1, filter none": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE],
        "level 1, filter sub": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB],
        "level 1, filter up": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP],
        "level 1, filter up, rle (store default)": [
            cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP,
            cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
        ],
        "level 0 (stored)": [cv2.IMWRITE_PNG_COMPRESSION, 0],
    }
    results = []
    for name, params in settings.items():
        samples = []
        for _ in range(repeats):
            start = time.perf_counter_ns()
            _, buffer = cv2.imencode(".png", bgr, params)
            samples.append(time.perf_counter_ns() - start)
        results.append({"setting": name, "bytes": int(buffer.size), **_summary(samples)})
    return results


def run(args: argparse.Namespace) -> int:
    if args.frames < 1 or args.append_frames < 1:
        print("dmc-mapping bench mapper: error: --frames and --append-frames must be >= 1", file=sys.stderr)
        return 2
    try:
        image = _load_image(args.image) if args.image else camera_like_image()
    except ValueError as exc:
        print(f"dmc-mapping bench mapper: error: {exc}", file=sys.stderr)
        return 2
    figures: dict[str, object] = {"image": str(args.image or "synthetic camera-like 640x480 RGB")}
    figures["decide"] = decide = bench_decide(args.frames)
    print(f"decide(): mean {decide['mean_ms'] * 1000:.1f} us, p99 {decide['p99_ms'] * 1000:.1f} us "
          f"over {decide['n']} frames  (goal < {DECIDE_GOAL_MS} ms: {_verdict(decide['mean_ms'], DECIDE_GOAL_MS)})")
    figures["png_settings"] = png = bench_png_settings(image)
    print("PNG encode of the 640x480 keyframe (cv2, encode only):")
    for row in png:
        print(f"  {row['setting']:<40} mean {row['mean_ms']:6.2f} ms  {row['bytes'] / 1024:7.1f} KiB")
    figures["append"] = {}
    print(f"decide + append() of a 640x480 RGB keyframe, every frame accepted, {args.append_frames} frames:")
    with tempfile.TemporaryDirectory(prefix="dmc_bench_") as folder:
        for image_format in IMAGE_FORMATS:
            row = bench_append(image, image_format, args.append_frames, Path(folder), progress=True)
            figures["append"][image_format] = row
            lossless = "lossy" if image_format == "jpeg" else "lossless"
            print(f"  {image_format:<5} ({lossless:<8}) mean {row['mean_ms']:6.2f} ms  p99 {row['p99_ms']:6.2f} ms  "
                  f"{row['bytes_per_keyframe'] / 1024:7.1f} KiB/kf  (goal < {APPEND_GOAL_MS} ms: "
                  f"{_verdict(row['mean_ms'], APPEND_GOAL_MS)})")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
        print(f"figures written to {args.json}")
    return 0


def _verdict(value_ms: float, goal_ms: float) -> str:
    return f"met, {goal_ms / value_ms:.1f}x under" if value_ms < goal_ms else f"missed by {value_ms / goal_ms:.1f}x"
