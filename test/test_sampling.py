"""Algorithm 1 and its baselines: every branch, the missing-input rules, and properties over random routes."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dmc_mapping.core.sampling import (
    UNDEFINED_CLASS,
    Decision,
    KeyframeSampler,
    Observation,
    Reason,
    SamplerParams,
    Strategy,
    UndefinedPolicy,
)

PARAMS = SamplerParams(
    strategy=Strategy.DMC,
    b_mem=-0.5,
    threshold_s=0.5,
    threshold_mem=0.7,
    dist_min=2.0,
    dist_max=20.0,
    distance_interval=5.0,
)


def obs(pos: float, mem: float | None = 0.0, cls: str | None = "road", score: float | None = 1.0) -> Observation:
    return Observation(path_position=pos, memorability=mem, scene_class=cls, scene_score=score)


def started(params: SamplerParams = PARAMS) -> KeyframeSampler:
    """A sampler whose first keyframe was taken at position 0."""
    sampler = KeyframeSampler(params)
    assert sampler.decide(obs(0.0)).accepted
    return sampler


# --- first frame -------------------------------------------------------------------------------


@pytest.mark.parametrize("strategy", list(Strategy))
def test_first_frame_is_accepted_by_every_strategy_whatever_its_inputs(strategy: Strategy) -> None:
    sampler = KeyframeSampler(PARAMS.replace(strategy=strategy))
    decision = sampler.decide(obs(123.0, mem=None, cls=None, score=None))
    assert decision == Decision(True, Reason.DISTANCE, 0.0, None)
    assert sampler.last_keyframe_position == 123.0


def test_discard_policy_waits_for_the_first_defined_frame() -> None:
    sampler = KeyframeSampler(PARAMS.replace(undefined_policy=UndefinedPolicy.DISCARD))
    assert not sampler.decide(obs(0.0, cls=UNDEFINED_CLASS, score=0.0)).accepted
    first = sampler.decide(obs(1.0, cls="road", score=1.0))
    assert first.accepted and first.reason is Reason.DISTANCE


# --- DMC branches ------------------------------------------------------------------------------


def test_context_branch_uses_the_memorability_bias_formula() -> None:
    sampler = started()
    s, mem = 0.8, 0.9
    biased = s + s * PARAMS.b_mem * mem  # 0.8 - 0.36 = 0.44 < 0.5
    decision = sampler.decide(obs(0.1, mem=mem, score=s))
    assert decision.accepted and decision.reason is Reason.CONTEXT
    assert decision.biased_score == pytest.approx(biased)
    # the same score without memorable content stays above the threshold
    assert not sampler.decide(obs(0.2, mem=0.0, score=s)).accepted


def test_positive_bias_penalises_memorable_frames() -> None:
    sampler = started(PARAMS.replace(b_mem=0.5))
    decision = sampler.decide(obs(0.1, mem=0.6, score=0.45))  # 0.45 * 1.3 = 0.585
    assert not decision.accepted
    assert decision.biased_score == pytest.approx(0.585)


def test_context_needs_no_distance() -> None:
    sampler = started()
    for _ in range(3):
        assert sampler.decide(obs(0.0, score=0.1)).reason is Reason.CONTEXT


def test_memorability_branch_needs_distance_above_dist_min_and_score_above_threshold() -> None:
    sampler = started()
    assert not sampler.decide(obs(2.0, mem=0.9)).accepted  # dist == dist_min: not strictly more
    assert not sampler.decide(obs(3.0, mem=0.7)).accepted  # mem == threshold: not strictly more
    decision = sampler.decide(obs(3.0, mem=0.71))
    assert decision.accepted and decision.reason is Reason.MEMORABILITY
    assert decision.distance_since_last == pytest.approx(3.0)


def test_distance_fallback_after_dist_max() -> None:
    sampler = started()
    assert not sampler.decide(obs(20.0)).accepted
    decision = sampler.decide(obs(20.5))
    assert decision == Decision(True, Reason.DISTANCE, 20.5, 1.0)
    assert not sampler.decide(obs(21.0)).accepted  # distance counts from the new keyframe


def test_dist_max_zero_disables_the_fallback() -> None:
    sampler = started(PARAMS.replace(dist_max=0.0))
    assert not sampler.decide(obs(1e6)).accepted


def test_undefined_falls_through_to_memorability_and_distance_but_never_context() -> None:
    sampler = started()
    assert not sampler.decide(obs(1.0, cls=UNDEFINED_CLASS, score=0.0)).accepted
    assert sampler.decide(obs(3.0, mem=0.9, cls=UNDEFINED_CLASS, score=0.0)).reason is Reason.MEMORABILITY
    assert sampler.decide(obs(30.0, cls=UNDEFINED_CLASS, score=0.0)).reason is Reason.DISTANCE


def test_undefined_discard_reproduces_the_listing() -> None:
    sampler = started(PARAMS.replace(undefined_policy="discard"))
    for position in (3.0, 30.0, 300.0):
        decision = sampler.decide(obs(position, mem=1.0, cls=UNDEFINED_CLASS, score=0.0))
        assert decision.reason is Reason.DISCARDED
        assert decision.distance_since_last == pytest.approx(position)
    assert sampler.decide(obs(301.0, cls="road")).reason is Reason.DISTANCE


# --- missing or bad inputs ---------------------------------------------------------------------


def test_missing_memorability_leaves_the_score_unbiased_and_skips_the_memorability_branch() -> None:
    sampler = started()
    decision = sampler.decide(obs(5.0, mem=None, score=0.6))
    assert not decision.accepted and decision.biased_score == 0.6
    assert sampler.decide(obs(5.0, mem=None, score=0.4)).reason is Reason.CONTEXT


@pytest.mark.parametrize("bad", [None, math.nan, math.inf])
def test_missing_scene_score_cannot_accept_for_context(bad: float | None) -> None:
    sampler = started()
    decision = sampler.decide(obs(1.0, score=bad))
    assert decision.biased_score is None and not decision.accepted
    assert sampler.decide(obs(3.0, mem=0.9, score=bad)).reason is Reason.MEMORABILITY


def test_missing_class_cannot_accept_for_context() -> None:
    sampler = started()
    assert not sampler.decide(obs(1.0, cls=None, score=0.0)).accepted
    assert sampler.decide(obs(25.0, cls=None, score=0.0)).reason is Reason.DISTANCE


@pytest.mark.parametrize("bad", [math.nan, -math.inf, math.inf])
def test_non_finite_memorability_counts_as_missing(bad: float) -> None:
    sampler = started()
    decision = sampler.decide(obs(3.0, mem=bad, score=0.8))
    assert not decision.accepted and decision.biased_score == 0.8


def test_non_finite_position_is_discarded_without_moving_the_anchor() -> None:
    sampler = started()
    decision = sampler.decide(obs(math.nan, score=0.0))
    assert decision.reason is Reason.DISCARDED and math.isnan(decision.distance_since_last)
    assert sampler.last_keyframe_position == 0.0


def test_path_going_backwards_re_anchors() -> None:
    sampler = started()
    assert sampler.decide(obs(25.0)).accepted
    assert sampler.decide(obs(4.0)).distance_since_last == 0.0  # e.g. a reset trajectory
    assert sampler.decide(obs(24.5)).reason is Reason.DISTANCE  # 20.5 m after the new anchor


# --- baselines ---------------------------------------------------------------------------------


def test_distance_baseline_takes_a_frame_every_interval_and_ignores_scores() -> None:
    sampler = started(PARAMS.replace(strategy="distance", dist_max=0.0))
    assert not sampler.decide(obs(4.9, mem=1.0, score=0.0)).accepted
    decision = sampler.decide(obs(5.0, mem=1.0, score=0.0))
    assert decision == Decision(True, Reason.DISTANCE, 5.0, None)


def test_memorability_baseline_ignores_context() -> None:
    sampler = started(PARAMS.replace(strategy="memorability"))
    decision = sampler.decide(obs(1.0, mem=0.0, score=0.0))
    assert not decision.accepted and decision.biased_score is None
    assert sampler.decide(obs(3.0, mem=0.9)).reason is Reason.MEMORABILITY
    assert sampler.decide(obs(23.5, mem=None)).reason is Reason.DISTANCE


def test_context_baseline_uses_the_raw_score_and_no_memorability() -> None:
    sampler = started(PARAMS.replace(strategy="context"))
    decision = sampler.decide(obs(3.0, mem=1.0, score=0.8))
    assert not decision.accepted and decision.biased_score == 0.8
    assert sampler.decide(obs(3.0, score=0.4)).reason is Reason.CONTEXT
    assert sampler.decide(obs(3.0, cls=UNDEFINED_CLASS, score=0.0)).reason is Reason.DISCARDED
    assert sampler.decide(obs(25.0, cls=UNDEFINED_CLASS, score=0.0)).reason is Reason.DISTANCE


# --- parameters --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"threshold_mem": 1.5}, "threshold_mem"),
        ({"dist_min": -1.0}, "dist_min"),
        ({"dist_max": -0.1}, "dist_max"),
        ({"dist_max": math.inf}, "dist_max"),
        ({"distance_interval": 0.0}, "distance_interval"),
        ({"b_mem": math.nan}, "b_mem"),
        ({"threshold_s": "low"}, "threshold_s"),
        ({"threshold_s": True}, "threshold_s"),
        ({"strategy": "random"}, "strategy"),
        ({"undefined_policy": "keep"}, "undefined_policy"),
    ],
)
def test_invalid_parameters_are_refused_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        PARAMS.replace(**changes)


def test_strings_become_enums() -> None:
    params = SamplerParams(strategy="context", undefined_policy="discard")
    assert params.strategy is Strategy.CONTEXT and params.undefined_policy is UndefinedPolicy.DISCARD


def test_constructor_and_setter_refuse_invalid_parameters() -> None:
    bad = SamplerParams(dist_min=-1.0)
    with pytest.raises(ValueError, match="dist_min"):
        KeyframeSampler(bad)
    sampler = KeyframeSampler(PARAMS)
    with pytest.raises(ValueError, match="dist_min"):
        sampler.params = bad
    assert sampler.params == PARAMS


def test_new_parameters_apply_from_the_next_frame_and_keep_the_anchor() -> None:
    sampler = started()
    assert not sampler.decide(obs(10.0)).accepted
    sampler.params = PARAMS.replace(dist_max=8.0)
    assert sampler.decide(obs(10.5)).reason is Reason.DISTANCE


def test_reset_starts_the_route_again() -> None:
    sampler = started()
    sampler.reset()
    assert sampler.last_keyframe_position is None
    assert sampler.decide(obs(50.0)).accepted


# --- properties --------------------------------------------------------------------------------

steps = st.floats(min_value=0.0, max_value=3.0, allow_nan=False)
maybe_unit = st.one_of(st.none(), st.floats(min_value=0.0, max_value=1.0))
classes = st.sampled_from([None, UNDEFINED_CLASS, "road", "tunnel"])
maybe_score = st.one_of(st.none(), st.floats(min_value=0.0, max_value=2.0))
frame = st.tuples(steps, maybe_unit, classes, maybe_score)
params_strategy = st.builds(
    SamplerParams,
    strategy=st.sampled_from(list(Strategy)),
    undefined_policy=st.sampled_from(list(UndefinedPolicy)),
    b_mem=st.floats(min_value=-1.0, max_value=1.0),
    threshold_s=st.floats(min_value=0.0, max_value=2.0),
    threshold_mem=st.floats(min_value=0.0, max_value=1.0),
    dist_min=st.floats(min_value=0.0, max_value=10.0),
    dist_max=st.one_of(st.just(0.0), st.floats(min_value=0.5, max_value=30.0)),
    distance_interval=st.floats(min_value=0.1, max_value=20.0),
).filter(lambda params: valid(params))


def valid(params: SamplerParams) -> bool:
    """Whether the sampler takes ``params`` (the rules between fields, e.g. dist_min <= dist_max)."""
    try:
        params.validate()
    except ValueError:
        return False
    return True


def run_route(params: SamplerParams, frames: list[tuple]) -> tuple[list[float], list[Decision]]:
    sampler = KeyframeSampler(params)
    position, positions, decisions = 0.0, [], []
    for step, mem, cls, score in frames:
        position += step
        positions.append(position)
        decisions.append(sampler.decide(Observation(position, mem, cls, score)))
    return positions, decisions


@settings(max_examples=150, deadline=None)
@given(params=params_strategy, frames=st.lists(frame, min_size=1, max_size=120))
def test_distance_strategy_never_places_keyframes_closer_than_the_interval(params, frames) -> None:
    params = dataclasses.replace(params, strategy=Strategy.DISTANCE)
    assume(valid(params))
    positions, decisions = run_route(params, frames)
    keyframes = [p for p, d in zip(positions, decisions, strict=True) if d.accepted]
    spacing = min(params.distance_interval, params.dist_max) if params.coverage_enabled else params.distance_interval
    for before, after in itertools.pairwise(keyframes):
        assert after - before >= spacing - 1e-9


@settings(max_examples=150, deadline=None)
@given(params=params_strategy, frames=st.lists(frame, min_size=1, max_size=120))
def test_dist_max_leaves_no_stretch_uncovered_unless_discarding(params, frames) -> None:
    params = dataclasses.replace(params, undefined_policy=UndefinedPolicy.FALLTHROUGH, dist_max=max(params.dist_max, 0.5))
    assume(valid(params))
    positions, decisions = run_route(params, frames)
    assert decisions[0].accepted, "the start of the route must be covered"
    last_keyframe = positions[0]
    for position, decision in zip(positions, decisions, strict=True):
        # the frame step is at most 3 m, so the gap can exceed dist_max by at most one step
        assert position - last_keyframe <= params.dist_max + 3.0
        if decision.accepted:
            last_keyframe = position


@settings(max_examples=100, deadline=None)
@given(params=params_strategy, frames=st.lists(frame, min_size=1, max_size=80))
def test_decisions_depend_only_on_the_inputs(params, frames) -> None:
    _, first = run_route(params, frames)
    _, second = run_route(params, frames)
    assert [d.accepted for d in first] == [d.accepted for d in second]
    assert [d.reason for d in first] == [d.reason for d in second]
    # a reset sampler behaves like a new one
    sampler = KeyframeSampler(params)
    for step, mem, cls, score in frames[: len(frames) // 2]:
        sampler.decide(Observation(step, mem, cls, score))
    sampler.reset()
    position, replay = 0.0, []
    for step, mem, cls, score in frames:
        position += step
        replay.append(sampler.decide(Observation(position, mem, cls, score)).reason)
    assert replay == [d.reason for d in first]
