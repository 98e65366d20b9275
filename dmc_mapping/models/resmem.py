"""ResMem (Needell & Bainbridge) on the shared trunk: only its own head runs here.

ResMem = a ResNet-152 classifier (its ``features``, 1000 logits) and an AlexNet-like conv branch
on the same 227x227 input in [0, 1], concatenated (9216 + 1000) into fc6..fc12 and a sigmoid.
The ResNet-152 part is the engine's ``resnet152_imagenet`` backbone (the ``features.*`` entries of
resmem's ``model.pt``), so ``ResMemHead`` holds the rest, loaded strictly from the same file with
``weights_only=True``. With the "resmem" preprocessing the engine's ``TrunkOutput`` carries both
inputs the head needs: ``logits`` and the preprocessed batch ``inputs``. On an engine with an
exported backend the head runs as an exported graph of the same backend, always FP32. We do not instantiate
the package's own ``ResMem`` class: its constructor asks torchvision for downloadable weights and
unpickles without ``weights_only``.
"""

from __future__ import annotations

import pathlib
from collections.abc import Hashable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dmc_mapping.models.backbones import (
    DEFAULT_BACKBONE,
    RESMEM_TRUNK_PREFIX,
    BackboneSpec,
    load_state_dict,
    load_strict,
    resmem_checkpoint_path,
)
from dmc_mapping.models.engine import PREPROCESSINGS, InferenceEngine, TrunkOutput, get_engine
from dmc_mapping.models.inference_backends import INPUTS, MEMORABILITY, TRUNK_LOGITS_INPUT, GraphRunner
from dmc_mapping.models.torch_thread import on_torch_thread

RESMEM_PREPROCESSING = "resmem"
RESMEM_INPUT_SIZE = 227  # the conv branch flattens to 256 * 6 * 6 = 9216 only for 227x227 inputs
TRUNK_LOGITS = 1000


class ResMemHead(nn.Module):
    """ResMem without its ResNet: conv branch + fully connected layers, named as in ``model.pt``.

    Dropout layers are left out: ResMem runs in eval mode, where they are the identity.
    """

    def __init__(self, cruise_altitude: int = 384) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 48, kernel_size=11, stride=4)
        self.pool1 = nn.MaxPool2d(3, 2)
        self.lrn1 = nn.LocalResponseNorm(5)
        self.conv2 = nn.Conv2d(48, 256, kernel_size=5, stride=1, padding=2, groups=2)
        self.pool2 = nn.MaxPool2d(3, 2)
        self.lrn2 = nn.LocalResponseNorm(5)
        self.conv3 = nn.Conv2d(256, cruise_altitude, kernel_size=3, padding=1, groups=2)
        self.conv4 = nn.Conv2d(cruise_altitude, cruise_altitude, kernel_size=3, padding=1, groups=2)
        self.conv5 = nn.Conv2d(cruise_altitude, 256, kernel_size=3, padding=1, groups=2)
        self.pool5 = nn.MaxPool2d(kernel_size=3, stride=2)
        self.fc6 = nn.Linear(9216 + TRUNK_LOGITS, 4096)
        self.fc7 = nn.Linear(4096, 4096)
        self.fc8 = nn.Linear(4096, 2048)
        self.fc9 = nn.Linear(2048, 1024)
        self.fc10 = nn.Linear(1024, 512)
        self.fc11 = nn.Linear(512, 256)
        self.fc12 = nn.Linear(256, 1)

    def forward(self, inputs: torch.Tensor, trunk_logits: torch.Tensor) -> torch.Tensor:
        """[N] memorability in (0, 1) from the [N,3,227,227] input and the trunk's [N,1000] logits."""
        x = self.lrn1(self.pool1(F.relu(self.conv1(inputs))))
        x = self.lrn2(self.pool2(F.relu(self.conv2(x))))
        x = F.relu(self.conv3(x))
        x = F.relu(self.conv4(x))
        x = self.pool5(F.relu(self.conv5(x)))
        hidden = torch.cat((x.flatten(1), trunk_logits), dim=1)
        for layer in (self.fc6, self.fc7, self.fc8, self.fc9, self.fc10, self.fc11):
            hidden = F.relu(layer(hidden))
        return torch.sigmoid(self.fc12(hidden)).squeeze(1)


@on_torch_thread
def load_resmem_head(path: str | pathlib.Path | None = None) -> ResMemHead:
    """The head with every non-``features.`` entry of a ResMem checkpoint, matched strictly.

    ``path`` defaults to the ``model.pt`` of the installed resmem package. CheckpointError names
    the file and the missing, unexpected or misshapen keys.
    """
    source = pathlib.Path(path) if path else resmem_checkpoint_path()
    state = {k: v for k, v in load_state_dict(source).items() if not k.startswith(RESMEM_TRUNK_PREFIX)}
    head = ResMemHead()
    load_strict(head, state, str(source))
    return head.eval()


class ResMemScorer:
    """ResMem scores from an engine's trunk; the trunk pass is shared with any other consumer.

    ``head`` is the torch module, or the runner of its exported graph (:func:`get_resmem_scorer`
    picks the engine's backend).
    """

    def __init__(self, engine: InferenceEngine, head: ResMemHead | GraphRunner) -> None:
        expected = PREPROCESSINGS[RESMEM_PREPROCESSING]
        if engine.preprocessing != expected:
            raise ValueError(
                f"ResMem needs the 'resmem' preprocessing {expected}, the engine has {engine.preprocessing}"
            )
        if not engine.has_classifier:
            raise ValueError(f"ResMem needs a trunk with {TRUNK_LOGITS} classifier logits; {engine.spec.name} has none")
        self.engine = engine
        self.head = head.to(engine.device).eval() if isinstance(head, ResMemHead) else head

    @on_torch_thread
    def score_trunk(self, trunk: TrunkOutput) -> np.ndarray:
        """[N] float64 memorability of a trunk output's frames (only the head runs)."""
        if trunk.logits is None or trunk.logits.shape[1] != TRUNK_LOGITS:
            raise ValueError(f"ResMem needs {TRUNK_LOGITS} trunk logits per frame")
        size = tuple(trunk.inputs.shape[-2:])
        if size != (RESMEM_INPUT_SIZE, RESMEM_INPUT_SIZE):
            raise ValueError(f"ResMem needs {RESMEM_INPUT_SIZE}x{RESMEM_INPUT_SIZE} inputs, got {size}")
        if not isinstance(self.head, ResMemHead):
            feed = {INPUTS: trunk.inputs.cpu().numpy(), TRUNK_LOGITS_INPUT: trunk.logits.cpu().numpy()}
            return self.head.run(feed)[MEMORABILITY].astype(np.float64)
        with torch.inference_mode():
            scores = self.head(trunk.inputs.to(self.engine.device), trunk.logits.to(self.engine.device))
        return scores.double().cpu().numpy()

    def score_frame(self, key: Hashable, rgb: np.ndarray) -> float:
        """Memorability of one frame; its trunk comes from (or goes into) the engine's frame cache."""
        return float(self.score_trunk(self.engine.trunk_for_frame(key, rgb))[0])

    def score_images(self, images: Sequence[np.ndarray], batch_size: int = 8) -> np.ndarray:
        """[N] memorability of a batch of HxWx3 uint8 RGB frames."""
        return self.score_trunk(self.engine.trunk(images, batch_size=batch_size))


_SCORERS: dict[tuple[str, str, str, str], ResMemScorer] = {}


@on_torch_thread
def get_resmem_scorer(
    device: str = "auto", threads: int = 0, checkpoint_path: str = "", backend: str = "torch", precision: str = "fp32"
) -> ResMemScorer:
    """The process's ResMem scorer on the shared ``resnet152_imagenet`` engine (built once).

    ``checkpoint_path`` empty uses the resmem package's ``model.pt`` for trunk and head alike,
    which is what makes the engine the one the scene classifier uses by default. ``backend`` and
    ``precision`` choose the engine as in ``get_engine``; the head follows the engine's backend.
    """
    engine = get_engine(
        BackboneSpec(DEFAULT_BACKBONE, checkpoint_path), RESMEM_PREPROCESSING, device, threads, backend, precision
    )
    key = (checkpoint_path, str(engine.device), engine.backend, engine.precision)
    scorer = _SCORERS.get(key)
    if scorer is None:
        scorer = ResMemScorer(engine, _head_for(engine, checkpoint_path, threads))
        _SCORERS[key] = scorer
    return scorer


def _head_for(engine: InferenceEngine, checkpoint_path: str, threads: int) -> ResMemHead | GraphRunner:
    if engine.backend == "torch":
        return load_resmem_head(checkpoint_path or None)
    from dmc_mapping.models.export_cache import checkpoint_sha256
    from dmc_mapping.models.exported_graphs import load_resmem_head_graph

    source = pathlib.Path(checkpoint_path) if checkpoint_path else resmem_checkpoint_path()
    runner, _entry = load_resmem_head_graph(
        lambda: load_resmem_head(source), checkpoint_sha256(source), RESMEM_INPUT_SIZE, engine.backend, threads
    )
    return runner
