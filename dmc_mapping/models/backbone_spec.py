"""Backbone names, ``BackboneSpec`` and ``CheckpointError``, without torch.

They live apart from :mod:`dmc_mapping.models.backbones` (which builds the networks in torch) so
that command lines, settings and the commands' error handling can name a backbone, and catch a bad
checkpoint, without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_BACKBONE = "resnet152_imagenet"
TINY_BACKBONE = "tiny"
TORCHVISION_PREFIX = "torchvision:"
#: the backbones known by name (``backbones.BACKBONES`` builds each); any ``torchvision:<arch>`` too
BACKBONE_NAMES = (DEFAULT_BACKBONE, TINY_BACKBONE)


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used: the message names the file and what did not match."""


@dataclass(frozen=True)
class BackboneSpec:
    """Which trunk to build: a registry name and, for ``torchvision:<arch>``, its checkpoint."""

    name: str = DEFAULT_BACKBONE
    checkpoint_path: str = ""

    def describe(self) -> str:
        return f"{self.name} ({self.checkpoint_path})" if self.checkpoint_path else self.name
