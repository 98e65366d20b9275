"""``dmc-mapping bench datasets``: conversion and replay throughput.

Conversion: a 640x480 St. Lucia-format video (MJPG .avi, rendered synthetic road frames) and its
fGPS file are converted to a raw rgb8 bag and to a JPEG bag; the figure is frames per second of
the whole converter (video decode, ENU, serialisation, write). Replay: the raw bag is published
as fast as a reliable subscriber in another context takes it, then in lock-step with a stand-in
decision responder (the per-image round trip the mapper adds). With ``--engine``, ``evaluate
cache`` runs over the JPEG bag: frames per second of the local engine, and with ``--engine ray``
of Ray with 1 and 2 workers (the machine's cores split between them) as ratios to the local run
(medians of rounds whose order rotates), the workers' start-up, the overhead per chunk (worker
time not spent scoring: reading, sending, scheduling) and the largest difference of any cached
value to the local run's. All figures come from one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.models.model_options import ModelOption, add_model_arguments

WIDTH, HEIGHT = 640, 480


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=150, help="video frames to convert and replay (default 150)")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    parser.add_argument("--no-replay", action="store_true", help="conversion only (no DDS)")
    parser.add_argument("--engine", choices=("local", "ray"), help="also time evaluate cache on the JPEG bag: "
                        "local, or local against Ray with 1 and 2 workers")
    add_model_arguments(parser, ModelOption.BACKBONE | ModelOption.DEVICE)  # evaluate cache's (tiny: a quick run)
    parser.add_argument("--chunk-frames", type=int, default=16, help="images per Ray chunk (default %(default)s)")
    parser.add_argument("--address", default="", help="Ray cluster for the Ray runs (default: a Ray instance here)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of evaluate cache runs, order rotated "
                        "(default %(default)s; the ratios are medians of the rounds' paired ratios)")


def _make_stlucia(folder: Path, frames: int) -> tuple[Path, Path]:
    import cv2

    from dmc_mapping.datasets.synth_render import render_frame
    from dmc_mapping.datasets.synth_world import Appearance, build_world, route_length

    world = build_world(1, route_length(frames))
    appearance = Appearance.sample(1, 0)
    video = folder / "webcam_video.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (WIDTH, HEIGHT))
    for i in range(frames):
        rgb = render_frame(world, appearance, i * 1.0, (WIDTH, HEIGHT), np.random.default_rng(i))
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    gps = folder / "fGPS.txt"
    gps.write_text("".join(f"{27.4975 + 1e-5 * i:.7f},{153.0140:.7f}\n" for i in range(frames)))
    return video, gps


def _convert(video: Path, gps: Path, out: Path, compressed: bool) -> tuple[float, int]:
    from dmc_mapping.datasets.convert import ConvertOptions, convert_stlucia

    start = time.perf_counter()
    report = convert_stlucia(video, gps, ConvertOptions(out=out, compressed=compressed, progress=False))
    elapsed = time.perf_counter() - start
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return report.frames_written / elapsed, size


def _replay(bag: Path, lockstep: bool) -> dict[str, float]:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions
    from dmc_mapping.ros.harness import RosHarness
    from dmc_mapping.ros.qos import RESULT_QOS, SENSOR_QOS

    with RosHarness("bench_replay_listener") as harness:
        node = harness.node
        received: list[int] = []
        decisions = node.create_publisher(DiagnosticArray, "/visual_map/decisions", RESULT_QOS)

        def on_image(data: bytes) -> None:
            received.append(len(data))

        def answer(msg: Image) -> None:
            decisions.publish(DiagnosticArray(header=msg.header))

        if lockstep:
            node.create_subscription(Image, "/camera/image_raw", answer, SENSOR_QOS)
        else:
            node.create_subscription(Image, "/camera/image_raw", on_image,
                                     QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE), raw=True)
        options = ReplayOptions(rate=0.0, lockstep=lockstep, reliable=True, wait_for_subscribers_s=10.0)
        with BagReplayer(bag, options) as replayer:
            counts = replayer.run()
        if not lockstep:
            harness.spin_until(lambda: len(received) >= counts.images, 10.0)
    result = {"images_per_s": counts.images / counts.elapsed_s, "images": float(counts.images)}
    if lockstep:
        result["answered"] = float(counts.answered)
    else:
        result["received"] = float(len(received))
        result["mb_per_s"] = sum(received) / counts.elapsed_s / 1e6
    return result


@dataclasses.dataclass
class _CacheRun:
    fps: float  # frames per second of scoring, the networks already built
    cache: Any
    stats: Any = None  # RayRunStats of a Ray run


def _cache_figures(bag: Path, args: argparse.Namespace, folder: Path) -> dict[str, object]:
    """evaluate cache over ``bag``: local, and (``--engine ray``) Ray with 1 and 2 workers, in rounds
    whose order rotates, so that a load that moves during the run favours no engine."""
    from dmc_mapping.evaluation.cache import CacheSettings, NetworkProducers

    cores = os.cpu_count() or 1
    settings = CacheSettings(backbone=args.backbone, device=args.device, threads=cores)
    started = time.perf_counter()
    producers = NetworkProducers(settings)
    engines: dict[str, Any] = {"local": lambda: _local_run(bag, producers)}
    figures: dict[str, object] = {"cache_backbone": args.backbone, "cache_rounds": args.rounds,
                                  "cache_local_start_s": round(time.perf_counter() - started, 2)}
    ray, started_here = None, False
    if args.engine == "ray":
        from dmc_mapping.evaluation.ray_engine import connect, require_ray

        ray = require_ray()
        started_here = connect(ray, args.address)  # one Ray instance for every run: its start-up is no run's
        figures["cache_chunk_frames"] = args.chunk_frames
        for workers in (1, 2):
            engines[f"ray{workers}"] = functools.partial(_ray_run, bag, settings, workers, args, folder)
    runs: dict[str, list[_CacheRun]] = {name: [] for name in engines}
    try:
        for round_index in range(args.rounds):
            order = list(engines)[round_index % len(engines):] + list(engines)[:round_index % len(engines)]
            for name in order:
                runs[name].append(engines[name]())
    finally:
        if started_here:
            ray.shutdown()
    local = runs["local"]
    figures["cache_frames"] = len(local[0].cache)
    figures["cache_local_fps"] = round(float(np.median([r.fps for r in local])), 2)
    print(f"evaluate cache, local ({cores} threads)     : {figures['cache_local_fps']:7.2f} frames/s "
          f"(median of {args.rounds} rounds; networks built in {figures['cache_local_start_s']:.1f} s)")
    for workers in (1, 2) if args.engine == "ray" else ():
        figures.update(_ray_figures(workers, runs[f"ray{workers}"], local, args.chunk_frames))
    return figures


def _local_run(bag: Path, producers: Any) -> _CacheRun:
    from dmc_mapping.evaluation.cache import build_cache

    started = time.perf_counter()
    cache = build_cache([bag], producers, progress=False)
    return _CacheRun(len(cache) / (time.perf_counter() - started), cache)


def _ray_run(bag: Path, settings: Any, workers: int, args: argparse.Namespace, folder: Path) -> _CacheRun:
    """One Ray run with ``workers`` workers sharing the machine's cores (its own chunk folder)."""
    from dmc_mapping.evaluation.ray_engine import RayOptions, build_cache_on_ray

    chunks = folder / f"chunks_{workers}"
    shutil.rmtree(chunks, ignore_errors=True)  # every round scores every chunk
    threads = max(1, (os.cpu_count() or 1) // workers)
    options = RayOptions(workers=workers, chunk_frames=args.chunk_frames, chunks_dir=chunks)
    cache, stats = build_cache_on_ray([bag], dataclasses.replace(settings, threads=threads),
                                      folder / f"ray_{workers}.npz", options=options, progress=False)
    return _CacheRun(len(cache) / stats.scoring_s, cache, stats)


def _ray_figures(workers: int, runs: list[_CacheRun], local: list[_CacheRun], chunk_frames: int) -> dict[str, object]:
    """Median figures of one Ray configuration; its ratio to local is the median of the paired rounds."""
    ratios = [run.fps / base.fps for run, base in zip(runs, local, strict=True)]
    difference = max(_max_abs_difference(run.cache, local[0].cache) for run in runs)
    threads = runs[0].cache.settings["threads"]
    figures = {"fps": float(np.median([r.fps for r in runs])), "vs_local": float(np.median(ratios)),
               "start_s": float(np.median([r.stats.startup_s for r in runs])),
               "overhead_per_chunk_ms": float(np.median([1000 * r.stats.overhead_per_chunk_s for r in runs]))}
    print(f"evaluate cache, ray {workers} worker{'s' if workers > 1 else ' '} ({threads} threads): {figures['fps']:7.2f} "
          f"frames/s (x{figures['vs_local']:.2f} local, rounds {', '.join(f'{r:.2f}' for r in ratios)}; workers "
          f"started in {figures['start_s']:.1f} s; {figures['overhead_per_chunk_ms']:.0f} ms overhead a chunk of "
          f"{chunk_frames}; max |diff| to local {difference:.2g})")
    result: dict[str, object] = {f"cache_ray{workers}_{key}": round(value, 3) for key, value in figures.items()}
    result[f"cache_ray{workers}_vs_local_rounds"] = [round(r, 3) for r in ratios]
    result[f"cache_ray{workers}_threads"] = threads
    result[f"cache_ray{workers}_chunks"] = runs[0].stats.computed
    result[f"cache_ray{workers}_max_abs_diff"] = difference
    return result


def _max_abs_difference(cache: Any, reference: Any) -> float:
    """Largest difference of any array to the reference cache's (0.0: identical; NaNs where both are NaN)."""
    worst = 0.0
    for name, array in reference.arrays.items():
        other = cache.arrays[name]
        if other.shape != array.shape:
            return math.inf
        delta = np.abs(other.astype(np.float64) - array.astype(np.float64))
        delta[np.isnan(other) & np.isnan(array)] = 0.0
        if np.isnan(delta).any():  # a NaN on one side only
            return math.inf
        worst = max(worst, float(delta.max(initial=0.0)))
    return worst


def run(args: argparse.Namespace) -> int:
    if args.frames < 2:
        print("dmc-mapping bench datasets: --frames must be at least 2", file=sys.stderr)
        return 2
    if args.chunk_frames < 1 or args.rounds < 1:
        print("dmc-mapping bench datasets: --chunk-frames and --rounds must be at least 1", file=sys.stderr)
        return 2
    figures: dict[str, object] = {"frames": args.frames, "size": f"{WIDTH}x{HEIGHT}"}
    with tempfile.TemporaryDirectory(prefix="dmc_bench_datasets_") as tmp:
        folder = Path(tmp)
        print(f"rendering a {args.frames}-frame {WIDTH}x{HEIGHT} St. Lucia-format video ...", flush=True)
        video, gps = _make_stlucia(folder, args.frames)
        for name, compressed in (("raw", False), ("compressed", True)):
            fps, size = _convert(video, gps, folder / name, compressed)
            figures[f"convert_{name}_fps"] = round(fps, 1)
            figures[f"convert_{name}_bytes_per_frame"] = size // args.frames
            print(f"convert stlucia {name:<10}: {fps:7.1f} frames/s  ({size / args.frames / 1024:.0f} KiB/frame)")
        if not args.no_replay:
            free = _replay(folder / "raw", lockstep=False)
            figures["replay_raw_images_per_s"] = round(free["images_per_s"], 1)
            figures["replay_raw_mb_per_s"] = round(free["mb_per_s"], 1)
            figures["replay_raw_received"] = int(free["received"])
            print(f"replay raw, as fast as possible : {free['images_per_s']:7.1f} images/s  ({free['mb_per_s']:.1f} MB/s, "
                  f"{int(free['received'])}/{int(free['images'])} received)")
            step = _replay(folder / "raw", lockstep=True)
            figures["replay_lockstep_images_per_s"] = round(step["images_per_s"], 1)
            print(f"replay raw, lock-step (stand-in): {step['images_per_s']:7.1f} images/s  "
                  f"({int(step['answered'])}/{int(step['images'])} answered)")
            figures["lockstep_vs_free_ratio"] = round(step["images_per_s"] / free["images_per_s"], 3)
        if args.engine:
            from dmc_mapping.evaluation.cache_format import CacheError

            try:
                figures.update(_cache_figures(folder / "compressed", args, folder))
            except CacheError as exc:
                print(f"dmc-mapping bench datasets: {exc}", file=sys.stderr)
                return 2
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0
