"""Dynamic-object detectors for staticity that need no model download.

The default is OpenCV's bundled HOG + linear-SVM people detector (Dalal & Triggs). OpenCV 5 moved
``HOGDescriptor`` out of its main modules, so with an OpenCV 5 wheel it is absent: ``hog_available()``
says so and ``HogPeopleDetector`` raises ``DetectorUnavailable`` with the reason, and the caller
chooses what to do (the memorability node switches staticity off and says so once).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dmc_mapping.core.memorability import Box, check_image
from dmc_mapping.core.parameters import param, validate_fields


class DetectorUnavailable(RuntimeError):
    """The requested detector cannot run in this installation; the message says why and what to do."""


def hog_available() -> bool:
    """True when the installed OpenCV has the HOG people detector."""

    return hasattr(cv2, "HOGDescriptor") and hasattr(cv2, "HOGDescriptor_getDefaultPeopleDetector")


@dataclass(frozen=True)
class HogParams:
    """The HOG detector's settings, each declared once (``core.parameters``); the memorability node
    exposes them as ``hog_*`` parameters."""

    win_stride: int = param(8, "HOG window stride (px): larger is faster and coarser.", min=4, max=64)
    scale: float = param(1.05, "HOG pyramid scale step (larger is faster, misses sizes between levels).",
                         min=1.01, max=2.0)
    hit_threshold: float = param(0.0, "HOG SVM margin a window must exceed.", min=-2.0, max=5.0)
    max_side: int = param(640, "Frames are downscaled to this longest side (px) for HOG (speed).", min=128, max=4096)

    def validate(self) -> None:
        validate_fields(self)


class HogPeopleDetector:
    """People boxes from OpenCV's default HOG detector (64x128 window: people smaller than ~128 px are missed)."""

    def __init__(self, params: HogParams | None = None) -> None:
        self.params = params or HogParams()
        self.params.validate()

        if not hog_available():
            raise DetectorUnavailable(
                f"OpenCV {cv2.__version__} has no HOGDescriptor (OpenCV 5 moved it out of the main modules): "
                "install an OpenCV 4 wheel (opencv-python-headless<5), or use detector 'torchvision' with a "
                "weights file, or switch staticity off (detector 'none' or w_staticity 0)"
            )
        self._hog = cv2.HOGDescriptor()
        self._hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())

    def __call__(self, image: np.ndarray) -> list[Box]:

        array = check_image(image)
        if array.ndim == 3 and array.shape[2] == 4:
            array = array[:, :, :3]
        height, width = array.shape[:2]
        factor = min(1.0, self.params.max_side / max(height, width))
        if factor < 1.0:
            size = (max(1, round(width * factor)), max(1, round(height * factor)))
            array = cv2.resize(array, size, interpolation=cv2.INTER_AREA)
        if array.shape[0] < 128 or array.shape[1] < 64:
            return []  # smaller than one detection window: nothing can be found
        stride = (self.params.win_stride, self.params.win_stride)
        rects, _ = self._hog.detectMultiScale(
            np.ascontiguousarray(array), hitThreshold=self.params.hit_threshold, winStride=stride, scale=self.params.scale
        )
        return [(x / factor, y / factor, (x + w) / factor, (y + h) / factor) for x, y, w, h in np.reshape(rects, (-1, 4))]

