"""``dmc-mapping bench inference``: every backend x precision against torch eager, on the same frames.

Per frame each variant runs what the nodes run: the trunk (one pass, batch 1) and the ResMem head.
Variants take turns within each round, frame by frame, so a moving load on a shared machine slows
all of them alike; ``speedup_vs_torch`` is the median over rounds of torch's time / the variant's
time in that round. Accuracy is measured on the same frames against torch FP32: the budget of
docs/inference.md (pooled cosine p5, ResMem |delta| p95, scene top-1 agreement with the sample's
scene classes). An INT8 variant is timed only when ``export-models --precision int8`` cached one.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dmc_mapping.core.scene_retrieval import read_class_folders
from dmc_mapping.datasets.bag_io import BagError, iter_images
from dmc_mapping.models.backbone_spec import CheckpointError
from dmc_mapping.models.engine import resolve_device
from dmc_mapping.models.inference_backends import resolve_backend
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments
from dmc_mapping.models.quantization import BUDGET, compare, measure
from dmc_mapping.models.resmem import ResMemScorer, get_resmem_scorer
from dmc_mapping.models.torch_thread import set_torch_threads, torch_threads

GOAL_SPEEDUP = 2.0
VARIANTS = (("torch", "fp32"), ("openvino", "fp32"), ("onnxruntime", "fp32"), ("openvino", "int8"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", type=Path, default=Path("bags/traversal_1"), help="frames to run (default: %(default)s)")
    parser.add_argument("--scene-classes", type=Path, default=Path("bags/scene_classes"),
                        help="reference classes for the top-1 agreement (default: %(default)s)")  # fmt: skip
    parser.add_argument("--frames", type=int, default=8, help="frames per round (evenly spread over the bag)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds (after one warm-up frame)")
    add_model_arguments(parser, ModelOption.DEVICE | ModelOption.THREADS)  # on CUDA only torch runs
    parser.add_argument("--json", dest="json_out", type=Path, help="write the figures to this JSON file")


def _frames(bag: Path, count: int) -> list[np.ndarray]:
    frames = [rgb for _, rgb in iter_images(bag)]
    if not frames:
        raise ValueError(f"bag {bag} has no images")
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    return [frames[i] for i in picks]


def _load_variants(model: ModelSettings) -> tuple[dict[tuple[str, str], ResMemScorer], dict[tuple[str, str], str]]:
    """Scorers (engine + ResMem head) per variant; the variants that cannot run here, with why."""
    device_type = resolve_device(model.device).type
    scorers, unavailable = {}, {}
    for backend, precision in VARIANTS:
        try:
            resolve_backend(backend, device_type)
            scorers[(backend, precision)] = get_resmem_scorer(model.device, model.threads, backend=backend,
                                                              precision=precision)  # fmt: skip
        except (ValueError, RuntimeError) as error:
            unavailable[(backend, precision)] = str(error)
    return scorers, unavailable


def run(args: argparse.Namespace) -> int:
    if args.frames < 1 or args.rounds < 1:
        print("dmc-mapping bench inference: --frames and --rounds must be >= 1", file=sys.stderr)
        return 2
    model = ModelSettings.from_args(args)
    try:
        if model.threads > 0:
            set_torch_threads(model.threads)
        frames = _frames(args.bag, args.frames + 1)
        references = read_class_folders(args.scene_classes).images if args.scene_classes.is_dir() else None
        scorers, unavailable = _load_variants(model)
    except (ValueError, RuntimeError, OSError, BagError, CheckpointError) as error:
        print(f"dmc-mapping bench inference: {error}", file=sys.stderr)
        return 2
    torch_key = ("torch", "fp32")
    reference_scorer = scorers[torch_key]
    device_type = reference_scorer.engine.device.type
    default = (resolve_backend("auto", device_type), "fp32")

    measurements = {key: measure(s.engine, frames, s.head, references) for key, s in
                    tqdm(scorers.items(), desc="accuracy", unit="variant")}  # fmt: skip
    timed = frames[1:]
    for scorer in scorers.values():  # warm-up: first-call allocations and lazy initialisation
        scorer.score_trunk(scorer.engine.trunk(frames[:1]))
    per_round: dict[tuple[str, str], list[float]] = {key: [] for key in scorers}
    for _ in tqdm(range(args.rounds), desc="rounds", unit="round"):
        elapsed = dict.fromkeys(scorers, 0.0)
        for frame in timed:
            for key, scorer in scorers.items():
                start = time.perf_counter()
                scorer.score_trunk(scorer.engine.trunk([frame]))
                elapsed[key] += time.perf_counter() - start
        for key in scorers:
            per_round[key].append(1000.0 * elapsed[key] / len(timed))

    rows = []
    for key in VARIANTS:
        backend, precision = key
        if key not in scorers:
            rows.append({"backend": backend, "precision": precision, "ms_per_frame": None, "speedup_vs_torch": None,
                         "pooled_cosine_p5": None, "memorability_abs_delta_p95": None, "scene_top1_agreement": None,
                         "within_budget": False, "unavailable": unavailable[key]})  # fmt: skip
            continue
        figures = compare(measurements[torch_key], measurements[key])
        ratios = [t / v for t, v in zip(per_round[torch_key], per_round[key], strict=True)]
        rows.append({
            "backend": backend, "precision": precision, "ms_per_frame": statistics.median(per_round[key]),
            "speedup_vs_torch": statistics.median(ratios), "pooled_cosine_p5": figures.pooled_cosine_p5,
            "memorability_abs_delta_p95": figures.memorability_abs_delta_p95,
            "scene_top1_agreement": figures.scene_top1_agreement, "within_budget": figures.within(BUDGET),
            "round_ratios": ratios,
        })  # fmt: skip
    report = {
        "default": {"backend": default[0], "precision": default[1]},
        "backends": rows,
        "conditions": {
            "frames": len(timed), "rounds": args.rounds, "bag": str(args.bag), "device": device_type,
            "threads": torch_threads(), "budget": BUDGET.__dict__, "goal_default_speedup": GOAL_SPEEDUP,
        },
    }

    print(f"inference, ResNet-152 trunk + ResMem head per frame, {len(timed)} frames x {args.rounds} rounds, "
          f"{torch_threads()} threads, {device_type}:")  # fmt: skip
    print(f"  {'backend':<12} {'prec':<5} {'ms/frame':>9} {'x torch':>8} {'cos p5':>8} {'|dM| p95':>9} {'top-1':>6}  budget")
    for row in rows:
        if row["ms_per_frame"] is None:
            print(f"  {row['backend']:<12} {row['precision']:<5} unavailable: {row['unavailable']}")
            continue
        agreement = "-" if row["scene_top1_agreement"] is None else f"{row['scene_top1_agreement']:.3f}"
        delta = "-" if row["memorability_abs_delta_p95"] is None else f"{row['memorability_abs_delta_p95']:.5f}"
        budget = "ok" if row["within_budget"] else "OVER"
        print(f"  {row['backend']:<12} {row['precision']:<5} {row['ms_per_frame']:9.1f} {row['speedup_vs_torch']:8.2f} "
              f"{row['pooled_cosine_p5']:8.5f} {delta:>9} {agreement:>6}  {budget}")  # fmt: skip
    chosen = next((r for r in rows if (r["backend"], r["precision"]) == default), None)
    if chosen is not None and chosen["speedup_vs_torch"] is not None:
        verdict = "meets" if chosen["speedup_vs_torch"] >= GOAL_SPEEDUP and chosen["within_budget"] else "MISSES"
        print(f"  default {default[0]} {default[1]}: {chosen['speedup_vs_torch']:.2f}x torch eager "
              f"({verdict} the goal >= {GOAL_SPEEDUP}x within budget)")  # fmt: skip
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"figures written to {args.json_out}")
    return 0
