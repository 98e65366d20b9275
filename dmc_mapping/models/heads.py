"""Scene embedding: pooled backbone features -> optional projection head -> L2 normalisation.

The head is the part trained with triplet loss (``dmc-mapping train-scene``); it is saved as a
dict of tensors and plain types (loaded back with ``weights_only=True``) carrying what it was
trained on, so a node refuses a head that does not fit its backbone instead of silently
producing meaningless distances.
"""

from __future__ import annotations

import datetime
import pathlib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from dmc_mapping.models.backbones import CheckpointError
from dmc_mapping.models.torch_thread import on_torch_thread

HEAD_FORMAT = "dmc_mapping.scene_head"
HEAD_VERSION = 1


class ProjectionHead(nn.Module):
    """Two-layer MLP (``in_dim`` -> ``hidden_dim`` -> ``out_dim``) with L2-normalised output."""

    def __init__(self, in_dim: int = 2048, out_dim: int = 256, hidden_dim: int = 512) -> None:
        super().__init__()
        for name, value in (("in_dim", in_dim), ("out_dim", out_dim), ("hidden_dim", hidden_dim)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.in_dim, self.out_dim, self.hidden_dim = in_dim, out_dim, hidden_dim
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim))

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.mlp(pooled), dim=1)


@dataclass(frozen=True)
class HeadInfo:
    """What a saved head was trained on, stored beside its weights."""

    backbone: str
    classes: tuple[str, ...]
    in_dim: int
    out_dim: int
    hidden_dim: int
    preprocessing: str = "resmem"
    created: str = field(default_factory=lambda: datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"))
    training: Mapping[str, float | int | str] = field(default_factory=dict)  # margin, epochs, accuracy...


def save_head(path: str | pathlib.Path, head: ProjectionHead, info: HeadInfo) -> None:
    """Write ``head`` and ``info`` atomically (a crash never leaves a half-written file)."""
    path = pathlib.Path(path)
    meta = asdict(info)
    meta["classes"] = list(info.classes)
    meta["training"] = dict(info.training)
    payload = {
        "format": HEAD_FORMAT,
        "version": HEAD_VERSION,
        "state_dict": {k: v.detach().cpu().clone() for k, v in head.state_dict().items()},
        **meta,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


@on_torch_thread
def load_head(
    path: str | pathlib.Path, backbone: str | None = None, feature_dim: int | None = None
) -> tuple[ProjectionHead, HeadInfo]:
    """Load a head saved by :func:`save_head`; CheckpointError when it does not fit ``backbone``/``feature_dim``."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: head file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a damaged file can make the unpickler fail in arbitrary ways
        raise CheckpointError(f"{path}: not a readable head file ({exc})") from exc
    if not isinstance(payload, Mapping) or payload.get("format") != HEAD_FORMAT:
        raise CheckpointError(f"{path}: not a dmc_mapping scene head (train one with dmc-mapping train-scene)")
    if payload.get("version") != HEAD_VERSION:
        raise CheckpointError(f"{path}: head format version {payload.get('version')!r}, this build reads {HEAD_VERSION}")
    try:
        info = HeadInfo(
            backbone=str(payload["backbone"]),
            classes=tuple(str(c) for c in payload["classes"]),
            in_dim=int(payload["in_dim"]),
            out_dim=int(payload["out_dim"]),
            hidden_dim=int(payload["hidden_dim"]),
            preprocessing=str(payload.get("preprocessing", "resmem")),
            created=str(payload.get("created", "")),
            training=dict(payload.get("training", {})),
        )
        state = payload["state_dict"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: head metadata is incomplete ({exc})") from exc
    if backbone is not None and info.backbone != backbone:
        raise CheckpointError(f"{path}: head was trained on backbone {info.backbone!r}, not {backbone!r}")
    if feature_dim is not None and info.in_dim != feature_dim:
        raise CheckpointError(f"{path}: head takes {info.in_dim}-d features, the backbone gives {feature_dim}-d")
    head = ProjectionHead(info.in_dim, info.out_dim, info.hidden_dim)
    try:
        head.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: head weights do not fit its own metadata ({exc})") from exc
    return head.eval(), info


class SceneEmbedder:
    """Pooled features -> scene embeddings (numpy float32), through the head when there is one."""

    def __init__(self, head: ProjectionHead | None = None, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.head = None if head is None else head.to(self.device).eval().requires_grad_(False)

    @property
    def dim(self) -> int | None:
        """Embedding size, or None without a head (it is then the backbone's feature size)."""
        return None if self.head is None else self.head.out_dim

    @on_torch_thread
    def __call__(self, pooled: torch.Tensor | np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            features = torch.as_tensor(pooled, dtype=torch.float32).to(self.device)
            if features.ndim == 1:
                features = features[None, :]
            out = F.normalize(features, dim=1) if self.head is None else self.head(features)
            return out.float().cpu().numpy()
