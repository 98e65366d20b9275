"""The process's inference engines: one per configuration, so one trunk pass per frame.

Nodes started in one process call ``get_engine(...)`` with the same spec and get the same engine,
and ``trunk_for_frame(key, image)`` computes a frame's trunk once however many nodes ask for it,
so the scene classifier and the memorability node share the ResNet-152 pass
(:mod:`dmc_mapping.models.inference_engine`). This registry sits above the exporters: it resolves
the backend and the precision (``auto`` takes BF16 where the CPU has it and the accuracy budget
holds: :mod:`dmc_mapping.models.bf16`), then loads the graph from the export cache, exporting it on
first use, or builds the torch reference.
"""

from __future__ import annotations

from dmc_mapping.models import bf16
from dmc_mapping.models.backbones import Backbone, BackboneSpec
from dmc_mapping.models.exported_graphs import load_trunk
from dmc_mapping.models.inference_backends import check_precision, resolve_backend
from dmc_mapping.models.inference_engine import InferenceEngine, resolve_device
from dmc_mapping.models.quantization import load_int8_trunk
from dmc_mapping.models.torch_thread import on_torch_thread, set_torch_threads
from dmc_mapping.models.trunk_types import PREPROCESSINGS, ExportedTrunk, Preprocessing, TrunkOutput

__all__ = ["PREPROCESSINGS", "InferenceEngine", "TrunkOutput", "get_engine", "resolve_device"]

_ENGINES: dict[tuple[BackboneSpec, str, str, str, str], InferenceEngine] = {}


@on_torch_thread
def get_engine(
    spec: BackboneSpec = BackboneSpec(),  # noqa: B008 - frozen dataclass, safe as a default
    preprocessing: str = "resmem",
    device: str = "auto",
    threads: int = 0,
    backend: str = "torch",
    precision: str = "auto",
) -> InferenceEngine:
    """The process's engine for (spec, preprocessing, device, backend, precision), built on first
    use (on the torch thread, so concurrent callers queue and get the same engine).

    ``threads`` > 0 sets torch's intra-op thread count, which is process-wide, and the exported
    backend's thread count. ``backend``: ``torch`` (the reference, the default here so callers that
    do not choose keep torch), ``openvino``, ``onnxruntime`` or ``auto`` (OpenVINO on the CPU, torch
    on CUDA). ``precision``: ``fp32``; ``auto`` (BF16 on OpenVINO where the CPU reports it and the
    budget holds, FP32 otherwise and on the other backends); ``bf16`` (OpenVINO, refused on a CPU
    without it or over budget); ``int8`` (the quantized OpenVINO trunk that ``export-models
    --precision int8`` left in the cache; refused when there is none within the budget). ``auto``
    and the precision it resolves to give the same engine. An exported trunk comes from the export
    cache (exported there on first use); ``engine.describe()`` says what runs and why.
    """
    if preprocessing not in PREPROCESSINGS:
        raise ValueError(f"unknown preprocessing {preprocessing!r}: use one of {sorted(PREPROCESSINGS)}")
    if threads < 0:
        raise ValueError(f"threads must be >= 0, got {threads}")
    resolved = resolve_device(device)
    chosen = resolve_backend(backend, resolved.type)
    precision = check_precision(chosen, precision)
    if threads > 0:
        set_torch_threads(threads)
    # Another preprocessing, backend or precision of the same trunk reuses its torch weights.
    shared = next((e.backbone for (s, _, d, _, _), e in _ENGINES.items()
                   if s == spec and d == str(resolved) and e.backbone is not None), None)  # fmt: skip
    choice = bf16.Bf16Choice(precision)
    if precision in ("auto", "bf16"):
        if chosen == "openvino":
            choice = bf16.choose(spec, PREPROCESSINGS[preprocessing], precision, threads, shared)
        else:
            choice = bf16.Bf16Choice("fp32", detail=f"auto: {chosen} computes in FP32")
    key = (spec, preprocessing, str(resolved), chosen, choice.precision)
    engine = _ENGINES.get(key)
    if engine is None:
        exported = None
        if chosen != "torch":
            exported = _exported_trunk(spec, PREPROCESSINGS[preprocessing], chosen, choice, threads, shared)
        engine = InferenceEngine(spec, resolved, PREPROCESSINGS[preprocessing], backbone=shared, exported=exported)
        _ENGINES[key] = engine
    return engine


def _exported_trunk(spec: BackboneSpec, preprocessing: Preprocessing, backend: str, choice: bf16.Bf16Choice,
                    threads: int, backbone: Backbone | None) -> ExportedTrunk:  # fmt: skip
    if choice.precision == "int8":
        runner, interface = load_int8_trunk(spec, preprocessing, threads)
        return ExportedTrunk(runner, interface, "int8", "cached within the accuracy budget")
    runner, interface, _entry = load_trunk(spec, preprocessing, backend, threads, backbone, choice.precision,
                                           choice.fp32_convolutions)  # fmt: skip
    return ExportedTrunk(runner, interface, choice.precision, choice.detail)
