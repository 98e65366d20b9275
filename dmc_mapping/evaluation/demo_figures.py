"""The demo's figures: how a DMC map compares with a distance-interval map of the same size.

Inclusion is the paper's measure: the share of scene-class frames of the mapped traversal that the
map holds. Localization R@1 is judged against ground truth: a match is correct when the matched
keyframe lies within a tolerance of the query frame's odometry position (synthetic traversals
share one frame). Everything here works on what a run recorded (:class:`PhaseResult`: the answers
of a lock-step replay by stamp), the map files and the bags' ground truth; no ROS.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.sampling import UNDEFINED_CLASS
from dmc_mapping.core.visual_map import Keyframe, VisualMap
from dmc_mapping.datasets.ground_truth import TraversalTruth
from dmc_mapping.datasets.sample_bags import SampleError
from dmc_mapping.evaluation.localization import QueryOutcome, summarise
from dmc_mapping.evaluation.metrics import bootstrap_change, bootstrap_recall, relative_change, significant

#: the paper's localization window, "approximately 100 nearby frames", turned into metres of route
PAPER_WINDOW_FRAMES = 100
#: tolerances of the localization figures besides the run's own (metres)
TOLERANCE_SWEEP_M = (5.0, 10.0, 20.0)


@dataclass
class PhaseResult:
    """What one lock-step replay recorded: images sent, answered, timed out, its seconds, the answers."""

    images: int
    answered: int
    timeouts: int
    seconds: float
    answers: dict[int, tuple[str, dict[str, str]]]
    malformed: int = 0


def distance_interval_selection(path: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` frames evenly spaced along the path (the distance baseline of one size).

    Each of ``count`` equally spaced path positions from the first to the last frame takes the
    frame nearest to it; frames without odometry are never chosen.
    """
    valid = np.flatnonzero(np.isfinite(path))
    if count <= 0 or valid.size == 0:
        return np.zeros(0, dtype=np.int64)
    count = min(count, valid.size)
    targets = np.linspace(path[valid[0]], path[valid[-1]], count)
    chosen: list[int] = []
    for target in targets:
        order = valid[np.argsort(np.abs(path[valid] - target), kind="stable")]
        chosen.append(int(next((i for i in order if i not in chosen), order[0])))
    return np.array(sorted(set(chosen)), dtype=np.int64)


def paper_window_m(truth: TraversalTruth) -> float:
    """The paper's ~100-frame window in metres at the traversal's mean frame spacing: a window of
    100 keyframes would cover the whole of a map of 42 keyframes, i.e. a global search."""
    path = truth.path[np.isfinite(truth.path)]
    if path.size < 2 or not path[-1] > path[0]:
        raise SampleError("the query traversal has no odometry path to size the localization window")
    return PAPER_WINDOW_FRAMES * float(path[-1] - path[0]) / (path.size - 1)


def inclusion_fraction(selected: np.ndarray, is_scene: np.ndarray) -> float:
    """Share (0..1) of the scene-class frames that are in the map; NaN without scene-class frames."""
    scene = int(np.count_nonzero(is_scene))
    return float(np.count_nonzero(selected & is_scene)) / scene if scene else math.nan


def query_outcomes(truth: TraversalTruth, answers: Mapping[int, tuple[str, Mapping[str, str]]],
                   keyframes: Sequence[Keyframe], tolerance_m: float) -> list[QueryOutcome]:
    """One ``evaluation.localization.QueryOutcome`` per query frame from the localizer's match messages.

    A match is correct when the matched keyframe lies within ``tolerance_m`` of the query's odometry
    position; a frame the localizer never answered counts as a failure (not correct, not confident).
    """
    ordered = sorted(keyframes, key=lambda kf: int(kf.id))
    ids = np.array([int(kf.id) for kf in ordered], dtype=np.int64)
    positions = np.array([kf.position for kf in ordered], dtype=float).reshape(-1, 3)
    outcomes = []
    for i, stamp in enumerate(truth.stamps):
        within = np.linalg.norm(positions - truth.positions[i], axis=1) <= tolerance_m
        label = truth.labels[i]
        values = answers.get(int(stamp), ("", {}))[1]
        row = _row_of(ids, values.get("keyframe_id"))
        if row is None:
            outcomes.append(QueryOutcome(False, label, bool(within.any()), 0.0, False, False))
            continue
        global_search = values.get("window", "global") == "global"
        window = within
        if not global_search:
            start, end = _row_of(ids, values.get("window_start_id")), _row_of(ids, values.get("window_end_id"))
            window = within[start : end + 1] if start is not None and end is not None else within
        outcomes.append(QueryOutcome(bool(within[row]), label, bool(within.any()),
                                     float(window.mean()) if window.size else 0.0, global_search,
                                     values.get("confident") == "true"))
    return outcomes


def _row_of(ids: np.ndarray, text: str | None) -> int | None:
    """Row of a keyframe id given as text in a result message; None when absent or unknown."""
    try:
        keyframe_id = int(text or "")
    except ValueError:
        return None
    row = int(np.searchsorted(ids, keyframe_id))
    return row if row < ids.size and ids[row] == keyframe_id else None


def map_keyframes(map_path: Path) -> list[Keyframe]:
    """The keyframes of a map store, without their images."""
    with VisualMap.open(map_path, "read") as store:
        return list(store.iter_keyframes(with_images=False))


def baseline_figures(path: Path, truth_query: TraversalTruth, localizing: PhaseResult,
                     tolerance_m: float) -> dict[str, Any]:
    """R@1 of the query traversal against the distance-interval map, and the change the DMC map makes."""
    outcomes = query_outcomes(truth_query, localizing.answers, map_keyframes(path), tolerance_m)
    figures = summarise(outcomes)
    return {
        "distance_baseline_map": str(path),
        "distance_baseline_recall_at_1": figures["recall_at_1"],
        "distance_baseline_recall_at_1_scene": figures["recall_at_1_scene"],
        "distance_baseline_recall_at_1_undefined": figures["recall_at_1_undefined"],
        "distance_baseline_recall_ceiling": figures["recall_ceiling"],
        "distance_baseline_matches": sum(int(s) in localizing.answers for s in truth_query.stamps),
    }


def dmc_versus_distance(truth: TraversalTruth, localizing: PhaseResult, keyframes: Sequence[Keyframe],
                        baseline: PhaseResult, baseline_keyframes: Sequence[Keyframe],
                        tolerances_m: Sequence[float]) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Per tolerance (metres, as text): R@1 of the DMC map and of the distance map over all,
    scene-class and undefined queries with bootstrap 95 % intervals, and the % change with its
    paired interval and whether that interval excludes 0 (the same queries, resampled together)."""
    subsets = {"": lambda label: True, "_scene": lambda label: label != UNDEFINED_CLASS,
               "_undefined": lambda label: label == UNDEFINED_CLASS}  # fmt: skip
    result: dict[str, dict[str, Any]] = {}
    for tolerance in tolerances_m:
        ours = query_outcomes(truth, localizing.answers, keyframes, tolerance)
        theirs = query_outcomes(truth, baseline.answers, baseline_keyframes, tolerance)
        row: dict[str, Any] = {}
        for suffix, member in subsets.items():
            chosen = [i for i, o in enumerate(ours) if member(o.label)]
            hits = np.array([ours[i].correct for i in chosen], dtype=bool)
            base = np.array([theirs[i].correct for i in chosen], dtype=bool)
            if not chosen:
                continue
            interval = bootstrap_change(hits, base)
            row[f"recall_at_1{suffix}"] = float(hits.mean())
            row[f"recall_at_1{suffix}_ci"] = list(bootstrap_recall(hits))
            row[f"distance_recall_at_1{suffix}"] = float(base.mean())
            row[f"distance_recall_at_1{suffix}_ci"] = list(bootstrap_recall(base))
            row[f"percent_change{suffix}"] = _finite_or_none(relative_change(float(hits.mean()), float(base.mean())))
            row[f"percent_change{suffix}_ci"] = [_finite_or_none(v) for v in interval]
            row[f"percent_change{suffix}_significant"] = significant(interval)
        result[f"{tolerance:g}"] = row
    return result


def _share(hits: Sequence[bool]) -> float | None:
    return float(np.mean(hits)) if len(hits) else None


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def summarize_demo(map_path: Path, tolerance_m: float, truth_map: TraversalTruth, truth_query: TraversalTruth,
                   mapping: PhaseResult, localizing: PhaseResult, timings: Mapping[str, float],
                   run_description: Mapping[str, Any]) -> dict[str, Any]:  # fmt: skip
    """The demo's figures (fractions in 0..1, NaN as None) from the map file and the recorded answers;
    ``run_description`` (backbone, descriptor, traversals, sampler settings) is copied into them."""
    keyframes = map_keyframes(map_path)
    map_index = truth_map.index_of()
    selected = np.zeros(len(truth_map), dtype=bool)
    true_class: Counter[str] = Counter()
    for kf in keyframes:
        i = map_index.get(kf.stamp_ns)
        if i is not None:
            selected[i] = True
            true_class[truth_map.labels[i]] += 1
    baseline = np.zeros(len(truth_map), dtype=bool)
    baseline[distance_interval_selection(truth_map.path, len(keyframes))] = True
    is_scene = truth_map.is_scene

    decision_outcomes: Counter[str] = Counter()
    classified = correct_class = 0
    for stamp, (message, values) in mapping.answers.items():
        decision_outcomes[message if message != "skipped" else f"skipped_{values.get('reason', '')}"] += 1
        i = map_index.get(stamp)
        predicted = values.get("scene_class", "")
        if i is not None and predicted:
            classified += 1
            correct_class += predicted == truth_map.labels[i]

    outcomes = query_outcomes(truth_query, localizing.answers, keyframes, tolerance_m)
    localization = summarise(outcomes)
    scene_outcomes = [o for o in outcomes if o.label != UNDEFINED_CLASS]
    undefined_outcomes = [o for o in outcomes if o.label == UNDEFINED_CLASS]
    figures: dict[str, Any] = {
        "keyframes": len(keyframes),
        "frames": len(truth_map),
        "scene_frames": int(np.count_nonzero(is_scene)),
        "scene_class_inclusion": inclusion_fraction(selected, is_scene),
        "distance_baseline_inclusion": inclusion_fraction(baseline, is_scene),
        "keyframes_by_reason": dict(sorted(Counter(kf.reason for kf in keyframes).items())),
        "keyframes_by_class": dict(sorted(Counter(kf.scene_class for kf in keyframes).items())),
        "keyframes_by_true_class": dict(sorted(true_class.items())),
        "decisions": mapping.answered,
        "decision_outcomes": dict(sorted(decision_outcomes.items())),
        "decision_timeouts": mapping.timeouts,
        "malformed_answers": mapping.malformed + localizing.malformed,
        "scene_accuracy": correct_class / classified if classified else math.nan,
        "queries": len(outcomes),
        "queries_scene": len(scene_outcomes),
        "matches": sum(int(stamp) in localizing.answers for stamp in truth_query.stamps),
        "match_timeouts": localizing.timeouts,
        "recall_at_1": localization["recall_at_1"],
        "recall_at_1_scene": localization["recall_at_1_scene"],
        "recall_at_1_undefined": localization["recall_at_1_undefined"],
        "recall_ceiling": localization["recall_ceiling"],
        "recall_ceiling_scene": _share([o.reachable for o in scene_outcomes]),
        "recall_ceiling_undefined": _share([o.reachable for o in undefined_outcomes]),
        "chance_rate": localization["chance_rate"],
        "confident_share": localization["confident_share"],
        "tolerance_m": tolerance_m,
        "map_path": str(map_path),
        **run_description,
        "timings": {key: round(value, 3) for key, value in timings.items()},
    }
    if mapping.images:
        figures["timings"]["mapping_s_per_frame"] = round(timings["mapping_s"] / mapping.images, 4)
    if localizing.images:
        figures["timings"]["localization_s_per_frame"] = round(timings["localization_s"] / localizing.images, 4)
    return {key: _finite_or_none(value) if isinstance(value, float) else value for key, value in figures.items()}


def write_details(folder: Path, map_path: Path, tolerance_m: float, truth_map: TraversalTruth, mapping: PhaseResult,
                  truth_query: TraversalTruth, localizing: PhaseResult) -> None:  # fmt: skip
    """Per-frame CSVs: ``mapping.csv`` (each decision with its inputs) and ``localization.csv`` (each match
    with its position error), for looking into a threshold or a failure beyond the summary figures."""
    folder.mkdir(parents=True, exist_ok=True)
    decision_keys = ("accepted", "reason", "keyframe_id", "scene_class", "scene_score", "biased_score",
                     "memorability", "path_position", "missing")  # fmt: skip
    with (folder / "mapping.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("frame", "stamp_ns", "true_class", "outcome", *decision_keys))
        for i, stamp in enumerate(truth_map.stamps):
            message, values = mapping.answers.get(int(stamp), ("unanswered", {}))
            writer.writerow((i, int(stamp), truth_map.labels[i], message, *(values.get(k, "") for k in decision_keys)))
    positions = {int(kf.id): np.asarray(kf.position, dtype=float) for kf in map_keyframes(map_path)}
    match_keys = ("keyframe_id", "distance", "margin", "confident", "scene_class", "window")
    with (folder / "localization.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("frame", "stamp_ns", "true_class", *match_keys, "error_m", "correct"))
        for i, stamp in enumerate(truth_query.stamps):
            message, values = localizing.answers.get(int(stamp), ("unanswered", {}))
            error = _match_error(values, positions, truth_query.positions[i])
            writer.writerow((i, int(stamp), truth_query.labels[i], *(values.get(k, "") for k in match_keys),
                             "" if error is None else f"{error:.3f}",
                             "" if error is None else int(error <= tolerance_m)))


def _match_error(values: Mapping[str, str], positions: Mapping[int, np.ndarray], query: np.ndarray) -> float | None:
    """Metres between a query's position and its matched keyframe's; None without a usable match."""
    try:
        position = positions.get(int(values.get("keyframe_id", "")))
    except ValueError:
        return None
    if position is None:
        return None
    error = float(np.linalg.norm(query - position))
    return error if math.isfinite(error) else None


def _interval_text(interval: Sequence[float | None] | None, scale: float = 100.0, signed: bool = False) -> str:
    if not interval or any(v is None or not math.isfinite(v) for v in interval):
        return "[n/a]"
    spec = "+.1f" if signed else ".1f"
    return f"[{scale * interval[0]:{spec}}, {scale * interval[1]:{spec}}]"  # type: ignore[operator]


def _comparison_lines(comparison: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """One line per tolerance and query subset of :func:`dmc_versus_distance`."""
    lines = []
    for tolerance, row in comparison.items():
        for suffix, name in (("", "all"), ("_scene", "scene-class"), ("_undefined", "undefined")):
            if f"recall_at_1{suffix}" not in row:
                continue
            change = row[f"percent_change{suffix}"]
            verdict = "significant" if row[f"percent_change{suffix}_significant"] else "not significant"
            lines.append(
                f"    {tolerance:>3} m {name:<11} DMC {_percent(row[f'recall_at_1{suffix}'])} "
                f"{_interval_text(row[f'recall_at_1{suffix}_ci'])}, distance "
                f"{_percent(row[f'distance_recall_at_1{suffix}'])} {_interval_text(row[f'distance_recall_at_1{suffix}_ci'])}"
                f", change {'n/a' if change is None else f'{change:+.1f}%'} "
                f"{_interval_text(row[f'percent_change{suffix}_ci'], 1.0, signed=True)} {verdict}"
            )
    return lines


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100.0 * value:.1f}%"


def format_summary(figures: Mapping[str, Any]) -> str:
    """The printed summary (the same figures as the JSON)."""
    def counts(mapping: Mapping[str, int]) -> str:
        return ", ".join(f"{name} {n}" for name, n in mapping.items()) or "none"

    t = figures["timings"]
    lines = [
        f"map {figures['map_path']}: {figures['keyframes']} keyframes from {figures['frames']} frames of "
        f"{figures['map_traversal']} ({figures['decisions']} decisions, {figures['decision_timeouts']} timed out)",
        f"  by reason: {counts(figures['keyframes_by_reason'])}",
        f"  by scene class (classifier): {counts(figures['keyframes_by_class'])}",
        f"  by scene class (ground truth): {counts(figures['keyframes_by_true_class'])}",
        f"  scene classifier accuracy on the mapped traversal: {_percent(figures['scene_accuracy'])}; "
        f"ResNet trunk passes per frame (scene retrieval and ResMem together): {figures['trunk_passes_per_frame']}",
        f"scene-class frames included: {_percent(figures['scene_class_inclusion'])} of {figures['scene_frames']} "
        f"(distance-interval map of the same size: {_percent(figures['distance_baseline_inclusion'])})",
        f"localization of {figures['query_traversal']} ({figures['descriptor']}, correct within "
        f"{figures['tolerance_m']:g} m): {figures['matches']} of {figures['queries']} frames matched",
        f"  R@1 scene-class frames: {_percent(figures['recall_at_1_scene'])} (ceiling "
        f"{_percent(figures['recall_ceiling_scene'])}), undefined frames: {_percent(figures['recall_at_1_undefined'])}"
        f" (ceiling {_percent(figures['recall_ceiling_undefined'])}), all: {_percent(figures['recall_at_1'])}",
        f"  against the distance-interval map of the same size: R@1 scene-class "
        f"{_percent(figures['distance_baseline_recall_at_1_scene'])}, undefined "
        f"{_percent(figures['distance_baseline_recall_at_1_undefined'])}, all "
        f"{_percent(figures['distance_baseline_recall_at_1'])}",
        f"  window {figures['localizer_window_m']:.0f} m (the paper's 100 frames at this route's frame spacing); "
        "DMC vs distance map, R@1 [95 % interval], % change [interval]:",
        *_comparison_lines(figures["dmc_versus_distance"]),
        f"time: start-up {t['startup_s']:.1f} s, mapping {t['mapping_s']:.1f} s, localizer start-up "
        f"{t['localizer_startup_s']:.1f} s, localization {t['localization_s']:.1f} s "
        f"(+ {t['baseline_localization_s']:.1f} s against the distance map)",
    ]
    return "\n".join(lines)
