"""``dmc-mapping bench scenes``: embedding cost per frame and classification cost.

Embedding: preprocessing + trunk (+ head) of 640x480 frames at batch 1 and batch 8, on the CPU
and, when one is present, on a GPU. Classification: one query against 5 classes x 100 references
for each aggregation rule, at the backbone's feature size and at the head's. All figures come from
one run on one machine; compare them only with figures of the same run.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from dmc_mapping.core.scene_retrieval import Aggregation, ReferenceClasses, Rejection, RetrievalParams, SceneClassifier
from dmc_mapping.models.backbone_spec import CheckpointError
from dmc_mapping.models.engine import InferenceEngine, get_engine
from dmc_mapping.models.heads import ProjectionHead, SceneEmbedder
from dmc_mapping.models.model_options import TORCH_REFERENCE, ModelOption, ModelSettings, add_model_arguments
from dmc_mapping.models.torch_thread import torch_threads

WIDTH, HEIGHT = 640, 480


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # torch by default: figures comparable with earlier runs; every device of --devices in one run
    shown = ModelOption.BACKBONE | ModelOption.CHECKPOINT | ModelOption.PREPROCESSING | ModelOption.THREADS
    add_model_arguments(parser, shown | ModelOption.INFERENCE, TORCH_REFERENCE)
    parser.add_argument("--devices", default="auto", help="comma-separated: cpu,cuda; auto = cpu plus cuda when present")
    parser.add_argument("--repeats", type=int, default=3, help="timed repetitions per batch size (median reported)")
    parser.add_argument("--classes", type=int, default=5)
    parser.add_argument("--references", type=int, default=100, help="references per class")
    parser.add_argument("--head-dim", type=int, default=256, help="embedding size with a projection head")
    parser.add_argument("--no-embedding", action="store_true", help="classification figures only (no network)")
    parser.add_argument("--feature-dim", type=int, default=2048, help="feature size used with --no-embedding")
    parser.add_argument("--json", type=pathlib.Path, help="also write the figures to this JSON file")


def _median_ms(work: Callable[[], object], repeats: int, synchronize: Callable[[], None]) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        synchronize()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def bench_embedding(engine: InferenceEngine, repeats: int, head_dim: int) -> dict[str, float]:
    """ms per frame: preprocessing alone, and preprocessing + trunk + head, at batch 1 and 8."""
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for _ in range(8)]
    embedder = SceneEmbedder(ProjectionHead(engine.feature_dim, head_dim), engine.device)
    cuda = engine.device.type == "cuda"

    def synchronize() -> None:
        if cuda:
            torch.cuda.synchronize(engine.device)

    engine.preprocess(frames[:1])  # warm-up: lazy imports
    figures = {"preprocess_ms_per_frame": _median_ms(lambda: engine.preprocess(frames), repeats, synchronize) / 8}
    for batch in (1, 8):
        subset = frames[:batch]

        def work(subset: list[np.ndarray] = subset, batch: int = batch) -> np.ndarray:
            return embedder(engine.trunk(subset, batch_size=batch).pooled)

        work()  # warm-up: allocator, cuDNN autotuning, lazy imports
        synchronize()
        figures[f"embed_ms_per_frame_batch{batch}"] = _median_ms(work, repeats, synchronize) / batch
    figures["batch8_speedup"] = figures["embed_ms_per_frame_batch1"] / figures["embed_ms_per_frame_batch8"]
    return figures


def bench_classification(classes: int, references: int, dims: tuple[int, ...]) -> dict[str, float]:
    """ms per query (one classify call) for each rule, and per query inside a batch of 100."""
    rng = np.random.default_rng(1)
    figures: dict[str, float] = {}
    for dim in dims:
        refs = ReferenceClasses({f"class{c}": rng.normal(c, 1.0, (references, dim)) for c in range(classes)})
        queries = rng.normal(2.0, 1.5, (100, dim))
        for aggregation in Aggregation:
            for rejection in (Rejection.NONE, Rejection.PER_CLASS):
                start = time.perf_counter()
                classifier = SceneClassifier(refs, RetrievalParams(aggregation, rejection=rejection))
                build_ms = 1000.0 * (time.perf_counter() - start)
                tag = f"{aggregation.value}{'_per_class' if rejection == Rejection.PER_CLASS else ''}_d{dim}"
                start = time.perf_counter()
                for q in queries[:20]:
                    classifier.classify(q)
                figures[f"classify_ms_{tag}"] = 1000.0 * (time.perf_counter() - start) / 20
                start = time.perf_counter()
                classifier.classify_batch(queries)
                figures[f"classify_batch_ms_per_query_{tag}"] = 1000.0 * (time.perf_counter() - start) / 100
                if rejection == Rejection.PER_CLASS:
                    figures[f"calibrate_ms_{tag}"] = build_ms
    return figures


def _devices(text: str) -> list[str]:
    if text == "auto":
        return ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"]
    return [d.strip() for d in text.split(",") if d.strip()]


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        print("bench scenes: --repeats must be >= 1", file=sys.stderr)
        return 2
    model = ModelSettings.from_args(args, TORCH_REFERENCE)
    spec = model.backbone_spec
    report: dict[str, object] = {
        "backbone": spec.describe(),
        "preprocessing": model.preprocessing,
        "frame": f"{WIDTH}x{HEIGHT}",
        "machine": platform.processor() or platform.machine(),
        "torch_threads": None,
        "embedding": {},
    }
    feature_dim = args.feature_dim
    try:
        for device in [] if args.no_embedding else _devices(args.devices):
            engine = get_engine(spec, model.preprocessing, device, model.threads, model.inference_backend, model.precision)
            report["torch_threads"] = torch_threads()
            report.setdefault("inference_backend", {})[str(engine.device)] = f"{engine.backend} {engine.precision}"  # type: ignore[index]
            name = torch.cuda.get_device_name(engine.device) if engine.device.type == "cuda" else "cpu"
            feature_dim = engine.feature_dim
            figures = bench_embedding(engine, args.repeats, args.head_dim)
            report["embedding"][f"{engine.device} ({name})"] = figures  # type: ignore[index]
            print(f"embedding on {engine.device} ({name}), {spec.describe()}, {engine.backend} {engine.precision}, "
                  f"{WIDTH}x{HEIGHT} frames:")
            for key, value in figures.items():
                print(f"  {key:<32} {value:9.2f}")
    except (CheckpointError, RuntimeError, ValueError) as exc:
        print(f"bench scenes: {exc}", file=sys.stderr)
        return 2
    classification = bench_classification(args.classes, args.references, (feature_dim, args.head_dim))
    report["classification"] = {"classes": args.classes, "references_per_class": args.references, **classification}
    print(f"classification, {args.classes} classes x {args.references} references (ms):")
    for key, value in classification.items():
        print(f"  {key:<52} {value:9.3f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"figures: {args.json}")
    return 0
