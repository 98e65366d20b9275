"""The model options of every command that runs the networks: one spelling and one default each.

A command declares the options it uses with :func:`add_model_arguments` and turns the parsed
namespace into one :class:`ModelSettings` with :meth:`ModelSettings.from_args`; library functions
take the settings, never the namespace, so they can be called without a command line. This module
imports neither torch nor rclpy: a command's ``--help`` stays light.
"""

from __future__ import annotations

import argparse
import enum
import re
from dataclasses import dataclass, fields, replace

from dmc_mapping.models.backbone_spec import BACKBONE_NAMES, DEFAULT_BACKBONE, TORCHVISION_PREFIX, BackboneSpec
from dmc_mapping.models.inference_backends import BACKENDS, PRECISIONS

#: the engine's input transforms (``models.engine.PREPROCESSINGS``); resmem is what ResMem was trained on
PREPROCESSINGS = ("resmem", "imagenet")
DEVICE_HELP = "auto (a GPU when there is one) | cpu | cuda | cuda:N"
#: the device names ``models.engine.resolve_device`` takes
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


class ModelOption(enum.Flag):
    """Which model options a command shows: a command without a trained head shows no ``--head``."""

    BACKBONE = enum.auto()
    CHECKPOINT = enum.auto()
    HEAD = enum.auto()
    PREPROCESSING = enum.auto()
    DEVICE = enum.auto()
    THREADS = enum.auto()
    INFERENCE_BACKEND = enum.auto()
    PRECISION = enum.auto()
    INFERENCE = INFERENCE_BACKEND | PRECISION
    #: what builds and runs a trunk: every command that embeds frames
    TRUNK = BACKBONE | CHECKPOINT | PREPROCESSING | DEVICE | THREADS
    ALL = TRUNK | HEAD | INFERENCE


@dataclass(frozen=True)
class ModelSettings:
    """The networks a command runs, where and how. Field names follow the nodes' parameters."""

    backbone: str = DEFAULT_BACKBONE
    checkpoint_path: str = ""  # weights of a torchvision:<arch> backbone, or another ResMem model.pt
    head_path: str = ""  # projection head from train-scene; empty: the backbone's features
    preprocessing: str = "resmem"
    device: str = "auto"
    #: inference threads of torch, OpenVINO and ONNX Runtime; 0 leaves each library its own default
    #: (one per core), which is what every command gets unless told otherwise
    threads: int = 0
    inference_backend: str = "auto"  # auto: OpenVINO on the CPU, torch on CUDA (models.inference_backends)
    precision: str = "auto"  # auto: BF16 where the CPU has it within the accuracy budget, else FP32 (models.bf16)

    @property
    def backbone_spec(self) -> BackboneSpec:
        return BackboneSpec(self.backbone, self.checkpoint_path)

    @classmethod
    def from_args(cls, args: argparse.Namespace, defaults: ModelSettings | None = None) -> ModelSettings:
        """The settings of a namespace parsed with :func:`add_model_arguments`; options the command
        does not show keep ``defaults`` (the ones it passed to :func:`add_model_arguments`)."""
        given = vars(args)
        return replace(defaults or cls(), **{f.name: given[f.name] for f in fields(cls) if f.name in given})


def device_refusal(device: str) -> str | None:
    """Why ``device`` is no device name the engine takes, or None. torch is not imported: a node or
    a command refuses a typo before any model is built (whether the GPU exists is the engine's check)."""
    if _DEVICE.fullmatch(device):
        return None
    return f"device must be auto, cpu, cuda or cuda:N, not {device!r}"


def is_cuda(device: str) -> bool:
    """Whether ``device`` asks for a GPU (``auto`` only takes one that exists)."""
    return device == "cuda" or device.startswith("cuda:")


def _device(text: str) -> str:
    reason = device_refusal(text)
    if reason is not None:
        raise argparse.ArgumentTypeError(reason)
    return text


#: the defaults of the commands whose figures were measured on torch (the stage benchmarks of the
#: networks, evaluate localization): their figures compare with earlier runs
TORCH_REFERENCE = replace(ModelSettings(), inference_backend="torch")


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, not {value}")
    return value


def add_model_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    which: ModelOption = ModelOption.TRUNK,
    defaults: ModelSettings = ModelSettings(),
) -> None:
    """Declare the ``which`` model options on ``parser``, their values landing on the
    :class:`ModelSettings` field names.

    ``defaults`` exists for a benchmark whose figures are defined on another setting (the stage
    benchmarks that time the torch reference pass ``inference_backend="torch"``); every other
    command keeps :class:`ModelSettings`' defaults.
    """
    d = defaults
    if ModelOption.BACKBONE in which:
        parser.add_argument("--backbone", default=d.backbone,
                            help=f"{' | '.join(BACKBONE_NAMES)} | {TORCHVISION_PREFIX}<arch> (default: %(default)s)")
    if ModelOption.CHECKPOINT in which:
        parser.add_argument("--checkpoint", dest="checkpoint_path", default=d.checkpoint_path, metavar="PATH",
                            help=f"weights of a {TORCHVISION_PREFIX}<arch> backbone, or another ResMem model.pt")
    if ModelOption.HEAD in which:
        parser.add_argument("--head", dest="head_path", default=d.head_path, metavar="PATH",
                            help="projection head from dmc-mapping train-scene (default: the backbone's features)")
    if ModelOption.PREPROCESSING in which:
        parser.add_argument("--preprocessing", default=d.preprocessing, choices=PREPROCESSINGS,
                            help="input transform (default: %(default)s)")
    if ModelOption.DEVICE in which:
        parser.add_argument("--device", type=_device, default=d.device, help=f"{DEVICE_HELP} (default: %(default)s)")
    if ModelOption.THREADS in which:
        parser.add_argument("--threads", type=_non_negative_int, default=d.threads,
                            help="inference threads of torch / OpenVINO / ONNX Runtime; 0: the library's own, "
                            "one per core (default: %(default)s)")
    if ModelOption.INFERENCE_BACKEND in which:
        parser.add_argument("--inference-backend", default=d.inference_backend, choices=BACKENDS,
                            help="auto: OpenVINO on the CPU, torch on CUDA; torch is the reference "
                            "(default: %(default)s)")
    if ModelOption.PRECISION in which:
        parser.add_argument("--precision", default=d.precision, choices=PRECISIONS,
                            help="auto: BF16 where OpenVINO reports it on this CPU and the accuracy budget "
                            "holds, FP32 otherwise; bf16: refused without; int8: the NNCF-quantized OpenVINO "
                            "trunk, which export-models builds within the budget (default: %(default)s)")

