"""ResMem (Needell & Bainbridge) without its ResNet: the head, its checkpoint, and scoring a trunk pass.

ResMem = a ResNet-152 classifier (its ``features``, 1000 logits) and an AlexNet-like conv branch
on the same 227x227 input in [0, 1], concatenated (9216 + 1000) into fc6..fc12 and a sigmoid.
The ResNet-152 part is the engine's ``resnet152_imagenet`` backbone (the ``features.*`` entries of
resmem's ``model.pt``), so ``ResMemHead`` holds the rest, loaded strictly from the same file with
``weights_only=True``. With the "resmem" preprocessing the engine's ``TrunkOutput`` carries both
inputs the head needs: ``logits`` and the preprocessed batch ``inputs``. We do not instantiate
the package's own ``ResMem`` class: its constructor asks torchvision for downloadable weights and
unpickles without ``weights_only``. The process-wide scorer on the shared engine is
:func:`dmc_mapping.models.resmem.get_resmem_scorer`; this module sits below the engine registry, so
the exporters and the accuracy measurement use the head without it.
"""

from __future__ import annotations

import pathlib
from collections.abc import Hashable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dmc_mapping.models.backbones import RESMEM_TRUNK_PREFIX, load_state_dict, load_strict, resmem_checkpoint_path
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.torch_thread import on_torch_thread
from dmc_mapping.models.trunk_types import (
    INPUTS,
    MEMORABILITY,
    PREPROCESSINGS,
    TRUNK_LOGITS_INPUT,
    GraphRunner,
    TrunkOutput,
)

RESMEM_PREPROCESSING = "resmem"
RESMEM_INPUT_SIZE = 227  # the conv branch flattens to 256 * 6 * 6 = 9216 only for 227x227 inputs
TRUNK_LOGITS = 1000


def head_precision(trunk_precision: str) -> str:
    """The exported head computes in BF16 beside a BF16 trunk, in FP32 otherwise (never INT8): the
    BF16 budget is measured with the head that way (models.bf16)."""
    return "bf16" if trunk_precision == "bf16" else "fp32"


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
