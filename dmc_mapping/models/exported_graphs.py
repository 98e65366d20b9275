"""The trunk and the ResMem head as exported graphs: what is exported, how it is keyed, how it loads.

The trunk graph takes the preprocessed batch and returns ``pooled``, ``logits`` (when the backbone
has a classifier) and one output per exposed stage (``layer3``, ``layer4``), the same tensors
``Backbone.forward`` gives, so the scene classifier, the CNN descriptor and ResMem read the same
values whichever backend ran. The head graph takes the batch and the trunk logits and returns the
memorability. A cache entry is keyed by the weights' SHA-256 (the checkpoint file's; for the seeded
``tiny`` network, its tensors'), so a changed checkpoint is exported again, never served stale.
"""

from __future__ import annotations

import hashlib
import pathlib
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import torch
from torch import nn

from dmc_mapping.models import export_cache
from dmc_mapping.models.backbones import (
    DEFAULT_BACKBONE,
    TINY_BACKBONE,
    Backbone,
    BackboneSpec,
    CheckpointError,
    build_backbone,
    resmem_checkpoint_path,
)
from dmc_mapping.models.inference_backends import backend_versions, load_runner, write_backend_files
from dmc_mapping.models.resmem_head import TRUNK_LOGITS, ResMemHead
from dmc_mapping.models.trunk_types import (
    INPUTS,
    MEMORABILITY,
    TRUNK_LOGITS_INPUT,
    GraphRunner,
    Preprocessing,
    TrunkInterface,
)


class _TrunkGraph(nn.Module):
    """``Backbone`` with its outputs flattened into a tuple in ``TrunkInterface.output_names`` order."""

    def __init__(self, backbone: Backbone) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.backbone(inputs)
        logits = (out.logits,) if out.logits is not None else ()
        return (out.pooled, *logits, *(out.feature_maps[layer] for layer in self.backbone.feature_layers))


def tensors_sha256(module: nn.Module) -> str:
    """SHA-256 of a module's state (names, shapes, bytes): the identity of weights without a file."""
    digest = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        digest.update(f"{name}:{tuple(tensor.shape)}:{tensor.dtype};".encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def weights_sha256(spec: BackboneSpec) -> str:
    """The checkpoint file's SHA-256 (resmem's model.pt by default); ``tiny`` hashes its seeded tensors."""
    if spec.name == TINY_BACKBONE:
        return tensors_sha256(build_backbone(spec))
    if spec.name == DEFAULT_BACKBONE and not spec.checkpoint_path:
        return export_cache.checkpoint_sha256(resmem_checkpoint_path())
    if not spec.checkpoint_path:
        raise ValueError(f"backbone {spec.name} needs checkpoint_path (nothing is downloaded)")
    if not pathlib.Path(spec.checkpoint_path).is_file():
        raise CheckpointError(f"{spec.checkpoint_path}: checkpoint file not found")
    return export_cache.checkpoint_sha256(spec.checkpoint_path)


def trunk_fields(spec: BackboneSpec, preprocessing: Preprocessing, backend: str, precision: str) -> dict[str, Any]:
    """Everything that changes an exported trunk: the cache key of its entry."""
    return {
        "kind": "trunk",
        "format": export_cache.EXPORT_FORMAT,
        "backbone": spec.name,
        "weights_sha256": weights_sha256(spec),
        "preprocessing": asdict(preprocessing),
        "backend": backend,
        "precision": precision,
        "versions": backend_versions(backend, precision),
    }


def export_trunk_files(backbone: Backbone, preprocessing: Preprocessing, backend: str, folder: pathlib.Path) -> dict:
    """Write ``backbone``'s FP32 trunk graph for ``backend`` into ``folder``; returns the manifest meta."""
    interface = TrunkInterface(backbone.feature_layers, backbone.has_classifier, backbone.feature_dim)
    example = torch.zeros(1, 3, *preprocessing.input_size)
    write_backend_files(backend, folder, _TrunkGraph(backbone.eval()), [example], [INPUTS], interface.output_names)
    return interface.as_meta()


def trunk_entry(
    spec: BackboneSpec, preprocessing: Preprocessing, backend: str, backbone: Backbone | None = None
) -> export_cache.CacheEntry:
    """The FP32 trunk graph's cache entry for ``backend``, exported now when absent (``backbone`` saves a load)."""
    fields = trunk_fields(spec, preprocessing, backend, "fp32")

    def build(folder: pathlib.Path) -> dict:
        return export_trunk_files(backbone or build_backbone(spec), preprocessing, backend, folder)

    return export_cache.lookup_or_store(fields, build, f"the {spec.describe()} trunk for {backend}")


def load_trunk(
    spec: BackboneSpec,
    preprocessing: Preprocessing,
    backend: str,
    threads: int = 0,
    backbone: Backbone | None = None,
    precision: str = "fp32",
    fp32_convolutions: int = 0,
) -> tuple[GraphRunner, TrunkInterface, export_cache.CacheEntry]:
    """The trunk runner for ``backend`` from its FP32 graph, computing in ``precision`` (OpenVINO's
    ``bf16``, with its first ``fp32_convolutions`` in FP32: :class:`OpenVinoRunner`)."""
    entry = trunk_entry(spec, preprocessing, backend, backbone)
    runner = load_runner(backend, entry, threads, precision, fp32_convolutions)
    return runner, TrunkInterface.from_meta(entry.meta), entry


class _HeadGraph(nn.Module):
    """ResMem's head with its score as a named [N] output."""

    def __init__(self, head: ResMemHead) -> None:
        super().__init__()
        self.head = head

    def forward(self, inputs: torch.Tensor, trunk_logits: torch.Tensor) -> torch.Tensor:
        return self.head(inputs, trunk_logits)


def head_fields(checkpoint_sha: str, size: int, backend: str) -> dict[str, Any]:
    return {
        "kind": "resmem_head",
        "format": export_cache.EXPORT_FORMAT,
        "weights_sha256": checkpoint_sha,
        "input_size": size,
        "backend": backend,
        "precision": "fp32",
        "versions": backend_versions(backend),
    }


def load_resmem_head_graph(
    load_head: Callable[[], ResMemHead], checkpoint_sha: str, size: int, backend: str, threads: int = 0,
    precision: str = "fp32",
) -> tuple[GraphRunner, export_cache.CacheEntry]:
    """The ResMem head runner for ``backend``, computing in ``precision`` (OpenVINO's ``bf16``
    compiles the FP32 graph with the BF16 hint; the head is never quantized: its scores spread
    over ~0.2 only); ``load_head`` is called only when the head must be exported."""

    def build(folder: pathlib.Path) -> dict:
        example = (torch.zeros(1, 3, size, size), torch.zeros(1, TRUNK_LOGITS))
        graph = _HeadGraph(load_head().eval())
        write_backend_files(backend, folder, graph, example, [INPUTS, TRUNK_LOGITS_INPUT], [MEMORABILITY])
        return {"input_size": size}

    entry = export_cache.lookup_or_store(head_fields(checkpoint_sha, size, backend), build, f"the ResMem head for {backend}")
    return load_runner(backend, entry, threads, precision), entry
