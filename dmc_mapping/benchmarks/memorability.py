"""``dmc-mapping bench memorability``: per-frame cost of ResMem, entropy and staticity, and of the
scene-classifier + memorability pair with one shared trunk pass against the two computed apart.

All figures come from one run on the same frames, interleaved frame by frame, so a busy machine
slows every variant alike and the ratios stay meaningful even where the absolute times do not.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from dmc_mapping.core.dynamic_objects import HogPeopleDetector, hog_available
from dmc_mapping.core.memorability import MemorabilityParams, local_entropy, staticity
from dmc_mapping.models.backbone_spec import CheckpointError
from dmc_mapping.models.detection import TorchvisionDetector
from dmc_mapping.models.heads import SceneEmbedder
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.model_options import TORCH_REFERENCE, ModelOption, ModelSettings, add_model_arguments
from dmc_mapping.models.resmem import get_resmem_scorer
from dmc_mapping.models.torch_thread import set_torch_threads, torch_threads
from dmc_mapping.models.trunk_types import TrunkOutput

GOAL_SHARED_OVER_RESMEM = 1.15


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=10, help="frames timed per variant (after one warm-up)")
    parser.add_argument("--width", type=int, default=640, help="width of the generated frames")
    parser.add_argument("--height", type=int, default=480, help="height of the generated frames")
    # the ResMem network on the default backbone; torch by default: figures comparable with earlier runs
    add_model_arguments(parser, ModelOption.DEVICE | ModelOption.THREADS | ModelOption.INFERENCE, TORCH_REFERENCE)
    parser.add_argument("--references", type=int, default=100, help="scene reference embeddings to score against")
    parser.add_argument("--detector-weights", default="", help="also time the torchvision detector with this file")
    parser.add_argument("--json", dest="json_out", help="write the figures to this JSON file")


def synthetic_frames(count: int, height: int, width: int, seed: int = 0) -> list[np.ndarray]:
    """Camera-like frames (smooth structure plus noise), so entropy and HOG see texture, not white noise."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(count):
        coarse = rng.integers(0, 256, (max(2, height // 16), max(2, width // 16), 3), dtype=np.uint8)
        smooth = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
        noise = rng.normal(0.0, 12.0, smooth.shape)
        frames.append(np.clip(smooth + noise, 0, 255).astype(np.uint8))
    return frames


def _time_ms(function: Callable[[], object]) -> float:
    start = time.perf_counter()
    function()
    return 1000.0 * (time.perf_counter() - start)


def _summary(samples: list[float]) -> dict[str, float]:
    return {"median_ms": statistics.median(samples), "min_ms": min(samples), "max_ms": max(samples)}


def run(args: argparse.Namespace) -> int:
    if args.frames < 1:
        print("dmc-mapping bench memorability: --frames must be >= 1", file=sys.stderr)
        return 2
    model = ModelSettings.from_args(args, TORCH_REFERENCE)
    if model.threads > 0:
        set_torch_threads(model.threads)
    try:
        scorer = get_resmem_scorer(model.device, model.threads, backend=model.inference_backend,
                                   precision=model.precision)  # fmt: skip
    except (CheckpointError, ValueError, RuntimeError) as error:
        print(f"dmc-mapping bench memorability: {error}", file=sys.stderr)
        return 1
    shared = scorer.engine
    # "Apart" = each node in its own process: its own engine, its own trunk pass (same weights here).
    apart_scene, apart_resmem = (
        InferenceEngine(shared.spec, shared.device, shared.preprocessing, backbone=shared.backbone, exported=shared.exported)
        for _ in range(2)
    )
    embedder = SceneEmbedder(device=shared.device)
    references = np.random.default_rng(1).normal(size=(args.references, shared.feature_dim)).astype(np.float32)
    references /= np.linalg.norm(references, axis=1, keepdims=True)

    def classify(trunk: TrunkOutput) -> float:
        embedding = embedder(trunk.pooled)
        return float(np.linalg.norm(references - embedding, axis=1).mean())  # the mean-distance rule's cost

    params = MemorabilityParams()
    hog = HogPeopleDetector() if hog_available() else None
    torchvision_detector = None
    if args.detector_weights:
        torchvision_detector = TorchvisionDetector.from_file(args.detector_weights, device=shared.device)

    frames = synthetic_frames(args.frames + 1, args.height, args.width)
    timings: dict[str, list[float]] = {}

    def record(name: str, function: Callable[[], object], warm_up: bool) -> None:
        elapsed = _time_ms(function)
        if not warm_up:
            timings.setdefault(name, []).append(elapsed)

    passes_before = shared.pass_count
    for index, frame in enumerate(tqdm(frames, desc="bench memorability", unit="frame")):
        warm_up = index == 0
        key = ("bench", index)
        record("resmem_torch", lambda f=frame: scorer.score_trunk(apart_resmem.trunk([f])), warm_up)
        trunk = apart_resmem.trunk([frame])
        record("resmem_head_only", lambda t=trunk: scorer.score_trunk(t), warm_up)
        record("entropy", lambda f=frame: local_entropy(f, params.entropy_radius, params.entropy_footprint,
                                                         params.entropy_size), warm_up)  # fmt: skip
        if hog is not None:
            record("staticity_hog", lambda f=frame: staticity(hog(f), *f.shape[:2]), warm_up)
        if torchvision_detector is not None:
            record("staticity_torchvision", lambda f=frame: staticity(torchvision_detector(f), *f.shape[:2]), warm_up)
        record("pair_apart", lambda f=frame: (scorer.score_trunk(apart_resmem.trunk([f])),
                                              classify(apart_scene.trunk([f]))), warm_up)  # fmt: skip

        def shared_pair(f=frame, k=key) -> None:
            scorer.score_frame(k, f)  # memorability node: computes the trunk
            classify(shared.trunk_for_frame(k, f))  # scene classifier: reuses it

        record("pair_shared", shared_pair, warm_up)
    shared_passes = shared.pass_count - passes_before

    figures: dict[str, object] = {name: _summary(samples) for name, samples in timings.items()}
    resmem_ms = figures["resmem_torch"]["median_ms"]  # type: ignore[index]
    shared_ms = figures["pair_shared"]["median_ms"]  # type: ignore[index]
    apart_ms = figures["pair_apart"]["median_ms"]  # type: ignore[index]
    figures["ratios"] = {
        "pair_shared_over_resmem": shared_ms / resmem_ms,
        "pair_apart_over_resmem": apart_ms / resmem_ms,
        "pair_apart_over_shared": apart_ms / shared_ms,
        "goal_pair_shared_over_resmem": GOAL_SHARED_OVER_RESMEM,
    }
    figures["shared_trunk_passes_per_frame"] = shared_passes / len(frames)
    figures["conditions"] = {
        "frames": args.frames,
        "frame_size": [args.width, args.height],
        "device": str(shared.device),
        "inference_backend": f"{shared.backend} {shared.precision}",
        "torch_threads": torch_threads(),
        "hog": "opencv" if hog is not None else "unavailable in this OpenCV",
    }

    print(f"memorability stage, {args.frames} frames of {args.width}x{args.height} on {shared.device} "
          f"({torch_threads()} torch threads), median ms per frame:")  # fmt: skip
    for name, summary in figures.items():
        if isinstance(summary, dict) and "median_ms" in summary:
            print(f"  {name:<24} {summary['median_ms']:9.2f}  (min {summary['min_ms']:.2f}, max {summary['max_ms']:.2f})")
    if hog is None:
        print("  staticity_hog            unavailable (this OpenCV has no HOGDescriptor)")
    ratios = figures["ratios"]
    verdict = "meets" if ratios["pair_shared_over_resmem"] <= GOAL_SHARED_OVER_RESMEM else "MISSES"  # type: ignore[index]
    print(f"  pair shared / one ResMem pass: {ratios['pair_shared_over_resmem']:.3f} "  # type: ignore[index]
          f"({verdict} the goal <= {GOAL_SHARED_OVER_RESMEM}); apart / shared: {ratios['pair_apart_over_shared']:.3f}; "  # type: ignore[index]
          f"trunk passes per frame, shared: {figures['shared_trunk_passes_per_frame']:.2f}")  # fmt: skip
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(figures, indent=2) + "\n")
        print(f"figures written to {args.json_out}")
    return 0
