"""The launch file, expanded for given launch arguments into the nodes it would start: with the real
``launch``/``launch_ros`` where they are importable (a full ROS install), else with stand-ins that
record what the file builds (this pip environment has neither). Both answer the same questions:
which executables, in which namespace, with which parameters."""

from __future__ import annotations

import ast
import importlib.util
import itertools
import sys
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

LAUNCH_FILE = Path(__file__).resolve().parents[1] / "launch" / "dmc_mapping.launch.py"
NODES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")
MAP_NODES = ("dmc_mapper_node", "localizer_node")
ISSUE_ARGUMENTS = {"namespace", "params_file", "map_path", "scene_classes_dir", "image_topic", "image_transport",
                   "use_sim_time", "managed"}


@dataclass(frozen=True)
class Started:
    """One node the launch would start."""

    executable: str
    name: str
    namespace: str  # absolute, "" when none
    parameters: dict[str, object]
    lifecycle: bool


def _real_launch_available() -> bool:
    spec = importlib.util.find_spec("launch_ros")
    launch = importlib.util.find_spec("launch")
    # the repository's own launch/ folder is a namespace package (no origin), not the launch library
    return spec is not None and launch is not None and launch.origin is not None


def _load_launch_file() -> types.ModuleType:
    spec = importlib.util.spec_from_file_location("dmc_mapping_launch_under_test", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --- stand-ins for launch / launch_ros: they keep what they are given -----------------------------


class _Context:
    def __init__(self) -> None:
        self.launch_configurations: dict[str, str] = {}


class _Recorded:
    def __init__(self, *args: object, **kwargs: object) -> None:
        self.args, self.kwargs = args, kwargs


class _DeclareLaunchArgument(_Recorded):
    def __init__(self, name: str, default_value: str | None = None, description: str = "") -> None:
        super().__init__(name)
        self.name, self.default_value = name, default_value


class _LaunchConfiguration(_Recorded):
    def perform(self, context: _Context) -> str:
        return context.launch_configurations[self.args[0]]


class _OpaqueFunction(_Recorded):
    def execute(self, context: _Context) -> list:
        return self.kwargs["function"](context)


class _Node(_Recorded):
    pass


class _LifecycleNode(_Node):
    def __init__(self, *, name: str, namespace: str, **kwargs: object) -> None:  # launch_ros requires both
        super().__init__(name=name, namespace=namespace, **kwargs)


class _ParameterValue(_Recorded):
    def __init__(self, value: object, *, value_type: type) -> None:
        super().__init__(value)
        self.value, self.value_type = value, value_type


def _stub_modules() -> dict[str, types.ModuleType]:
    def module(name: str, **attributes: object) -> types.ModuleType:
        created = types.ModuleType(name)
        created.__dict__.update(attributes)
        return created

    return {
        "launch": module("launch"),
        "launch.actions": module("launch.actions", DeclareLaunchArgument=_DeclareLaunchArgument,
                                 GroupAction=_Recorded, OpaqueFunction=_OpaqueFunction),
        "launch.launch_context": module("launch.launch_context", LaunchContext=_Context),
        "launch.launch_description": module("launch.launch_description", LaunchDescription=_Recorded),
        "launch.substitutions": module("launch.substitutions", LaunchConfiguration=_LaunchConfiguration),
        "launch_ros": module("launch_ros"),
        "launch_ros.actions": module("launch_ros.actions", Node=_Node, LifecycleNode=_LifecycleNode,
                                     PushRosNamespace=_Recorded),
        "launch_ros.parameter_descriptions": module("launch_ros.parameter_descriptions", ParameterValue=_ParameterValue),
    }


def _expand_stubbed(module: types.ModuleType, arguments: dict[str, str]) -> list[Started]:
    description = module.generate_launch_description()
    context = _Context()
    actions = []
    for entity in description.args[0]:
        if isinstance(entity, _DeclareLaunchArgument):
            context.launch_configurations[entity.name] = arguments.get(entity.name, entity.default_value)
        else:
            actions.extend(entity.execute(context))
    started = []
    for group in actions:
        namespace = ""
        for action in group.args[0]:
            if isinstance(action, _Node):
                parameters: dict[str, object] = {}
                for item in action.kwargs["parameters"]:
                    parameters.update(
                        {k: v.value_type(v.value) if isinstance(v, _ParameterValue) else v for k, v in item.items()}
                    )
                started.append(Started(action.kwargs["executable"], action.kwargs["name"],
                                       "/".join(filter(None, (namespace, action.kwargs["namespace"]))),
                                       parameters, isinstance(action, _LifecycleNode)))
            else:  # PushRosNamespace
                namespace = "/" + action.args[0].strip("/")
    return started


# --- the real thing ---------------------------------------------------------------------------


def _expand_real(module: types.ModuleType, arguments: dict[str, str]) -> list[Started]:
    from launch.action import Action
    from launch.launch_context import LaunchContext
    from launch.substitutions import TextSubstitution
    from launch.utilities import perform_substitutions
    from launch_ros.actions import LifecycleNode, Node

    context = LaunchContext()
    context.launch_configurations.update(arguments)
    started = []

    def visit(entities: list) -> None:
        for entity in entities:
            if isinstance(entity, Node):
                entity._perform_substitutions(context)  # what execute() does before starting the process
                # plain-text parts only: the executable and the ros-specific arguments resolve at start
                command = [
                    perform_substitutions(context, part) if all(isinstance(s, TextSubstitution) for s in part) else ""
                    for part in entity.cmd
                ]
                parameters: dict[str, object] = {}
                for flag, value in itertools.pairwise(command):
                    if flag == "--params-file":
                        # launch_ros writes list values as !!python/tuple, which FullLoader reads
                        for section in yaml.load(Path(value).read_text(), Loader=yaml.FullLoader).values():
                            parameters.update(section["ros__parameters"])
                started.append(Started(entity.node_executable, entity.node_name.rsplit("/", 1)[-1],
                                       entity.expanded_node_namespace.rstrip("/"), parameters,
                                       isinstance(entity, LifecycleNode)))
                continue
            if isinstance(entity, Action):  # declared arguments set their defaults, scopes push and pop
                returned = entity.execute(context)
                if returned:
                    visit(list(returned))
            visit(list(entity.get_sub_entities()))

    visit(module.generate_launch_description().entities)
    return started


@pytest.fixture(params=["real", "stubbed"])
def expand(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., list[Started]]]:
    """expand(**launch_arguments) -> the nodes the launch file starts."""
    if request.param == "real":
        if not _real_launch_available():
            pytest.skip("launch/launch_ros are not importable here (no full ROS install)")
        module = _load_launch_file()
        yield lambda **arguments: _expand_real(module, arguments)
        return
    for name, stub in _stub_modules().items():
        monkeypatch.setitem(sys.modules, name, stub)
    module = _load_launch_file()
    yield lambda **arguments: _expand_stubbed(module, arguments)


@pytest.fixture
def params_file(repo_root: Path) -> str:
    return str(repo_root / "config" / "dmc_mapping.yaml")


def by_name(started: list[Started]) -> dict[str, Started]:
    return {node.name: node for node in started}


def _load_arguments() -> dict[str, tuple[str, str]]:
    """The launch file's ARGUMENTS table, read without importing launch."""
    tree = ast.parse(LAUNCH_FILE.read_text())
    value = next(
        node.value for node in tree.body
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "ARGUMENTS" for t in node.targets)
    )
    return ast.literal_eval(value)


def test_declares_the_arguments_a_robot_stack_sets_and_empty_defaults_keep_the_params_file() -> None:
    arguments = _load_arguments()
    assert set(arguments) >= ISSUE_ARGUMENTS
    assert {name: default for name, (default, _) in arguments.items() if default} == {"managed": "false"}
    assert all(description for _, description in arguments.values())


def test_empty_arguments_keep_every_value_of_the_params_file(expand: Callable[..., list[Started]], tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    chosen = {"image_topic": "front/image_raw", "odom_topic": "wheel/odom", "image_transport": "compressed",
              "use_sim_time": True}  # fmt: skip
    params.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": chosen},
        "/**/scene_classifier_node": {"ros__parameters": {"scene_classes_dir": "/data/classes"}},
        "/**/dmc_mapper_node": {"ros__parameters": {"map_path": "maps/mine.db"}},
    }))  # fmt: skip
    for namespace in ("", "robot1"):
        nodes = by_name(expand(params_file=str(params), namespace=namespace))
        for node in nodes.values():
            assert {key: node.parameters[key] for key in chosen} == chosen, (namespace, node.name)
        assert nodes["scene_classifier_node"].parameters["scene_classes_dir"] == "/data/classes"
        assert {nodes[name].parameters["map_path"] for name in MAP_NODES} == {"maps/mine.db"}
    overridden = by_name(expand(params_file=str(params), image_transport="raw", use_sim_time="false"))
    assert {node.parameters["image_transport"] for node in overridden.values()} == {"raw"}
    assert {node.parameters["use_sim_time"] for node in overridden.values()} == {False}


def test_starts_the_four_nodes_with_one_map_path(expand: Callable[..., list[Started]], params_file: str) -> None:
    nodes = by_name(expand(params_file=params_file))
    assert set(nodes) == set(NODES)
    assert {node.executable for node in nodes.values()} == set(NODES)
    with open(params_file) as stream:
        mapper_default = yaml.safe_load(stream)["/**/dmc_mapper_node"]["ros__parameters"]["map_path"]
    assert {nodes[name].parameters["map_path"] for name in MAP_NODES} == {mapper_default}
    explicit = by_name(expand(params_file=params_file, map_path="/data/run2.db"))
    assert {explicit[name].parameters["map_path"] for name in MAP_NODES} == {"/data/run2.db"}


def test_map_path_is_shared_even_when_the_params_file_disagrees(
    expand: Callable[..., list[Started]], tmp_path: Path
) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({
        "dmc_mapper_node": {"ros__parameters": {"map_path": "maps/mapper.db", "keyframe_history": 42}},
        "localizer_node": {"ros__parameters": {"map_path": "maps/other.db"}},
    }))
    nodes = by_name(expand(params_file=str(params)))
    assert nodes["dmc_mapper_node"].parameters["map_path"] == "maps/mapper.db"
    assert nodes["localizer_node"].parameters["map_path"] == "maps/mapper.db"
    assert nodes["dmc_mapper_node"].parameters["keyframe_history"] == 42


def test_namespace_moves_every_node_and_keeps_plain_params_file_keys(
    expand: Callable[..., list[Started]], tmp_path: Path
) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": {"threads": 2}},
        "dmc_mapper_node": {"ros__parameters": {"keyframe_history": 42}},
        "/robot1/dmc_mapper_node": {"ros__parameters": {"keyframe_history": 7}},
    }))
    nodes = by_name(expand(params_file=str(params), namespace="robot1"))
    assert {node.namespace for node in nodes.values()} == {"/robot1"}
    assert nodes["dmc_mapper_node"].parameters["keyframe_history"] == 7  # the namespace's own key wins
    assert {node.parameters["threads"] for node in nodes.values()} == {2}
    plain = by_name(expand(params_file=str(params)))
    assert {node.namespace for node in plain.values()} == {""}
    assert plain["dmc_mapper_node"].parameters["keyframe_history"] == 42


def test_arguments_reach_the_nodes_that_have_the_parameter(
    expand: Callable[..., list[Started]], params_file: str
) -> None:
    nodes = by_name(expand(params_file=params_file, image_topic="front/image_raw", image_transport="compressed",
                           scene_classes_dir="/data/classes", use_sim_time="true"))
    assert {node.parameters["image_topic"] for node in nodes.values()} == {"front/image_raw"}
    assert {node.parameters["image_transport"] for node in nodes.values()} == {"compressed"}
    assert {node.parameters["use_sim_time"] for node in nodes.values()} == {True}
    assert nodes["scene_classifier_node"].parameters["scene_classes_dir"] == "/data/classes"
    assert "scene_classes_dir" not in nodes["dmc_mapper_node"].parameters
    defaults = by_name(expand(params_file=params_file))
    assert {node.parameters["image_transport"] for node in defaults.values()} == {"auto"}  # the file's
    assert not any("use_sim_time" in node.parameters for node in defaults.values())  # the nodes' own (false)
    with open(params_file) as stream:
        file_topic = yaml.safe_load(stream)["/**/memorability_node"]["ros__parameters"]["image_topic"]
    assert defaults["memorability_node"].parameters["image_topic"] == file_topic  # empty argument: the file's


def test_the_shipped_params_file_applies_in_any_namespace_as_rcl_reads_it(
    expand: Callable[..., list[Started]], params_file: str, tmp_path: Path
) -> None:
    with open(params_file) as stream:
        shipped = yaml.safe_load(stream)
    assert set(shipped) == {f"/**/{node}" for node in NODES}  # rcl matches these in any namespace
    for namespace in ("", "robot1", "fleet/robot2"):
        nodes = by_name(expand(params_file=params_file, namespace=namespace))
        for name, node in nodes.items():
            assert node.parameters == shipped[f"/**/{name}"]["ros__parameters"], (namespace, name)
    params = tmp_path / "params.yaml"  # rcl's precedence: file order, whatever the key's form
    params.write_text(yaml.safe_dump({
        "/robot1/dmc_mapper_node": {"ros__parameters": {"keyframe_history": 7, "dist_max": 9.0}},
        "/*/dmc_mapper_node": {"ros__parameters": {"keyframe_history": 8}},
        "/other/dmc_mapper_node": {"ros__parameters": {"keyframe_history": 9}},
    }, sort_keys=False))  # fmt: skip
    mapper = by_name(expand(params_file=str(params), namespace="robot1"))["dmc_mapper_node"]
    assert (mapper.parameters["keyframe_history"], mapper.parameters["dist_max"]) == (8, 9.0)
    assert "keyframe_history" not in by_name(expand(params_file=str(params)))["dmc_mapper_node"].parameters


def test_an_unreadable_params_file_is_refused_in_one_line(expand: Callable[..., list[Started]], tmp_path: Path) -> None:
    broken = tmp_path / "broken.yaml"
    broken.write_text("dmc_mapper_node:\n  ros__parameters:\n    dist_max: [1\n")
    with pytest.raises(ValueError, match=r"broken.yaml is not valid YAML: .* at line 4"):
        expand(params_file=str(broken))
    with pytest.raises(ValueError, match="cannot read params file"):
        expand(params_file=str(tmp_path / "absent.yaml"))


def test_managed_starts_the_lifecycle_mapper_and_localizer(
    expand: Callable[..., list[Started]], params_file: str, repo_root
) -> None:
    nodes = by_name(expand(params_file=params_file, managed="true"))
    assert nodes["dmc_mapper_node"].executable == "dmc_mapper_lifecycle_node"
    assert nodes["localizer_node"].executable == "localizer_lifecycle_node"
    assert {name for name, node in nodes.items() if node.lifecycle} == {"dmc_mapper_node", "localizer_node"}
    assert nodes["memorability_node"].executable == "memorability_node"
    scripts = (repo_root / "setup.py").read_text()
    for node in nodes.values():  # every executable the launch file starts is a console script of the package
        assert f'"{node.executable} = dmc_mapping.' in scripts, node.executable
    assert not any(node.lifecycle for node in expand(params_file=params_file, managed="false"))


def test_a_bad_boolean_is_refused(expand: Callable[..., list[Started]], params_file: str) -> None:
    with pytest.raises(ValueError, match="not a boolean"):
        expand(params_file=params_file, managed="maybe")
