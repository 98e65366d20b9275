"""Backbone names and ``BackboneSpec``, without torch.

They live apart from :mod:`dmc_mapping.models.backbones` (which builds the networks in torch) so
that command lines, settings and ``dmc-mapping --help`` can name a backbone without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_BACKBONE = "resnet152_imagenet"
TINY_BACKBONE = "tiny"
TORCHVISION_PREFIX = "torchvision:"
#: the backbones known by name (``backbones.BACKBONES`` builds each); any ``torchvision:<arch>`` too
BACKBONE_NAMES = (DEFAULT_BACKBONE, TINY_BACKBONE)


@dataclass(frozen=True)
class BackboneSpec:
    """Which trunk to build: a registry name and, for ``torchvision:<arch>``, its checkpoint."""

    name: str = DEFAULT_BACKBONE
    checkpoint_path: str = ""

    def describe(self) -> str:
        return f"{self.name} ({self.checkpoint_path})" if self.checkpoint_path else self.name
