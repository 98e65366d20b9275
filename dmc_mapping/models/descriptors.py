"""The CNN place descriptor: GeM-pooled backbone stages, through the shared inference engine.

The trunk pass comes from ``dmc_mapping.models.engine`` so that, in one process, the localizer
reuses the pass the scene classifier and the memorability node already ran for a frame
(``describe_frame`` with the same key). torch is imported lazily: a patchnorm-only localizer
never loads it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dmc_mapping.core.place_descriptors import Metric, PatchNormDescriber, PatchNormParams, l2_normalise
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE, BackboneSpec
from dmc_mapping.models.torch_thread import on_torch_thread

if TYPE_CHECKING:
    import torch

    from dmc_mapping.models.inference_engine import InferenceEngine
    from dmc_mapping.models.trunk_types import TrunkOutput

DESCRIPTOR_KINDS = ("patchnorm", "cnn")


def gem(feature_map: torch.Tensor, p: float = 3.0, eps: float = 1e-6) -> torch.Tensor:
    """Generalised-mean pooling [N, C, h, w] -> [N, C]: p = 1 is average, p -> inf is max pooling.
    Activations are clamped to eps so the p-th root is defined (post-ReLU maps are >= 0 anyway)."""
    import torch

    if feature_map.ndim != 4:
        raise ValueError(f"GeM expects an [N, C, h, w] map, got shape {tuple(feature_map.shape)}")
    clamped = feature_map.float().clamp(min=eps)
    if math.isinf(p):
        return clamped.amax(dim=(2, 3))
    return clamped.pow(p).mean(dim=(2, 3)).pow(1.0 / p).to(torch.float32)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")


@dataclass(frozen=True)
class CnnDescriptorParams:
    backbone: str = DEFAULT_BACKBONE
    checkpoint_path: str = ""
    layers: tuple[str, ...] = ("layer4",)
    gem_p: float = 3.0
    preprocessing: str = "resmem"
    metric: Metric = Metric.COSINE

    def validate(self) -> None:
        if not self.layers:
            raise ValueError("cnn descriptor needs at least one layer to pool")
        if not (self.gem_p >= 1.0):
            raise ValueError(f"gem_p must be >= 1 (1 = average pooling), got {self.gem_p}")
        if Metric(self.metric) is Metric.MAD:
            raise ValueError("cnn descriptors compare by cosine or euclidean, not mad")

    @property
    def name(self) -> str:
        """Storage name in the map: everything that changes the stored vector (not the metric)."""
        parts = ["cnn", _slug(self.backbone)]
        if self.checkpoint_path:
            parts.append(_slug(self.checkpoint_path.rsplit("/", 1)[-1].rsplit(".", 1)[0]))
        if self.preprocessing != "resmem":
            parts.append(self.preprocessing)
        parts.append(f"gem{self.gem_p:g}")
        parts.append("+".join(self.layers))
        return "-".join(parts)


class CnnDescriber:
    """:class:`dmc_mapping.core.localization.Describer` on backbone features.

    Each layer's GeM vector is L2-normalised before concatenation, so layer3 (1024 channels) and
    layer4 (2048) weigh equally, then the concatenation is normalised again."""

    def __init__(
        self,
        params: CnnDescriptorParams = CnnDescriptorParams(),
        device: str = "auto",
        threads: int = 0,
        engine: InferenceEngine | None = None,
        backend: str = "torch",
        precision: str = "auto",
    ) -> None:
        params.validate()
        self.params = params
        self.name = params.name
        self.metric = Metric(params.metric)
        if engine is None:
            from dmc_mapping.models.engine import get_engine  # torch: only for a cnn describer

            spec = BackboneSpec(params.backbone, params.checkpoint_path)
            engine = get_engine(spec, params.preprocessing, device, threads, backend, precision)
        self.engine = engine
        missing = [layer for layer in params.layers if layer not in engine.feature_layers]
        if missing:
            raise ValueError(f"backbone {params.backbone} exposes layers {list(engine.feature_layers)}, not {missing}")

    @on_torch_thread
    def from_trunk(self, trunk: TrunkOutput) -> np.ndarray:
        """[N, D] float32 descriptors from a trunk pass that already ran."""
        pooled = [gem(trunk.feature_maps[layer], self.params.gem_p).cpu().numpy() for layer in self.params.layers]
        return l2_normalise(np.concatenate([l2_normalise(p) for p in pooled], axis=1))

    def describe(self, images: Sequence[np.ndarray], batch_size: int = 8) -> np.ndarray:
        if len(images) == 0:
            return np.zeros((0, 0), dtype=np.float32)
        return self.from_trunk(self.engine.trunk(images, batch_size))

    def describe_frame(self, key: Hashable, image: np.ndarray) -> np.ndarray:
        """One frame's descriptor, sharing the engine's per-frame trunk pass with other nodes."""
        return self.from_trunk(self.engine.trunk_for_frame(key, image))[0]


def create_describer(
    kind: str,
    *,
    patchnorm: PatchNormParams = PatchNormParams(),  # noqa: B008 - frozen dataclass
    cnn: CnnDescriptorParams = CnnDescriptorParams(),
    device: str = "auto",
    threads: int = 0,
    backend: str = "torch",
    precision: str = "auto",
) -> PatchNormDescriber | CnnDescriber:
    """The describer a ``descriptor: patchnorm|cnn`` setting names (a network only for cnn, run by
    ``backend`` as in ``engine.get_engine``)."""
    if kind == "patchnorm":
        return PatchNormDescriber(patchnorm)
    if kind == "cnn":
        return CnnDescriber(cnn, device=device, threads=threads, backend=backend, precision=precision)
    raise ValueError(f"unknown descriptor {kind!r}: use one of {DESCRIPTOR_KINDS}")
