"""What produces the score cache's per-frame scores: its settings and the networks (torch, imported lazily).

``CacheSettings`` is the one object every engine builds its producers from (the local run, each
Ray worker), and ``NetworkProducers`` runs the online nodes' networks and scorers in batches over
cached frames. Torch and the models are imported when the producers are built, so reading the
settings (a Ray driver, a command's ``--help``) stays light.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.trajectory import DEFAULT_MAX_JUMP_M
from dmc_mapping.evaluation.cache_format import file_digest, folder_digest
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE

THUMBNAIL_HEIGHT = 72

#: settings the fingerprint names through its own entries (digests of their files, engine details)
FINGERPRINTED_SETTINGS = frozenset({"backbone", "checkpoint_path", "head_path", "preprocessing", "resmem", "staticity",
                                    "descriptors"})
#: settings that change how fast the scores come or which frames are kept, never a frame's scores: the
#: header's ``settings`` records them, and caches that differ in them may still be merged
SETTINGS_OUTSIDE_FINGERPRINT = frozenset({"device", "threads", "batch_size", "thumbnail_height", "max_jump_m"})


@dataclass(frozen=True)
class CacheSettings:
    """What produces the cached scores. Every engine (local, each Ray worker) builds its producers
    from this one object, so a field added here reaches them all; a field in neither set above
    enters the fingerprint as its value."""

    backbone: str = DEFAULT_BACKBONE
    checkpoint_path: str = ""
    head_path: str = ""
    preprocessing: str = "resmem"
    device: str = "auto"
    threads: int = 2
    batch_size: int = 8
    resmem: bool = True  # ResMem memorability (off: the combined score uses entropy and staticity only)
    staticity: str = "hog"  # "hog" | "none"
    descriptors: tuple[str, ...] = ("patchnorm", "cnn")
    thumbnail_height: int = THUMBNAIL_HEIGHT
    max_jump_m: float = DEFAULT_MAX_JUMP_M  # odometry steps longer than this are glitches (H1's Trajectory)
    inference_backend: str = "auto"  # what runs the trunk (models.inference_backends): the CLI's default too
    #: FP32, not auto: the cache is the experiments' reference data, and chunks scored on hosts with and
    #: without BF16 (a Ray cluster) must merge; --precision auto or bf16 is there for speed
    precision: str = "fp32"

    def validate(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.staticity not in ("hog", "none"):
            raise ValueError(f"staticity must be hog or none, got {self.staticity!r}")
        unknown = sorted(set(self.descriptors) - {"patchnorm", "cnn"})
        if unknown:
            raise ValueError(f"unknown descriptors {unknown}: use patchnorm and/or cnn")
        if not (math.isfinite(self.max_jump_m) and self.max_jump_m > 0):
            raise ValueError(f"max_jump_m must be a positive distance, got {self.max_jump_m}")
        if not 8 <= self.thumbnail_height <= 512:
            raise ValueError(f"thumbnail_height must be in 8..512, got {self.thumbnail_height}")


@dataclass
class BatchScores:
    embedding: np.ndarray  # [B, D]
    memorability: np.ndarray  # [B] (NaN when ResMem is off)
    entropy: np.ndarray
    staticity: np.ndarray
    score: np.ndarray
    descriptors: dict[str, np.ndarray]


class NetworkProducers:
    """The networks and scorers of the online nodes, run in batches over cached frames.

    The embedding is what the scene classifier compares: H3's ``SceneEmbedder`` on the pooled
    features (through the projection head when one is given, L2-normalised). Memorability is ResMem on the same trunk
    pass plus H4's entropy and staticity, combined with the memorability node's default weights.
    """

    def __init__(self, settings: CacheSettings) -> None:

        from dmc_mapping.core.memorability import MemorabilityParams
        from dmc_mapping.core.place_descriptors import PatchNormDescriber
        from dmc_mapping.models.backbones import BackboneSpec
        from dmc_mapping.models.engine import get_engine
        from dmc_mapping.models.torch_thread import set_torch_threads

        settings.validate()
        self.settings = settings
        set_torch_threads(max(1, settings.threads))
        self.engine = get_engine(BackboneSpec(settings.backbone, settings.checkpoint_path), settings.preprocessing,
                                 settings.device, settings.threads, settings.inference_backend, settings.precision)
        self.embedder = _embedder(settings, self.engine)
        self.resmem = None
        if settings.resmem:
            from dmc_mapping.models.resmem import get_resmem_scorer
            from dmc_mapping.models.resmem_head import ResMemScorer, load_resmem_head

            torch_resnet = settings.backbone == DEFAULT_BACKBONE and self.engine.backend == "torch"
            shares_pass = settings.preprocessing == "resmem" and (settings.backbone == "tiny" or torch_resnet)
            if shares_pass:  # the same trunk pass feeds scene embedding and ResMem (tiny: a test-size stand-in)
                self.resmem = ResMemScorer(self.engine, load_resmem_head())
            else:  # an exported resnet152_imagenet engine is the one get_resmem_scorer returns, head exported too
                self.resmem = get_resmem_scorer(settings.device, settings.threads, "", settings.inference_backend,
                                                settings.precision)  # fmt: skip
        self.detector = None
        self.notes: list[str] = []
        if settings.staticity == "hog":
            from dmc_mapping.core.dynamic_objects import DetectorUnavailable, HogPeopleDetector

            try:
                self.detector = HogPeopleDetector()
            except DetectorUnavailable as exc:
                self.notes.append(f"staticity off: {exc}")
        self.memorability_params = MemorabilityParams(
            w_memorability=1.0 if self.resmem is not None else 0.0,
            w_staticity=1.0 if self.detector is not None else 0.0,
        )
        self.memorability_params.validate()
        self.describers: dict[str, Any] = {}
        if "patchnorm" in settings.descriptors:
            patchnorm = PatchNormDescriber()
            self.describers[patchnorm.name] = patchnorm
        self.cnn = None
        if "cnn" in settings.descriptors:
            self.cnn = _cnn_describer(settings, self.engine)

    # -- identity -----------------------------------------------------------------------------

    def fingerprint(self, scene_classes: Path | None) -> dict[str, str]:
        s = self.settings
        checkpoint = s.checkpoint_path or (_resmem_path() if s.backbone == DEFAULT_BACKBONE else "")
        resmem = "off"
        if self.resmem is not None:
            resmem = f"resmem {file_digest(_resmem_path())[:16]}"
        return {
            "backbone": s.backbone,
            "checkpoint": file_digest(checkpoint)[:16] if checkpoint else "none",
            "head": file_digest(s.head_path)[:16] if s.head_path else "none",
            "preprocessing": f"{s.preprocessing} {self.engine.preprocessing}",
            # what ran, not what was asked: auto resolves per host (OpenVINO or torch, BF16 or FP32)
            "inference": f"{self.engine.backend} {self.engine.precision}",
            "reference_classes": folder_digest(scene_classes)[:16] if scene_classes else "none",
            "memorability": f"{resmem}; staticity {'hog' if self.detector else 'off'}; {self.memorability_params}",
            "descriptors": ",".join(self.descriptor_metrics()),
            **{name: str(value) for name, value in sorted(s.__dict__.items())
               if name not in FINGERPRINTED_SETTINGS | SETTINGS_OUTSIDE_FINGERPRINT},
        }

    def descriptor_metrics(self) -> dict[str, str]:
        metrics = {name: str(d.metric) for name, d in self.describers.items()}
        if self.cnn is not None:
            metrics[self.cnn.name] = str(self.cnn.metric)
        return metrics

    # -- scoring ------------------------------------------------------------------------------

    def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Scene embeddings [N, D] (references and frames alike)."""
        return self._embedding(self.engine.trunk(images, batch_size=self.settings.batch_size))

    def _embedding(self, trunk: Any) -> np.ndarray:
        return self.embedder(trunk.pooled)

    def score(self, images: Sequence[np.ndarray]) -> BatchScores:
        from dmc_mapping.core.memorability import score_frame

        trunk = self.engine.trunk(images, batch_size=self.settings.batch_size)
        resmem = self.resmem.score_trunk(trunk) if self.resmem is not None else np.full(len(images), math.nan)
        results = [score_frame(image, self.memorability_params, float(m) if self.resmem is not None else None,
                               self.detector) for image, m in zip(images, resmem, strict=True)]
        descriptors = {name: d.describe(images) for name, d in self.describers.items()}
        if self.cnn is not None:
            descriptors[self.cnn.name] = self.cnn.from_trunk(trunk)
        return BatchScores(
            embedding=self._embedding(trunk),
            memorability=np.asarray([r.memorability for r in results], np.float32),
            entropy=np.asarray([r.entropy for r in results], np.float32),
            staticity=np.asarray([r.staticity for r in results], np.float32),
            score=np.asarray([r.score for r in results], np.float32),
            descriptors=descriptors,
        )


def _resmem_path() -> str:
    from dmc_mapping.models.backbones import resmem_checkpoint_path

    return str(resmem_checkpoint_path())


def _embedder(settings: CacheSettings, engine: Any) -> Any:
    """H3's scene embedder: the projection head when one is given (checked against the backbone)."""
    from dmc_mapping.models.heads import SceneEmbedder, load_head

    head = None
    if settings.head_path:
        head, _ = load_head(settings.head_path, settings.backbone, engine.feature_dim)
    return SceneEmbedder(head, engine.device)


def _cnn_describer(settings: CacheSettings, engine: Any) -> Any:
    """H6's CNN descriptor (GeM of layer4) on this engine, so it reuses the batch's trunk pass."""
    from dmc_mapping.models.descriptors import CnnDescriber, CnnDescriptorParams

    params = CnnDescriptorParams(backbone=settings.backbone, checkpoint_path=settings.checkpoint_path,
                                 preprocessing=settings.preprocessing)
    return CnnDescriber(params, engine=engine)

