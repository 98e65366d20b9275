"""Optional dynamic-object detector for staticity: a torchvision detection model and a weights file.

Nothing is downloaded: the architecture is built with ``weights=None, weights_backbone=None`` and
its weights come from the user's file (``torch.load(weights_only=True)``, matched strictly). The
COCO classes that move (person, bicycle, car, motorcycle, bus, truck) above a score threshold
count as dynamic.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np
import torch
from torch import nn

from dmc_mapping.core.memorability import Box, check_image
from dmc_mapping.models.backbones import load_state_dict, load_strict
from dmc_mapping.models.torch_thread import on_torch_thread

DEFAULT_ARCH = "fasterrcnn_mobilenet_v3_large_320_fpn"
#: torchvision's COCO category ids (91-entry list, as in ``weights.meta["categories"]``) of dynamic objects
DYNAMIC_COCO_LABELS: dict[int, str] = {1: "person", 2: "bicycle", 3: "car", 4: "motorcycle", 6: "bus", 8: "truck"}
MIN_SIDE = 16  # pixels; thinner frames are not passed to the model


def detection_architectures() -> list[str]:
    from torchvision import models

    return sorted(models.list_models(module=models.detection))


@on_torch_thread
def build_detection_model(weights_path: str | pathlib.Path, arch: str = DEFAULT_ARCH) -> nn.Module:
    """``arch`` with the weights of ``weights_path`` (strict), in eval mode on the CPU."""
    from torchvision import models

    if arch not in detection_architectures():
        raise ValueError(f"unknown torchvision detection architecture {arch!r} (choose from {detection_architectures()})")
    if not str(weights_path):
        raise ValueError(f"detector {arch} needs a weights file (nothing is downloaded)")
    state = load_state_dict(weights_path)
    model = models.get_model(arch, weights=None, weights_backbone=None)
    load_strict(model, state, f"{weights_path} ({arch})")
    return model.eval()


class TorchvisionDetector:
    """Boxes of dynamic COCO objects scoring at least ``score_threshold``; a ``Detector`` for staticity."""

    def __init__(
        self, model: nn.Module, score_threshold: float = 0.5, device: torch.device | str = "cpu"
    ) -> None:
        if not (math.isfinite(score_threshold) and 0.0 <= score_threshold <= 1.0):
            raise ValueError(f"score_threshold must be in [0, 1], got {score_threshold!r}")
        self.score_threshold = float(score_threshold)
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()

    @classmethod
    def from_file(
        cls, weights_path: str | pathlib.Path, arch: str = DEFAULT_ARCH, score_threshold: float = 0.5,
        device: torch.device | str = "cpu",
    ) -> TorchvisionDetector:
        return cls(build_detection_model(weights_path, arch), score_threshold, device)

    @on_torch_thread
    def __call__(self, image: np.ndarray) -> list[Box]:
        array = check_image(image)
        if min(array.shape[:2]) < MIN_SIDE:
            return []  # too small for the detector's resize and anchors: nothing to find
        if array.ndim == 2:
            array = np.repeat(array[:, :, None], 3, axis=2)
        elif array.shape[2] == 1:
            array = np.repeat(array, 3, axis=2)
        rgb = np.ascontiguousarray(array[:, :, :3])
        tensor = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0).to(self.device)
        with torch.inference_mode():  # one call at a time (torch thread): the model keeps per-call state
            output = self.model([tensor])[0]
        boxes = output["boxes"].float().cpu().numpy().reshape(-1, 4)
        labels = output["labels"].cpu().numpy().reshape(-1)
        scores = output["scores"].float().cpu().numpy().reshape(-1)
        keep = np.isin(labels, list(DYNAMIC_COCO_LABELS)) & (scores >= self.score_threshold)
        return [tuple(float(v) for v in box) for box in boxes[keep]]
