"""The model options helper: one spelling and one default each, a command shows only what it uses."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys

import pytest

from dmc_mapping.benchmarks.commands import BENCHMARKS
from dmc_mapping.cli import COMMANDS
from dmc_mapping.evaluation.commands import EXPERIMENTS
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE, BackboneSpec
from dmc_mapping.models.model_options import (
    PREPROCESSINGS,
    TORCH_REFERENCE,
    ModelOption,
    ModelSettings,
    add_model_arguments,
    device_refusal,
)
from dmc_mapping.models.trunk_types import PREPROCESSINGS as ENGINE_PREPROCESSINGS


def _parser(which: ModelOption = ModelOption.ALL, defaults: ModelSettings = ModelSettings()) -> argparse.ArgumentParser:  # noqa: B008
    parser = argparse.ArgumentParser()
    add_model_arguments(parser, which, defaults)
    return parser


def test_defaults_are_the_settings_defaults() -> None:
    settings = ModelSettings.from_args(_parser().parse_args([]))
    assert settings == ModelSettings()
    assert (settings.backbone, settings.device, settings.threads) == (DEFAULT_BACKBONE, "auto", 0)
    assert (settings.inference_backend, settings.precision, settings.preprocessing) == ("auto", "auto", "resmem")


def test_every_option_lands_on_its_field() -> None:
    argv = ["--backbone", "torchvision:resnet18", "--checkpoint", "w.pt", "--head", "h.pt", "--preprocessing",
            "imagenet", "--device", "cpu", "--threads", "3", "--inference-backend", "onnxruntime", "--precision", "int8"]
    settings = ModelSettings.from_args(_parser().parse_args(argv))
    assert settings == ModelSettings("torchvision:resnet18", "w.pt", "h.pt", "imagenet", "cpu", 3, "onnxruntime", "int8")
    assert settings.backbone_spec == BackboneSpec("torchvision:resnet18", "w.pt")


def test_a_command_shows_only_the_options_it_chose() -> None:
    parser = _parser(ModelOption.TRUNK)
    help_text = parser.format_help()
    assert "--backbone" in help_text and "--checkpoint" in help_text and "--threads" in help_text
    assert "--head" not in help_text and "--inference-backend" not in help_text
    with pytest.raises(SystemExit):
        parser.parse_args(["--head", "h.pt"])
    # options left out keep their defaults in the settings
    assert ModelSettings.from_args(parser.parse_args(["--device", "cpu"])) == ModelSettings(device="cpu")


def test_one_spelling_each() -> None:
    parser = _parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["--checkpoint-path", "w.pt"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--head-path", "h.pt"])


def test_choices_and_ranges_are_checked_by_argparse() -> None:
    parser = _parser()
    for argv in (["--inference-backend", "tensorflow"], ["--precision", "fp16"], ["--preprocessing", "clip"],
                 ["--threads", "-1"], ["--device", "gpu"], ["--device", "cuda:"], ["--device", "cuda:x"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)


def test_device_names_are_the_engines() -> None:
    """Every command and node takes what models.engine.resolve_device takes, cuda:N included."""
    parser = _parser()
    for device in ("auto", "cpu", "cuda", "cuda:0", "cuda:12"):
        assert device_refusal(device) is None
        assert ModelSettings.from_args(parser.parse_args(["--device", device])).device == device
    for device in ("gpu", "CUDA", "cuda:", "cuda:-1", " cpu", ""):
        assert device_refusal(device) is not None, device


def test_a_benchmark_of_the_torch_reference_changes_only_the_backend_default() -> None:
    assert ModelSettings(inference_backend="torch") == TORCH_REFERENCE
    assert ModelSettings.from_args(_parser(defaults=TORCH_REFERENCE).parse_args([])) == TORCH_REFERENCE
    # a command that does not show --inference-backend still runs its default
    trunk_only = _parser(ModelOption.TRUNK, TORCH_REFERENCE).parse_args([])
    assert ModelSettings.from_args(trunk_only, TORCH_REFERENCE).inference_backend == "torch"


def test_preprocessings_match_the_engine() -> None:
    assert tuple(ENGINE_PREPROCESSINGS) == PREPROCESSINGS


def test_importing_the_helper_loads_neither_torch_nor_rclpy() -> None:
    code = "import sys, dmc_mapping.models.model_options; print('torch' in sys.modules, 'rclpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False False"


def _command_parsers() -> dict[str, argparse.ArgumentParser]:
    """Every ``dmc-mapping`` command's parser, the ``evaluate`` and ``bench`` groups' included."""
    tables = {"evaluate": EXPERIMENTS, "bench": BENCHMARKS}
    modules = {name: module for name, (module, _) in COMMANDS.items() if name not in tables}
    for group, table in tables.items():
        modules.update({f"{group} {name}": module for name, (module, _) in table.items()})
    parsers = {}
    for name, module in modules.items():
        parser = argparse.ArgumentParser(prog=name)
        importlib.import_module(module).add_arguments(parser)
        parsers[name] = parser
    return parsers


def test_every_command_spells_and_defaults_the_model_options_alike() -> None:
    defaults = {"--backbone": DEFAULT_BACKBONE, "--checkpoint": "", "--head": "", "--preprocessing": "resmem",
                "--device": "auto"}
    seen = set()
    for name, parser in _command_parsers().items():
        for action in parser._actions:
            for option in action.option_strings:
                assert option not in ("--checkpoint-path", "--head-path"), f"{name}: {option}"
                if option in defaults:
                    assert action.default == defaults[option], f"{name}: {option} defaults to {action.default!r}"
                    seen.add(option)
    assert seen == set(defaults)
