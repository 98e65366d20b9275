"""Export the networks ahead of time: the FP32 graphs for OpenVINO / ONNX Runtime, the BF16 verdict
(which BF16 configuration, if any, keeps the accuracy budget on this CPU) and the INT8 OpenVINO
trunk within the budget (docs/inference.md).

``dmc-mapping export-models`` (``apps.export_models``) is the command line over these; it reads the
calibration frames from a bag, this module takes them as images.
"""

from __future__ import annotations

import pathlib
import sys
from collections.abc import Mapping, Sequence

import numpy as np

from dmc_mapping.models import bf16
from dmc_mapping.models.accuracy import BUDGET
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE
from dmc_mapping.models.backbones import resmem_checkpoint_path
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.export_cache import checkpoint_sha256
from dmc_mapping.models.exported_graphs import load_resmem_head_graph, trunk_entry
from dmc_mapping.models.inference_backends import EXPORTED_BACKENDS, bf16_refusal
from dmc_mapping.models.model_options import ModelSettings
from dmc_mapping.models.quantization import quantize_trunk
from dmc_mapping.models.resmem import get_resmem_scorer
from dmc_mapping.models.resmem_head import RESMEM_INPUT_SIZE, load_resmem_head
from dmc_mapping.models.trunk_types import PREPROCESSINGS


def exports_resmem(model: ModelSettings, resmem: bool = True) -> bool:
    """The ResMem head is exported with the default backbone and its preprocessing only."""
    return resmem and model.backbone == DEFAULT_BACKBONE and model.preprocessing == "resmem"


def export_int8(model: ModelSettings, references: Mapping[str, Sequence[np.ndarray]], frames: Sequence[np.ndarray],
                heldout: Sequence[np.ndarray], source: str, resmem: bool = True) -> int:  # fmt: skip
    """Quantize the OpenVINO trunk within the accuracy budget, calibrated on the scene-class
    ``references`` and ``frames``, measured on ``heldout`` (all RGB; ``source`` names where they
    came from): 0 when kept, 1 (with the measured figures on stderr) when refused."""
    engine = get_engine(model.backbone_spec, model.preprocessing, "cpu", model.threads, "openvino", "fp32")
    head = get_resmem_scorer("cpu", model.threads, model.checkpoint_path, "openvino", "fp32").head if resmem else None
    images = [image for class_images in references.values() for image in class_images] + list(frames)
    inputs = np.concatenate([engine.preprocess(images[i : i + 16]).numpy() for i in range(0, len(images), 16)])
    print(f"INT8 budget: {BUDGET}; {len(images)} calibration frames ({len(images) - len(frames)} references), "
          f"{len(heldout)} held-back frames of {source}")  # fmt: skip
    result = quantize_trunk(engine, inputs, list(heldout), head, dict(references) or None, threads=model.threads)
    if result.entry is None:
        print(result.refusal(), file=sys.stderr)
        return 1
    print(f"int8 openvino trunk ({result.chosen}): {result.entry.path}")
    return 0


def export_fp32(model: ModelSettings, backends: Sequence[str] = EXPORTED_BACKENDS, resmem: bool = True) -> None:
    """The FP32 trunk (and the ResMem head when ``resmem``) for each backend, printed with its path."""
    spec = model.backbone_spec
    source = None
    if resmem:
        source = pathlib.Path(model.checkpoint_path) if model.checkpoint_path else resmem_checkpoint_path()
    for backend in sorted({"openvino" if b == "auto" else b for b in backends}):
        entry = trunk_entry(spec, PREPROCESSINGS[model.preprocessing], backend)
        print(f"{backend} fp32 trunk of {spec.describe()} ({model.preprocessing}): {entry.path}")
        if source is not None:
            _runner, entry = load_resmem_head_graph(
                lambda: load_resmem_head(source), checkpoint_sha256(source), RESMEM_INPUT_SIZE, backend, model.threads
            )
            print(f"{backend} fp32 ResMem head: {entry.path}")


def export_bf16(model: ModelSettings, references: Mapping[str, Sequence[np.ndarray]], frames: Sequence[np.ndarray],
                source: str) -> int:  # fmt: skip
    """Measure every BF16 attempt against FP32 on ``frames`` (RGB, from ``source``) and the scene-class
    ``references``, and cache the verdict ``precision: auto`` reads (it replaces one measured on the
    probe photographs): 0 when an attempt met the budget, 1 (with the figures) when none did or the
    CPU has no BF16."""
    if reason := bf16_refusal():
        print(reason, file=sys.stderr)
        return 1
    spec, preprocessing = model.backbone_spec, PREPROCESSINGS[model.preprocessing]
    print(f"BF16 budget: {BUDGET}; {len(frames)} held-back frames of {source}, "
          f"{sum(len(v) for v in references.values())} scene-class references")  # fmt: skip
    meta = bf16.measure_attempts(spec, preprocessing, frames, dict(references) or None, model.threads, progress=print)
    entry = bf16.store_verdict(spec, preprocessing, meta, f"{len(frames)} frames of {source}")
    print(f"BF16 verdict ({bf16.describe_verdict(entry.meta)}): {entry.path}")
    return 0 if meta["chosen"] is not None else 1


def probe_bf16(model: ModelSettings) -> None:
    """The BF16 verdict ``precision: auto`` takes on this CPU (measured on the probe photographs when
    the cache has none), printed; nothing where the CPU has no BF16."""
    if bf16_refusal():
        return
    spec, preprocessing = model.backbone_spec, PREPROCESSINGS[model.preprocessing]
    print(f"BF16 verdict for auto: {bf16.describe_verdict(bf16.verdict(spec, preprocessing, model.threads))}")
