"""The accuracy budget a faster precision must keep against FP32, and how it is measured.

BF16 (models.bf16) and INT8 (models.quantization) change the numbers the nodes act on, so either is
admitted only when, on frames it was not tuned on, it moves them less than :data:`BUDGET` allows:
the pooled scene embedding (cosine, 5th percentile), ResMem (|delta|, 95th percentile) and the
scene class (top-1 agreement, mean-distance rule with the references embedded by the same engine,
as the scene classifier does). The measurement runs the trunk and the head it is given; it knows
nothing of exporting, so both exporters and the engine registry above them use it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassifier
from dmc_mapping.models.heads import SceneEmbedder
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.resmem_head import ResMemHead, ResMemScorer
from dmc_mapping.models.trunk_types import GraphRunner


@dataclass(frozen=True)
class AccuracyBudget:
    """How far a faster precision may move the outputs the nodes use, measured against FP32.

    One budget for BF16 and INT8 (issue 23). ResMem's scores spread over ~0.2 on the sample, so
    0.005 is 2.5 % of that spread; INT8 was held to 0.995 / 0.01 / 0.98 before BF16 existed."""

    pooled_cosine_p5: float = 0.999  # 5th percentile of per-frame cosine(pooled, reference pooled), at least
    memorability_abs_delta_p95: float = 0.005  # 95th percentile of |ResMem - reference ResMem|, at most
    scene_top1_agreement: float = 0.99  # share of frames given the reference's scene class, at least

    def tightened(self, share: float) -> AccuracyBudget:
        """The budget with only ``share`` of each allowance (0.5: half as far from FP32)."""
        return AccuracyBudget(1.0 - share * (1.0 - self.pooled_cosine_p5), share * self.memorability_abs_delta_p95,
                              1.0 - share * (1.0 - self.scene_top1_agreement))  # fmt: skip


BUDGET = AccuracyBudget()


@dataclass(frozen=True)
class AccuracyFigures:
    """A candidate's outputs measured against the reference on the same frames."""

    pooled_cosine_p5: float
    memorability_abs_delta_p95: float | None  # None without a classifier (no ResMem)
    scene_top1_agreement: float | None  # None without scene classes
    frames: int

    def within(self, budget: AccuracyBudget = BUDGET) -> bool:
        delta, agreement = self.memorability_abs_delta_p95, self.scene_top1_agreement
        return (
            self.pooled_cosine_p5 >= budget.pooled_cosine_p5
            and (delta is None or delta <= budget.memorability_abs_delta_p95)
            and (agreement is None or agreement >= budget.scene_top1_agreement)
        )

    def describe(self, budget: AccuracyBudget = BUDGET) -> str:
        parts = [f"pooled cosine p5 {self.pooled_cosine_p5:.5f} (>= {budget.pooled_cosine_p5:g})"]
        if self.memorability_abs_delta_p95 is not None:
            limit = budget.memorability_abs_delta_p95
            parts.append(f"ResMem |delta| p95 {self.memorability_abs_delta_p95:.4f} (<= {limit:g})")
        if self.scene_top1_agreement is not None:
            parts.append(f"scene top-1 agreement {self.scene_top1_agreement:.3f} (>= {budget.scene_top1_agreement:g})")
        return ", ".join(parts) + f" on {self.frames} held-back frames"


def cosine_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-row cosine similarity of two [N, D] arrays (a zero row against a zero row counts as 1)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"expected two [N, D] arrays of one shape, got {a.shape} and {b.shape}")
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    dots = np.einsum("ij,ij->i", a, b)
    both_zero = (np.linalg.norm(a, axis=1) == 0) & (np.linalg.norm(b, axis=1) == 0)
    return np.where(both_zero, 1.0, dots / np.where(norms > 0, norms, 1.0))


def compare_outputs(
    reference_pooled: np.ndarray,
    pooled: np.ndarray,
    reference_memorability: np.ndarray | None = None,
    memorability: np.ndarray | None = None,
    reference_labels: Sequence[str] | None = None,
    labels: Sequence[str] | None = None,
) -> AccuracyFigures:
    """The budget's three figures for one candidate against its reference on the same frames."""
    cosine = cosine_rows(reference_pooled, pooled)
    if cosine.size == 0:
        raise ValueError("no frames to compare")
    delta = None
    if reference_memorability is not None and memorability is not None:
        delta = float(np.percentile(np.abs(np.asarray(memorability) - np.asarray(reference_memorability)), 95))
    agreement = None
    if reference_labels is not None and labels is not None:
        if len(labels) != len(reference_labels):
            raise ValueError(f"{len(labels)} labels against {len(reference_labels)} reference labels")
        agreement = float(np.mean([a == b for a, b in zip(labels, reference_labels, strict=True)]))
    return AccuracyFigures(float(np.percentile(cosine, 5)), delta, agreement, int(cosine.size))


@dataclass(frozen=True)
class Measurement:
    """What the budget compares, from one engine on the held-back frames."""

    pooled: np.ndarray  # [N, D]
    memorability: np.ndarray | None  # [N], None without a ResMem head
    labels: list[str] | None  # scene class per frame, None without reference classes


def measure(
    engine: InferenceEngine,
    frames: Sequence[np.ndarray],
    resmem_head: ResMemHead | GraphRunner | None = None,
    reference_images: Mapping[str, Sequence[np.ndarray]] | None = None,
    batch_size: int = 8,
) -> Measurement:
    """Pooled features, ResMem (``resmem_head``: a ``ResMemHead`` or head runner) and the scene label
    (mean-distance rule, references embedded by the same engine, as the node does) of ``frames``."""
    trunk = engine.trunk(list(frames), batch_size=batch_size)
    pooled = trunk.pooled.float().cpu().numpy()
    memorability = ResMemScorer(engine, resmem_head).score_trunk(trunk) if resmem_head is not None else None
    labels = None
    if reference_images:
        embedder = SceneEmbedder()
        references = ReferenceClasses.from_images(
            reference_images, lambda images: embedder(engine.trunk(images, batch_size=batch_size).pooled)
        )
        labels = [r.label for r in SceneClassifier(references).classify_batch(embedder(pooled))]
    return Measurement(pooled, memorability, labels)


def compare(reference: Measurement, candidate: Measurement) -> AccuracyFigures:
    return compare_outputs(reference.pooled, candidate.pooled, reference.memorability, candidate.memorability,
                           reference.labels, candidate.labels)  # fmt: skip
