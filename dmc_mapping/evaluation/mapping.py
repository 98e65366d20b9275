"""``dmc-mapping evaluate mapping``: scene-class inclusion against map share (paper Section IV-B, Figs. 7/8).

Protocol (the paper's, made concrete so that every number is a setting a user can run):

* The map size ``M`` is a fixed fraction (``--map-fraction``, default 0.5) of the frames that may
  enter the map.
* For a strategy that uses context (``context``, ``dmc``), each seed draws 25 % of every scene
  class's frames and 10 % of the ``undefined`` frames as reference examples (the scene classes of
  that run, classified with H3's :class:`~dmc_mapping.core.scene_retrieval.SceneClassifier` on the
  cached embeddings). Those frames leave the map and the counts, and ``M`` is taken of what is left
  (the compensation). With ``--references classes`` the cache's reference-class distances are used
  instead and nothing is drawn.
* A strategy sources a share ``σ`` of the map: its branch threshold (``threshold_s`` for
  context, ``threshold_mem`` for memorability, both for DMC, split by ``--dmc-memorability-fraction``)
  is set from the ranked cached scores so that ``k = σ·M`` frames pass it, then H1's
  :class:`~dmc_mapping.core.sampling.KeyframeSampler` replays the traversal with those thresholds
  and a coverage distance ``dist_max`` found by bisection so that the map holds ``M`` keyframes:
  the distance rule fills the rest. ``σ = 0`` is pure distance mapping; the ``distance`` baseline
  is the sampler's interval strategy with the interval that gives ``M`` keyframes.
* The metric is the percentage of the available scene-class frames (ground truth) that the map
  includes, mean and standard deviation over the seeds.

The replayed decisions are the online mapper's: the JSON reports, per share, the thresholds and
distances that produced each map, so running ``dmc_mapper_node`` with them reproduces the map.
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

from dmc_mapping.core.sampling import (
    UNDEFINED_CLASS,
    KeyframeSampler,
    Observation,
    Reason,
    SamplerParams,
    Strategy,
    UndefinedPolicy,
)
from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassifier
from dmc_mapping.evaluation.cache import CacheError, ScoreCache
from dmc_mapping.evaluation.metrics import inclusion, mean_std

STRATEGIES = (Strategy.DISTANCE, Strategy.MEMORABILITY, Strategy.CONTEXT, Strategy.DMC)
DEFAULT_STEPS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
BISECTION_STEPS = 40


@dataclass(frozen=True)
class MappingSettings:
    map_fraction: float = 0.5
    steps: tuple[float, ...] = DEFAULT_STEPS
    seeds: int = 5
    references: str = "traversal"  # "traversal": drawn per seed (the paper); "classes": the cache's classes
    reference_fraction: float = 0.25
    undefined_reference_fraction: float = 0.1
    b_mem: float = SamplerParams().b_mem
    dmc_memorability_fraction: float = 0.25  # of DMC's share, taken by its memorability branch
    dist_min: float = 0.0  # metres before a memorable frame may be taken (0: the ranking alone decides)
    undefined_policy: UndefinedPolicy = UndefinedPolicy.FALLTHROUGH

    def validate(self) -> None:
        if not 0.0 < self.map_fraction <= 1.0:
            raise ValueError(f"map_fraction must be in (0, 1], got {self.map_fraction}")
        if not self.steps or any(not 0.0 <= s <= 1.0 for s in self.steps):
            raise ValueError(f"steps must be shares in [0, 1], got {list(self.steps)}")
        if self.seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if self.references not in ("traversal", "classes"):
            raise ValueError(f"references must be traversal or classes, got {self.references!r}")
        for name in ("reference_fraction", "undefined_reference_fraction", "dmc_memorability_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not -1.0 <= self.b_mem <= 1.0:
            raise ValueError(f"b_mem must be in [-1, 1] (the mapper's range), got {self.b_mem}")
        if not (math.isfinite(self.dist_min) and self.dist_min >= 0.0):
            raise ValueError(f"dist_min must be >= 0 metres, got {self.dist_min}")


@dataclass
class FrameInputs:
    """What the sampler sees for one run: the pool (frames that may enter the map) and its scores."""

    pool: np.ndarray  # bool [N]: not a reference example
    scene_class: np.ndarray  # str [N] predicted class ("" when no classifier ran)
    scene_score: np.ndarray  # float [N] score of the predicted class (nan when none)
    observations: list[Observation] = field(default_factory=list)  # pool frames only, in order
    pool_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass(frozen=True)
class MapSelection:
    """One map: which frames it keeps, why, and the sampler settings that produced it."""

    strategy: Strategy
    share: float
    seed: int | None
    accepted: np.ndarray  # bool [N] over the traversal's frames
    reasons: np.ndarray  # str [N] ("" for frames not in the map)
    params: SamplerParams
    pool: np.ndarray  # bool [N]
    target_size: int
    size_correction: int = 0  # keyframes added (+) or removed (-) after the replay to reach target_size

    @property
    def size(self) -> int:
        return int(np.count_nonzero(self.accepted))

    @property
    def achieved_share(self) -> float:
        """Fraction of the keyframes the strategy's own branches took (context/memorability)."""
        own = np.isin(self.reasons, [Reason.CONTEXT.value, Reason.MEMORABILITY.value])
        return float(np.count_nonzero(own & self.accepted)) / self.size if self.size else math.nan


def scene_frames(labels: np.ndarray) -> np.ndarray:
    """Ground-truth scene-class frames: labelled, and not ``undefined``."""
    labels = np.asarray(labels, dtype=str)
    return (labels != "") & (labels != UNDEFINED_CLASS)


def draw_references(labels: np.ndarray, rng: np.random.Generator, fraction: float, undefined_fraction: float) -> np.ndarray:
    """bool [N]: per class, ``fraction`` of its frames (``undefined_fraction`` for undefined), at least one."""
    labels = np.asarray(labels, dtype=str)
    chosen = np.zeros(labels.shape[0], dtype=bool)
    for name in sorted(set(labels.tolist()) - {""}):
        rows = np.flatnonzero(labels == name)
        share = undefined_fraction if name == UNDEFINED_CLASS else fraction
        count = min(max(1, round(share * rows.size)), rows.size - 1) if share > 0 else 0
        if count > 0:
            chosen[rng.choice(rows, size=count, replace=False)] = True
    return chosen


def classify_with_references(embeddings: np.ndarray, labels: np.ndarray, references: np.ndarray,
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Predicted class and score of every frame against classes made of the reference frames
    (H3's mean-distance rule): the paper's protocol of drawing examples from the traversal."""
    labels = np.asarray(labels, dtype=str)
    classes = {name: embeddings[references & (labels == name)] for name in sorted(set(labels[references].tolist()) - {""})}
    classifier = SceneClassifier(ReferenceClasses(classes))
    results = classifier.classify_batch(embeddings)
    return np.asarray([r.label for r in results], dtype=str), np.asarray([r.score for r in results], dtype=np.float64)


class MappingExperiment:
    """The mapping experiment over one cached traversal (see the module docstring)."""

    def __init__(self, frames: Any, classes: Sequence[str], settings: MappingSettings = MappingSettings()) -> None:
        settings.validate()
        self.frames = frames
        self.classes = list(classes)
        self.settings = settings
        self.is_scene = scene_frames(frames.labels)
        if not np.any(self.is_scene):
            raise ValueError(f"traversal {frames.name!r} has no labelled scene-class frame: nothing to include")
        if settings.references == "classes" and not self.classes:
            raise ValueError("--references classes needs a cache built with --scene-classes")
        self._inputs: dict[int | None, FrameInputs] = {}

    # -- inputs per seed ----------------------------------------------------------------------

    def inputs(self, seed: int | None) -> FrameInputs:
        """Pool and classification of one seed (``None``: no reference drawn, for distance/memorability)."""
        if seed not in self._inputs:
            self._inputs[seed] = self._make_inputs(seed)
        return self._inputs[seed]

    def _make_inputs(self, seed: int | None) -> FrameInputs:
        frames, settings = self.frames, self.settings
        count = len(frames)
        pool = np.ones(count, dtype=bool)
        scene_class = np.full(count, "", dtype=object)
        scene_score = np.full(count, np.nan)
        if seed is not None and settings.references == "traversal":
            rng = np.random.default_rng(seed)
            references = draw_references(frames.labels, rng, settings.reference_fraction,
                                         settings.undefined_reference_fraction)
            pool = ~references
            predicted, scores = classify_with_references(frames.scene_embedding, frames.labels, references)
            scene_class, scene_score = predicted.astype(object), scores
        elif seed is not None:
            distances = np.asarray(frames.scene_distances, dtype=np.float64)
            best = np.argmin(distances, axis=1)
            scene_class = np.asarray(self.classes, dtype=object)[best]
            scene_score = distances[np.arange(count), best]
        rows = np.flatnonzero(pool)
        memorability = np.asarray(frames.memorability_score, dtype=np.float64)
        observations = [
            Observation(
                path_position=float(frames.path_position[i]),
                memorability=float(memorability[i]) if math.isfinite(memorability[i]) else None,
                scene_class=scene_class[i] or None,
                scene_score=float(scene_score[i]) if math.isfinite(scene_score[i]) else None,
            )
            for i in rows
        ]
        return FrameInputs(pool, scene_class.astype(str), scene_score, observations, rows)

    def map_size(self, inputs: FrameInputs) -> int:
        return max(1, round(self.settings.map_fraction * int(inputs.pool.sum())))

    # -- replay -------------------------------------------------------------------------------

    def replay(self, params: SamplerParams, inputs: FrameInputs) -> tuple[np.ndarray, np.ndarray]:
        """H1's sampler over the pool frames: accepted mask and reason per traversal frame."""
        sampler = KeyframeSampler(params)
        accepted = np.zeros(len(self.frames), dtype=bool)
        reasons = np.full(len(self.frames), "", dtype=object)
        for row, obs in zip(inputs.pool_rows, inputs.observations, strict=True):
            decision = sampler.decide(obs)
            if decision.accepted:
                accepted[row] = True
                reasons[row] = decision.reason.value
        return accepted, reasons.astype(str)

    def _fit_distance(self, params: SamplerParams, field_name: str, target: int, inputs: FrameInputs,
                      ) -> tuple[SamplerParams, np.ndarray, np.ndarray]:
        """Bisection on a distance (``dist_max`` or ``distance_interval``) for a map of ``target`` keyframes.

        The keyframe count falls as the distance grows (the forced accepts do not depend on it), so
        bisection finds the boundary; the closer of its two sides wins (the smaller map on a tie)."""
        path = self.frames.path_position[inputs.pool_rows]
        length = float(path.max() - path.min()) if path.size else 0.0
        low, high = 1e-6, max(length, 1e-6) * 1.01 + 1.0
        best: tuple[int, SamplerParams, np.ndarray, np.ndarray] | None = None
        for _ in range(BISECTION_STEPS):
            middle = 0.5 * (low + high)
            candidate = params.replace(**{field_name: middle})
            accepted, reasons = self.replay(candidate, inputs)
            size = int(accepted.sum())
            key = (abs(size - target), size)
            if best is None or key < (abs(best[0] - target), best[0]):
                best = (size, candidate, accepted, reasons)
            if size == target:
                break
            if size > target:
                low = middle
            else:
                high = middle
        assert best is not None
        return best[1], best[2], best[3]

    # -- thresholds ---------------------------------------------------------------------------

    @staticmethod
    def _lower_threshold(values: np.ndarray, k: int) -> float:
        """A threshold t with exactly the k smallest values below it (ties aside); for k = 0 it is
        0 when every value is >= 0 (scene scores are distances), so it stays in the node's range."""
        ordered = np.sort(values[np.isfinite(values)])
        if k <= 0 or ordered.size == 0:
            return min(0.0, float(ordered[0])) if ordered.size else 0.0
        if k >= ordered.size:
            return float(ordered[-1] + 1.0)
        return float(0.5 * (ordered[k - 1] + ordered[k]))

    @staticmethod
    def _upper_threshold(values: np.ndarray, k: int) -> float:
        """A threshold t in [0, 1] with exactly the k largest values above it (ties aside)."""
        ordered = np.sort(values[np.isfinite(values)])[::-1]
        if k <= 0 or ordered.size == 0:
            return 1.0
        if k >= ordered.size:
            return 0.0 if ordered[-1] > 0.0 else float(ordered[-1])
        return float(np.clip(0.5 * (ordered[k - 1] + ordered[k]), 0.0, 1.0))

    def _thresholds(self, strategy: Strategy, k: int, inputs: FrameInputs) -> dict[str, float]:
        settings = self.settings
        rows = inputs.pool_rows[1:]  # the first pool frame is taken by the start-of-route rule
        memorability = np.asarray(self.frames.memorability_score, dtype=np.float64)[rows]
        defined = (inputs.scene_class[rows] != UNDEFINED_CLASS) & (inputs.scene_class[rows] != "")
        score = inputs.scene_score[rows]
        if strategy is Strategy.MEMORABILITY:
            return {"threshold_mem": self._upper_threshold(memorability, k), "threshold_s": 0.0}
        if strategy is Strategy.CONTEXT:
            return {"threshold_s": self._lower_threshold(np.where(defined, score, np.nan), k), "threshold_mem": 1.0}
        mem = np.where(np.isfinite(memorability), memorability, 0.0)
        biased = np.where(defined, score + score * settings.b_mem * mem, np.nan)
        k_mem = round(settings.dmc_memorability_fraction * k)
        threshold_s = self._lower_threshold(biased, k - k_mem)
        by_context = np.isfinite(biased) & (biased < threshold_s)
        threshold_mem = self._upper_threshold(np.where(by_context, np.nan, memorability), k_mem)
        return {"threshold_s": threshold_s, "threshold_mem": threshold_mem}

    def select(self, strategy: Strategy | str, share: float, seed: int | None = 0, target: int | None = None,
               ) -> MapSelection:
        """The map that ``strategy`` builds when it sources ``share`` of the keyframes
        (``target``: a map size other than the experiment's, e.g. a baseline matched to another map)."""
        strategy = Strategy(strategy)
        settings = self.settings
        uses_context = strategy in (Strategy.CONTEXT, Strategy.DMC)
        inputs = self.inputs(seed if uses_context else None)
        target = self.map_size(inputs) if target is None else max(1, min(int(target), len(inputs.pool_rows)))
        base = SamplerParams(strategy=strategy, undefined_policy=settings.undefined_policy, b_mem=settings.b_mem,
                             dist_min=settings.dist_min, dist_max=0.0)
        if strategy is Strategy.DISTANCE:
            params, accepted, reasons = self._fit_distance(base, "distance_interval", target, inputs)
        else:
            k = min(round(share * target), target - 1)
            params = base.replace(**self._thresholds(strategy, k, inputs))
            params, accepted, reasons = self._fit_distance(params, "dist_max", target, inputs)
        replayed = int(accepted.sum())
        accepted, reasons = self._exact_size(accepted, reasons, target, inputs)
        return MapSelection(strategy, float(share), seed if uses_context else None, accepted, reasons, params,
                            inputs.pool, target, target - replayed)

    def _exact_size(self, accepted: np.ndarray, reasons: np.ndarray, target: int, inputs: FrameInputs,
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Make the map exactly ``target`` keyframes, changing only distance-rule keyframes.

        A distance can only be tuned in steps of the frame spacing, so the replay may miss the size
        by a few frames; comparing maps of different sizes would favour the larger. A surplus drops
        the distance keyframe whose neighbours lie closest together; a shortfall adds the pool frame
        nearest the middle of the longest gap. ``size_correction`` in the results counts these."""
        accepted, reasons = accepted.copy(), reasons.copy()
        path = np.asarray(self.frames.path_position, dtype=np.float64)
        while accepted.sum() > target:
            rows = np.flatnonzero(accepted)
            removable = [j for j in range(1, len(rows)) if reasons[rows[j]] == Reason.DISTANCE.value]
            if not removable:
                break
            after = np.append(path[rows][1:], path[rows][-1])
            span = {j: after[j] - path[rows[j - 1]] for j in removable}
            drop = rows[min(removable, key=lambda j: (span[j], j))]
            accepted[drop], reasons[drop] = False, ""
        while accepted.sum() < target:
            free = inputs.pool_rows[~accepted[inputs.pool_rows]]
            if free.size == 0:
                break
            rows = np.flatnonzero(accepted)
            edges = np.concatenate([[path[inputs.pool_rows[0]]], path[rows], [path[inputs.pool_rows[-1]]]])
            gap = int(np.argmax(np.diff(edges)))
            middle = 0.5 * (edges[gap] + edges[gap + 1])
            pick = free[int(np.argmin(np.abs(path[free] - middle)))]
            accepted[pick], reasons[pick] = True, Reason.DISTANCE.value
        return accepted, reasons

    def inclusion(self, selection: MapSelection) -> float:
        return inclusion(selection.accepted, self.is_scene, selection.pool)

    # -- the whole experiment -----------------------------------------------------------------

    def run(self, strategies: Sequence[Strategy] = STRATEGIES, progress: bool = True) -> dict[str, Any]:
        """``{strategy: [{share, inclusion_mean, inclusion_std, ...}], "settings": {...}}``."""
        settings = self.settings
        jobs = [(Strategy(s), share) for s in strategies for share in settings.steps]
        result: dict[str, Any] = {}
        with tqdm(total=len(jobs), desc=f"mapping {self.frames.name}", unit="share", disable=not progress) as bar:
            distance_row: dict[str, Any] | None = None
            for strategy, share in jobs:
                if strategy is Strategy.DISTANCE and distance_row is not None:
                    row = {**distance_row, "share": float(share)}  # the baseline does not depend on the share
                else:
                    seeds = range(settings.seeds) if strategy in (Strategy.CONTEXT, Strategy.DMC) else [None]
                    row = self._row([self.select(strategy, share, seed) for seed in seeds])
                    if strategy is Strategy.DISTANCE:
                        distance_row = row
                result.setdefault(strategy.value, []).append(row)
                bar.update(1)
        result["settings"] = self.describe()
        return result

    def _row(self, selections: Sequence[MapSelection]) -> dict[str, Any]:
        inclusions = [self.inclusion(s) for s in selections]
        mean, std = mean_std(inclusions)
        row: dict[str, Any] = {
            "share": selections[0].share,
            "inclusion_mean": mean,
            "inclusion_std": std,
            "inclusion_per_seed": inclusions,
            "map_size_mean": float(np.mean([s.size for s in selections])),
            "target_map_size": int(selections[0].target_size),
            "achieved_share_mean": mean_std(s.achieved_share for s in selections)[0],
            "size_correction_mean": float(np.mean([s.size_correction for s in selections])),
        }
        strategy = selections[0].strategy
        names = {Strategy.DISTANCE: ("distance_interval",), Strategy.MEMORABILITY: ("threshold_mem", "dist_max"),
                 Strategy.CONTEXT: ("threshold_s", "dist_max"),
                 Strategy.DMC: ("threshold_s", "threshold_mem", "dist_max")}[strategy]
        for name in names:
            values = [float(getattr(s.params, name)) for s in selections]
            row[name] = float(np.mean(values))
            if len(values) > 1:
                row[f"{name}_per_seed"] = values
        if strategy is Strategy.DMC:
            row["b_mem"] = selections[0].params.b_mem
        return row

    def describe(self) -> dict[str, Any]:
        s = self.settings
        return {
            "traversal": self.frames.name,
            "frames": len(self.frames),
            "scene_frames": int(self.is_scene.sum()),
            "map_fraction": s.map_fraction,
            "steps": list(s.steps),
            "seeds": s.seeds,
            "references": s.references,
            "reference_fraction": s.reference_fraction,
            "undefined_reference_fraction": s.undefined_reference_fraction,
            "b_mem": s.b_mem,
            "dmc_memorability_fraction": s.dmc_memorability_fraction,
            "dist_min": s.dist_min,
            "undefined_policy": str(s.undefined_policy),
        }


def parse_steps(text: str) -> tuple[float, ...]:
    try:
        steps = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--steps {text!r}: expected comma-separated shares like 0,0.5,1") from None
    if not steps:
        raise argparse.ArgumentTypeError("--steps is empty")
    return steps


def pick_traversal(cache: ScoreCache, name: str | None) -> str:
    """The named traversal, or the cache's first one."""
    if name is None:
        return cache.traversal_names[0]
    cache.traversal_info(name)
    return name


def format_table(result: dict[str, Any]) -> str:
    """Inclusion (mean ± std, %) per strategy and share, as the figures plot it."""
    strategies = [s.value for s in STRATEGIES if s.value in result]
    shares = [row["share"] for row in result[strategies[0]]]
    lines = ["share    " + "".join(f"{s:>20}" for s in strategies)]
    for i, share in enumerate(shares):
        cells = []
        for s in strategies:
            row = result[s][i]
            cells.append(f"{row['inclusion_mean']:10.1f} ± {row['inclusion_std']:<7.1f}")
        lines.append(f"{share:<9.2f}" + "".join(f"{c:>20}" for c in cells))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = MappingSettings()
    parser.add_argument("cache", type=Path, help="score cache (dmc-mapping evaluate cache)")
    parser.add_argument("--traversal", help="traversal to map (default: the cache's first)")
    parser.add_argument("--map-fraction", type=float, default=d.map_fraction, help="map size / frames (default %(default)s)")
    parser.add_argument("--steps", type=parse_steps, default=d.steps, help="shares of the map the strategy sources")
    parser.add_argument("--seeds", type=int, default=d.seeds, help="random reference draws (default %(default)s)")
    parser.add_argument("--references", choices=("traversal", "classes"), default=d.references,
                        help="traversal: examples drawn from the traversal per seed (the paper); classes: the cache's")
    parser.add_argument("--b-mem", type=float, default=d.b_mem, help="DMC memorability bias (default %(default)s)")
    parser.add_argument("--dmc-memorability-fraction", type=float, default=d.dmc_memorability_fraction,
                        help="part of DMC's share taken by its memorability branch (default %(default)s)")
    parser.add_argument("--dist-min", type=float, default=d.dist_min, help="metres before a memorable frame (default 0)")
    parser.add_argument("--undefined-policy", choices=[p.value for p in UndefinedPolicy], default=d.undefined_policy.value)
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--no-progress", action="store_true")


def settings_from_args(args: argparse.Namespace) -> MappingSettings:
    return MappingSettings(
        map_fraction=args.map_fraction, steps=tuple(args.steps), seeds=args.seeds, references=args.references,
        b_mem=args.b_mem, dmc_memorability_fraction=args.dmc_memorability_fraction, dist_min=args.dist_min,
        undefined_policy=UndefinedPolicy(args.undefined_policy),
    )


def run(args: argparse.Namespace) -> int:
    try:
        cache = ScoreCache.load(args.cache)
        name = pick_traversal(cache, args.traversal)
        experiment = MappingExperiment(cache.traversal(name), cache.classes, settings_from_args(args))
        result = experiment.run(progress=not args.no_progress)
    except (CacheError, ValueError) as exc:
        print(f"evaluate mapping: {exc}", file=sys.stderr)
        return 2
    result["settings"]["cache"] = str(args.cache)
    print(f"scene-class inclusion (%) on {name}: map = {args.map_fraction:.0%} of the frames, {args.seeds} seeds")
    print(format_table(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0
