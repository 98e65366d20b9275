"""Frame memorability after "Memorable Maps" (Zaffar et al.): ResMem, entropy, staticity, combined.

Pure numpy: the ResMem score is computed elsewhere (``dmc_mapping.models.resmem``) and passed in,
and the dynamic-object detector is injected (``dmc_mapping.core.dynamic_objects``), so this module
is testable without torch or ROS. Every component lies in [0, 1]; a component whose weight is 0 is
switched off: it is not computed (that saves its cost) and is reported as NaN ("not computed").
:class:`FrameScorer` computes the pixel components (entropy, staticity) on a thread of their own
while the caller computes ResMem, with the values of :func:`score_frame`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import ClassVar

import cv2
import numpy as np
from skimage.filters.rank import entropy as rank_entropy
from skimage.morphology import disk, footprint_rectangle

from dmc_mapping.core.parameters import Rule, coerce_choices, param, validate_fields

#: An axis-aligned box in pixel coordinates of the image given to the detector: (x0, y0, x1, y1).
Box = tuple[float, float, float, float]
#: A dynamic-object detector: HxWx3 uint8 RGB -> boxes of the people / vehicles it found.
Detector = Callable[[np.ndarray], Sequence[Box]]

ENTROPY_BITS = 8.0  # a uint8 grey level carries at most 8 bits: the normalisation of the paper


class Footprint(StrEnum):
    """Neighbourhood of the local entropy filter."""

    DISK = "disk"
    SQUARE = "square"


@dataclass(frozen=True)
class MemorabilityResult:
    """One frame's scores; a switched-off component is NaN, the others and ``score`` in [0, 1]."""

    memorability: float
    entropy: float
    staticity: float
    score: float

    def as_dict(self) -> dict[str, float]:
        return {"memorability": self.memorability, "entropy": self.entropy, "staticity": self.staticity, "score": self.score}


@dataclass(frozen=True)
class MemorabilityParams:
    """Weights of the combination and the entropy filter, each declared once (``core.parameters``):
    the memorability node's parameters come from these fields; ``validate`` names the faulty field."""

    w_memorability: float = param(1.0, "Weight of the ResMem score; 0 switches ResMem off.", min=0.0)
    w_entropy: float = param(1.0, "Weight of the local-entropy score; 0 switches it off.", min=0.0)
    w_staticity: float = param(1.0, "Weight of staticity (1 - dynamic-object area); 0 switches the detector off.",
                               min=0.0)
    entropy_footprint: Footprint = param(
        Footprint.DISK, "Neighbourhood of the local entropy.")
    entropy_radius: int = param(4, "Neighbourhood radius (px of the downscaled image; square side 2r+1).",
                                min=1, max=32)
    entropy_size: int = param(128, "Longest side (px) the grey image is downscaled to first.", min=8, max=4096)

    def __post_init__(self) -> None:
        coerce_choices(self)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("at least one of w_memorability, w_entropy, w_staticity > 0 (else nothing is scored)",
             ("w_memorability", "w_entropy", "w_staticity"), lambda *weights: sum(weights) > 0.0),
        Rule("2 * entropy_radius + 1 <= entropy_size (the neighbourhood fits the downscaled image)",
             ("entropy_radius", "entropy_size"), lambda radius, size: 2 * radius + 1 <= size),
    )  # fmt: skip

    def validate(self) -> None:
        validate_fields(self)

    def replace(self, **changes: object) -> MemorabilityParams:
        """A validated copy with ``changes`` applied."""
        params = replace(self, **changes)
        params.validate()
        return params

    @property
    def uses_memorability(self) -> bool:
        return self.w_memorability > 0.0

    @property
    def uses_entropy(self) -> bool:
        return self.w_entropy > 0.0

    @property
    def uses_staticity(self) -> bool:
        return self.w_staticity > 0.0


def check_image(image: np.ndarray) -> np.ndarray:
    """The image as an array if it is HxW or HxWx{1,3,4} uint8 with at least one pixel; ValueError otherwise."""
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {array.dtype}")
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (1, 3, 4)):
        raise ValueError(f"image must be HxW or HxWx1/3/4, got shape {array.shape}")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"image is empty, shape {array.shape}")
    return array


def to_grey(image: np.ndarray) -> np.ndarray:
    """ITU-R BT.601 luma of an RGB(A) image as uint8 (what OpenCV's RGB2GRAY computes); grey passes through."""
    array = check_image(image)
    if array.ndim == 2:
        return array
    if array.shape[2] == 1:
        return array[:, :, 0]
    rgb = array[:, :, :3].astype(np.float32)
    grey = rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def downscale(grey: np.ndarray, longest_side: int) -> np.ndarray:
    """Area-averaged copy whose longest side is at most ``longest_side`` (never upscales)."""
    height, width = grey.shape
    factor = longest_side / max(height, width)
    if factor >= 1.0:
        return grey

    size = (max(1, round(width * factor)), max(1, round(height * factor)))
    return cv2.resize(grey, size, interpolation=cv2.INTER_AREA)


def local_entropy(
    image: np.ndarray, radius: int = 4, footprint: Footprint | str = Footprint.DISK, size: int = 128
) -> float:
    """Mean local Shannon entropy (bits) of the grey image divided by 8 bits, in [0, 1].

    The ceiling for a neighbourhood of n pixels is log2(n) / 8 (0.70 for the default disk of 49
    pixels): the paper's normalisation by 8 bits, kept so scores compare across settings.
    """

    grey = downscale(to_grey(image), size)
    shape = Footprint(footprint)
    neighbourhood = disk(radius) if shape is Footprint.DISK else footprint_rectangle((2 * radius + 1, 2 * radius + 1))
    # A neighbourhood's entropy depends only on which of its pixels are equal, so the grey levels the
    # image holds are renumbered 0..K-1 in order: the rank filter then sums K histogram bins per pixel
    # instead of 256, in the same order (the same values, bit for bit; ~15 % less time on the sample).
    _levels, dense = np.unique(grey, return_inverse=True)
    bits = rank_entropy(dense.reshape(grey.shape).astype(np.uint16), neighbourhood)
    return float(np.clip(bits.mean() / ENTROPY_BITS, 0.0, 1.0))


def valid_boxes(boxes: Sequence[Box], height: int, width: int) -> list[tuple[int, int, int, int]]:
    """Boxes clipped to the image and rounded outward to whole pixels; non-finite or empty ones dropped."""
    kept = []
    for box in boxes:
        x0, y0, x1, y1 = (float(v) for v in box)
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
            continue
        left, right = max(0, math.floor(min(x0, x1))), min(width, math.ceil(max(x0, x1)))
        top, bottom = max(0, math.floor(min(y0, y1))), min(height, math.ceil(max(y0, y1)))
        if right > left and bottom > top:
            kept.append((left, top, right, bottom))
    return kept


def staticity(boxes: Sequence[Box], height: int, width: int) -> float:
    """1 − (union area of the boxes / image area): overlapping detections are counted once."""
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    clipped = valid_boxes(boxes, height, width)
    if not clipped:
        return 1.0
    covered = np.zeros((height, width), dtype=bool)
    for left, top, right, bottom in clipped:
        covered[top:bottom, left:right] = True
    return float(1.0 - covered.mean())


def combine(params: MemorabilityParams, memorability: float, entropy: float, staticity_: float) -> float:
    """Weighted mean of the switched-on components, clipped to [0, 1]."""
    pairs = [
        (params.w_memorability, memorability),
        (params.w_entropy, entropy),
        (params.w_staticity, staticity_),
    ]
    used = [(w, v) for w, v in pairs if w > 0.0]
    for _, value in used:
        if not math.isfinite(value):
            raise ValueError(f"a switched-on component is not finite: {value!r}")
    total = sum(w for w, _ in used)
    return float(np.clip(sum(w * v for w, v in used) / total, 0.0, 1.0))


@dataclass(frozen=True)
class PixelScores:
    """The components computed from the pixels alone; NaN for one switched off."""

    entropy: float
    staticity: float


def pixel_scores(image: np.ndarray, params: MemorabilityParams, detector: Detector | None = None) -> PixelScores:
    """Entropy and staticity of one frame (``detector`` required when ``w_staticity`` > 0)."""
    array = check_image(image)
    nan = float("nan")
    ent = nan
    if params.uses_entropy:
        ent = local_entropy(array, params.entropy_radius, params.entropy_footprint, params.entropy_size)
    stat = nan
    if params.uses_staticity:
        if detector is None:
            raise ValueError("w_staticity > 0 needs a dynamic-object detector")
        stat = staticity(detector(array), array.shape[0], array.shape[1])
    return PixelScores(ent, stat)


def _memorability(params: MemorabilityParams, memorability: float | None) -> float:
    if not params.uses_memorability:
        return float("nan")
    if memorability is None or not math.isfinite(memorability):
        raise ValueError(f"w_memorability > 0 needs a finite ResMem score, got {memorability!r}")
    return float(np.clip(memorability, 0.0, 1.0))


def _result(params: MemorabilityParams, mem: float, pixels: PixelScores) -> MemorabilityResult:
    score = combine(params, mem, pixels.entropy, pixels.staticity)
    return MemorabilityResult(memorability=mem, entropy=pixels.entropy, staticity=pixels.staticity, score=score)


def score_frame(
    image: np.ndarray,
    params: MemorabilityParams,
    memorability: float | None = None,
    detector: Detector | None = None,
) -> MemorabilityResult:
    """All switched-on components of one frame and their combination.

    ``memorability`` is the ResMem score of this frame (required when ``w_memorability`` > 0);
    ``detector`` finds dynamic objects (required when ``w_staticity`` > 0).
    """
    array = check_image(image)
    mem = _memorability(params, memorability)
    return _result(params, mem, pixel_scores(array, params, detector))


class FrameScorer:
    """:func:`score_frame` with the pixel components on a thread of their own while the caller's
    ResMem runs: HOG and the entropy filter release the GIL, and a network pass on a few cores
    leaves them room (measured on 2 cores: trunk + head then entropy + HOG in 116-174 ms a frame,
    overlapped in 97-117 ms). The values are :func:`score_frame`'s; :meth:`close` ends the thread."""

    def __init__(self, name: str = "memorability_pixels") -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)

    def score(self, image: np.ndarray, params: MemorabilityParams, memorability: Callable[[], float] | None,
              detector: Detector | None = None) -> MemorabilityResult:  # fmt: skip
        """Score one frame; ``memorability`` computes its ResMem score (required when
        ``w_memorability`` > 0) on the calling thread. Errors of either side reach the caller, once
        both sides are done."""
        array = check_image(image)
        pixels = self._pool.submit(pixel_scores, array, params, detector)
        try:
            value = memorability() if memorability is not None and params.uses_memorability else None
            mem = _memorability(params, value)
        except BaseException:
            wait([pixels])
            raise
        return _result(params, mem, pixels.result())

    def close(self) -> None:
        self._pool.shutdown(wait=True)
