"""Place descriptors without a network: the Describer protocol, SeqSLAM's patchnorm, distances, PCA.

Pure numpy (+ cv2 for the thumbnail resize): no rclpy, no torch. The CNN descriptor lives in
``dmc_mapping.models.descriptors`` and plugs in through the :class:`Describer` protocol.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar, Protocol

import cv2
import numpy as np

from dmc_mapping.core.parameters import Rule, param, validate_fields


class Metric(StrEnum):
    MAD = "mad"  # mean absolute difference (patchnorm, SeqSLAM)
    COSINE = "cosine"  # 1 - a.b on L2-normalised vectors
    EUCLIDEAN = "euclidean"


class Describer(Protocol):
    """Turns RGB images into descriptor vectors; ``name`` says the method and its settings."""

    name: str
    metric: Metric

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray: ...  # [N, D] float32

    def describe_frame(self, key: Hashable, image: np.ndarray) -> np.ndarray: ...  # [D]; key lets passes be shared


#: CLAHE settings of ``PatchNormParams.clahe`` (clip limit; tiles per side of the image)
CLAHE_CLIP_LIMIT = 2.0
CLAHE_TILES = 4


@dataclass(frozen=True)
class PatchNormParams:
    """SeqSLAM's descriptor: a grey thumbnail normalised patch by patch (``core.parameters`` fields)."""

    width: int = param(64, "patchnorm thumbnail width (px).", min=8, max=1024)
    height: int = param(32, "patchnorm thumbnail height (px).", min=8, max=1024)
    patch: int = param(8, "patchnorm normalisation patch (px); divides width and height.", min=2, max=128)
    clahe: bool = param(False, "patchnorm: contrast-limited histogram equalisation before the thumbnail.")

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("patch divides width and height (the thumbnail is a whole number of patches)", ("width", "height", "patch"),
             lambda width, height, patch: width % patch == 0 and height % patch == 0),
    )

    def validate(self) -> None:
        validate_fields(self)

    @property
    def name(self) -> str:
        return f"patchnorm-{self.width}x{self.height}-{self.patch}" + ("-clahe" if self.clahe else "")


#: the localizer's and ``evaluate localization``'s patchnorm, chosen on the real sets: on Nordland's
#: 1500 summer/winter frames it gains 6.2 points of R@1 over 64x32-8 (block-bootstrap 95 % interval
#: [2.1, 10.2], known prior, single frame; on the selection half and the held-out half alike), on the
#: VPR-Bench corridor it loses 1.8 points ([-11.7, +9.9]: 2 of 111 queries). The other users of
#: patchnorm (the score cache, the benchmarks) keep the dataclass's 64x32-8.
LOCALIZATION_PATCHNORM = PatchNormParams(patch=16, clahe=True)


def to_grey(image: np.ndarray) -> np.ndarray:
    """HxW or HxWx{1,3,4} uint8/float -> HxW float32 grey (ITU-R 601 luma, like cv2)."""
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        rgb = array[..., :3].astype(np.float32)
        return rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    if array.ndim == 3 and array.shape[2] == 1:
        return array[..., 0].astype(np.float32)
    if array.ndim == 2:
        return array.astype(np.float32)
    raise ValueError(f"expected an HxW or HxWxC image, got shape {array.shape}")


def patch_normalise(grey: np.ndarray, patch: int) -> np.ndarray:
    """Each non-overlapping patch to zero mean and unit variance; a flat patch becomes zeros
    (no information, and no division by zero)."""
    height, width = grey.shape
    blocks = grey.reshape(height // patch, patch, width // patch, patch).astype(np.float64)
    mean = blocks.mean(axis=(1, 3), keepdims=True)
    std = blocks.std(axis=(1, 3), keepdims=True)
    flat = std < 1e-6
    normalised = np.where(flat, 0.0, (blocks - mean) / np.where(flat, 1.0, std))
    return normalised.reshape(height, width).astype(np.float32)


def equalise(grey: np.ndarray) -> np.ndarray:
    """CLAHE on an 8-bit copy of a grey image: winter and night frames get the local contrast that
    summer frames have, before patch normalisation compares them."""

    eight_bit = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    return cv2.createCLAHE(CLAHE_CLIP_LIMIT, (CLAHE_TILES, CLAHE_TILES)).apply(eight_bit).astype(np.float32)


def patchnorm_descriptor(image: np.ndarray, params: PatchNormParams = PatchNormParams()) -> np.ndarray:
    """SeqSLAM's descriptor: grey thumbnail, patch-normalised, flattened ([height*width] float32)."""

    array = np.asarray(image)
    if array.ndim < 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"cannot describe an image of shape {array.shape}")
    grey = to_grey(array)
    if not np.all(np.isfinite(grey)):
        raise ValueError("image contains non-finite pixel values")
    if params.clahe:
        grey = equalise(grey)
    interpolation = cv2.INTER_AREA if grey.shape[1] >= params.width else cv2.INTER_LINEAR
    thumb = cv2.resize(grey, (params.width, params.height), interpolation=interpolation)
    return patch_normalise(thumb, params.patch).reshape(-1)


class PatchNormDescriber:
    """:class:`Describer` for patchnorm; no model, compared by mean absolute difference."""

    metric = Metric.MAD

    def __init__(self, params: PatchNormParams = PatchNormParams()) -> None:
        params.validate()
        self.params = params
        self.name = params.name

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        size = self.params.width * self.params.height
        if len(images) == 0:
            return np.zeros((0, size), dtype=np.float32)
        return np.stack([patchnorm_descriptor(image, self.params) for image in images])

    def describe_frame(self, key: Hashable, image: np.ndarray) -> np.ndarray:
        return patchnorm_descriptor(image, self.params)


def l2_normalise(matrix: np.ndarray) -> np.ndarray:
    """Rows to unit length; an all-zero row stays zero."""
    matrix = np.asarray(matrix, dtype=np.float32)
    norms = np.linalg.norm(matrix, axis=-1, keepdims=True)
    return matrix / np.where(norms > 0, norms, 1.0)


def distances(query: np.ndarray, matrix: np.ndarray, metric: Metric) -> np.ndarray:
    """Distance from one query vector [D] to every row of ``matrix`` [N, D] (lower = more similar).

    Cosine and Euclidean assume L2-normalised inputs (the index normalises them), so both come
    from one matrix-vector product."""
    metric = Metric(metric)
    if matrix.shape[0] == 0:
        return np.zeros(0, dtype=np.float32)
    if metric is Metric.MAD:
        return np.abs(matrix - query).mean(axis=1, dtype=np.float32)
    dot = matrix @ query
    if metric is Metric.COSINE:
        return (1.0 - dot).astype(np.float32)
    return np.sqrt(np.maximum(2.0 - 2.0 * dot, 0.0)).astype(np.float32)


@dataclass
class PcaProjection:
    """PCA fitted on the map's descriptors (optional whitening); output re-normalised to unit length."""

    mean: np.ndarray  # [D]
    components: np.ndarray  # [K, D]
    scale: np.ndarray  # [K] (1 without whitening)

    @classmethod
    def fit(cls, matrix: np.ndarray, dim: int, whiten: bool = False) -> PcaProjection:
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.ndim != 2 or matrix.shape[0] < 2:
            raise ValueError(f"PCA needs at least 2 descriptors, got {matrix.shape[0] if matrix.ndim == 2 else 0}")
        keep = min(dim, matrix.shape[0] - 1, matrix.shape[1])
        if keep < 1:
            raise ValueError(f"PCA dimension must be at least 1, got {dim}")
        mean = matrix.mean(axis=0)
        _, singular, vt = np.linalg.svd(matrix - mean, full_matrices=False)
        variance = singular[:keep] ** 2 / (matrix.shape[0] - 1)
        scale = 1.0 / np.sqrt(variance + 1e-9) if whiten else np.ones(keep)
        return cls(mean.astype(np.float32), vt[:keep].astype(np.float32), scale.astype(np.float32))

    def apply(self, matrix: np.ndarray) -> np.ndarray:
        projected = (np.asarray(matrix, dtype=np.float32) - self.mean) @ self.components.T * self.scale
        return l2_normalise(projected)
