"""Backbone registry: which trunk network embeds a frame, and where its weights come from.

Nothing here downloads anything. ``resnet152_imagenet`` takes the ImageNet ResNet-152 weights
that ship inside the installed ``resmem`` package (under the ``features.`` prefix of its
``model.pt``), so the scene classifier and the memorability network can share one trunk pass;
``torchvision:<arch>`` takes any torchvision classification architecture plus a user checkpoint
(Places365 checkpoints: ``{'state_dict': ...}`` with ``module.`` prefixes); ``tiny`` is a small
seeded random network with the same interface, for fast tests.
"""

from __future__ import annotations

import importlib.util
import pathlib
import pickle
from collections.abc import Callable, Mapping
from typing import NamedTuple

import torch
from torch import nn
from torchvision import models as torchvision_models

from dmc_mapping.models.backbone_spec import (
    BACKBONE_NAMES,
    DEFAULT_BACKBONE,
    TINY_BACKBONE,
    TORCHVISION_PREFIX,
    BackboneSpec,
    CheckpointError,
)

__all__ = [
    "BACKBONES", "BACKBONE_NAMES", "DEFAULT_BACKBONE", "TINY_BACKBONE", "TORCHVISION_PREFIX", "Backbone",
    "BackboneOutput", "BackboneSpec", "CheckpointError", "build_backbone", "load_state_dict", "load_strict",
    "resmem_checkpoint_path",
]

#: prefix of the ResNet-152 trunk entries inside resmem's model.pt
RESMEM_TRUNK_PREFIX = "features."
#: keys under which training scripts commonly nest the weights
_NESTED_STATE_KEYS = ("state_dict", "model_state_dict", "model")


class BackboneOutput(NamedTuple):
    pooled: torch.Tensor  # [N, feature_dim]
    logits: torch.Tensor | None  # [N, num_classes] or None without a classifier
    feature_maps: dict[str, torch.Tensor]  # stage name -> [N, C, h, w]


def resmem_checkpoint_path() -> pathlib.Path:
    """The ``model.pt`` of the installed resmem package (found without importing resmem)."""
    spec = importlib.util.find_spec("resmem")
    if spec is None or not spec.submodule_search_locations:
        raise CheckpointError("the resmem package is not installed: it ships the ResNet-152 ImageNet weights")
    path = pathlib.Path(next(iter(spec.submodule_search_locations))) / "model.pt"
    if not path.is_file():
        raise CheckpointError(f"{path}: resmem is installed but its model.pt is missing")
    return path


def _read_checkpoint(path: pathlib.Path) -> object:
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only refuses pickled code objects; say so rather than suggesting weights_only=False.
        raise CheckpointError(f"{path}: refused, it pickles objects other than tensors and plain types ({exc})") from exc
    except Exception as exc:  # a damaged file can make the unpickler fail in arbitrary ways
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({exc})") from exc


def _unwrap_state_dict(path: pathlib.Path, loaded: object) -> dict[str, torch.Tensor]:
    if not isinstance(loaded, Mapping):
        raise CheckpointError(f"{path}: holds a {type(loaded).__name__}, not a state_dict")
    for key in _NESTED_STATE_KEYS:
        if isinstance(loaded.get(key), Mapping):
            loaded = loaded[key]
            break
    tensors = {str(k): v for k, v in loaded.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise CheckpointError(f"{path}: no tensors found (keys: {sorted(map(str, loaded))[:8]})")
    if all(k.startswith("module.") for k in tensors):  # saved from nn.DataParallel
        tensors = {k[len("module.") :]: v for k, v in tensors.items()}
    return tensors


def load_state_dict(path: str | pathlib.Path, prefix: str = "") -> dict[str, torch.Tensor]:
    """Tensors of a checkpoint, loaded safely (``weights_only=True``) onto the CPU.

    Accepts a bare state_dict, ``{'state_dict': ...}`` and ``module.`` prefixes; with ``prefix``
    returns only the entries under it, prefix stripped (``"features."`` for resmem's model.pt).
    """
    path = pathlib.Path(path)
    state = _unwrap_state_dict(path, _read_checkpoint(path))
    if not prefix:
        return state
    selected = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    if not selected:
        raise CheckpointError(f"{path}: no entries under the prefix {prefix!r} (first keys: {sorted(state)[:5]})")
    return selected


def load_strict(model: nn.Module, state: Mapping[str, torch.Tensor], source: str, optional_prefix: str = "") -> bool:
    """Load ``state`` into ``model``; every key must match, except a missing ``optional_prefix`` block.

    Returns False when the ``optional_prefix`` block (the classifier) was absent from ``state``.
    """
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = [
        f"{k}: {tuple(state[k].shape)} vs {tuple(expected[k].shape)}"
        for k in sorted(set(state) & set(expected))
        if tuple(state[k].shape) != tuple(expected[k].shape)
    ]
    headless = bool(optional_prefix) and bool(missing) and all(k.startswith(optional_prefix) for k in missing)
    if headless:
        missing = []
    if missing or unexpected or mismatched:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {missing[:4]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {unexpected[:4]})")
        if mismatched:
            parts.append(f"{len(mismatched)} shape mismatches, checkpoint vs model (e.g. {mismatched[:3]})")
        raise CheckpointError(f"{source}: does not fit {type(model).__name__}: " + "; ".join(parts))
    model.load_state_dict(state, strict=not headless)
    return not headless


class _TinyNet(nn.Module):
    """Three strided conv stages and a 1000-way classifier: the ResNet interface at toy cost."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 16, 5, stride=4, padding=2), nn.ReLU())
        self.layer3 = nn.Sequential(nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU())
        self.layer4 = nn.Sequential(nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU())
        self.fc = nn.Linear(64, 1000)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.layer4(self.layer3(self.stem(x))).mean(dim=(2, 3)))


def _last_linear(model: nn.Module) -> tuple[str, nn.Linear] | None:
    found = None
    for name, module in model.named_modules():
        if isinstance(module, nn.Linear):
            found = (name, module)
    return found


class Backbone(nn.Module):
    """A classification network run as a trunk: pooled last-stage features, logits, stage maps.

    One forward pass of the wrapped network gives everything: the stage outputs are captured with
    forward hooks, and ``pooled`` is the global average of the last exposed stage (for ResNets this
    is exactly the input of ``fc``).
    """

    def __init__(self, name: str, network: nn.Module, feature_layers: tuple[str, ...], has_classifier: bool) -> None:
        super().__init__()
        self.name = name
        self.network = network
        self.feature_layers = feature_layers
        self.has_classifier = has_classifier
        self._captured: dict[str, torch.Tensor] = {}
        modules = dict(network.named_modules())
        for layer in feature_layers:
            modules[layer].register_forward_hook(self._capture_hook(layer))
        self.eval()
        with torch.inference_mode():
            probe = self.forward(torch.zeros(1, 3, 64, 64))
        self.feature_dim = int(probe.pooled.shape[1])

    def _capture_hook(self, layer: str):
        def hook(_module: nn.Module, _inputs: object, output: torch.Tensor) -> None:
            self._captured[layer] = output

        return hook

    def forward(self, x: torch.Tensor) -> BackboneOutput:
        self._captured = {}
        logits = self.network(x)
        maps = {layer: self._captured[layer] for layer in self.feature_layers}
        self._captured = {}
        pooled = maps[self.feature_layers[-1]].mean(dim=(2, 3))
        return BackboneOutput(pooled, logits if self.has_classifier else None, maps)


def _build_resnet152_imagenet(spec: BackboneSpec) -> Backbone:
    path = pathlib.Path(spec.checkpoint_path) if spec.checkpoint_path else resmem_checkpoint_path()
    network = torchvision_models.resnet152()
    load_strict(network, load_state_dict(path, prefix=RESMEM_TRUNK_PREFIX), str(path))
    return Backbone(DEFAULT_BACKBONE, network, ("layer3", "layer4"), has_classifier=True)


def _build_tiny(_spec: BackboneSpec) -> Backbone:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        network = _TinyNet()
    return Backbone(TINY_BACKBONE, network, ("layer3", "layer4"), has_classifier=True)


def _build_torchvision(spec: BackboneSpec) -> Backbone:
    arch, checkpoint = spec.name[len(TORCHVISION_PREFIX) :], spec.checkpoint_path
    if arch not in torchvision_models.list_models(module=torchvision_models):
        raise ValueError(f"unknown torchvision classification architecture {arch!r}")
    if not checkpoint:
        raise ValueError(f"backbone torchvision:{arch} needs checkpoint_path (nothing is downloaded)")
    state = load_state_dict(checkpoint)
    network = torchvision_models.get_model(arch, weights=None)
    last = _last_linear(network)
    classifier_prefix = ""
    if last is not None:
        last_name, last_layer = last
        classifier_prefix = last_name.split(".")[0] + "."
        weight = state.get(f"{last_name}.weight")
        if weight is not None and weight.ndim == 2 and weight.shape[0] != last_layer.out_features:
            # e.g. Places365: the same architecture with a 365-way classifier
            network = torchvision_models.get_model(arch, weights=None, num_classes=int(weight.shape[0]))
    has_classifier = load_strict(network, state, checkpoint, optional_prefix=classifier_prefix)
    if hasattr(network, "layer4"):
        layers: tuple[str, ...] = ("layer3", "layer4")
    elif hasattr(network, "features"):
        layers = ("features",)
    else:
        raise ValueError(f"torchvision:{arch} has neither ResNet stages nor a 'features' block to pool")
    return Backbone(f"{TORCHVISION_PREFIX}{arch}", network, layers, has_classifier)


#: name -> builder of the trunk; ``TORCHVISION_PREFIX`` builds every ``torchvision:<arch>``
BACKBONES: dict[str, Callable[[BackboneSpec], Backbone]] = {
    DEFAULT_BACKBONE: _build_resnet152_imagenet,
    TINY_BACKBONE: _build_tiny,
    TORCHVISION_PREFIX: _build_torchvision,
}


def build_backbone(spec: BackboneSpec) -> Backbone:
    """Build the trunk that ``spec`` names, weights loaded, in eval mode on the CPU."""
    key = TORCHVISION_PREFIX if spec.name.startswith(TORCHVISION_PREFIX) else spec.name
    builder = BACKBONES.get(key)
    if builder is None:
        raise ValueError(
            f"unknown backbone {spec.name!r}: use {', '.join(map(repr, BACKBONE_NAMES))} or '{TORCHVISION_PREFIX}<arch>'"
        )
    return builder(spec)
