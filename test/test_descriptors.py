"""The CNN descriptor (GeM over backbone stages via the shared engine) on the tiny backbone."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from dmc_mapping.core.descriptor_index import build_index, load_map_descriptors
from dmc_mapping.core.localization import Localizer
from dmc_mapping.core.place_descriptors import Metric, PatchNormDescriber
from dmc_mapping.core.visual_map import Keyframe, VisualMap
from dmc_mapping.models.backbones import BackboneSpec
from dmc_mapping.models.descriptors import CnnDescriber, CnnDescriptorParams, create_describer, gem
from dmc_mapping.models.engine import get_engine

torch.set_num_threads(2)
TINY = CnnDescriptorParams(backbone="tiny")
RNG = np.random.default_rng(11)


def frames(count: int) -> list[np.ndarray]:
    return [RNG.integers(0, 256, size=(96, 128, 3), dtype=np.uint8) for _ in range(count)]


def test_gem_p1_is_average_and_large_p_approaches_max():
    x = torch.rand(2, 5, 4, 3)
    torch.testing.assert_close(gem(x, 1.0), x.mean(dim=(2, 3)))
    torch.testing.assert_close(gem(x, float("inf")), x.amax(dim=(2, 3)))
    assert torch.all(gem(x, 50.0) <= x.amax(dim=(2, 3)) + 1e-5)
    assert torch.all(gem(x, 3.0) >= gem(x, 1.0) - 1e-6)  # power means grow with p
    with pytest.raises(ValueError):
        gem(torch.rand(2, 5, 4))


def test_names_encode_every_setting_that_changes_the_vector():
    assert CnnDescriptorParams().name == "cnn-resnet152_imagenet-gem3-layer4"
    two = CnnDescriptorParams(layers=("layer3", "layer4"), gem_p=4.0, preprocessing="imagenet")
    assert two.name == "cnn-resnet152_imagenet-imagenet-gem4-layer3+layer4"
    places = CnnDescriptorParams(backbone="torchvision:resnet50", checkpoint_path="/w/resnet50_places365.pth.tar")
    assert places.name == "cnn-torchvision_resnet50-resnet50_places365_pth-gem3-layer4"


@pytest.mark.parametrize(
    "params", [CnnDescriptorParams(layers=()), CnnDescriptorParams(gem_p=0.5), CnnDescriptorParams(metric=Metric.MAD)]
)
def test_invalid_cnn_params_are_refused(params):
    with pytest.raises(ValueError):
        params.validate()


def test_tiny_descriptor_shapes_and_unit_length():
    one = CnnDescriber(TINY, device="cpu")
    two = CnnDescriber(CnnDescriptorParams(backbone="tiny", layers=("layer3", "layer4")), device="cpu")
    images = frames(3)
    a, b = one.describe(images), two.describe(images)
    assert a.shape == (3, 64) and b.shape == (3, 96)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-5)
    # each layer weighs equally: both halves of the concatenation have the same norm
    np.testing.assert_allclose(np.linalg.norm(b[:, :32], axis=1), np.linalg.norm(b[:, 32:], axis=1), atol=1e-5)
    np.testing.assert_allclose(one.describe(images[:1])[0], one.describe_frame(("t", 0), images[0]), atol=1e-5)


def test_unknown_layer_names_the_available_ones():
    with pytest.raises(ValueError, match="layer3"):
        CnnDescriber(CnnDescriptorParams(backbone="tiny", layers=("layer9",)), device="cpu")


def test_describe_frame_shares_the_engine_pass_with_other_nodes():
    engine = get_engine(BackboneSpec("tiny"), device="cpu")
    describer = CnnDescriber(TINY, device="cpu")
    assert describer.engine is engine
    image = frames(1)[0]
    before = engine.pass_count
    engine.trunk_for_frame((123, "camera"), image)  # e.g. the scene classifier ran first
    describer.describe_frame((123, "camera"), image)
    assert engine.pass_count == before + 1


def test_cuda_requested_without_a_gpu_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(RuntimeError, match="cuda"):
        CnnDescriber(TINY, device="cuda")


def test_patchnorm_describer_does_not_import_torch():
    code = (
        "import sys; from dmc_mapping.models.descriptors import create_describer; "
        "d = create_describer('patchnorm'); assert 'torch' not in sys.modules, 'torch imported'; print(d.name)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "patchnorm-64x32-8"
    with pytest.raises(ValueError, match="unknown descriptor"):
        create_describer("sift")


def test_map_built_with_patchnorm_is_localized_with_cnn(tmp_path):
    path = tmp_path / "map.db"
    images = frames(8)
    patchnorm = PatchNormDescriber()
    with VisualMap.open(path, "create") as store:
        for i, image in enumerate(images):
            store.append(
                Keyframe(
                    stamp_ns=i + 1, frame_id="camera", position=(float(i), 0, 0), orientation=(0, 0, 0, 1),
                    scene_class="corridor", score=0.2, memorability=0.4, reason="distance", distance_since_last=1.0,
                    path_position=float(i), image=image, descriptors={patchnorm.name: patchnorm.describe([image])[0]},
                )
            )
    cnn = CnnDescriber(TINY, device="cpu")
    with VisualMap.open(path, "append") as store:
        rows = load_map_descriptors(store, cnn, progress=False)
        assert rows.computed == 8 and sorted(store.descriptor_names()) == sorted([patchnorm.name, cnn.name])
    index = build_index(rows, cnn.metric)
    assert Localizer(index).localize(cnn.describe([images[5]])[0]).keyframe_id == int(rows.ids[5])
