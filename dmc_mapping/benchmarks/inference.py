"""``dmc-mapping bench inference``: every backend x precision against torch eager, on the same frames.

Per frame each variant runs what the nodes run: the trunk (one pass, batch 1) and the ResMem head.
Variants take turns within each round, frame by frame, so a moving load on a shared machine slows
all of them alike; ``speedup_vs_torch`` (and, for the faster precisions, ``speedup_vs_openvino_fp32``)
is the median over rounds of the reference's time / the variant's time in that round. Accuracy
is measured against torch FP32 on more frames of the same bag (``--accuracy-frames``): the budget
of docs/inference.md (pooled cosine p5, ResMem |delta| p95, scene top-1 agreement with the
sample's scene classes). Every BF16 attempt is a row where this CPU has BF16 (the one ``precision:
auto`` takes is marked, with the verdict the export cache holds); an INT8 row is timed only when
``export-models --precision int8`` cached one. The JSON names the CPU the figures hold for.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dmc_mapping.benchmarks import cpu_conditions
from dmc_mapping.core.scene_retrieval import read_class_folders
from dmc_mapping.datasets.bag_io import BagError, iter_images
from dmc_mapping.models import bf16
from dmc_mapping.models.accuracy import BUDGET, compare, measure
from dmc_mapping.models.backbone_spec import CheckpointError
from dmc_mapping.models.exported_graphs import trunk_entry
from dmc_mapping.models.inference_backends import has_bf16, load_runner, openvino_cpu, resolve_backend
from dmc_mapping.models.inference_engine import InferenceEngine, resolve_device
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments
from dmc_mapping.models.resmem import get_resmem_scorer
from dmc_mapping.models.resmem_head import ResMemScorer
from dmc_mapping.models.torch_thread import set_torch_threads, torch_threads
from dmc_mapping.models.trunk_types import TrunkInterface

GOAL_SPEEDUP = 2.0
VARIANTS = (("torch", "fp32"), ("openvino", "fp32"), ("onnxruntime", "fp32"), ("openvino", "int8"))


@dataclass(frozen=True)
class Variant:
    backend: str
    precision: str
    attempt: str = ""  # a BF16 attempt's name (models.bf16.ATTEMPTS)

    @property
    def label(self) -> str:
        return f"{self.backend} {self.precision}" + (f" ({self.attempt})" if self.attempt else "")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", type=Path, default=Path("bags/traversal_1"), help="frames to run (default: %(default)s)")
    parser.add_argument("--scene-classes", type=Path, default=Path("bags/scene_classes"),
                        help="reference classes for the top-1 agreement (default: %(default)s)")  # fmt: skip
    parser.add_argument("--frames", type=int, default=8, help="timed frames per round (evenly spread over the bag)")
    parser.add_argument("--accuracy-frames", type=int, default=40,
                        help="frames the accuracy figures are measured on (evenly spread; default: %(default)s)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds (after one warm-up frame)")
    add_model_arguments(parser, ModelOption.DEVICE | ModelOption.THREADS)  # on CUDA only torch runs
    parser.add_argument("--json", dest="json_out", type=Path, help="write the figures to this JSON file")


def _frames(bag: Path, count: int) -> list[np.ndarray]:
    frames = [rgb for _, rgb in iter_images(bag)]
    if not frames:
        raise ValueError(f"bag {bag} has no images")
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    return [frames[i] for i in picks]


def _bf16_attempt_scorers(fp32: ResMemScorer, threads: int) -> dict[Variant, ResMemScorer]:
    """One scorer per BF16 attempt that applies to the trunk: its split graph and the BF16 head."""
    engine = fp32.engine
    entry = trunk_entry(engine.spec, engine.preprocessing, "openvino")
    head = bf16.head_runner(engine.spec, "bf16", threads)
    scorers = {}
    for attempt in bf16.ATTEMPTS:
        try:
            runner = load_runner("openvino", entry, threads, "bf16", attempt.fp32_convolutions)
        except ValueError:
            continue  # no tensor to cut at: the attempt does not apply to this graph
        candidate = InferenceEngine.on_graph(engine.spec, engine.preprocessing, runner, TrunkInterface.from_meta(entry.meta))
        scorers[Variant("openvino", "bf16", attempt.name)] = ResMemScorer(candidate, head)
    return scorers


def _load_variants(model: ModelSettings) -> tuple[dict[Variant, ResMemScorer], dict[Variant, str]]:
    """Scorers (engine + ResMem head) per variant; the variants that cannot run here, with why."""
    device_type = resolve_device(model.device).type
    scorers, unavailable = {}, {}
    for backend, precision in VARIANTS:
        variant = Variant(backend, precision)
        try:
            resolve_backend(backend, device_type)
            scorers[variant] = get_resmem_scorer(model.device, model.threads, backend=backend, precision=precision)
        except (ValueError, RuntimeError) as error:
            unavailable[variant] = str(error)
    fp32 = scorers.get(Variant("openvino", "fp32"))
    if fp32 is not None and not has_bf16():
        unavailable[Variant("openvino", "bf16")] = f"{openvino_cpu()['device']} reports no BF16"
    elif fp32 is not None:
        scorers.update(_bf16_attempt_scorers(fp32, model.threads))
    return scorers, unavailable


def _time_rounds(scorers: dict[Variant, ResMemScorer], frames: list[np.ndarray], rounds: int) -> dict[Variant, list[float]]:
    """ms per frame of each variant in each round, the variants taking turns frame by frame."""
    for scorer in scorers.values():  # warm-up: first-call allocations and lazy initialisation
        scorer.score_trunk(scorer.engine.trunk(frames[:1]))
    per_round: dict[Variant, list[float]] = {key: [] for key in scorers}
    for _ in tqdm(range(rounds), desc="rounds", unit="round"):
        elapsed = dict.fromkeys(scorers, 0.0)
        for frame in frames[1:]:
            for key, scorer in scorers.items():
                start = time.perf_counter()
                scorer.score_trunk(scorer.engine.trunk([frame]))
                elapsed[key] += time.perf_counter() - start
        for key in scorers:
            per_round[key].append(1000.0 * elapsed[key] / (len(frames) - 1))
    return per_round


def _speedup(per_round: dict[Variant, list[float]], reference: Variant, variant: Variant) -> float | None:
    if reference not in per_round:
        return None
    return statistics.median(r / v for r, v in zip(per_round[reference], per_round[variant], strict=True))


def run(args: argparse.Namespace) -> int:
    if args.frames < 1 or args.rounds < 1 or args.accuracy_frames < 1:
        print("dmc-mapping bench inference: --frames, --accuracy-frames and --rounds must be >= 1", file=sys.stderr)
        return 2
    model = ModelSettings.from_args(args)
    try:
        if model.threads > 0:
            set_torch_threads(model.threads)
        frames = _frames(args.bag, args.frames + 1)
        accuracy_frames = _frames(args.bag, args.accuracy_frames)
        references = read_class_folders(args.scene_classes).images if args.scene_classes.is_dir() else None
        scorers, unavailable = _load_variants(model)
        auto = get_resmem_scorer(model.device, model.threads, backend="auto", precision="auto").engine
    except (ValueError, RuntimeError, OSError, BagError, CheckpointError) as error:
        print(f"dmc-mapping bench inference: {error}", file=sys.stderr)
        return 2
    torch_key, openvino_key = Variant("torch", "fp32"), Variant("openvino", "fp32")
    attempt = ""
    if auto.precision == "bf16":
        attempt = bf16.verdict(auto.spec, auto.preprocessing)["chosen"]["name"]
    default = Variant(auto.backend, auto.precision, attempt)
    measurements = {key: measure(s.engine, accuracy_frames, s.head, references)
                    for key, s in tqdm(scorers.items(), desc="accuracy", unit="variant")}  # fmt: skip
    per_round = _time_rounds(scorers, frames, args.rounds)

    rows = []
    for key in [*scorers, *unavailable]:
        row: dict[str, object] = {"backend": key.backend, "precision": key.precision, "attempt": key.attempt,
                                  "default": key == default}  # fmt: skip
        if key in unavailable:
            rows.append({**row, "ms_per_frame": None, "within_budget": False, "unavailable": unavailable[key]})
            continue
        figures = compare(measurements[torch_key], measurements[key])
        rows.append({
            **row, "ms_per_frame": statistics.median(per_round[key]),
            "speedup_vs_torch": _speedup(per_round, torch_key, key),
            "speedup_vs_openvino_fp32": _speedup(per_round, openvino_key, key),
            "pooled_cosine_p5": figures.pooled_cosine_p5, "memorability_abs_delta_p95": figures.memorability_abs_delta_p95,
            "scene_top1_agreement": figures.scene_top1_agreement, "within_budget": figures.within(BUDGET),
            "round_ms": per_round[key],
        })  # fmt: skip
    report = {
        "default": {"backend": auto.backend, "precision": auto.precision, "detail": auto.precision_detail},
        "backends": rows,
        "conditions": {
            "frames": len(frames) - 1, "accuracy_frames": len(accuracy_frames), "rounds": args.rounds,
            "bag": str(args.bag), "device": str(auto.device), "threads": torch_threads(), "budget": BUDGET.__dict__,
            "goal_default_speedup": GOAL_SPEEDUP, **cpu_conditions(),
        },
    }  # fmt: skip
    _print(report)
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"figures written to {args.json_out}")
    return 0


def _print(report: dict) -> None:
    conditions = report["conditions"]
    print(f"inference, ResNet-152 trunk + ResMem head per frame, {conditions['frames']} frames x {conditions['rounds']} "
          f"rounds, {conditions['threads']} threads, {conditions['device']} ({conditions['openvino']['device']}; "
          f"OpenVINO capabilities {', '.join(conditions['openvino']['capabilities'])}; flags "
          f"{' '.join(conditions['cpu_flags'])}; load {conditions['load_average']}); accuracy against torch fp32 on "
          f"{conditions['accuracy_frames']} frames:")  # fmt: skip
    print(f"  {'variant':<40} {'ms/frame':>9} {'x torch':>8} {'x ov32':>7} {'cos p5':>8} {'|dM| p95':>9} "
          f"{'top-1':>6}  budget")
    for row in report["backends"]:
        label = Variant(row["backend"], row["precision"], row["attempt"]).label + (" *" if row["default"] else "")
        if row["ms_per_frame"] is None:
            print(f"  {label:<40} unavailable: {row['unavailable']}")
            continue
        fmt = lambda value, spec: "-" if value is None else format(value, spec)  # noqa: E731
        print(f"  {label:<40} {row['ms_per_frame']:9.1f} {fmt(row['speedup_vs_torch'], '8.2f')} "
              f"{fmt(row['speedup_vs_openvino_fp32'], '7.2f')} {row['pooled_cosine_p5']:8.5f} "
              f"{fmt(row['memorability_abs_delta_p95'], '9.5f')} {fmt(row['scene_top1_agreement'], '6.3f')}  "
              f"{'ok' if row['within_budget'] else 'OVER'}")  # fmt: skip
    default = report["default"]
    print(f"  * the default (inference_backend auto, precision auto) here: {default['backend']} {default['precision']}"
          f" ({default['detail']})")  # fmt: skip
    chosen = next((r for r in report["backends"] if r["default"] and r["ms_per_frame"] is not None), None)
    if chosen is not None and chosen["speedup_vs_torch"] is not None:
        verdict = "meets" if chosen["speedup_vs_torch"] >= GOAL_SPEEDUP and chosen["within_budget"] else "MISSES"
        print(f"  default: {chosen['speedup_vs_torch']:.2f}x torch eager ({verdict} the goal >= {GOAL_SPEEDUP}x "
              "within budget)")  # fmt: skip
