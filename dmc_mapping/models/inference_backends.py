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
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np

from dmc_mapping.models import export_cache
from dmc_mapping.models.trunk_types import GraphRunner

if TYPE_CHECKING:
    from torch import nn

BACKENDS = ("auto", "torch", "openvino", "onnxruntime")
EXPORTED_BACKENDS = ("openvino", "onnxruntime")
#: auto: BF16 where the CPU has it and the accuracy budget holds, FP32 elsewhere (models.bf16)
PRECISIONS = ("auto", "fp32", "bf16", "int8")
ONNX_OPSET = 17
ONNX_FILE = "model.onnx"
OPENVINO_FILE = "model.xml"
#: OpenVINO's names of the precisions it computes in (INFERENCE_PRECISION_HINT)
_OPENVINO_HINTS = {"fp32": "f32", "bf16": "bf16"}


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
    """The precision name, lower-cased; ``bf16`` and ``int8`` exist for OpenVINO only (torch and
    ONNX Runtime run FP32, so ``auto`` means FP32 there). Whether this CPU has BF16 is for
    :func:`openvino_cpu` to say, where the trunk is built."""
    name = precision.strip().lower()
    if name not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    if name in ("bf16", "int8") and backend != "openvino":
        raise ValueError(f"precision {name} needs the openvino backend, not {backend}")
    return name


@cache
def openvino_cpu() -> dict[str, Any]:
    """What OpenVINO's CPU plugin says about this CPU: its name and ``OPTIMIZATION_CAPABILITIES``
    (``BF16`` where it computes in bfloat16 natively: AVX512-BF16 or AMX), asked once per process.
    An empty capability list when OpenVINO is not installed."""
    try:
        import openvino as ov
    except ImportError:
        return {"device": "unknown (openvino is not installed)", "capabilities": []}
    core = ov.Core()
    return {"device": str(core.get_property("CPU", "FULL_DEVICE_NAME")),
            "capabilities": sorted(str(c) for c in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))}  # fmt: skip


def has_bf16() -> bool:
    """True when the OpenVINO CPU plugin reports BF16 among its optimization capabilities."""
    return "BF16" in openvino_cpu()["capabilities"]


def bf16_refusal() -> str:
    """Why ``precision: bf16`` cannot run here (say so to the user), or "" when it can."""
    if has_bf16():
        return ""
    cpu = openvino_cpu()
    reported = ", ".join(cpu["capabilities"]) or "nothing"
    return (f"precision bf16 needs a CPU whose OpenVINO plugin reports BF16 (AVX512-BF16 or AMX); "
            f"{cpu['device']} reports {reported}: use precision auto or fp32")  # fmt: skip


#: the parameter of the second part of a split graph (``split_after_convolutions``)
CUT_INPUT = "fp32_part"


def split_after_convolutions(model: Any, count: int) -> tuple[Any, Any] | None:
    """``model`` cut in two after its ``count``-th convolution, at the first tensor that every later
    computation flows through (in a ResNet: a stage's or a block's output), as (first part, rest);
    None when no such tensor comes before the model's outputs. ``model`` is changed: read it afresh.

    The first part takes the model's inputs and returns that tensor; the rest takes it as
    :data:`CUT_INPUT` and returns the model's outputs, so the two parts can run in two precisions.
    """
    import openvino as ov
    from openvino import opset13

    ops = model.get_ordered_ops()
    position = {op.get_name(): i for i, op in enumerate(ops)}
    carries_data: set[str] = set()  # ops fed (transitively) by an input, not only by constants
    for op in ops:
        sources = [inp.get_source_output().get_node().get_name() for inp in op.inputs()]
        if op.get_type_name() == "Parameter" or any(name in carries_data for name in sources):
            carries_data.add(op.get_name())
    last_use: dict[tuple[str, int], int] = {}  # each data tensor: the position of its last consumer
    for op in ops:
        if op.get_name() in carries_data:
            for port, output in enumerate(op.outputs()):
                uses = [position[target.get_node().get_name()] for target in output.get_target_inputs()]
                if uses:
                    last_use[(op.get_name(), port)] = max(uses)
    live: set[tuple[str, int]] = set()  # tensors made so far that a later op still reads
    convolutions = 0
    for i, op in enumerate(ops):
        if op.get_type_name() == "Result":
            return None  # an output comes first: nothing left to cut
        made = {(op.get_name(), port) for port in range(op.get_output_size())} & last_use.keys()
        live = {key for key in live | made if last_use[key] > i}
        convolutions += op.get_type_name() in ("Convolution", "GroupConvolution")
        if convolutions >= count and len(live) == 1 and live <= made:
            output = op.output(next(iter(live))[1])
            targets = list(output.get_target_inputs())
            first = ov.Model([opset13.result(output)], model.get_parameters(), "fp32_part")
            cut = opset13.parameter(output.get_partial_shape(), output.get_element_type(), name=CUT_INPUT)
            cut.output(0).get_tensor().set_names({CUT_INPUT})
            for target in targets:
                target.replace_source_output(cut.output(0))
            return first, ov.Model(model.get_results(), [cut], "rest")
    return None


class OpenVinoRunner:
    """An OpenVINO IR compiled for the CPU in latency mode, one infer request per part.

    ``precision`` ``fp32`` (also for an INT8-quantized IR: its unquantized layers stay FP32) or
    ``bf16`` (``INFERENCE_PRECISION_HINT``; the plugin must confirm it). With ``fp32_convolutions``
    = k > 0 and bf16, the graph runs in two parts: up to its k-th convolution in FP32, the rest in
    BF16 (``split_after_convolutions``; models.bf16 measured why: the early layers carry most of
    BF16's error).
    """

    backend = "openvino"

    def __init__(self, model_path: pathlib.Path, threads: int = 0, precision: str = "fp32",
                 fp32_convolutions: int = 0) -> None:  # fmt: skip
        import openvino as ov

        if precision not in ("fp32", "bf16", "int8"):
            raise ValueError(f"OpenVINO runs fp32, bf16 or int8, not {precision}")
        self.precision = precision
        core = ov.Core()
        model = core.read_model(str(model_path))
        # Names from the model as exported: compiling may fuse an output's node and rename it.
        self._outputs = [output.get_any_name() for output in model.outputs]
        parts = [(model, "bf16" if precision == "bf16" else "fp32")]
        if precision == "bf16" and fp32_convolutions > 0:
            split = split_after_convolutions(model, fp32_convolutions)
            if split is None:
                raise ValueError(f"{model_path} has no tensor to cut at after {fp32_convolutions} convolutions")
            parts = [(split[0], "fp32"), (split[1], "bf16")]
        self._requests = []
        for part, hint in parts:
            config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": _OPENVINO_HINTS[hint]}
            if threads > 0:
                config["INFERENCE_NUM_THREADS"] = threads
            compiled = core.compile_model(part, "CPU", config)
            got = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()
            if got != _OPENVINO_HINTS[hint]:
                raise RuntimeError(f"OpenVINO compiled {model_path.name} in {got}, not the {hint} asked for")
            self._requests.append(compiled.create_infer_request())

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        feed: Mapping[str, np.ndarray] = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in inputs.items()}
        *first, last = self._requests
        for request in first:  # the FP32 part of a split graph hands its one tensor on
            request.infer(feed)
            feed = {CUT_INPUT: request.get_output_tensor(0).data}
        last.infer(feed)
        return {name: last.get_output_tensor(i).data.copy() for i, name in enumerate(self._outputs)}


class OnnxRuntimeRunner:
    """An ONNX model in an ONNX Runtime CPU session, all graph optimisations on, its threads not
    spinning after a run: on 2 cores they took the next computation's CPU (an OpenVINO pass right
    after one took 47-72 ms with spinning, 40-43 ms without; ONNX Runtime's own 106 against 114 ms)."""

    backend = "onnxruntime"
    precision = "fp32"

    def __init__(self, model_path: pathlib.Path, threads: int = 0) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if threads > 0:
            options.intra_op_num_threads = threads
        self._session = ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
        self._outputs = [output.name for output in self._session.get_outputs()]

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        feed = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in inputs.items()}
        return dict(zip(self._outputs, self._session.run(self._outputs, feed), strict=True))


def load_runner(backend: str, entry: export_cache.CacheEntry, threads: int = 0, precision: str = "fp32",
                fp32_convolutions: int = 0) -> GraphRunner:  # fmt: skip
    """The runner of a verified cache entry for ``backend`` (``precision`` and ``fp32_convolutions``:
    OpenVINO's, see :class:`OpenVinoRunner`)."""
    if backend == "openvino":
        return OpenVinoRunner(entry.file(OPENVINO_FILE), threads, precision, fp32_convolutions)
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
