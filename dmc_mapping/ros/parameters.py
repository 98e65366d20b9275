"""Declarative node parameters: descriptors with ranges and choices, validation, runtime apply.

Each node lists its parameters once as ``ParamSpec``s. ``ParameterSet`` declares them with
descriptors (so ``ros2 param describe`` shows ranges), refuses an invalid change with a reason
(range, choice, or a node's cross-field rule) and hands accepted changes to the node after they
are set, so a new threshold really applies from the next frame.

A node parameter that mirrors a field of a core parameter dataclass (``SamplerParams``,
``MemorabilityParams``, ...) is not written here again: ``DataclassParameters`` makes its
``ParamSpec`` from the field's ``core.parameters.param()`` declaration and builds the validated
dataclass back from the node's values, so default, description and rule have one source.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, Generic, Protocol, TypeVar

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from dmc_mapping.core.parameters import param_fields

ParamValue = bool | int | float | str | list[str]


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: ParamValue
    description: str
    min: float | int | None = None
    max: float | int | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False
    min_exclusive: bool = False  # the value must be above min (a ROS range cannot say so: the check does)

    def descriptor(self) -> ParameterDescriptor:
        text = self.description
        if self.choices:
            text = f"{text} One of: {', '.join(self.choices)}."
        descriptor = ParameterDescriptor(
            name=self.name, type=self._type(), description=text, read_only=self.read_only
        )
        if self.choices:
            descriptor.additional_constraints = f"one of {', '.join(self.choices)}"
        elif self.min_exclusive:
            descriptor.additional_constraints = f"greater than {self.min}"
        if self.min is not None or self.max is not None:
            if isinstance(self.default, bool) or not isinstance(self.default, int | float):
                raise TypeError(f"parameter {self.name}: a range needs a numeric default")
            if isinstance(self.default, int):
                low, high = int(_bound(self.min, -(2**63))), int(_bound(self.max, 2**63 - 1))
                descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=0)]
            else:
                low, high = float(_bound(self.min, -1.7e308)), float(_bound(self.max, 1.7e308))
                descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high, step=0.0)]
        return descriptor

    def check(self, value: object) -> str | None:
        """The reason ``value`` is refused, or None. rclpy checks type and range too; this adds choices."""
        if self.choices and value not in self.choices:
            return f"{self.name} must be one of {', '.join(self.choices)}, not {value!r}"
        if isinstance(value, int | float) and not isinstance(value, bool):
            if self.min is not None and self.min_exclusive and value <= self.min:
                return f"{self.name} must be > {self.min}, not {value}"
            if self.min is not None and value < self.min:
                return f"{self.name} must be >= {self.min}, not {value}"
            if self.max is not None and value > self.max:
                return f"{self.name} must be <= {self.max}, not {value}"
        return None

    def _type(self) -> int:
        if isinstance(self.default, bool):
            return ParameterType.PARAMETER_BOOL
        if isinstance(self.default, int):
            return ParameterType.PARAMETER_INTEGER
        if isinstance(self.default, float):
            return ParameterType.PARAMETER_DOUBLE
        if isinstance(self.default, str):
            return ParameterType.PARAMETER_STRING
        return ParameterType.PARAMETER_STRING_ARRAY


class ValidatedParams(Protocol):
    """A core parameter dataclass: ``validate()`` raises ValueError naming the faulty field."""

    def validate(self) -> None: ...


P = TypeVar("P", bound=ValidatedParams)


class DataclassParameters(Generic[P]):
    """The node parameters that mirror a core parameter dataclass's ``param()`` fields.

    ``prefix`` and ``names`` (field -> parameter name) say what the node calls a field,
    ``fields`` picks the fields the node exposes (the others keep their defaults), and
    ``overrides`` (field -> ``ParamSpec`` attributes) states what the node alone adds, e.g. narrower
    ``choices``. ``specs()`` goes into the node's ``ParamSpec`` table, ``build(values)`` makes the
    validated dataclass from the node's values (ValueError names the field), and
    ``parameter_names`` tells whether a change concerns it::

        SAMPLER = DataclassParameters(SamplerParams)
        HOG = DataclassParameters(HogParams, prefix="hog_", names={"win_stride": "hog_stride"})
        PARAMETERS = (ParamSpec("image_topic", ...), *SAMPLER.specs(), ...)
        sampler = KeyframeSampler(SAMPLER.build(parameter_set.values))
    """

    def __init__(
        self,
        params_type: type[P],
        *,
        prefix: str = "",
        names: Mapping[str, str] | None = None,
        fields: Sequence[str] | None = None,
        overrides: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> None:
        declared = {field.name: (field, info) for field, info in param_fields(params_type)}
        chosen = tuple(declared) if fields is None else tuple(fields)
        unknown = (set(chosen) | set(names or {}) | set(overrides or {})) - set(declared)
        if unknown:
            raise TypeError(f"{params_type.__name__} declares no param() field {', '.join(sorted(unknown))}")
        self._type = params_type
        self._declared = {name: declared[name] for name in chosen}
        self._names = {name: (names or {}).get(name, prefix + name) for name in chosen}
        self._overrides = dict(overrides or {})

    @property
    def parameter_names(self) -> frozenset[str]:
        return frozenset(self._names.values())

    def specs(self) -> tuple[ParamSpec, ...]:
        """One ``ParamSpec`` per exposed field, in declaration order."""
        specs = []
        for name, (field, info) in self._declared.items():
            default = field.default.value if isinstance(field.default, Enum) else field.default
            spec = ParamSpec(self._names[name], default, info.description, info.min, info.max, info.choices,
                             info.read_only, info.min_exclusive)  # fmt: skip
            specs.append(dataclasses.replace(spec, **self._overrides.get(name, {})))
        return tuple(specs)

    def build(self, values: Mapping[str, object]) -> P:
        """The dataclass of the node's values, validated by its own ``validate()``."""
        params = self._type(**{name: values[self._names[name]] for name in self._declared})
        params.validate()
        return params


class StartUpParameters:
    """The read-only parameters of a node's table (topics, the map path, ...): what its subscriptions
    and stores are made from. A managed node declares them writable, so they may change between
    cleanup and configure, and refuses a change while it is configured, as a plain node refuses it
    always (rclpy's read-only)."""

    def __init__(self, specs: Sequence[ParamSpec]) -> None:
        self._specs = tuple(specs)
        self.names = tuple(spec.name for spec in specs if spec.read_only)

    def specs(self, managed: bool) -> tuple[ParamSpec, ...]:
        return tuple(dataclasses.replace(spec, read_only=False) for spec in self._specs) if managed else self._specs

    def refusal(self, candidate: Mapping[str, object], current: Mapping[str, object]) -> str | None:
        """Why a running node refuses to change ``current`` to ``candidate``, or None."""
        fixed = [name for name in self.names if candidate[name] != current[name]]
        if fixed:
            return f"{', '.join(fixed)} can change only while the node is unconfigured (cleanup, set, configure)"
        return None


def _bound(value: float | int | None, fallback: float | int) -> float | int:
    return fallback if value is None else value


class ParameterSet:
    """The declared parameters of one node and their current, always valid, values."""

    def __init__(
        self,
        node: Node,
        specs: Sequence[ParamSpec],
        on_change: Callable[[dict[str, object]], None] | None = None,
        validate: Callable[[Mapping[str, object]], str | None] | None = None,
    ) -> None:
        self._node = node
        self._specs = {spec.name: spec for spec in specs}
        self._on_change = on_change
        self._validate = validate
        self._lock = threading.Lock()
        self._pending: dict[str, object] = {}
        for spec in specs:
            # An empty list cannot tell rclpy its element type: declare it typed instead.
            initial = Parameter.Type.STRING_ARRAY if spec.default == [] else spec.default
            node.declare_parameter(spec.name, initial, spec.descriptor())
            try:
                node.get_parameter(spec.name)
            except ParameterUninitializedException:
                node.set_parameters([Parameter(spec.name, Parameter.Type.STRING_ARRAY, [])])
        self.values: dict[str, object] = {
            name: _plain(node.get_parameter(name).value, spec.default) for name, spec in self._specs.items()
        }
        reason = self._refusal(self.values)
        if reason is not None:
            raise ValueError(f"{node.get_name()}: invalid parameters: {reason}")
        node.add_on_set_parameters_callback(self._check_change)
        node.add_post_set_parameters_callback(self._apply_change)

    def __getitem__(self, name: str) -> object:
        return self.values[name]

    def _refusal(self, candidate: Mapping[str, object]) -> str | None:
        for name, value in candidate.items():
            reason = self._specs[name].check(value)
            if reason is not None:
                return reason
        return self._validate(candidate) if self._validate is not None else None

    def _check_change(self, parameters: list[Parameter]) -> SetParametersResult:
        ours = {p.name: _plain(p.value, self._specs[p.name].default) for p in parameters if p.name in self._specs}
        if not ours:
            return SetParametersResult(successful=True)
        candidate = {**self.values, **ours}
        reason = self._refusal(candidate)
        if reason is not None:
            self._node.get_logger().warning(f"parameter change refused: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _apply_change(self, parameters: list[Parameter]) -> None:
        changed = {p.name: _plain(p.value, self._specs[p.name].default) for p in parameters if p.name in self._specs}
        if not changed:
            return
        with self._lock:
            self.values = {**self.values, **changed}
        self._node.get_logger().info(
            "parameters applied: " + ", ".join(f"{k}={v!r}" for k, v in changed.items())
        )
        if self._on_change is not None:
            self._on_change(changed)


def _plain(value: object, default: ParamValue) -> object:
    """rclpy returns arrays as array.array or tuples and an unset array as None; the node sees lists."""
    if value is None and isinstance(default, list):
        return []
    if isinstance(value, str | bool | int | float) or value is None:
        return value
    return list(value)  # type: ignore[call-overload]
