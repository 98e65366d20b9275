"""core.parameters: one declaration per parameter on a dataclass field, one validation rule, and the
rules between parameters (each refuses what breaks it, and only that)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import ClassVar

import pytest

from dmc_mapping.core.parameters import (
    Rule,
    coerce_choices,
    param,
    param_fields,
    rules_of,
    rules_refusal,
    validate_fields,
)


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


# --- rules between parameters -------------------------------------------------------------------


@dataclass(frozen=True)
class RangeParams:
    low: float = param(1.0, "Lower end.", min=0.0)
    high: float = param(2.0, "Upper end; 0 = open.", min=0.0)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("low <= high, or high 0 (open)", ("low", "high"), lambda low, high: high == 0 or low <= high),
    )


def test_a_rule_refuses_with_its_text_and_the_values_that_broke_it() -> None:
    validate_fields(RangeParams(low=5.0, high=0.0))
    with pytest.raises(ValueError) as refused:
        validate_fields(RangeParams(low=5.0))
    assert str(refused.value) == "low <= high, or high 0 (open) (got low 5.0, high 2.0)"
    with pytest.raises(ValueError, match=r"high: -1\.0 must be >= 0\.0"):  # a field's own rule first
        validate_fields(RangeParams(low=5.0, high=-1.0))
    (rule,) = rules_of(RangeParams)
    assert rule.refusal({"low": 1.0}) is None  # not this table's rule
    renamed = rule.renamed({"low": "range_low", "high": "range_high"})
    assert renamed.text == "range_low <= range_high, or range_high 0 (open)"
    assert rules_refusal([renamed], {"range_low": 3.0, "range_high": 1.0}).endswith("(got range_low 3.0, range_high 1.0)")


def _node_defaults(module) -> dict[str, object]:
    return {spec.name: spec.default for spec in module.PARAMETERS}


def _rule_cases():
    """(where, the rules, valid values, the change that breaks one rule, the rule's words): one per rule."""
    from dmc_mapping.core.localization import SearchParams
    from dmc_mapping.core.memorability import MemorabilityParams
    from dmc_mapping.core.place_descriptors import PatchNormParams
    from dmc_mapping.core.sampling import SamplerParams
    from dmc_mapping.nodes import dmc_mapper_node, localizer_node, memorability_node, scene_classifier_node

    def fields(params) -> dict[str, object]:
        return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}

    sampler, search = fields(SamplerParams()), fields(SearchParams())
    memorability, patchnorm = fields(MemorabilityParams()), fields(PatchNormParams())
    mapper, localizer = _node_defaults(dmc_mapper_node), _node_defaults(localizer_node)
    scene, scorer = _node_defaults(scene_classifier_node), _node_defaults(memorability_node)
    return [
        ("SamplerParams", SamplerParams.RULES, sampler, {"dist_min": 30.0}, "dist_min <= dist_max"),
        ("SamplerParams", SamplerParams.RULES, {**sampler, "strategy": "distance"}, {"distance_interval": 25.0},
         "distance_interval <= dist_max with strategy distance"),
        ("SearchParams", SearchParams.RULES, search, {"velocity_min": 2.0}, "velocity_min <= velocity_max"),
        ("MemorabilityParams", MemorabilityParams.RULES, memorability,
         {"w_memorability": 0.0, "w_entropy": 0.0, "w_staticity": 0.0}, "at least one of w_memorability"),
        ("MemorabilityParams", MemorabilityParams.RULES, memorability, {"entropy_radius": 8, "entropy_size": 16},
         "2 * entropy_radius + 1 <= entropy_size"),
        ("PatchNormParams", PatchNormParams.RULES, patchnorm, {"width": 60}, "patch divides width and height"),
        ("dmc_mapper_node", dmc_mapper_node.RULES, mapper, {"join_pose_wait_s": 3.0},
         "join_pose_wait_s <= join_timeout_s"),
        ("localizer_node", localizer_node.RULES, localizer, {"map_frame": ""}, "map_frame names a frame"),
        ("localizer_node", localizer_node.RULES, localizer, {"map_frame": "odom"}, "map_frame differs from odom_frame"),
        ("localizer_node", localizer_node.RULES, {**localizer, "odom_frame": "world"},
         {"map_frame": "world"}, "map_frame differs from odom_frame"),
        ("localizer_node", localizer_node.RULES, localizer, {"base_frame": "map"}, "base_frame (base_link when empty)"),
        ("localizer_node", localizer_node.RULES, localizer, {"window": 5.0}, "window > 2 * exclusion + 1"),
        ("scene_classifier_node", scene_classifier_node.RULES, scene, {"backbone": "torchvision:resnet18"},
         "needs checkpoint_path"),
        ("memorability_node", memorability_node.RULES, scorer, {"detector": "torchvision"},
         "detector torchvision needs detector_weights"),
    ]  # fmt: skip


@pytest.mark.parametrize("case", range(14))
def test_each_rule_between_parameters_refuses_what_breaks_it_and_only_that(case: int) -> None:
    cases = _rule_cases()
    assert len(cases) == 14  # one test per rule: a new rule needs its case here
    where, rules, valid, change, words = cases[case]
    assert rules_refusal(rules, valid) is None, where
    reason = rules_refusal(rules, {**valid, **change})
    assert reason is not None and words in reason, (where, reason)
    assert all(f"{name} " in reason.partition("(got ")[2] for name in change), reason  # it names the values


def test_rules_that_allow_their_exceptions() -> None:
    from dmc_mapping.core.sampling import SamplerParams, Strategy

    SamplerParams(dist_min=30.0, dist_max=0.0).validate()  # no coverage fallback: nothing to order
    SamplerParams(strategy=Strategy.DMC, distance_interval=25.0).validate()  # the interval only spaces 'distance'
    with pytest.raises(ValueError, match="dist_min <= dist_max"):
        SamplerParams(dist_min=30.0).validate()


@pytest.mark.ros
def test_every_node_refuses_a_change_that_breaks_a_rule_and_says_why(tmp_path) -> None:
    """The rules are hooked up: a parameter change that breaks one is refused at set time with the reason
    (``ros2 param set`` prints it) and the value stays; ``ros2 param describe`` lists the rule."""
    from rclpy.parameter import Parameter

    from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode
    from dmc_mapping.nodes.localizer_node import LocalizerNode
    from dmc_mapping.nodes.memorability_node import MemorabilityNode
    from dmc_mapping.nodes.scene_classifier_node import SceneClassifierNode
    from dmc_mapping.ros.harness import RosHarness

    nodes = [
        (SceneClassifierNode, {"backbone": "tiny"}, [("backbone", "torchvision:resnet18")], "needs checkpoint_path"),
        (MemorabilityNode, {"w_memorability": 0.0, "w_staticity": 0.0}, [("w_entropy", 0.0)],
         "at least one of w_memorability, w_entropy, w_staticity > 0"),
        (DmcMapperNode, {"map_path": str(tmp_path / "map.db")}, [("dist_min", 30.0)], "dist_min <= dist_max"),
        (LocalizerNode, {"map_path": str(tmp_path / "absent.db"), "map_retry_s": 3600.0}, [("map_frame", "odom")],
         "map_frame differs from odom_frame"),
    ]  # fmt: skip
    with RosHarness("rules_host", spin_in_thread=False) as host:
        for node_class, parameters, change, words in nodes:
            node = host.add_node(node_class, parameters)
            (name, value), = change
            before = node.get_parameter(name).value
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and words in result.reason, (node.get_name(), result.reason)
            assert node.get_parameter(name).value == before
            assert words[:20] in node.describe_parameter(name).additional_constraints


@pytest.mark.ros
@pytest.mark.parametrize(
    ("make", "ros_args", "words"),
    [
        (None, ["-p", "dmc_mapper_node:dist_max:=abc"], "dist_max"),  # a wrong type
        (lambda tmp: (tmp / "adir").mkdir(), ["-p", "dmc_mapper_node:map_path:=adir"], "is a directory"),
        (lambda tmp: (tmp / "p.yaml").write_text("dmc_mapper_node:\n  ros__parameters:\n    dist_max: [1\n"), [],
         "p.yaml is not valid YAML"),
        (lambda tmp: (tmp / "p.yaml").write_text("dmc_mapper_node:\n  ros__parameters:\n    dist_min: 30.0\n"), [],
         "dist_min <= dist_max"),
        (None, ["-p", "dmc_mapper_node:dist_max:=[1, b]"], "cannot start"),  # a value rcl cannot parse
        (lambda tmp: (tmp / "q.yaml").write_text("a: [1\n"), ["--params-file", "q.yaml"], "q.yaml is not valid YAML"),
    ],
    ids=["wrong_type", "directory_map_path", "yaml_syntax", "broken_rule", "unparsable_value", "ros_args_params_file"],
)
def test_dmc_mapping_run_refuses_bad_parameters_in_one_line(make, ros_args: list[str], words: str, tmp_path) -> None:
    import subprocess
    import sys

    if make is not None:
        make(tmp_path)
    files = ["--params-file", str(tmp_path / "p.yaml")] if (tmp_path / "p.yaml").exists() else []
    command = [sys.executable, "-m", "dmc_mapping.cli", "run", "--nodes", "dmc_mapper_node", *files,
               "--ros-args", "-p", f"dmc_mapper_node:map_path:={tmp_path / 'map.db'}", *ros_args]  # fmt: skip
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("dmc-mapping run: ")]
    assert len(lines) == 1 and words in lines[0], result.stderr
    assert "Traceback" not in result.stderr + result.stdout


# --- params files and -p rules as rcl matches them ----------------------------------------------


@pytest.mark.parametrize(
    ("key", "matches"),
    [
        ("dmc_mapper_node", {"/dmc_mapper_node"}),
        ("/dmc_mapper_node", {"/dmc_mapper_node"}),
        ("/**/dmc_mapper_node", {"/dmc_mapper_node", "/robot1/dmc_mapper_node", "/fleet/robot2/dmc_mapper_node"}),
        ("/**", {"/dmc_mapper_node", "/robot1/dmc_mapper_node", "/fleet/robot2/dmc_mapper_node", "/robot1/localizer_node"}),
        ("/*/dmc_mapper_node", {"/robot1/dmc_mapper_node"}),
        ("/robot1/dmc_mapper_node", {"/robot1/dmc_mapper_node"}),
        ("/robot1/*", {"/robot1/dmc_mapper_node", "/robot1/localizer_node"}),
    ],
)
def test_params_file_keys_match_nodes_as_rcl_does(key: str, matches: set[str]) -> None:
    """rcl's rule (rclpy's node.cpp): a leading / implied, /* one level, /** any number of levels."""
    from dmc_mapping.ros.parameters import node_key_matches

    names = {"/dmc_mapper_node", "/robot1/dmc_mapper_node", "/fleet/robot2/dmc_mapper_node", "/robot1/localizer_node"}
    assert {name for name in names if node_key_matches(key, name)} == matches


def test_plain_node_keys_are_read_for_any_namespace_and_a_namespace_s_own_section_wins() -> None:
    from dmc_mapping.ros.parameters import file_parameters, for_any_namespace

    document = {
        "/robot1/dmc_mapper_node": {"ros__parameters": {"dist_max": 7.0}},
        "/**": {"ros__parameters": {"use_sim_time": True, "dist_max": 1.0}},
        "dmc_mapper_node": {"ros__parameters": {"dist_max": 9.0, "keyframe_history": 42}},
        "/**/dmc_mapper_node": {"ros__parameters": {"keyframe_history": 43}},
    }
    read = for_any_namespace(document)
    assert list(read) == ["/**", "/**/dmc_mapper_node", "/robot1/dmc_mapper_node"]
    assert file_parameters(read, "/robot1/dmc_mapper_node") == {"use_sim_time": True, "dist_max": 7.0,
                                                                 "keyframe_history": 43}  # fmt: skip
    assert file_parameters(read, "/robot2/dmc_mapper_node") == {"use_sim_time": True, "dist_max": 9.0,
                                                                 "keyframe_history": 43}  # fmt: skip
    assert file_parameters(document, "/robot2/dmc_mapper_node") == {"use_sim_time": True, "dist_max": 1.0,
                                                                     "keyframe_history": 43}  # rcl alone  # fmt: skip


def test_node_prefixed_rules_go_to_their_node_and_the_others_stay_for_every_node() -> None:
    from dmc_mapping.ros.parameters import route_parameter_rules

    shared, own = route_parameter_rules(
        ["-r", "__ns:=/robot9", "-p", "dmc_mapper_node:map_path:=x1.db", "-p", "threads:=2", "--param",
         "localizer_node:map_path:=/maps/a:b.db", "-p", "other_node:x:=1", "--params-file", "p.yaml"],
        ["dmc_mapper_node", "localizer_node"],
    )  # fmt: skip
    assert shared == ["-r", "__ns:=/robot9", "-p", "threads:=2", "-p", "other_node:x:=1", "--params-file", "p.yaml"]
    assert own == {"dmc_mapper_node": ["-p", "map_path:=x1.db"], "localizer_node": ["--param", "map_path:=/maps/a:b.db"]}


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("dmc_mapper_node:\n  ros__parameters:\n    dist_max: [1\n", "is not valid YAML: expected ',' or ']'"),
        ("- 1\n- 2\n", "the top level must map node names to sections"),
        ("dmc_mapper_node: 3\n", "section 'dmc_mapper_node' must hold a ros__parameters mapping"),
        ("dmc_mapper_node:\n  ros__parameters: [1]\n", "must hold a ros__parameters mapping"),
    ],
)
def test_an_unreadable_params_file_is_refused_in_one_line(text: str, words: str, tmp_path) -> None:
    from dmc_mapping.ros.parameters import read_params_file

    path = tmp_path / "p.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as refused:
        read_params_file(path)
    assert words in str(refused.value) and "\n" not in str(refused.value)
    assert read_params_file(_written(tmp_path / "empty.yaml", "")) == {}


def _written(path, text: str):
    path.write_text(text)
    return path
