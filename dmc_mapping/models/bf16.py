"""BF16 for the OpenVINO trunk and the ResMem head, used only within the accuracy budget.

On a CPU with AVX512-BF16 or AMX, OpenVINO's CPU plugin computes a ResNet-152 pass in bfloat16
about four times faster than in FP32. bfloat16 keeps 8 bits of mantissa, and measured here that
moved ResMem by 0.006 (p95; the budget is 0.005) on the sample: the error starts in the first
convolution, whose input is the [0, 1] image. So the same FP32 graph is tried from the fastest to
the most conservative (:data:`ATTEMPTS`: all BF16, then the first convolutions kept in FP32 by
cutting the graph in two, ``inference_backends.split_after_convolutions``), each against FP32 on
held-back frames, with the ResMem head computing in BF16 too where the trunk has one; the first
within ``accuracy.BUDGET`` is used.

The verdict is an export-cache entry (``bf16_budget-openvino-bf16-*``: its manifest holds every
attempt's figures) keyed by the FP32 graph, the head, the budget, the attempts and the CPU as
OpenVINO names it, so a changed model, library or host is measured again. It is measured at first
use on :func:`probe_frames` (photographs bundled with scikit-image: no download, nothing the trunk
was tuned on) within :data:`PROBE_SHARE` of the budget, or ahead of time on a recording of the
robot's own with scene classes by ``dmc-mapping export-models --calibration BAG`` (which replaces
the probe's verdict). ``precision: auto`` takes BF16 when the verdict admits it and FP32 otherwise;
``precision: bf16`` refuses on a CPU without BF16, or when no attempt met the budget.
"""

from __future__ import annotations

import json
import pathlib
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dmc_mapping.models import export_cache, inference_backends
from dmc_mapping.models.accuracy import BUDGET, AccuracyBudget, Measurement, compare, measure
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE, BackboneSpec
from dmc_mapping.models.backbones import Backbone, resmem_checkpoint_path
from dmc_mapping.models.exported_graphs import head_fields, load_resmem_head_graph, trunk_entry, trunk_fields
from dmc_mapping.models.inference_backends import load_runner
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.resmem_head import RESMEM_INPUT_SIZE, RESMEM_PREPROCESSING, head_precision, load_resmem_head
from dmc_mapping.models.torch_thread import on_torch_thread
from dmc_mapping.models.trunk_types import PREPROCESSINGS, GraphRunner, Preprocessing, TrunkInterface

FIGURES_FILE = "figures.json"
#: the share of each budget allowance a verdict measured on the probe photographs may use. They stand
#: in for frames nobody has shown the trunk and carry no scene classes, and measured here they are
#: kinder: all-BF16 moved ResMem by 0.0047 (p95) on them but by 0.0059 on the sample bag, and
#: "first convolution fp32" (0.0025 on them) flipped the scene class of 2 of 150 sample frames
#: (agreement 0.987, budget 0.99) where "first block fp32" flipped at most 1
PROBE_SHARE = 0.4
#: scikit-image's bundled photographs (colour and grey, indoor, outdoor, texture, text)
PROBE_IMAGES = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble_deep_field", "retina",
                "colorwheel", "camera", "coins", "moon", "brick", "grass", "gravel", "clock", "page")  # fmt: skip


@dataclass(frozen=True)
class Attempt:
    """One BF16 configuration: the graph's first ``fp32_convolutions`` convolutions (up to the next
    tensor everything flows through) stay FP32, the rest computes in BF16."""

    name: str
    fp32_convolutions: int = 0


#: fastest first. In ResNet-152 the first convolution is the stem's, the second opens layer1.0
#: (cut after that block), the eleventh closes layer1. Measured on the sample (docs/inference.md):
#: ResMem |delta| p95 0.0056 all in BF16, 0.0034 / 0.0017 / 0.0015 with these FP32 prefixes.
ATTEMPTS = (
    Attempt("bf16 everywhere"),
    Attempt("first convolution fp32", 1),
    Attempt("first block fp32", 2),
    Attempt("first stage fp32", 11),
)


@dataclass(frozen=True)
class Bf16Choice:
    """What a precision request resolved to: ``bf16`` with its attempt, or ``fp32``, and why."""

    precision: str
    fp32_convolutions: int = 0
    detail: str = ""


def probe_frames() -> list[np.ndarray]:
    """32 RGB frames: :data:`PROBE_IMAGES` and their mirror images (grey ones replicated to RGB)."""
    from skimage import data

    frames = []
    for name in PROBE_IMAGES:
        image = np.asarray(getattr(data, name)())
        rgb = np.repeat(image[:, :, None], 3, axis=2) if image.ndim == 2 else image[:, :, :3]
        frames += [np.ascontiguousarray(rgb), np.ascontiguousarray(rgb[:, ::-1])]
    return frames


def has_resmem_head(spec: BackboneSpec, preprocessing: Preprocessing) -> bool:
    """The default trunk with ResMem's preprocessing feeds ResMem: its verdict includes the head."""
    return spec.name == DEFAULT_BACKBONE and preprocessing == PREPROCESSINGS[RESMEM_PREPROCESSING]


def _head_source(spec: BackboneSpec) -> pathlib.Path:
    return pathlib.Path(spec.checkpoint_path) if spec.checkpoint_path else resmem_checkpoint_path()


def budget_fields(spec: BackboneSpec, preprocessing: Preprocessing) -> dict[str, Any]:
    """The key of a BF16 verdict: the FP32 graphs it was measured on, the budget, the attempts, the CPU."""
    head = None
    if has_resmem_head(spec, preprocessing):
        head = head_fields(export_cache.checkpoint_sha256(_head_source(spec)), RESMEM_INPUT_SIZE, "openvino")
    return {
        "kind": "bf16_budget",
        "format": export_cache.EXPORT_FORMAT,
        "backend": "openvino",
        "precision": "bf16",
        "trunk": trunk_fields(spec, preprocessing, "openvino", "fp32"),
        "resmem_head": head,
        "budget": asdict(BUDGET),
        "attempts": [asdict(attempt) for attempt in ATTEMPTS],
        "cpu": inference_backends.openvino_cpu(),
    }


def head_runner(spec: BackboneSpec, precision: str, threads: int = 0) -> GraphRunner:
    """The ResMem head (of ``spec``'s checkpoint) on OpenVINO, computing in ``precision``."""
    source = _head_source(spec)
    runner, _entry = load_resmem_head_graph(lambda: load_resmem_head(source), export_cache.checkpoint_sha256(source),
                                            RESMEM_INPUT_SIZE, "openvino", threads, precision)  # fmt: skip
    return runner


@on_torch_thread
def measure_attempts(
    spec: BackboneSpec,
    preprocessing: Preprocessing,
    frames: Sequence[np.ndarray],
    references: Mapping[str, Sequence[np.ndarray]] | None = None,
    threads: int = 0,
    backbone: Backbone | None = None,
    progress: Callable[[str], None] | None = None,
    budget: AccuracyBudget = BUDGET,
) -> dict[str, Any]:
    """Every attempt's figures against FP32 on ``frames`` (and ``references``' scene classes), up to
    the first within ``budget``: the verdict's meta, with ``chosen`` (None: none within budget)."""
    entry = trunk_entry(spec, preprocessing, "openvino", backbone)
    interface = TrunkInterface.from_meta(entry.meta)
    resmem = has_resmem_head(spec, preprocessing)
    fp32 = InferenceEngine.on_graph(spec, preprocessing, load_runner("openvino", entry, threads), interface)
    reference: Measurement = measure(fp32, frames, head_runner(spec, "fp32", threads) if resmem else None, references)
    del fp32  # one trunk's weights compiled at a time
    head = head_runner(spec, head_precision("bf16"), threads) if resmem else None
    attempts: list[dict[str, Any]] = []
    chosen = None
    for attempt in ATTEMPTS:
        try:
            runner = load_runner("openvino", entry, threads, "bf16", attempt.fp32_convolutions)
        except ValueError as error:  # this graph has no tensor to cut at there
            attempts.append({"attempt": attempt.name, "applicable": False, "describe": str(error)})
            continue
        candidate = InferenceEngine.on_graph(spec, preprocessing, runner, interface)
        figures = compare(reference, measure(candidate, frames, head, references))
        kept = figures.within(budget)
        attempts.append({"attempt": attempt.name, "applicable": True, **asdict(figures), "within_budget": kept,
                         "describe": figures.describe(budget)})  # fmt: skip
        if progress is not None:
            progress(f"BF16 attempt '{attempt.name}': {figures.describe(budget)} -> {'kept' if kept else 'over budget'}")
        if kept:
            chosen = attempt
            break
    return {"chosen": asdict(chosen) if chosen else None, "attempts": attempts, "frames": len(frames),
            "scene_classes": sorted(references) if references else [], "budget": asdict(budget)}  # fmt: skip


#: verdicts read or measured by this process (the cache entry is verified once, not per engine)
_VERDICTS: dict[tuple[BackboneSpec, Preprocessing, pathlib.Path], dict[str, Any]] = {}


def store_verdict(spec: BackboneSpec, preprocessing: Preprocessing, meta: Mapping[str, Any],
                  source: str) -> export_cache.CacheEntry:  # fmt: skip
    """Write a verdict (``measure_attempts``' meta, measured on ``source``) into the export cache,
    replacing the one there; its figures also go to ``figures.json`` beside the manifest."""
    record = {**meta, "source": source}

    def build(folder: pathlib.Path) -> dict[str, Any]:
        (folder / FIGURES_FILE).write_text(json.dumps(record, indent=2) + "\n")
        return record

    entry = export_cache.store(budget_fields(spec, preprocessing), build, f"the BF16 verdict for {spec.describe()}")
    _VERDICTS.pop((spec, preprocessing, export_cache.exports_dir()), None)
    return entry


@on_torch_thread
def verdict(spec: BackboneSpec, preprocessing: Preprocessing, threads: int = 0,
            backbone: Backbone | None = None) -> dict[str, Any]:  # fmt: skip
    """The BF16 verdict for this trunk on this CPU: from the cache, or measured now on the probe
    frames (on the torch thread, so concurrent callers wait for one measurement)."""
    key = (spec, preprocessing, export_cache.exports_dir())
    if key not in _VERDICTS:
        entry = export_cache.lookup(budget_fields(spec, preprocessing))
        if entry is None:
            frames = probe_frames()
            print(f"dmc_mapping: measuring BF16 against FP32 for {spec.describe()} on {len(frames)} probe frames "
                  "(first use on this CPU; cached afterwards)", file=sys.stderr, flush=True)  # fmt: skip
            meta = measure_attempts(spec, preprocessing, frames, threads=threads, backbone=backbone,
                                    budget=BUDGET.tightened(PROBE_SHARE))  # fmt: skip
            entry = store_verdict(spec, preprocessing, meta,
                                  f"{len(frames)} probe photographs (scikit-image), {PROBE_SHARE:g} of the budget")
        _VERDICTS[key] = entry.meta
    return _VERDICTS[key]


def describe_verdict(meta: Mapping[str, Any]) -> str:
    """One line: which attempt was chosen on what, with its figures; or why none was."""
    measured = [a for a in meta["attempts"] if a.get("applicable")]
    if meta["chosen"] is None:
        tried = "; ".join(f"{a['attempt']}: {a['describe']}" for a in measured) or "no attempt applied"
        return f"BF16 over the accuracy budget on {meta['source']} ({tried})"
    return f"{meta['chosen']['name']}; {measured[-1]['describe']}; {meta['source']}"


def choose(spec: BackboneSpec, preprocessing: Preprocessing, precision: str, threads: int = 0,
           backbone: Backbone | None = None) -> Bf16Choice:  # fmt: skip
    """Resolve ``auto`` or ``bf16`` for the OpenVINO trunk: BF16 with the verdict's attempt, or FP32
    (``auto`` only; ``bf16`` raises saying why it cannot run)."""
    if not inference_backends.has_bf16():
        if precision == "bf16":
            raise ValueError(inference_backends.bf16_refusal())
        return Bf16Choice("fp32", detail=f"auto: {inference_backends.openvino_cpu()['device']} reports no BF16")
    try:
        meta = verdict(spec, preprocessing, threads, backbone)
    except (RuntimeError, ValueError, OSError) as error:  # auto still has FP32, which raises on its own if it fails
        if precision == "bf16":
            raise
        return Bf16Choice("fp32", detail=f"auto: BF16 could not be measured ({error})")
    if meta["chosen"] is None:
        if precision == "bf16":
            raise RuntimeError(f"precision bf16 refused: {describe_verdict(meta)}; use precision auto or fp32")
        return Bf16Choice("fp32", detail=f"auto: {describe_verdict(meta)}")
    return Bf16Choice("bf16", int(meta["chosen"]["fp32_convolutions"]), f"{precision}: {describe_verdict(meta)}")
