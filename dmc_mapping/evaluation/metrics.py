"""Metric helpers shared by the experiments: inclusion, recall, relative change, seed statistics.

Pure numpy. Percentages are in 0..100 and a quantity that cannot be computed (no frame of the
kind, a zero baseline) is NaN rather than a made-up 0, so tables show "n/a" instead of a number
nobody measured.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np


def percentage(part: float, whole: float) -> float:
    """``100 * part / whole``; NaN when ``whole`` is 0."""
    return 100.0 * float(part) / float(whole) if whole else math.nan


def inclusion(selected: np.ndarray, is_scene: np.ndarray, pool: np.ndarray | None = None) -> float:
    """Percentage of the scene-class frames of ``pool`` that ``selected`` contains.

    ``selected``, ``is_scene`` and ``pool`` are boolean masks over the same frames; ``pool`` (the
    frames that could enter the map: not used as references) defaults to every frame.
    """
    selected = np.asarray(selected, dtype=bool)
    is_scene = np.asarray(is_scene, dtype=bool)
    pool = np.ones_like(is_scene) if pool is None else np.asarray(pool, dtype=bool)
    available = is_scene & pool
    return percentage(int(np.count_nonzero(selected & available)), int(np.count_nonzero(available)))


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and population standard deviation over seeds, ignoring NaN (NaN, NaN if none left)."""
    array = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if array.size == 0:
        return math.nan, math.nan
    return float(array.mean()), float(array.std())


def relative_change(value: float, baseline: float) -> float:
    """Percentage change of ``value`` against ``baseline`` (the paper's tables); NaN when the
    baseline is 0 or either is NaN."""
    if not (math.isfinite(value) and math.isfinite(baseline)) or baseline == 0.0:
        return math.nan
    return 100.0 * (value - baseline) / baseline


def recall_at_1(correct: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Percentage of queries (optionally those in ``mask``) whose first match is correct."""
    correct = np.asarray(correct, dtype=bool)
    if mask is not None:
        correct = correct[np.asarray(mask, dtype=bool)]
    return percentage(int(np.count_nonzero(correct)), correct.size)


def confusion_matrix(truth: Sequence[str], predicted: Sequence[str], classes: Sequence[str]) -> np.ndarray:
    """Counts [true class, predicted class] over ``classes`` (pairs naming another class are ignored)."""
    position = {name: i for i, name in enumerate(classes)}
    matrix = np.zeros((len(classes), len(classes)), dtype=np.int64)
    for t, p in zip(truth, predicted, strict=True):
        if t in position and p in position:
            matrix[position[t], position[p]] += 1
    return matrix


def format_number(value: float, digits: int = 1, signed: bool = False) -> str:
    """Table text for a figure: fixed digits, ``n/a`` for NaN."""
    if value is None or not math.isfinite(value):
        return "n/a"
    if abs(value) < 0.5 * 10.0**-digits:
        value = 0.0  # no "-0.0" for a change that rounds to nothing
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"
