"""INT8 for the OpenVINO trunk: NNCF post-training quantization, kept only within an accuracy budget.

Naive INT8 (NNCF defaults, 45 frames) ran ResNet-152 3x faster here but moved ResMem by up to 0.085
(its scores on the sample spread over ~0.1) and the scene embedding down to cosine 0.944. So an
INT8 trunk is measured against the FP32 one on held-back frames (never the calibration frames) and
cached only if it meets ``accuracy.BUDGET`` (BF16's); attempts go from plain quantization towards
more layers in FP32 (ignored scopes: the stem and the first stages, where the sample showed the
error starts). NNCF's accuracy-aware quantization, measured with that budget on this AMX-INT8 CPU,
was still six times over it after reverting eleven layer groups (docs/inference.md), so it is no
attempt here.
The ResMem head is never quantized: it stays an FP32 graph of its own.
When no attempt meets the budget, :func:`quantize_trunk` returns the figures of each attempt and
nothing is cached, so ``precision: int8`` refuses with them instead of running a degraded model.
"""

from __future__ import annotations

import pathlib
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dmc_mapping.models import export_cache
from dmc_mapping.models.accuracy import compare, measure
from dmc_mapping.models.backbones import BackboneSpec
from dmc_mapping.models.exported_graphs import trunk_entry, trunk_fields
from dmc_mapping.models.inference_backends import OPENVINO_FILE, OpenVinoRunner
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.resmem_head import ResMemHead
from dmc_mapping.models.trunk_types import GraphRunner, Preprocessing, TrunkInterface


@dataclass(frozen=True)
class Attempt:
    """One quantization configuration: which node-name patterns stay FP32, and the NNCF preset."""

    name: str
    ignored_patterns: tuple[str, ...] = ()
    preset: str = "performance"  # or "mixed": asymmetric activations, better for post-ReLU maps


#: from the fastest to the most conservative (patterns match the exported trunk's ONNX node names).
#: Measured on the sample (docs/inference.md): keeping the classifier and layer4 in FP32 left the
#: pooled cosine where plain INT8 put it (0.974), so the later attempts keep the early layers in
#: FP32 instead (0.988 with the stem and layer1, 0.989 with layer2 too; the budget was 0.995, now 0.999).
ATTEMPTS = (
    Attempt("int8 everywhere", ()),
    Attempt("stem and layer1 fp32", (r"/backbone/network/conv1/.*", r".*/layer1/.*"), "mixed"),
    Attempt("stem, layer1 and layer2 fp32", (r"/backbone/network/conv1/.*", r".*/layer1/.*", r".*/layer2/.*"), "mixed"),
)


@dataclass
class QuantizationResult:
    """Every attempt's figures; ``chosen`` is the first within budget (None: INT8 refused)."""

    attempts: list[dict[str, Any]] = field(default_factory=list)
    chosen: str | None = None
    entry: export_cache.CacheEntry | None = None

    def refusal(self) -> str:
        tried = "; ".join(f"{a['attempt']}: {a['describe']}" for a in self.attempts) or "no attempt ran"
        return f"INT8 refused, no configuration met the accuracy budget ({tried})"


def int8_fields(spec: BackboneSpec, preprocessing: Preprocessing) -> dict[str, Any]:
    return trunk_fields(spec, preprocessing, "openvino", "int8")


def load_int8_trunk(
    spec: BackboneSpec, preprocessing: Preprocessing, threads: int = 0
) -> tuple[GraphRunner, TrunkInterface]:
    """The cached INT8 trunk that met the budget; refuses (saying how to build one) when there is none."""
    entry = export_cache.lookup(int8_fields(spec, preprocessing))
    if entry is None or not entry.meta.get("within_budget"):
        raise RuntimeError(
            f"no INT8 trunk for {spec.describe()} within the accuracy budget in {export_cache.exports_dir()}: "
            "build one with `dmc-mapping export-models --precision int8 --calibration BAG` (it refuses, with "
            "the measured figures, when INT8 cannot meet the budget), or use precision fp32"
        )
    return OpenVinoRunner(entry.file(OPENVINO_FILE), threads, "int8"), TrunkInterface.from_meta(entry.meta)


def _nncf_quantize(xml: pathlib.Path, calibration: np.ndarray, attempt: Attempt) -> Any:
    import nncf
    import openvino as ov

    model = ov.Core().read_model(str(xml))
    dataset = nncf.Dataset([calibration[i : i + 1] for i in range(len(calibration))])
    preset = nncf.QuantizationPreset.MIXED if attempt.preset == "mixed" else nncf.QuantizationPreset.PERFORMANCE
    kwargs: dict[str, Any] = {"subset_size": len(calibration), "preset": preset, "fast_bias_correction": True}
    if attempt.ignored_patterns:
        kwargs["ignored_scope"] = nncf.IgnoredScope(patterns=list(attempt.ignored_patterns), validate=False)
    return nncf.quantize(model, dataset, **kwargs)


def quantize_trunk(
    fp32_engine: InferenceEngine,
    calibration_inputs: np.ndarray,
    heldout_frames: Sequence[np.ndarray],
    resmem_head: ResMemHead | GraphRunner | None = None,
    reference_images: Mapping[str, Sequence[np.ndarray]] | None = None,
    attempts: Sequence[Attempt] = ATTEMPTS,
    threads: int = 0,
    progress: Callable[[str], None] = print,
) -> QuantizationResult:
    """Quantize ``fp32_engine``'s OpenVINO trunk with each attempt until one meets the budget on
    ``heldout_frames`` against the FP32 engine; cache that one, or nothing.

    ``calibration_inputs`` is the preprocessed [N, 3, H, W] calibration batch (never held-back frames).
    """
    import openvino as ov

    if fp32_engine.backend != "openvino" or fp32_engine.precision != "fp32":
        raise ValueError(f"INT8 starts from the FP32 OpenVINO trunk, not {fp32_engine.backend} {fp32_engine.precision}")
    if len(calibration_inputs) == 0 or not heldout_frames:
        raise ValueError("INT8 needs calibration frames and held-back frames")
    spec, preprocessing = fp32_engine.spec, fp32_engine.preprocessing
    fp32_entry = trunk_entry(spec, preprocessing, "openvino")
    reference = measure(fp32_engine, heldout_frames, resmem_head, reference_images)
    result = QuantizationResult()
    for attempt in attempts:
        progress(f"INT8 attempt '{attempt.name}': quantizing with {len(calibration_inputs)} calibration frames")
        quantized = _nncf_quantize(fp32_entry.file(OPENVINO_FILE), calibration_inputs, attempt)
        with tempfile.TemporaryDirectory(prefix="dmc_int8_") as staging:
            xml = pathlib.Path(staging) / OPENVINO_FILE
            ov.save_model(quantized, str(xml), compress_to_fp16=False)
            runner = OpenVinoRunner(xml, threads, "int8")
            candidate = InferenceEngine.on_graph(spec, preprocessing, runner, fp32_engine.interface)
            figures = compare(reference, measure(candidate, heldout_frames, resmem_head, reference_images))
        kept = figures.within()
        result.attempts.append({"attempt": attempt.name, **asdict(figures), "within_budget": kept,
                                "describe": figures.describe()})  # fmt: skip
        progress(f"INT8 attempt '{attempt.name}': {figures.describe()} -> {'kept' if kept else 'over budget'}")
        if kept:
            meta = {**fp32_engine.interface.as_meta(), "within_budget": True, "attempt": asdict(attempt),
                    "figures": asdict(figures), "calibration_frames": len(calibration_inputs)}  # fmt: skip

            def write(folder: pathlib.Path, model: Any = quantized, meta: dict[str, Any] = meta) -> dict[str, Any]:
                ov.save_model(model, str(folder / OPENVINO_FILE), compress_to_fp16=False)
                return meta

            result.entry = export_cache.store(int8_fields(spec, preprocessing), write, f"the INT8 {spec.describe()} trunk")
            result.chosen = attempt.name
            break
    return result
