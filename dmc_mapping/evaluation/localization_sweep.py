"""``dmc-mapping evaluate localization-sweep``: localization change against distance maps (paper Tables IV/V).

For the maps of the mapping experiment (``evaluate mapping``) at 20 %, 60 % and 100 % share, every
query traversal is localized against the map with the windowed search
(:class:`~dmc_mapping.core.localization.Localizer`; ``--prior known`` by default: the window centred
on the query's true place, as in the paper) on each cached descriptor, and the recall@1
is compared with that of the distance-interval map of the same size: the percentage change,
separately for scene-class and ``undefined`` query frames (ground truth labels).

A match is correct when the matched keyframe's position lies within ``--tolerance-m`` metres of
the query's odometry position (traversals of one route share one frame, as the synthetic bags
and GPS-derived bags do). Maps of strategies that draw reference examples are averaged over the
seeds; the recall ceiling (some keyframe within tolerance at all) is reported beside each figure.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dmc_mapping.core.descriptor_index import DescriptorIndex
from dmc_mapping.core.localization import Localizer, Prior, SearchParams, WindowUnit
from dmc_mapping.core.place_descriptors import Metric
from dmc_mapping.core.sampling import Strategy
from dmc_mapping.evaluation.cache import CacheError, ScoreCache
from dmc_mapping.evaluation.mapping import MappingExperiment, MappingSettings, MapSelection, parse_steps, scene_frames
from dmc_mapping.evaluation.metrics import (
    bootstrap_change,
    bootstrap_recall,
    default_block_length,
    format_number,
    mean_std,
    recall_at_1,
    relative_change,
    significant,
)

SWEEP_SHARES = (0.2, 0.6, 1.0)
SWEEP_STRATEGIES = (Strategy.MEMORABILITY, Strategy.CONTEXT, Strategy.DMC)
DEFAULT_TOLERANCE_M = 10.0


@dataclass(frozen=True)
class SweepSettings:
    shares: tuple[float, ...] = SWEEP_SHARES
    tolerance_m: float = DEFAULT_TOLERANCE_M
    search: SearchParams = field(default_factory=lambda: SearchParams(prior=Prior.KNOWN))
    block_length: int | None = None  # block bootstrap; None: default_block_length of one query traversal

    def validate(self) -> None:
        if not self.shares or any(not 0.0 <= s <= 1.0 for s in self.shares):
            raise ValueError(f"shares must lie in [0, 1], got {list(self.shares)}")
        if not (math.isfinite(self.tolerance_m) and self.tolerance_m > 0.0):
            raise ValueError(f"tolerance_m must be a positive distance, got {self.tolerance_m}")
        if self.block_length is not None and self.block_length < 1:
            raise ValueError(f"block_length must be >= 1, got {self.block_length}")
        self.search.validate()


@dataclass(frozen=True)
class QueryOutcome:
    """Per query frame: whether the first match is correct, and whether any keyframe could be."""

    correct: np.ndarray  # bool [Q]
    reachable: np.ndarray  # bool [Q]
    is_scene: np.ndarray  # bool [Q]
    is_undefined: np.ndarray  # bool [Q]


def localize_queries(map_frames: Any, selection: MapSelection, queries: Sequence[Any], descriptor: str, metric: str,
                     settings: SweepSettings) -> QueryOutcome:
    """Localize every frame of ``queries`` (in order, one tracking state per traversal) against the map."""
    rows = np.flatnonzero(selection.accepted)
    index = DescriptorIndex.build(
        Metric(metric), rows.tolist(), map_frames.descriptors[descriptor][rows], map_frames.path_position[rows],
        map_frames.position[rows], map_frames.labels[rows].tolist(),
    )
    map_positions = map_frames.position[rows]
    map_path = map_frames.path_position[rows]
    parts: list[tuple[np.ndarray, ...]] = []
    for query in queries:
        localizer = Localizer(index, settings.search)
        matched = np.empty((len(query), 3))
        gaps = np.linalg.norm(query.position[:, None, :] - map_positions[None, :, :], axis=2)  # [Q, K] metres
        true_rows = np.argmin(gaps, axis=1)  # prior "known": the window centres on the nearest keyframe
        for i in range(len(query)):
            result = localizer.localize(query.descriptors[descriptor][i], float(query.path_position[i]),
                                        float(map_path[true_rows[i]]))  # fmt: skip
            assert result is not None  # the map is never empty here
            matched[i] = result.position
        error = np.linalg.norm(matched - query.position, axis=1)
        nearest = gaps[np.arange(len(query)), true_rows]
        labels = np.asarray(query.labels, dtype=str)
        parts.append((error <= settings.tolerance_m, nearest <= settings.tolerance_m, scene_frames(labels),
                      labels == "undefined"))
    return QueryOutcome(*(np.concatenate([p[k] for p in parts]) for k in range(4)))


def _intervals(kind: str, runs: Sequence[tuple[int, QueryOutcome, QueryOutcome]], block: int) -> dict[str, Any]:
    """Block-bootstrap 95 % intervals (percent) of a row's R@1 and, paired with the distance map on the
    same queries, of its % change; the queries of every seed's map are pooled in drive order (each seed
    is one drive), and resampled in blocks of ``block`` consecutive queries (a drive's queries are
    right or wrong in runs)."""
    masks = [getattr(ours, f"is_{kind}") for _, ours, _ in runs]
    hits = np.concatenate([ours.correct[mask] for (_, ours, _), mask in zip(runs, masks, strict=True)])
    base = np.concatenate([theirs.correct[mask] for (_, _, theirs), mask in zip(runs, masks, strict=True)])
    change = bootstrap_change(hits, base, block=block)
    return {
        f"recall_{kind}_ci": [100.0 * v for v in bootstrap_recall(hits, block=block)],
        f"change_{kind}_ci": list(change),
        f"change_{kind}_significant": significant(change),
    }


def _recalls(outcome: QueryOutcome) -> dict[str, float]:
    return {
        "recall_scene": recall_at_1(outcome.correct, outcome.is_scene),
        "recall_undefined": recall_at_1(outcome.correct, outcome.is_undefined),
        "ceiling_scene": recall_at_1(outcome.reachable, outcome.is_scene),
        "ceiling_undefined": recall_at_1(outcome.reachable, outcome.is_undefined),
    }


class LocalizationSweep:
    """Maps of the mapping experiment on one traversal, localized with the others' frames."""

    def __init__(self, cache: ScoreCache, map_traversal: str, query_traversals: Sequence[str],
                 mapping: MappingSettings | None = None, settings: SweepSettings | None = None) -> None:
        mapping = mapping or MappingSettings()
        settings = settings or SweepSettings()
        settings.validate()
        if not query_traversals:
            raise ValueError("give at least one query traversal")
        if map_traversal in query_traversals:
            raise ValueError(f"the map traversal {map_traversal!r} cannot also be a query traversal")
        if not cache.descriptor_metrics:
            raise ValueError(f"{cache.source} holds no localization descriptor (rebuild it with --descriptors)")
        self.cache = cache
        self.settings = settings
        self.map_frames = cache.traversal(map_traversal)
        self.queries = [cache.traversal(name) for name in query_traversals]
        self.experiment = MappingExperiment(self.map_frames, cache.classes, mapping)
        self._baselines: dict[tuple[str, int], QueryOutcome] = {}

    def _evaluate(self, selection: MapSelection, descriptor: str) -> QueryOutcome:
        metric = self.cache.descriptor_metrics[descriptor]
        return localize_queries(self.map_frames, selection, self.queries, descriptor, metric, self.settings)

    def baseline(self, descriptor: str, size: int) -> QueryOutcome:
        """Outcomes of the distance-interval map with ``size`` keyframes (computed once per size)."""
        key = (descriptor, size)
        if key not in self._baselines:
            selection = self.experiment.select(Strategy.DISTANCE, 0.0, None, target=size)
            self._baselines[key] = self._evaluate(selection, descriptor)
        return self._baselines[key]

    @property
    def block_length(self) -> int:
        """The bootstrap's block: the one asked for, else the default for one query traversal's frames."""
        shortest = min(len(query) for query in self.queries)
        return self.settings.block_length or default_block_length(shortest, self.settings.search.sequence_length)

    def run(self, descriptors: Sequence[str] | None = None, progress: bool = True) -> dict[str, Any]:
        descriptors = list(descriptors or self.cache.descriptor_metrics)
        unknown = sorted(set(descriptors) - set(self.cache.descriptor_metrics))
        if unknown:
            raise ValueError(f"descriptors {unknown} are not in the cache (it has {sorted(self.cache.descriptor_metrics)})")
        seeds = self.experiment.settings.seeds
        block = self.block_length
        jobs = [(d, s, share) for d in descriptors for s in SWEEP_STRATEGIES for share in self.settings.shares]
        results: dict[str, dict[str, list[dict[str, Any]]]] = {}
        with tqdm(total=len(jobs), desc="localization sweep", unit="map", disable=not progress) as bar:
            for descriptor, strategy, share in jobs:
                runs = []
                for seed in range(seeds) if strategy in (Strategy.CONTEXT, Strategy.DMC) else [None]:
                    selection = self.experiment.select(strategy, share, seed)
                    runs.append((selection.size, self._evaluate(selection, descriptor),
                                 self.baseline(descriptor, selection.size)))
                row: dict[str, Any] = {"share": float(share), "map_size": float(np.mean([r[0] for r in runs]))}
                for kind in ("scene", "undefined"):
                    recalls = [(_recalls(r[1]), _recalls(r[2])) for r in runs]
                    value = mean_std(ours[f"recall_{kind}"] for ours, _ in recalls)[0]
                    base = mean_std(theirs[f"recall_{kind}"] for _, theirs in recalls)[0]
                    row[f"recall_{kind}"] = value
                    row[f"distance_recall_{kind}"] = base
                    row[f"change_{kind}"] = relative_change(value, base)
                    row[f"ceiling_{kind}"] = mean_std(ours[f"ceiling_{kind}"] for ours, _ in recalls)[0]
                    row.update(_intervals(kind, runs, block))
                results.setdefault(descriptor, {}).setdefault(strategy.value, []).append(row)
                bar.update(1)
        return {"results": results, "settings": self.describe(descriptors)}

    def describe(self, descriptors: Sequence[str]) -> dict[str, Any]:
        search = self.settings.search
        return {
            "map_traversal": self.map_frames.name,
            "query_traversals": [q.name for q in self.queries],
            "descriptors": {d: self.cache.descriptor_metrics[d] for d in descriptors},
            "shares": list(self.settings.shares),
            "tolerance_m": self.settings.tolerance_m,
            "prior": str(search.prior),
            "window": search.window,
            "window_unit": str(search.window_unit),
            "sequence_length": search.sequence_length,
            "bootstrap_block": self.block_length,
            "mapping": self.experiment.describe(),
        }


def format_table(result: dict[str, Any]) -> str:
    """% change in recall@1 against the distance map, one row per strategy and share (as Tables IV/V);
    ``*`` marks a change whose bootstrap 95 % interval excludes 0."""
    lines = []
    for descriptor, by_strategy in result["results"].items():
        lines.append(f"{descriptor}: % change in R@1 vs distance map (scene / undefined; * = significant, 95 %, "
                     f"block bootstrap of {result['settings'].get('bootstrap_block', 1)} queries)")
        for strategy, rows in by_strategy.items():
            for row in rows:
                lines.append(
                    f"  {strategy:<13}{row['share']:>5.0%}  {_change_cell(row, 'scene'):>9}"
                    f"  {_change_cell(row, 'undefined'):>9}"
                    f"   (R@1 {format_number(row['recall_scene'])} / {format_number(row['recall_undefined'])},"
                    f" distance {format_number(row['distance_recall_scene'])} /"
                    f" {format_number(row['distance_recall_undefined'])})"
                )
    return "\n".join(lines)


def _change_cell(row: dict[str, Any], kind: str) -> str:
    marker = "*" if row.get(f"change_{kind}_significant") else ""
    return format_number(row[f"change_{kind}"], signed=True) + marker


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d, m = SearchParams(), MappingSettings()
    parser.add_argument("cache", type=Path, help="score cache (dmc-mapping evaluate cache)")
    parser.add_argument("--map-traversal", required=True, help="traversal the maps are built from")
    parser.add_argument("--query-traversals", type=_names, required=True, help="comma list of query traversals")
    parser.add_argument("--shares", type=parse_steps, default=SWEEP_SHARES, help="map shares (default 0.2,0.6,1)")
    parser.add_argument("--descriptors", type=_names, help="comma list (default: every descriptor in the cache)")
    parser.add_argument("--tolerance-m", type=float, default=DEFAULT_TOLERANCE_M, help="correct-match radius (metres)")
    parser.add_argument("--prior", choices=[p.value for p in Prior], default=Prior.KNOWN.value,
                        help="window centre: the query's true place (known, the paper's), the route filter's "
                             "estimate (tracking) or none (global)")
    parser.add_argument("--window", type=float, default=d.window, help="search window (default %(default)s; 0 = global)")
    parser.add_argument("--window-unit", choices=[u.value for u in WindowUnit], default=d.window_unit.value)
    parser.add_argument("--sequence", type=int, default=d.sequence_length, help="sequence length (1 = single frame)")
    parser.add_argument("--map-fraction", type=float, default=m.map_fraction)
    parser.add_argument("--seeds", type=int, default=m.seeds)
    parser.add_argument("--block-length", type=int, default=None,
                        help="block bootstrap block length in queries (default: the square root of one query "
                             "traversal's frames, at least --sequence)")
    parser.add_argument("--references", choices=("traversal", "classes"), default=m.references)
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    try:
        cache = ScoreCache.load(args.cache)
        search = SearchParams(prior=Prior(args.prior), window=args.window, window_unit=WindowUnit(args.window_unit),
                              sequence_length=args.sequence)
        sweep = LocalizationSweep(
            cache, args.map_traversal, args.query_traversals,
            MappingSettings(map_fraction=args.map_fraction, seeds=args.seeds, references=args.references),
            SweepSettings(shares=tuple(args.shares), tolerance_m=args.tolerance_m, search=search,
                          block_length=args.block_length),
        )
        result = sweep.run(args.descriptors, progress=not args.no_progress)
    except (CacheError, ValueError) as exc:
        print(f"evaluate localization-sweep: {exc}", file=sys.stderr)
        return 2
    result["settings"]["cache"] = str(args.cache)
    print(format_table(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0
