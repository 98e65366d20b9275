"""The types every part of the inference stack shares: preprocessings, a trunk's outputs, an
exported graph's interface and runner, the names of the graphs' inputs and outputs.

This module is the bottom of ``dmc_mapping.models`` (it imports nothing of the package and no
torch at import time), so the engine, the exporters, the accuracy measurement and the ResMem head
can all name these types without importing each other (``.importlinter``: models-layers).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

#: names of the exported graphs' inputs and outputs (stage maps are named by their layer)
INPUTS = "inputs"
POOLED = "pooled"
LOGITS = "logits"
TRUNK_LOGITS_INPUT = "trunk_logits"
MEMORABILITY = "memorability"


@dataclass(frozen=True)
class Preprocessing:
    """Resize to ``resize`` = (height, width) (PIL bilinear), optional centre crop, scale to [0, 1].

    The default is exactly ResMem's transform: Resize((256, 256)), CenterCrop(227), ToTensor.
    """

    resize: tuple[int, int] = (256, 256)
    crop: int | None = 227
    normalize: bool = False  # ImageNet mean/std when True

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the preprocessed batch: the crop, or the resize without one."""
        return (self.crop, self.crop) if self.crop is not None else self.resize


PREPROCESSINGS: dict[str, Preprocessing] = {
    "resmem": Preprocessing(),
    "imagenet": Preprocessing((256, 256), 224, True),
}


@dataclass
class TrunkOutput:
    """Everything one trunk pass produced for a batch, on the engine's device.

    The tensors are inference tensors (made under ``torch.inference_mode()``): feed them to other
    modules inside ``inference_mode`` too, or ``.clone()`` them first to use them in autograd.
    """

    inputs: torch.Tensor  # [N, 3, H, W] the preprocessed batch
    pooled: torch.Tensor  # [N, feature_dim]
    logits: torch.Tensor | None  # [N, 1000] or None without a classifier
    feature_maps: dict[str, torch.Tensor] = field(default_factory=dict)

    def row(self, i: int) -> TrunkOutput:
        """Frame ``i`` of the batch, keeping the batch dimension (size 1)."""
        return TrunkOutput(
            inputs=self.inputs[i : i + 1],
            pooled=self.pooled[i : i + 1],
            logits=None if self.logits is None else self.logits[i : i + 1],
            feature_maps={name: fm[i : i + 1] for name, fm in self.feature_maps.items()},
        )

    def __len__(self) -> int:
        return int(self.pooled.shape[0])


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


class GraphRunner(Protocol):
    """A compiled graph: named float32 arrays in, named float32 arrays out (copies, caller-owned).

    ``precision`` is what the runtime computes in (``fp32``, ``bf16``, ``int8``), as it reported it."""

    backend: str
    precision: str

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]: ...


@dataclass(frozen=True)
class ExportedTrunk:
    """A trunk graph compiled for an exported backend, with what it returns.

    ``detail`` says how its precision was chosen (the start-up log and /diagnostics repeat it)."""

    runner: GraphRunner
    interface: TrunkInterface
    precision: str = "fp32"
    detail: str = ""
