"""Backbone registry and checkpoint loading: safe loads, clear errors, the accepted layouts."""

from __future__ import annotations

import pathlib
import re

import pytest
import torch
from torch import nn

from dmc_mapping.models.backbones import (
    BACKBONE_NAMES,
    BACKBONES,
    RESMEM_TRUNK_PREFIX,
    TORCHVISION_PREFIX,
    BackboneSpec,
    CheckpointError,
    build_backbone,
    load_state_dict,
    resmem_checkpoint_path,
)


def _resnet18_state(num_classes: int = 1000) -> dict[str, torch.Tensor]:
    from torchvision.models import resnet18

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1)
        return resnet18(num_classes=num_classes).state_dict()


def test_the_registry_builds_every_named_backbone_and_the_torchvision_family() -> None:
    assert set(BACKBONES) == {*BACKBONE_NAMES, TORCHVISION_PREFIX}


def test_tiny_is_deterministic_and_exposes_the_trunk_interface() -> None:
    a = build_backbone(BackboneSpec("tiny"))
    b = build_backbone(BackboneSpec("tiny"))
    assert a.name == "tiny"
    assert a.feature_dim == 64
    assert a.has_classifier
    assert a.feature_layers == ("layer3", "layer4")
    for (name, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(pa, pb), name
    out = a(torch.rand(2, 3, 227, 227))
    assert out.pooled.shape == (2, 64)
    assert out.logits is not None and out.logits.shape == (2, 1000)
    assert set(out.feature_maps) == {"layer3", "layer4"}
    # pooled is the classifier's input: fc(pooled) reproduces the logits of the same pass
    assert torch.allclose(a.network.fc(out.pooled), out.logits, atol=1e-6)


def test_building_tiny_leaves_the_global_rng_alone() -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    build_backbone(BackboneSpec("tiny"))
    assert torch.equal(torch.rand(3), expected)


def test_unknown_backbone_names_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown backbone"):
        build_backbone(BackboneSpec("vgg_places"))
    with pytest.raises(ValueError, match="unknown torchvision"):
        build_backbone(BackboneSpec("torchvision:not_an_arch", "/x.pt"))
    with pytest.raises(ValueError, match="needs checkpoint_path"):
        build_backbone(BackboneSpec("torchvision:resnet18"))


def test_missing_file_names_the_file(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "absent.pt"
    with pytest.raises(CheckpointError, match=re.escape("absent.pt: checkpoint file not found")):
        load_state_dict(path)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_corrupt_file_is_a_checkpoint_error(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "corrupt.pt"
    path.write_bytes(b"\x80\x04this is not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match=re.escape("corrupt.pt")):
        load_state_dict(path)
    truncated = tmp_path / "truncated.pt"
    torch.save({"w": torch.zeros(100)}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:200])
    with pytest.raises(CheckpointError, match=re.escape("truncated.pt")):
        load_state_dict(truncated)


class _Pickled:
    """A non-tensor object: weights_only loading must refuse to unpickle it."""

    def __init__(self) -> None:
        self.payload = 1


def test_pickled_objects_are_refused_not_executed(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "object.pt"
    torch.save({"state_dict": {"w": torch.zeros(1)}, "extra": _Pickled()}, path)
    with pytest.raises(CheckpointError, match=re.escape("object.pt: refused")):
        load_state_dict(path)


def test_non_mapping_and_tensorless_checkpoints(tmp_path: pathlib.Path) -> None:
    tensor_file = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor_file)
    with pytest.raises(CheckpointError, match="not a state_dict"):
        load_state_dict(tensor_file)
    empty = tmp_path / "empty.pt"
    torch.save({"epoch": 3, "arch": "resnet18"}, empty)
    with pytest.raises(CheckpointError, match="no tensors"):
        load_state_dict(empty)


def test_accepted_layouts_bare_nested_and_module_prefix(tmp_path: pathlib.Path) -> None:
    state = {"conv.weight": torch.ones(2, 2), "fc.bias": torch.arange(3.0)}
    layouts = {
        "bare.pt": state,
        "nested.pt": {"epoch": 90, "arch": "resnet18", "state_dict": state, "best_prec1": 54.6},
        "dataparallel.pt": {"state_dict": {f"module.{k}": v for k, v in state.items()}},
    }
    for name, content in layouts.items():
        torch.save(content, tmp_path / name)
        loaded = load_state_dict(tmp_path / name)
        assert set(loaded) == set(state), name
        assert all(torch.equal(loaded[k], state[k]) for k in state), name


def test_prefix_selects_and_strips(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "resmem_like.pt"
    torch.save({"features.conv1.weight": torch.ones(1), "fc6.weight": torch.zeros(1)}, path)
    assert list(load_state_dict(path, prefix="features.")) == ["conv1.weight"]
    with pytest.raises(CheckpointError, match=re.escape("no entries under the prefix 'trunk.'")):
        load_state_dict(path, prefix="trunk.")


def test_torchvision_checkpoint_places365_style(tmp_path: pathlib.Path) -> None:
    """A Places365-like checkpoint: nested, DataParallel prefixes, a 365-way classifier."""
    state = _resnet18_state(num_classes=365)
    path = tmp_path / "resnet18_places365.pth.tar"
    torch.save({"epoch": 90, "arch": "resnet18", "state_dict": {f"module.{k}": v for k, v in state.items()}}, path)
    backbone = build_backbone(BackboneSpec("torchvision:resnet18", str(path)))
    assert backbone.feature_dim == 512
    assert backbone.has_classifier
    assert torch.equal(backbone.network.fc.weight, state["fc.weight"])
    out = backbone.eval()(torch.rand(1, 3, 224, 224))
    assert out.logits is not None and out.logits.shape == (1, 365)
    assert out.feature_maps["layer3"].shape[1] == 256


def test_headless_checkpoint_gives_no_logits(tmp_path: pathlib.Path) -> None:
    state = {k: v for k, v in _resnet18_state().items() if not k.startswith("fc.")}
    path = tmp_path / "trunk_only.pt"
    torch.save(state, path)
    backbone = build_backbone(BackboneSpec("torchvision:resnet18", str(path)))
    assert not backbone.has_classifier
    assert backbone(torch.rand(1, 3, 64, 64)).logits is None


def test_keys_that_do_not_fit_are_listed(tmp_path: pathlib.Path) -> None:
    state = _resnet18_state()
    del state["layer1.0.conv1.weight"]
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "wrong_keys.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointError) as info:
        build_backbone(BackboneSpec("torchvision:resnet18", str(path)))
    message = str(info.value)
    assert "wrong_keys.pt" in message
    assert "layer1.0.conv1.weight" in message and "extra.weight" in message


def test_wrong_architecture_shapes_are_listed(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "resnet18.pt"
    torch.save(_resnet18_state(), path)
    with pytest.raises(CheckpointError, match=re.escape("resnet18.pt: does not fit ResNet")):
        build_backbone(BackboneSpec("torchvision:resnet50", str(path)))


def test_vgg_like_networks_pool_their_features_block(tmp_path: pathlib.Path) -> None:
    """Architectures without ResNet stages (VGG, as in the paper) expose their 'features' block."""
    from torchvision.models import alexnet

    path = tmp_path / "alexnet.pt"
    torch.save(alexnet().state_dict(), path)
    backbone = build_backbone(BackboneSpec("torchvision:alexnet", str(path)))
    assert backbone.feature_layers == ("features",)
    assert backbone.feature_dim == 256
    assert isinstance(backbone.network.classifier[-1], nn.Linear)


@pytest.mark.real_weights
def test_resmem_file_holds_the_resnet152_trunk() -> None:
    try:
        path = resmem_checkpoint_path()
    except CheckpointError as exc:
        pytest.skip(str(exc))
    trunk = load_state_dict(path, prefix=RESMEM_TRUNK_PREFIX)
    assert len(trunk) == 932
    assert trunk["fc.weight"].shape == (1000, 2048)
