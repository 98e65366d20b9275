"""Declarative node parameters: descriptors with ranges and choices, validation, runtime apply.

Each node lists its parameters once as ``ParamSpec``s. ``ParameterSet`` declares them with
descriptors (so ``ros2 param describe`` shows ranges and the rules between parameters), refuses an
invalid change with a reason (range, choice, a ``core.parameters.Rule`` between parameters, or a
node's own check) and hands accepted changes to the node after they are set, so a new threshold
really applies from the next frame. Overrides the node does not declare (a typo in a params file)
are named in one warning at start-up: rclpy would ignore them without a word.

Params files as rcl reads them (pure functions, for ``dmc-mapping run`` and the launch file): a
section applies to a node when its key, read as a pattern (``/*`` one namespace level, ``/**`` any
number), matches the node's fully qualified name, in file order; ``read_params_file`` refuses a
file rcl could not read in one line; ``for_any_namespace`` reads a plain ``node:`` key as
``/**/node:`` (what launch users expect of a file keyed by node names); ``route_parameter_rules``
gives each node the ``-p node:name:=value`` rules meant for it, which rcl matches only outside a
namespace.

A node parameter that mirrors a field of a core parameter dataclass (``SamplerParams``,
``MemorabilityParams``, ...) is not written here again: ``DataclassParameters`` makes its
``ParamSpec`` from the field's ``core.parameters.param()`` declaration and builds the validated
dataclass back from the node's values, so default, description and rule have one source; the
dataclass's ``RULES`` come along, spelt with the node's parameter names.
"""

from __future__ import annotations

import dataclasses
import re
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

import yaml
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

from dmc_mapping.core.parameters import Rule, field_refusal, param_fields, rules_of, rules_refusal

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
    constraints: tuple[str, ...] = ()  # the rules between this parameter and others, as ``Rule.text`` says them

    def descriptor(self) -> ParameterDescriptor:
        text = self.description
        if self.choices:
            text = f"{text} One of: {', '.join(self.choices)}."
        descriptor = ParameterDescriptor(
            name=self.name, type=self._type(), description=text, read_only=self.read_only
        )
        constraints = list(self.constraints)
        if self.choices:
            constraints.insert(0, f"one of {', '.join(self.choices)}")
        elif self.min_exclusive:
            constraints.insert(0, f"greater than {self.min}")
        descriptor.additional_constraints = "; ".join(constraints)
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
        # the rules between exposed fields, in the node's names; a rule on a hidden field stays the dataclass's
        renames = {name: self._names.get(name, name) for name in declared}
        self.rules = tuple(rule.renamed(renames) for rule in rules_of(params_type) if set(rule.names) <= set(chosen))

    @property
    def parameter_names(self) -> frozenset[str]:
        return frozenset(self._names.values())

    def specs(self) -> tuple[ParamSpec, ...]:
        """One ``ParamSpec`` per exposed field, in declaration order, with the rules that name it."""
        specs = []
        for name, (field, info) in self._declared.items():
            default = field.default.value if isinstance(field.default, Enum) else field.default
            spec = ParamSpec(self._names[name], default, info.description, info.min, info.max, info.choices,
                             info.read_only, info.min_exclusive, constraints_of(self.rules, self._names[name]))  # fmt: skip
            specs.append(dataclasses.replace(spec, **self._overrides.get(name, {})))
        return tuple(specs)

    def build(self, values: Mapping[str, object]) -> P:
        """The dataclass of the node's values; ValueError names the parameter (the node's name for it)
        or the rule they break, then the dataclass's own ``validate()`` has the last word."""
        params = self._type(**{name: values[self._names[name]] for name in self._declared})
        reason = self._refusal(params)
        if reason is not None:
            raise ValueError(reason)
        params.validate()
        return params

    def _refusal(self, params: P) -> str | None:
        for name, (field, info) in self._declared.items():
            reason = field_refusal(self._names[name], getattr(params, name), field.default, info)
            if reason is not None:
                return reason
        return rules_refusal(self.rules, {self._names[name]: getattr(params, name) for name in self._declared})


def constraints_of(rules: Sequence[Rule], name: str) -> tuple[str, ...]:
    """The texts of the rules that name parameter ``name``: its constraints for ``ros2 param describe``."""
    return tuple(rule.text for rule in rules if name in rule.names)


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
        rules: Sequence[Rule] = (),
    ) -> None:
        """``rules`` are the node's rules between parameters no dataclass holds (``DataclassParameters``
        brings its own through ``validate``'s ``build``); each is checked before ``validate``."""
        self._node = node
        self._rules = tuple(rules)
        unknown = {name for rule in self._rules for name in rule.names} - {spec.name for spec in specs}
        if unknown:
            raise TypeError(f"rules name parameters the node does not declare: {', '.join(sorted(unknown))}")
        specs = [dataclasses.replace(spec, constraints=(*spec.constraints, *constraints_of(self._rules, spec.name)))
                 for spec in specs]  # fmt: skip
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
        unknown = unknown_overrides(node)
        if unknown:
            node.get_logger().warning(
                f"ignoring parameters this node does not have: {', '.join(unknown)} (given by a params file or -p; "
                f"ros2 param list {node.get_fully_qualified_name()} shows the node's own)"
            )
        node.add_on_set_parameters_callback(self._check_change)
        node.add_post_set_parameters_callback(self._apply_change)

    def __getitem__(self, name: str) -> object:
        return self.values[name]

    def _refusal(self, candidate: Mapping[str, object]) -> str | None:
        for name, value in candidate.items():
            reason = self._specs[name].check(value)
            if reason is not None:
                return reason
        reason = rules_refusal(self._rules, candidate)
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


def unknown_overrides(node: Node) -> list[str]:
    """The names of the parameter overrides rcl matched to ``node`` (params files, ``-p``, launch) that
    it has not declared, sorted. rclpy keeps the overrides privately (``Node._parameter_overrides``);
    without it nothing is reported."""
    overrides = getattr(node, "_parameter_overrides", {})
    return sorted(name for name in overrides if not node.has_parameter(name))


def _plain(value: object, default: ParamValue) -> object:
    """rclpy returns arrays as array.array or tuples and an unset array as None; the node sees lists."""
    if value is None and isinstance(default, list):
        return []
    if isinstance(value, str | bool | int | float) or value is None:
        return value
    return list(value)  # type: ignore[call-overload]


# --- params files and -p rules, as rcl matches them --------------------------------------------

#: the key under a node's section that holds its parameters
ROS_PARAMETERS = "ros__parameters"


def read_params_file(path: str | Path) -> dict[str, object]:
    """A ROS 2 params file as a mapping of node keys to sections; ValueError in one line when it is
    missing, not YAML, or not shaped as rcl reads it (``<node>: {ros__parameters: {...}}``)."""
    try:
        document = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
    except OSError as error:
        raise ValueError(f"cannot read params file {path}: {error.strerror or error}") from None
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ValueError(f"params file {path} is not valid YAML: {error.problem}{where}") from None
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise ValueError(f"params file {path} is not valid YAML: {error}") from None
    if not isinstance(document, dict):
        raise ValueError(f"params file {path}: the top level must map node names to sections, not {document!r:.40}")
    for key, section in document.items():
        if not isinstance(section, dict) or not isinstance(section.get(ROS_PARAMETERS) or {}, dict):
            raise ValueError(f"params file {path}: section {key!r} must hold a {ROS_PARAMETERS} mapping")
    return document


def node_key_matches(key: str, fully_qualified_name: str) -> bool:
    """Whether a params-file key names a node, as rcl decides: a leading ``/`` is implied, ``/*`` is one
    namespace level and ``/**`` any number (so ``/**/mapper`` matches ``/mapper`` and ``/a/b/mapper``)."""
    pattern = key if key.startswith("/") else f"/{key}"
    return re.fullmatch(re.escape(pattern).replace(r"/\*", r"(/\w+)").replace(r"\*", "*"), fully_qualified_name) is not None


def for_any_namespace(document: Mapping[str, object]) -> dict[str, object]:
    """``document`` as a file keyed by node names is meant: each node section keyed without a namespace
    (``mapper``, ``/mapper``) keyed ``/**/mapper`` (merged into a ``/**/mapper`` section already there),
    and the sections that name a namespace (``/robot1/mapper``, ``/*/mapper``) after all the others,
    so a robot's own section wins over the general ones; otherwise the file's order (rcl's precedence)."""
    general: dict[str, object] = {}
    specific: dict[str, object] = {}
    for key, section in document.items():
        key = str(key)
        if _plain_node_key(key, section):
            key = f"/**/{key.strip('/')}"
        target = general if _applies_outside_namespaces(key) else specific
        if key in target and isinstance(section, Mapping) and isinstance(target[key], Mapping):
            earlier = target[key].get(ROS_PARAMETERS) or {}  # type: ignore[union-attr]
            section = {**section, ROS_PARAMETERS: {**earlier, **(section.get(ROS_PARAMETERS) or {})}}
        target[key] = section
    return {**general, **specific}


def file_parameters(document: Mapping[str, object], fully_qualified_name: str) -> dict[str, object]:
    """The parameters a params file gives one node: every matching section, later ones winning."""
    merged: dict[str, object] = {}
    for key, section in document.items():
        if isinstance(section, Mapping) and node_key_matches(str(key), fully_qualified_name):
            merged.update(section.get(ROS_PARAMETERS) or {})
    return merged


def route_parameter_rules(ros_args: Sequence[str], nodes: Sequence[str]) -> tuple[list[str], dict[str, list[str]]]:
    """(the arguments for every node, ``-p name:=value`` per node of ``nodes``): each ``-p node:name:=value``
    for one of ``nodes`` becomes that node's own ``-p name:=value``, which applies in any namespace (rcl
    matches a ``-p`` node prefix against the node's name only outside a namespace, and takes no wildcard)."""
    shared: list[str] = []
    own: dict[str, list[str]] = {name: [] for name in nodes}
    arguments = iter(ros_args)
    for argument in arguments:
        if argument in ("-p", "--param"):
            rule = next(arguments, "")
            target, assigned, value = rule.partition(":=")
            node, prefixed, name = target.partition(":")
            if assigned and prefixed and node in own and name:
                own[node] += [argument, f"{name}:={value}"]
                continue
            shared += [argument, rule]
        else:
            shared.append(argument)
    return shared, own


def _applies_outside_namespaces(key: str) -> bool:
    """Whether a key matches a node without a namespace (``/**``, ``/*``, ``/**/mapper``, ``mapper``)."""
    name = key.rstrip("/").rsplit("/", 1)[-1]
    return node_key_matches(key, f"/{'node' if '*' in name else name}")


def _plain_node_key(key: str, section: object) -> bool:
    name = key.strip("/")
    return bool(name) and "/" not in name and "*" not in name and isinstance(section, Mapping) and ROS_PARAMETERS in section

