"""Inference backends for the shared trunk and the ResMem head: torch eager, OpenVINO, ONNX Runtime.

torch stays the reference and the training path; the other backends run graphs exported from the
torch modules (ONNX through torch's TorchScript exporter, then OpenVINO IR read from that ONNX), so
their outputs are torch's up to FP32 rounding. On this project's 2-core CPUs OpenVINO runs a
ResNet-152 pass about twice as fast as torch eager, hence ``auto`` = OpenVINO on the CPU, torch
on CUDA. The exported trunk graph returns everything a consumer takes from the trunk (pooled
features, logits, every exposed stage map), the head graph ResMem's score, so no consumer needs
torch for a pass. Graphs are cached by :mod:`dmc_mapping.models.export_cache`.

Every call of a runner happens on the torch thread (the engine's and scorer's methods carry
``@on_torch_thread``): one thread drives all inference of a process, whichever library runs it.

torch, OpenVINO and ONNX Runtime are imported where they are used: ``dmc_mapping.models.model_options``
reads this module's names (``BACKENDS``, ``PRECISIONS``) for every command's options, and loading a
runtime there would slow each ``--help``.
"""

from __future__ import annotations

import pathlib
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from dmc_mapping.models import export_cache

if TYPE_CHECKING:
    from torch import nn

BACKENDS = ("auto", "torch", "openvino", "onnxruntime")
EXPORTED_BACKENDS = ("openvino", "onnxruntime")
PRECISIONS = ("fp32", "int8")
ONNX_OPSET = 17
ONNX_FILE = "model.onnx"
OPENVINO_FILE = "model.xml"
#: names of the exported graphs' inputs and outputs (stage maps are named by their layer)
INPUTS = "inputs"
POOLED = "pooled"
LOGITS = "logits"
TRUNK_LOGITS_INPUT = "trunk_logits"
MEMORABILITY = "memorability"


def resolve_backend(backend: str, device_type: str) -> str:
    """The concrete backend: ``auto`` is OpenVINO on the CPU and torch on CUDA.

    An exported backend on a CUDA device is refused rather than silently run on the CPU.
    """
    name = backend.strip().lower()
    if name not in BACKENDS:
        raise ValueError(f"unknown inference backend {backend!r}: use one of {', '.join(BACKENDS)}")
    if name == "auto":
        return "openvino" if device_type == "cpu" else "torch"
    if name in EXPORTED_BACKENDS and device_type != "cpu":
        raise ValueError(f"inference backend {name} runs on the CPU; use torch (or auto) for device {device_type}")
    return name


def check_precision(backend: str, precision: str) -> str:
    """``int8`` exists for OpenVINO only (NNCF-quantized); torch and ONNX Runtime run FP32."""
    name = precision.strip().lower()
    if name not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    if name == "int8" and backend != "openvino":
        raise ValueError(f"precision int8 needs the openvino backend, not {backend}")
    return name


class GraphRunner(Protocol):
    """A compiled graph: named float32 arrays in, named float32 arrays out (copies, caller-owned)."""

    backend: str

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class OpenVinoRunner:
    """An OpenVINO IR compiled for the CPU in FP32 (no BF16 hint), latency mode, one infer request."""

    backend = "openvino"

    def __init__(self, model_path: pathlib.Path, threads: int = 0) -> None:
        import openvino as ov

        config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"}
        if threads > 0:
            config["INFERENCE_NUM_THREADS"] = threads
        core = ov.Core()
        model = core.read_model(str(model_path))
        # Names from the model as exported: compiling may fuse an output's node and rename it.
        self._outputs = [output.get_any_name() for output in model.outputs]
        self._request = core.compile_model(model, "CPU", config).create_infer_request()

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        self._request.infer({name: np.ascontiguousarray(a, dtype=np.float32) for name, a in inputs.items()})
        return {name: self._request.get_output_tensor(i).data.copy() for i, name in enumerate(self._outputs)}


class OnnxRuntimeRunner:
    """An ONNX model in an ONNX Runtime CPU session, all graph optimisations on."""

    backend = "onnxruntime"

    def __init__(self, model_path: pathlib.Path, threads: int = 0) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.inter_op_num_threads = 1
        if threads > 0:
            options.intra_op_num_threads = threads
        self._session = ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
        self._outputs = [output.name for output in self._session.get_outputs()]

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        feed = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in inputs.items()}
        return dict(zip(self._outputs, self._session.run(self._outputs, feed), strict=True))


def load_runner(backend: str, entry: export_cache.CacheEntry, threads: int = 0) -> GraphRunner:
    """The runner of a verified cache entry for ``backend``."""
    if backend == "openvino":
        return OpenVinoRunner(entry.file(OPENVINO_FILE), threads)
    if backend == "onnxruntime":
        return OnnxRuntimeRunner(entry.file(ONNX_FILE), threads)
    raise ValueError(f"backend {backend} runs no exported graph")


def backend_versions(backend: str, precision: str = "fp32") -> dict[str, str]:
    """The libraries whose versions key an exported entry: the exporter's and the runtime's."""
    names = ["torch", "onnx", "openvino" if backend == "openvino" else "onnxruntime"]
    if precision == "int8":
        names.append("nncf")
    return export_cache.library_versions(*names)


def export_onnx(
    module: nn.Module,
    example_inputs: Sequence[Any],
    input_names: Sequence[str],
    output_names: Sequence[str],
    path: pathlib.Path,
) -> None:
    """``module`` as ONNX with a dynamic batch axis on every input and output.

    The TorchScript exporter (``dynamo=False``) needs nothing beyond torch, and traces the
    backbones' stage hooks as they run. It exports in eval mode and afterwards sets every submodule
    to the *top* module's former mode, which would leave a shared engine's backbone in training mode
    (batch-norm on batch statistics: wrong outputs); every submodule's own mode is restored here.
    """
    import torch

    modes = [(submodule, submodule.training) for submodule in module.modules()]
    axes = {name: {0: "batch"} for name in (*input_names, *output_names)}
    try:
        with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
            warnings.simplefilter("ignore")  # the exporter's deprecation and tracer notices
            torch.onnx.export(
                module.eval(), tuple(example_inputs), str(path), dynamo=False, opset_version=ONNX_OPSET,
                input_names=list(input_names), output_names=list(output_names), dynamic_axes=axes,
            )  # fmt: skip
    finally:
        for submodule, training in modes:
            submodule.train(training)


def onnx_to_openvino(onnx_path: pathlib.Path, xml_path: pathlib.Path) -> None:
    """OpenVINO IR from an ONNX file, weights kept FP32 (``save_model`` would halve them to FP16)."""
    import openvino as ov

    ov.save_model(ov.convert_model(str(onnx_path)), str(xml_path), compress_to_fp16=False)


def write_backend_files(
    backend: str,
    folder: pathlib.Path,
    module: nn.Module,
    example_inputs: Sequence[Any],
    input_names: Sequence[str],
    output_names: Sequence[str],
) -> None:
    """Export ``module`` into ``folder`` as the files ``backend`` loads (ONNX, or IR via ONNX)."""
    if backend == "onnxruntime":
        export_onnx(module, example_inputs, input_names, output_names, folder / ONNX_FILE)
        return
    with tempfile.TemporaryDirectory(dir=folder.parent, prefix=f".{folder.name}.onnx.") as scratch:
        staged = pathlib.Path(scratch) / ONNX_FILE
        export_onnx(module, example_inputs, input_names, output_names, staged)
        onnx_to_openvino(staged, folder / OPENVINO_FILE)


@dataclass(frozen=True)
class TrunkInterface:
    """What an exported trunk graph returns, stored in its manifest so loading needs no torch model."""

    feature_layers: tuple[str, ...]
    has_classifier: bool
    feature_dim: int

    @property
    def output_names(self) -> tuple[str, ...]:
        return (POOLED, *((LOGITS,) if self.has_classifier else ()), *self.feature_layers)

    def as_meta(self) -> dict[str, Any]:
        return {"feature_layers": list(self.feature_layers), "has_classifier": self.has_classifier,
                "feature_dim": self.feature_dim}  # fmt: skip

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> TrunkInterface:
        return cls(tuple(meta["feature_layers"]), bool(meta["has_classifier"]), int(meta["feature_dim"]))
