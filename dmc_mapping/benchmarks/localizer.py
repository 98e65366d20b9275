"""``dmc-mapping bench localizer``: query latency and memory against map size.

Maps of random unit descriptors (256-d by default, what a PCA-reduced CNN descriptor is) at 1k,
10k and 100k keyframes; queries walk along the map as a robot would. Cases: the window on the known
place (the paper's protocol), tracking (the route filter's window; every ``global_interval``-th
query measures globally, which the p95 shows), global search, and the route filter alone (motion
update, windowed measurement update and estimate, no descriptor distances). Search latency excludes
the descriptor; the descriptor's own cost per 640x480 frame is measured once (patchnorm, and
ResNet-152 GeM with ``--cnn``) and added for the "included" figures.
Goals: windowed < 2 ms, the route filter < 2 ms and global < 20 ms at 100k keyframes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import faiss
import numpy as np
from tqdm import tqdm

from dmc_mapping.core.descriptor_index import DescriptorIndex
from dmc_mapping.core.localization import Localizer, Prior, SearchParams
from dmc_mapping.core.place_descriptors import Metric, PatchNormDescriber
from dmc_mapping.core.route_filter import RouteFilter
from dmc_mapping.models.descriptors import CnnDescriber
from dmc_mapping.models.model_options import TORCH_REFERENCE, ModelOption, ModelSettings, add_model_arguments

GOAL_WINDOWED_MS = 2.0
GOAL_GLOBAL_MS = 20.0
GOAL_FILTER_MS = 2.0


def _random_map(size: int, dim: int, rng: np.random.Generator) -> np.ndarray:
    matrix = rng.standard_normal((size, dim), dtype=np.float32)
    return matrix / np.linalg.norm(matrix, axis=1, keepdims=True)


def time_search(index: DescriptorIndex, params: SearchParams, matrix: np.ndarray, queries: int,
                rng: np.random.Generator) -> dict[str, float]:  # fmt: skip
    """Median and p95 ms of ``localize`` over queries walking the map from a random start."""
    localizer = Localizer(index, params)
    start = int(rng.integers(0, max(len(index) - queries - 10, 1)))
    noise = 0.5 / np.sqrt(matrix.shape[1])
    times, hits = [], 0
    for step in range(queries + 5):  # the first few warm up (and establish tracking)
        row = min(start + step, len(index) - 1)
        query = matrix[row] + rng.normal(scale=noise, size=matrix.shape[1]).astype(np.float32)
        began = time.perf_counter()
        result = localizer.localize(query, float(row), known_path=float(row))
        elapsed = time.perf_counter() - began
        if step >= 5:
            times.append(1000.0 * elapsed)
            hits += result is not None and result.row == row
    return {
        "median_ms": statistics.median(times),
        "p95_ms": float(np.percentile(times, 95)),
        "top1_correct": hits / queries,
    }


def time_filter(size: int, window: int, queries: int, rng: np.random.Generator) -> dict[str, float]:
    """Median and p95 ms of the route filter's own work per query on a map of ``size`` keyframes:
    motion update, measurement update from a window of scores, estimate."""
    route = RouteFilter(np.arange(size, dtype=np.float64))
    times = []
    for step in range(queries + 5):
        centre = min(size // 2 + step, size - window)
        rows = np.arange(centre, centre + window)
        scores = rng.random(window)
        began = time.perf_counter()
        route.predict(1.0)
        route.update(rows, scores)
        route.estimate()
        if step >= 5:
            times.append(1000.0 * (time.perf_counter() - began))
    return {"median_ms": statistics.median(times), "p95_ms": float(np.percentile(times, 95)), "top1_correct": None}


def time_descriptor(describer, frames: list[np.ndarray]) -> float:
    describer.describe_frame(("warm-up", 0), frames[0])
    began = time.perf_counter()
    for i, frame in enumerate(frames):
        describer.describe_frame(("bench", i), frame)
    return 1000.0 * (time.perf_counter() - began) / len(frames)


def _cell(value: float | None, width: int, spec: str) -> str:
    """A table cell; ``-`` for a figure the case does not have (the route filter has no top-1)."""
    return f"{'-':>{width}}" if value is None else f"{value:>{width}{spec}}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000], help="map sizes (keyframes)")
    parser.add_argument("--dim", type=int, default=256, help="descriptor length")
    parser.add_argument("--queries", type=int, default=100, help="timed queries per case")
    parser.add_argument("--window", type=int, default=100, help="windowed search width (keyframes)")
    parser.add_argument("--sequence", type=int, default=10, help="also time sequence matching of this length (1 = off)")
    parser.add_argument("--cnn", action="store_true", help="also time the ResNet-152 GeM descriptor (loads weights)")
    cnn = parser.add_argument_group("with --cnn: the network of the cnn descriptor (torch, as its figures were measured)")
    add_model_arguments(cnn, ModelOption.DEVICE | ModelOption.THREADS, TORCH_REFERENCE)
    parser.add_argument("--faiss-threads", type=int, default=1,
                        help="faiss OpenMP threads (0 = faiss default; one query gains little from more)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the figures here")


def run(args: argparse.Namespace) -> int:
    if args.dim < 1 or args.queries < 1 or any(size < args.window + 2 for size in args.sizes):
        print("bench localizer: --dim and --queries must be >= 1 and every size larger than --window")
        return 2
    rng = np.random.default_rng(args.seed)
    frames = [rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8) for _ in range(10)]
    descriptor_ms = {"patchnorm-64x32-8": time_descriptor(PatchNormDescriber(), frames)}
    if args.cnn:
        model = ModelSettings.from_args(args, TORCH_REFERENCE)
        cnn = CnnDescriber(device=model.device, threads=model.threads, backend=model.inference_backend)
        descriptor_ms[cnn.name] = time_descriptor(cnn, frames[:3])
    if args.faiss_threads > 0:
        faiss.omp_set_num_threads(args.faiss_threads)
    windowed = SearchParams(prior=Prior.KNOWN, window=args.window)
    global_ = SearchParams(prior=Prior.NONE)
    cases = [("windowed", "numpy", windowed, 0, "flat")]
    if args.sequence > 1:
        sequence = windowed.replace(sequence_length=args.sequence)
        cases.append((f"windowed_seq{args.sequence}", "numpy", sequence, 0, "flat"))
    cases += [("tracking", "numpy", windowed.replace(prior=Prior.TRACKING), 0, "flat"),
              ("global", "numpy", global_, 0, "flat"), ("global", "faiss", global_, 1, "flat"),
              ("global", "faiss-sq8", global_, 1, "sq8")]  # fmt: skip
    rows = []
    with tqdm(total=len(args.sizes) * (len(cases) + 1), desc="bench localizer", unit="case") as bar:
        for size in args.sizes:
            matrix = _random_map(size, args.dim, rng)
            path = np.arange(size, dtype=np.float64)
            for search, backend, params, faiss_threshold, faiss_index in cases:
                index = DescriptorIndex.build(
                    Metric.COSINE, range(size), matrix, path, faiss_threshold=faiss_threshold, faiss_index=faiss_index
                )
                figures = time_search(index, params, matrix, args.queries, rng)
                rows.append({
                    "keyframes": size, "search": search, "backend": backend, **figures,
                    "bytes_per_keyframe": index.memory_bytes() / size,
                })  # fmt: skip
                bar.update()
            rows.append({"keyframes": size, "search": "route_filter", "backend": "numpy",
                         **time_filter(size, args.window, args.queries, rng), "bytes_per_keyframe": None})
            bar.update()
    print("descriptor cost per 640x480 frame: " + ", ".join(f"{k} {v:.2f} ms" for k, v in descriptor_ms.items()))
    print(f"{'keyframes':>9} {'search':<14} {'backend':<9} {'median ms':>9} {'p95 ms':>8} {'B/kf':>7} {'top-1':>6}"
          + "".join(f" {'+' + name[:18]:>20}" for name in descriptor_ms))  # fmt: skip
    for row in rows:
        included = "".join(f" {row['median_ms'] + ms:>20.2f}" for ms in descriptor_ms.values())
        print(f"{row['keyframes']:>9} {row['search']:<14} {row['backend']:<9} {row['median_ms']:>9.3f} "
              f"{row['p95_ms']:>8.3f} {_cell(row['bytes_per_keyframe'], 7, '.0f')} "
              f"{_cell(row['top1_correct'], 6, '.2f')}{included}")  # fmt: skip
    largest = max(args.sizes)
    windowed = next(r for r in rows if r["keyframes"] == largest and r["search"] == "windowed")
    route_filter = next(r for r in rows if r["keyframes"] == largest and r["search"] == "route_filter")
    best_global = min((r for r in rows if r["keyframes"] == largest and r["search"] == "global"),
                      key=lambda r: r["median_ms"])  # fmt: skip
    print(f"at {largest} keyframes: windowed {windowed['median_ms']:.3f} ms (goal < {GOAL_WINDOWED_MS} ms), "
          f"global {best_global['median_ms']:.3f} ms with {best_global['backend']} (goal < {GOAL_GLOBAL_MS} ms); "
          f"global/windowed ratio {best_global['median_ms'] / windowed['median_ms']:.1f}; route filter alone "
          f"{route_filter['median_ms']:.3f} ms (goal < {GOAL_FILTER_MS} ms), "
          f"filter/windowed ratio {route_filter['median_ms'] / windowed['median_ms']:.1f}")  # fmt: skip
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"dim": args.dim, "descriptor_ms": descriptor_ms, "cases": rows}, indent=2) + "\n")
    return 0
