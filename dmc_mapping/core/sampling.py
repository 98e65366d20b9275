"""Keyframe selection: Algorithm 1 of the paper (DMC) and its baselines, one frame at a time.

The sampler is a small state machine: it remembers only where along the path the last keyframe
was taken, so the same sequence of observations always yields the same decisions, live or replayed.

Rules beyond the printed listing (see docs/core.md for why):

* The first frame that may enter the map is accepted (reason ``distance``), so the start of the
  route is always covered.
* ``undefined_policy: fallthrough`` lets an ``undefined`` frame reach the memorability and distance
  branches; ``discard`` drops it as the listing does (and then also the start-of-route rule waits
  for the first defined frame).
* An input a branch needs that is missing (``None`` or not finite) means that branch cannot
  accept; the other branches still run. A missing memorability leaves the scene score unbiased.
* ``dist_max`` is the coverage fallback of every strategy; ``0`` disables it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar

from dmc_mapping.core.parameters import Rule, coerce_choices, param, validate_fields

UNDEFINED_CLASS = "undefined"


class Strategy(StrEnum):
    """Which keyframe selection rule runs: the paper's DMC or one of its baselines."""

    DISTANCE = "distance"
    MEMORABILITY = "memorability"
    CONTEXT = "context"
    DMC = "dmc"


class UndefinedPolicy(StrEnum):
    """What an ``undefined`` scene class does: fall through to the other branches, or discard."""

    FALLTHROUGH = "fallthrough"
    DISCARD = "discard"


class Reason(StrEnum):
    """Why a frame was accepted (or ``discarded`` when it was not)."""

    CONTEXT = "context"
    MEMORABILITY = "memorability"
    DISTANCE = "distance"
    DISCARDED = "discarded"


def _finite(value: float | None) -> float | None:
    """The value as a float when it is a usable number, else None (NaN and inf carry no information)."""
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


@dataclass(frozen=True)
class SamplerParams:
    """Thresholds of Algorithm 1, each declared once (``core.parameters``): the mapper node's parameters
    and every other caller's validation come from these fields.

    ``threshold_s`` and ``threshold_mem`` suit the default models (ImageNet ResNet-152 without a
    head, whose biased scene distances lay in 0.33..0.44 on the sample bags, and the combined
    memorability, 0.67..0.76 there): about 28 % of the frames become keyframes. Other backbones,
    heads or data need their own (``dmc-mapping evaluate mapping`` searches them for a map share).
    """

    strategy: Strategy = param(
        Strategy.DMC, "dmc: the paper's Algorithm 1; distance, memorability, context: its baselines.")
    undefined_policy: UndefinedPolicy = param(
        UndefinedPolicy.FALLTHROUGH, "fallthrough: undefined frames may still be taken for memorability or distance; "
        "discard: the printed listing.")
    b_mem: float = param(-0.5, "B_mem, memorability bias of the scene score: s' = s + s*B_mem*mem (negative favours "
                         "memorable frames).", min=-1.0, max=1.0)
    threshold_s: float = param(0.38, "threshold_S: accept for context when the biased scene score (a distance, "
                               "lower = surer) is below it.", min=0.0)
    threshold_mem: float = param(0.75, "threshold_mem: accept for memorability above this combined score once "
                                 "dist_min is covered.", min=0.0, max=1.0)
    dist_min: float = param(2.0, "dist_min (m): path length since the last keyframe before a memorable frame may "
                            "be taken.", min=0.0)
    dist_max: float = param(20.0, "dist_max (m): take any frame after this much path without a keyframe "
                            "(coverage); 0 disables.", min=0.0)
    distance_interval: float = param(5.0, "Keyframe spacing (m) of strategy distance.", min=0.0, min_exclusive=True)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("dist_min <= dist_max (a memorable frame could never be taken before the coverage one), or dist_max "
             "0 (off)", ("dist_min", "dist_max"), lambda dist_min, dist_max: dist_max == 0.0 or dist_min <= dist_max),
        Rule("distance_interval <= dist_max with strategy distance (dist_max would space the keyframes instead), "
             "or dist_max 0 (off)", ("strategy", "distance_interval", "dist_max"),
             lambda strategy, interval, dist_max: strategy != Strategy.DISTANCE or dist_max == 0.0 or interval <= dist_max),
    )  # fmt: skip

    def __post_init__(self) -> None:
        # Plain strings (ROS parameters, YAML) become the enums, kept in the frozen instance.
        coerce_choices(self)

    def validate(self) -> None:
        """Raise ValueError naming the first field whose value the sampler cannot work with."""
        validate_fields(self)

    def replace(self, **changes: object) -> SamplerParams:
        """A validated copy with some fields changed (unknown field names raise TypeError)."""
        params = dataclasses.replace(self, **changes)
        params.validate()
        return params

    @property
    def coverage_enabled(self) -> bool:
        return self.dist_max > 0.0


@dataclass(frozen=True)
class Observation:
    """What the sampler knows about one frame."""

    path_position: float  # metres along the path (cumulative odometry path length)
    memorability: float | None  # combined memorability score 0..1 (None: not available)
    scene_class: str | None
    scene_score: float | None  # mean distance, lower = more confident


@dataclass(frozen=True)
class Decision:
    accepted: bool
    reason: Reason
    distance_since_last: float  # metres since the previous keyframe (0 for the first; nan if unknown)
    biased_score: float | None  # scene score the context branch compared (None: not used or unavailable)


class KeyframeSampler:
    """Incremental keyframe selection: one observation in, one decision out."""

    def __init__(self, params: SamplerParams) -> None:
        params.validate()
        self._params = params
        self._last_keyframe_position: float | None = None

    @property
    def params(self) -> SamplerParams:
        return self._params

    @params.setter
    def params(self, params: SamplerParams) -> None:
        """Applies from the next decision; the position of the last keyframe is kept."""
        params.validate()
        self._params = params

    @property
    def last_keyframe_position(self) -> float | None:
        """Path position of the last accepted keyframe, None before the first."""
        return self._last_keyframe_position

    def reset(self) -> None:
        """Forget the last keyframe: the next frame that may enter the map starts it again."""
        self._last_keyframe_position = None

    def decide(self, obs: Observation) -> Decision:
        p = self._params
        position = _finite(obs.path_position)
        memorability = _finite(obs.memorability)
        score = _finite(obs.scene_score)
        uses_context = p.strategy in (Strategy.CONTEXT, Strategy.DMC)
        undefined = uses_context and obs.scene_class == UNDEFINED_CLASS
        biased = self._biased_score(score, memorability) if uses_context and obs.scene_class is not None else None

        if position is None:  # no idea where we are: no distance rule can hold
            return Decision(False, Reason.DISCARDED, math.nan, biased)
        if undefined and p.undefined_policy is UndefinedPolicy.DISCARD:
            dist = self._distance_to(position)
            return Decision(False, Reason.DISCARDED, dist, biased)
        if self._last_keyframe_position is None:
            return self._accept(position, Reason.DISTANCE, 0.0, biased)

        dist = self._distance_to(position)
        reason = self._branch(dist, memorability, biased, undefined)
        if reason is Reason.DISCARDED:
            return Decision(False, reason, dist, biased)
        return self._accept(position, reason, dist, biased)

    def _biased_score(self, score: float | None, memorability: float | None) -> float | None:
        if score is None:
            return None
        if self._params.strategy is not Strategy.DMC or memorability is None:
            return score
        return score + score * self._params.b_mem * memorability

    def _distance_to(self, position: float) -> float:
        """Path length since the last keyframe; a path that went backwards (a reset trajectory) re-anchors."""
        if self._last_keyframe_position is None:
            return 0.0
        if position < self._last_keyframe_position:
            self._last_keyframe_position = position
        return position - self._last_keyframe_position

    def _branch(self, dist: float, memorability: float | None, biased: float | None, undefined: bool) -> Reason:
        p = self._params
        if p.strategy is Strategy.DISTANCE:
            if dist >= p.distance_interval:
                return Reason.DISTANCE
        else:
            if (
                p.strategy in (Strategy.CONTEXT, Strategy.DMC)
                and not undefined
                and biased is not None
                and biased < p.threshold_s
            ):
                return Reason.CONTEXT
            if (
                p.strategy in (Strategy.MEMORABILITY, Strategy.DMC)
                and memorability is not None
                and dist > p.dist_min
                and memorability > p.threshold_mem
            ):
                return Reason.MEMORABILITY
        if p.coverage_enabled and dist > p.dist_max:
            return Reason.DISTANCE
        return Reason.DISCARDED

    def _accept(self, position: float, reason: Reason, dist: float, biased: float | None) -> Decision:
        self._last_keyframe_position = position
        return Decision(True, reason, dist, biased)
