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


#: bootstrap resamples behind every 95 % interval (enough for two stable digits of a percentage)
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_LEVEL = 0.95


def _resampled_means(hits: np.ndarray, indices: np.ndarray) -> np.ndarray:
    return hits[indices].mean(axis=1)


def _resample_indices(count: int, resamples: int, seed: int, block: int = 1) -> np.ndarray:
    """Indices of ``resamples`` resamples of ``count`` items: single items (``block`` 1) or circular
    blocks of ``block`` consecutive items (the moving-block bootstrap of a series)."""
    rng = np.random.default_rng(seed)
    if block <= 1:
        return rng.integers(0, count, size=(resamples, count))
    block = min(block, count)
    starts = rng.integers(0, count, size=(resamples, math.ceil(count / block)))
    indices = (starts[:, :, None] + np.arange(block)[None, None, :]) % count
    return indices.reshape(resamples, -1)[:, :count]


def default_block_length(count: int, sequence_length: int = 1) -> int:
    """Block length of the block bootstrap over ``count`` consecutive queries: the square root of
    the count (a conservative choice for strongly correlated series such as a tracked drive: 12 of
    150, 39 of 1500), and never shorter than the sequence a match spans."""
    return max(1, math.ceil(math.sqrt(max(count, 1))), int(sequence_length))


def block_bootstrap_mean(values: Sequence[float] | np.ndarray, block: int, resamples: int = BOOTSTRAP_RESAMPLES,
                         seed: int = 0, level: float = BOOTSTRAP_LEVEL) -> tuple[float, float]:  # fmt: skip
    """Percentile interval of a mean over a series whose consecutive items are correlated (a drive's
    queries: a tracked run is right or wrong for many frames in a row), resampled in blocks of
    ``block`` consecutive items; (NaN, NaN) for no items."""
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0:
        return math.nan, math.nan
    return _interval(_resampled_means(array, _resample_indices(array.size, resamples, seed, block)), level)


def _interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    finite = samples[np.isfinite(samples)]
    if finite.size == 0:
        return math.nan, math.nan
    tail = 50.0 * (1.0 - level)
    low, high = np.percentile(finite, [tail, 100.0 - tail])
    return float(low), float(high)


def bootstrap_recall(correct: Sequence[bool] | np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0,
                     level: float = BOOTSTRAP_LEVEL, block: int = 1) -> tuple[float, float]:  # fmt: skip
    """Percentile-bootstrap interval of a recall (share of correct queries, 0..1) over the queries;
    (NaN, NaN) without queries. Queries are resampled with replacement, one at a time (``block``
    1: independent queries, e.g. a scene set) or in blocks of consecutive queries (a drive, whose
    queries are correlated: :func:`default_block_length`), so the interval says how much the figure
    would move on another drive of the same length."""
    return block_bootstrap_mean(np.asarray(correct, dtype=np.float64), block, resamples, seed, level)


def bootstrap_change(correct: Sequence[bool] | np.ndarray, baseline_correct: Sequence[bool] | np.ndarray,
                     resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0,
                     level: float = BOOTSTRAP_LEVEL, block: int = 1) -> tuple[float, float]:  # fmt: skip
    """Paired percentile-bootstrap interval of the % change of a recall against a baseline's on the
    same queries (one resample draws the same queries, or blocks of them, for both maps)."""
    hits = np.asarray(correct, dtype=np.float64)
    base = np.asarray(baseline_correct, dtype=np.float64)
    if hits.shape != base.shape:
        raise ValueError(f"paired bootstrap needs the same queries, got {hits.size} and {base.size}")
    if hits.size == 0:
        return math.nan, math.nan
    indices = _resample_indices(hits.size, resamples, seed, block)
    value, baseline = _resampled_means(hits, indices), _resampled_means(base, indices)
    with np.errstate(divide="ignore", invalid="ignore"):
        change = np.where(baseline > 0, 100.0 * (value - baseline) / baseline, np.nan)
    return _interval(change, level)


def significant(interval: tuple[float, float]) -> bool:
    """Whether a change's interval excludes 0 (a difference the queries support)."""
    low, high = interval
    return math.isfinite(low) and math.isfinite(high) and (low > 0.0 or high < 0.0)
