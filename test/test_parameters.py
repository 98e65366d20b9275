"""core.parameters: one declaration per parameter on a dataclass field, one validation rule."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import pytest

from dmc_mapping.core.parameters import coerce_choices, param, param_fields, validate_fields


class Mode(StrEnum):
    FAST = "fast"
    SLOW = "slow"


@dataclass(frozen=True)
class WidgetParams:
    mode: Mode = param(Mode.FAST, "How fast.")
    gain: float = param(0.5, "A gain.", min=0.0, max=1.0)
    spacing: float = param(5.0, "Metres between widgets.", min=0.0, min_exclusive=True)
    count: int = param(3, "How many.", min=1)
    enabled: bool = param(True, "On or off.")
    label: str = param("a", "A label.", choices=("a", "b"), read_only=True)
    notes: tuple[str, ...] = field(default=())  # no param(): not a parameter

    def __post_init__(self) -> None:
        coerce_choices(self)


def test_fields_carry_their_declaration_and_enums_bring_their_choices() -> None:
    declared = {f.name: info for f, info in param_fields(WidgetParams)}
    assert list(declared) == ["mode", "gain", "spacing", "count", "enabled", "label"]
    assert declared["mode"].choices == ("fast", "slow") and declared["label"].read_only
    assert (declared["gain"].min, declared["gain"].max, declared["gain"].description) == (0.0, 1.0, "A gain.")
    assert WidgetParams().gain == 0.5 and WidgetParams(mode="slow").mode is Mode.SLOW


def test_defaults_pass_and_each_broken_rule_names_its_field() -> None:
    validate_fields(WidgetParams())
    validate_fields(WidgetParams(gain=1.0, spacing=1e-9, count=10**9))  # inclusive bounds, no upper bound
    for changes, why in [
        ({"gain": 1.5}, "gain: 1.5 must lie in [0.0, 1.0]"),
        ({"gain": math.nan}, "gain: nan must be finite"),
        ({"gain": "high"}, "gain: 'high' is not a number"),
        ({"gain": True}, "gain: True is not a number"),
        ({"spacing": 0.0}, "spacing: 0.0 must be > 0.0"),
        ({"count": 0}, "count: 0 must be >= 1"),
        ({"count": 2.5}, "count: 2.5 is not an integer"),
        ({"enabled": 1}, "enabled: 1 is not a bool"),
        ({"label": "c"}, "label: 'c' is not one of a, b"),
    ]:
        with pytest.raises(ValueError) as refused:
            validate_fields(WidgetParams(**changes))
        assert str(refused.value) == why


def test_a_string_that_is_no_choice_is_refused_when_built() -> None:
    with pytest.raises(ValueError, match="mode: 'warp' is not one of fast, slow"):
        WidgetParams(mode="warp")
