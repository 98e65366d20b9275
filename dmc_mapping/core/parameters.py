"""One declaration per parameter: default, description and rule on the core dataclass's own field.

A parameter of the core (a threshold of Algorithm 1, a weight of the memorability combination, ...)
is declared once, with ``param()`` on its dataclass field, and everything else reads it from there:
the dataclass's ``validate()`` calls ``validate_fields`` (the one rule every caller gets, node,
command line or test), and ``ros.parameters.DataclassParameters`` turns the same fields into the
node's ``ParamSpec``s (default, description, range, choices) and node values back into a validated
instance. Pure Python, so the core stays free of rclpy::

    @dataclass(frozen=True)
    class WidgetParams:
        mode: Mode = param(Mode.FAST, "fast: ...; slow: ...")       # an enum field: its members are the choices
        gain: float = param(0.5, "Gain of ...", min=0.0, max=1.0)
        spacing: float = param(5.0, "Metres between ...", min=0.0, min_exclusive=True)

        def __post_init__(self) -> None:
            coerce_choices(self)                                    # "slow" (ROS, YAML) becomes Mode.SLOW

        RULES: ClassVar[tuple[Rule, ...]] = (
            Rule("gain <= 1 / spacing", ("gain", "spacing"), lambda gain, spacing: gain <= 1.0 / spacing),
        )

        def validate(self) -> None:
            validate_fields(self)                                   # the fields' rules, then RULES

Bounds are inclusive unless ``min_exclusive``; a float must be finite, an int integral, a bool a
bool, and a field with choices one of them. Fields declared without ``param()`` are no parameters
(a nested dataclass, say) and are left alone.

A rule between parameters (``dist_min <= dist_max``) is a ``Rule``: the same object refuses a
dataclass that breaks it (``RULES``, checked by ``validate_fields``) and, in a node, a parameter
change that would (``ros.parameters.ParameterSet(rules=...)`` for rules between node parameters
that no dataclass holds), and its text is what ``ros2 param describe`` shows as the constraint.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
from collections.abc import Callable, Mapping, Sequence
from enum import Enum
from typing import Any

#: the key of a field's ``dataclasses.field`` metadata that holds its ``ParamInfo``
METADATA_KEY = "dmc_mapping.param"


@dataclasses.dataclass(frozen=True)
class ParamInfo:
    """What a field declares beside its default: the description and the rule its value follows."""

    description: str
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False  # the value must be above ``min`` (a spacing of 0 metres means nothing)
    choices: tuple[str, ...] = ()
    read_only: bool = False  # for a node: fixed once it runs (topics are subscribed once)


def param(
    default: Any,
    description: str,
    *,
    min: float | None = None,
    max: float | None = None,
    min_exclusive: bool = False,
    choices: Sequence[str] = (),
    read_only: bool = False,
) -> Any:
    """A dataclass field with its default and its ``ParamInfo``; an enum default brings its members as choices."""
    if isinstance(default, Enum) and not choices:
        choices = tuple(str(member.value) for member in type(default))
    info = ParamInfo(description, min, max, min_exclusive, tuple(choices), read_only)
    return dataclasses.field(default=default, metadata={METADATA_KEY: info})


def param_fields(params: Any) -> tuple[tuple[dataclasses.Field, ParamInfo], ...]:
    """The fields of a dataclass (type or instance) declared with ``param()``, in declaration order."""
    return tuple(
        (field, field.metadata[METADATA_KEY]) for field in dataclasses.fields(params) if METADATA_KEY in field.metadata
    )


def coerce_choices(instance: Any) -> None:
    """Turn the strings of enum fields (ROS parameters, YAML, command lines) into their enum, in place
    (frozen dataclasses too), so the instance holds enums whatever it was built from; ValueError names
    the field whose string is none of the choices."""
    for field, info in param_fields(instance):
        enum = type(field.default)
        value = getattr(instance, field.name)
        if isinstance(field.default, Enum) and not isinstance(value, enum):
            try:
                object.__setattr__(instance, field.name, enum(value))
            except ValueError:
                raise ValueError(f"{field.name}: {value!r} is not one of {', '.join(info.choices)}") from None


@dataclasses.dataclass(frozen=True)
class Rule:
    """A rule between parameters: ``holds`` takes the values of ``names`` in that order; ``text`` is
    the rule as a user reads it (the constraint ``ros2 param describe`` shows), and a refusal adds
    the values that broke it."""

    text: str
    names: tuple[str, ...]
    holds: Callable[..., bool]

    def refusal(self, values: Mapping[str, Any]) -> str | None:
        """Why ``values`` break the rule, or None (also when one of its names is absent: not this rule's table)."""
        if any(name not in values for name in self.names):
            return None
        if self.holds(*(values[name] for name in self.names)):
            return None
        got = ", ".join(f"{name} {_shown(values[name])}" for name in self.names)
        return f"{self.text} (got {got})"

    def renamed(self, names: Mapping[str, str]) -> Rule:
        """The same rule over parameters named differently (a node's ``hog_stride`` for ``win_stride``)."""
        text = re.sub(r"\b\w+\b", lambda word: names.get(word.group(), word.group()), self.text)
        return Rule(text, tuple(names.get(name, name) for name in self.names), self.holds)


def rules_refusal(rules: Sequence[Rule], values: Mapping[str, Any]) -> str | None:
    """The first of ``rules`` that ``values`` break, as its refusal, or None."""
    for rule in rules:
        reason = rule.refusal(values)
        if reason is not None:
            return reason
    return None


def rules_of(params: Any) -> tuple[Rule, ...]:
    """The ``RULES`` a parameter dataclass (type or instance) declares between its fields."""
    return tuple(getattr(params, "RULES", ()))


def validate_fields(instance: Any) -> None:
    """Raise ValueError naming the first ``param()`` field whose value breaks its declared rule, then
    the first of the dataclass's ``RULES`` its values break."""
    for field, info in param_fields(instance):
        reason = field_refusal(field.name, getattr(instance, field.name), field.default, info)
        if reason is not None:
            raise ValueError(reason)
    values = {field.name: getattr(instance, field.name) for field in dataclasses.fields(instance)}
    reason = rules_refusal(rules_of(instance), values)
    if reason is not None:
        raise ValueError(reason)


def _shown(value: Any) -> str:
    """A value as a user typed it: an enum by its value, a string quoted."""
    if isinstance(value, Enum):
        value = value.value
    return repr(value) if isinstance(value, str) else str(value)


def field_refusal(name: str, value: Any, default: Any, info: ParamInfo) -> str | None:
    """Why ``value`` breaks the rule of the field ``name`` (whose default gives its type), or None."""
    if info.choices:
        return None if value in info.choices else f"{name}: {value!r} is not one of {', '.join(info.choices)}"
    if isinstance(default, bool):
        return None if isinstance(value, bool) else f"{name}: {value!r} is not a bool"
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            return f"{name}: {value!r} is not an integer"
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return f"{name}: {value!r} is not a number"
        if not math.isfinite(value):
            return f"{name}: {value!r} must be finite"
    elif isinstance(default, str):
        return None if isinstance(value, str) else f"{name}: {value!r} is not a string"
    return _range_refusal(name, value, info)


def _range_refusal(name: str, value: Any, info: ParamInfo) -> str | None:
    low, high = info.min, info.max
    if low is not None and (value <= low if info.min_exclusive else value < low):
        if high is None:
            return f"{name}: {value!r} must be {'>' if info.min_exclusive else '>='} {low}"
        return f"{name}: {value!r} must lie in {'(' if info.min_exclusive else '['}{low}, {high}]"
    if high is not None and value > high:
        return f"{name}: {value!r} must be <= {high}" if low is None else f"{name}: {value!r} must lie in [{low}, {high}]"
    return None
