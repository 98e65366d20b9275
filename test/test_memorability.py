"""Memorability scoring: entropy, staticity, the combination, bad input (core, no torch), and the
optional torchvision detector."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dmc_mapping.core.dynamic_objects import DetectorUnavailable, HogParams, HogPeopleDetector, hog_available
from dmc_mapping.core.memorability import (
    MemorabilityParams,
    MemorabilityResult,
    combine,
    local_entropy,
    score_frame,
    staticity,
    to_grey,
)

RNG = np.random.default_rng(3)
EDGE_IMAGES = {
    "random": RNG.integers(0, 256, (120, 160, 3), dtype=np.uint8),
    "black": np.zeros((120, 160, 3), np.uint8),
    "white": np.full((120, 160, 3), 255, np.uint8),
    "one_pixel_wide": RNG.integers(0, 256, (200, 1, 3), dtype=np.uint8),
    "one_pixel_high": RNG.integers(0, 256, (1, 300, 3), dtype=np.uint8),
    "single_pixel": np.full((1, 1, 3), 77, np.uint8),
    "mono": RNG.integers(0, 256, (90, 70), dtype=np.uint8),
    "rgba": RNG.integers(0, 256, (64, 48, 4), dtype=np.uint8),
    "large": RNG.integers(0, 256, (960, 1280, 3), dtype=np.uint8),
}


def box_detector(*boxes):
    """An injected detector that reports fixed boxes (clipped by the staticity rule, not by us)."""
    return lambda image: list(boxes)


@pytest.mark.parametrize("name", sorted(EDGE_IMAGES))
@pytest.mark.parametrize("memorability", [0.0, 0.37, 1.0])
def test_every_component_in_unit_interval(name: str, memorability: float) -> None:
    image = EDGE_IMAGES[name]
    detector = box_detector((0, 0, image.shape[1] / 2, image.shape[0] / 3))
    result = score_frame(image, MemorabilityParams(), memorability=memorability, detector=detector)
    for value in result.as_dict().values():
        assert math.isfinite(value) and 0.0 <= value <= 1.0, (name, result)


def test_black_and_white_have_no_entropy_and_random_has_the_most() -> None:
    assert local_entropy(EDGE_IMAGES["black"]) == 0.0
    assert local_entropy(EDGE_IMAGES["white"]) == 0.0
    random_entropy = local_entropy(EDGE_IMAGES["random"])
    # A disk of radius 4 holds 49 pixels: at most log2(49) bits of 8 in any neighbourhood.
    assert 0.6 < random_entropy <= math.log2(49) / 8 + 1e-9


def test_entropy_footprint_and_radius_change_the_ceiling() -> None:
    image = EDGE_IMAGES["random"]
    square = local_entropy(image, radius=4, footprint="square")  # 81 pixels > disk's 49
    assert square > local_entropy(image, radius=4, footprint="disk")
    assert local_entropy(image, radius=2) < local_entropy(image, radius=6)


def test_entropy_is_computed_on_the_downscaled_image() -> None:
    # Stripes one pixel wide vanish into flat grey when averaged down, so entropy drops.
    stripes = np.zeros((512, 512), np.uint8)
    stripes[:, ::2] = 255
    assert local_entropy(stripes, size=512) > 0.1
    assert local_entropy(stripes, size=64) < 0.01


def test_tunnel_frames_have_lower_entropy_than_daylight_frames(shared_data) -> None:
    cv2 = pytest.importorskip("cv2")
    files = sorted((shared_data / "nordland_thumbs" / "summer").glob("*.png"))
    if len(files) < 100:
        pytest.skip("nordland_thumbs/summer is incomplete")
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    brightness = np.array([f.mean() for f in frames])
    # Near-black tunnel frames by their brightness, daylight ones above the season's median.
    tunnel = np.flatnonzero(brightness < 20.0)
    daylight = np.flatnonzero(brightness > np.median(brightness))
    assert len(tunnel) >= 20 and len(daylight) >= 20
    pick = lambda idx: idx[np.linspace(0, len(idx) - 1, 25).astype(int)]  # noqa: E731 - spread over the route
    tunnel_entropy = [local_entropy(frames[i]) for i in pick(tunnel)]
    daylight_entropy = [local_entropy(frames[i]) for i in pick(daylight)]
    assert max(tunnel_entropy) < min(daylight_entropy)


def test_staticity_is_one_minus_union_area() -> None:
    assert staticity([], 100, 200) == 1.0
    assert staticity([(0, 0, 100, 100)], 100, 200) == pytest.approx(0.5)
    # Two overlapping boxes: the overlap is counted once (union 50x100 + 50x100 - 25x100).
    assert staticity([(0, 0, 50, 100), (25, 0, 75, 100)], 100, 200) == pytest.approx(1 - 7500 / 20000)
    # Boxes outside the image are clipped; reversed corners are accepted; NaN and empty boxes ignored.
    assert staticity([(-50, -50, 50, 50)], 100, 200) == pytest.approx(1 - 2500 / 20000)
    assert staticity([(100, 100, 0, 0)], 100, 200) == pytest.approx(0.5)
    assert staticity([(math.nan, 0, 10, 10), (5, 5, 5, 50), (300, 0, 400, 10)], 100, 200) == 1.0
    assert staticity([(-1e9, -1e9, 1e9, 1e9)], 100, 200) == 0.0


def test_detected_person_lowers_staticity_and_empty_scene_scores_one() -> None:
    image = EDGE_IMAGES["random"]
    params = MemorabilityParams(w_memorability=0.0, w_entropy=0.0)
    seen = []

    def detector(frame: np.ndarray):
        seen.append(frame.shape)
        return [(40, 20, 72, 100)] if frame.mean() > 10 else []

    person = score_frame(image, params, detector=detector)
    empty = score_frame(EDGE_IMAGES["black"], params, detector=detector)
    assert person.staticity == pytest.approx(1 - 32 * 80 / (120 * 160))
    assert person.score == person.staticity
    assert empty.staticity == 1.0
    assert seen == [image.shape, EDGE_IMAGES["black"].shape]  # the detector sees the full-size frame


def test_combination_is_the_weighted_mean_of_switched_on_components() -> None:
    params = MemorabilityParams(w_memorability=2.0, w_entropy=1.0, w_staticity=1.0)
    assert combine(params, 0.9, 0.5, 0.1) == pytest.approx((2 * 0.9 + 0.5 + 0.1) / 4)
    only_mem = MemorabilityParams(w_entropy=0.0, w_staticity=0.0)
    assert combine(only_mem, 0.42, math.nan, math.nan) == pytest.approx(0.42)
    with pytest.raises(ValueError, match="not finite"):
        combine(params, math.nan, 0.5, 0.1)


def test_switched_off_components_are_not_computed_and_report_nan() -> None:
    def must_not_run(_image):
        raise AssertionError("the detector of a switched-off staticity ran")

    params = MemorabilityParams(w_memorability=0.0, w_staticity=0.0)
    result = score_frame(EDGE_IMAGES["random"], params, memorability=None, detector=must_not_run)
    assert isinstance(result, MemorabilityResult)
    assert math.isnan(result.memorability) and math.isnan(result.staticity)
    assert result.score == result.entropy > 0.5


def test_missing_inputs_of_switched_on_components_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="ResMem score"):
        score_frame(EDGE_IMAGES["random"], MemorabilityParams(), memorability=None, detector=box_detector())
    with pytest.raises(ValueError, match="ResMem score"):
        score_frame(EDGE_IMAGES["random"], MemorabilityParams(), memorability=math.nan, detector=box_detector())
    with pytest.raises(ValueError, match="detector"):
        score_frame(EDGE_IMAGES["random"], MemorabilityParams(), memorability=0.5, detector=None)


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((0, 10, 3), np.uint8),
        np.zeros((10, 10, 2), np.uint8),
        np.zeros((10, 10, 3), np.float32),
        np.zeros((2, 2, 2, 3), np.uint8),
        np.zeros(5, np.uint8),
    ],
    ids=["empty", "two_channels", "float", "4d", "1d"],
)
def test_malformed_images_are_refused_with_a_reason(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match="image"):
        score_frame(image, MemorabilityParams(), memorability=0.5, detector=box_detector())


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"w_entropy": -1.0}, "w_entropy"),
        ({"w_memorability": math.nan}, "w_memorability"),
        ({"w_memorability": 0.0, "w_entropy": 0.0, "w_staticity": 0.0}, "at least one"),
        ({"entropy_radius": 0}, "entropy_radius"),
        ({"entropy_size": 4}, "entropy_size"),
        ({"entropy_footprint": "hexagon"}, "hexagon"),
    ],
)
def test_invalid_parameters_name_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        MemorabilityParams().replace(**changes)


def test_grey_conversion_matches_opencv() -> None:
    cv2 = pytest.importorskip("cv2")
    rgb = EDGE_IMAGES["random"]
    assert np.abs(to_grey(rgb).astype(int) - cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(int)).max() <= 1


def test_hog_parameters_are_validated() -> None:
    with pytest.raises(ValueError, match="win_stride"):
        HogParams(win_stride=2).validate()
    with pytest.raises(ValueError, match="scale"):
        HogParams(scale=1.0).validate()


def test_hog_unavailable_is_a_clear_error() -> None:
    if hog_available():
        pytest.skip("this OpenCV has HOGDescriptor")
    with pytest.raises(DetectorUnavailable, match="HOGDescriptor"):
        HogPeopleDetector()


def test_hog_finds_real_pedestrians_and_not_an_empty_railway(shared_data) -> None:
    """The real pedestrians on the Oxford pedestrian-crossing sample (about 40 px tall) enlarged
    to HOG's 128-px window lower staticity; an empty Nordland railway frame scores 1."""
    cv2 = pytest.importorskip("cv2")
    if not hog_available():
        pytest.skip(f"OpenCV {cv2.__version__} has no HOGDescriptor (moved out of OpenCV 5's main modules)")
    samples = shared_data / "scene_class_samples"

    def read_rgb(name: str) -> np.ndarray:
        return cv2.cvtColor(cv2.imread(str(samples / name)), cv2.COLOR_BGR2RGB)

    oxford = read_rgb("oxford_pedestrian_crossing_frame_with_annotation_box.png")
    pedestrians = cv2.resize(oxford[60:200, 60:180], None, fx=4, fy=4, interpolation=cv2.INTER_CUBIC)
    railway = read_rgb("nordland_bridge_frame_with_annotation_box.png")
    detector = HogPeopleDetector(HogParams(max_side=1024))
    params = MemorabilityParams(w_memorability=0.0, w_entropy=0.0)
    assert score_frame(pedestrians, params, detector=detector).staticity < 1.0
    assert score_frame(railway, params, detector=detector).staticity == 1.0


# --- the optional torchvision detector (models/detection.py) -------------------------------------


class FixedDetections:
    """Stands in for a torchvision detection model: returns the same output for any image."""

    def __init__(self, boxes, labels, scores) -> None:
        self.output = {"boxes": boxes, "labels": labels, "scores": scores}
        self.calls = 0

    def to(self, _device):
        return self

    def eval(self):
        return self

    def __call__(self, tensors):
        self.calls += 1
        assert len(tensors) == 1 and tensors[0].shape[0] == 3 and float(tensors[0].max()) <= 1.0
        return [self.output]


def test_torchvision_detector_keeps_dynamic_classes_above_threshold() -> None:
    torch = pytest.importorskip("torch")
    from dmc_mapping.models.detection import TorchvisionDetector

    model = FixedDetections(
        boxes=torch.tensor([[0, 0, 10, 10], [10, 10, 20, 20], [20, 20, 30, 30], [30, 30, 40, 40]], dtype=torch.float32),
        labels=torch.tensor([1, 3, 15, 1]),  # person, car, bench (static), person
        scores=torch.tensor([0.9, 0.6, 0.99, 0.3]),
    )
    detector = TorchvisionDetector(model, score_threshold=0.5)  # type: ignore[arg-type]
    assert detector(EDGE_IMAGES["random"]) == [(0.0, 0.0, 10.0, 10.0), (10.0, 10.0, 20.0, 20.0)]
    assert detector(EDGE_IMAGES["one_pixel_wide"]) == [] and model.calls == 1  # too thin to run the model
    with pytest.raises(ValueError, match="score_threshold"):
        TorchvisionDetector(model, score_threshold=1.5)  # type: ignore[arg-type]


@pytest.mark.slow
def test_torchvision_detector_loads_a_weights_file_strictly(tmp_path) -> None:
    torch = pytest.importorskip("torch")
    from torchvision import models

    from dmc_mapping.models.backbones import CheckpointError
    from dmc_mapping.models.detection import DEFAULT_ARCH, TorchvisionDetector, build_detection_model

    torch.manual_seed(0)
    network = models.get_model(DEFAULT_ARCH, weights=None, weights_backbone=None)
    weights = tmp_path / "detector.pt"
    torch.save(network.state_dict(), weights)
    detector = TorchvisionDetector.from_file(weights, score_threshold=0.0)
    result = score_frame(EDGE_IMAGES["random"], MemorabilityParams(w_memorability=0.0), detector=detector)
    assert 0.0 <= result.staticity <= 1.0  # random weights: any boxes, but a valid score

    partial = tmp_path / "partial.pt"
    torch.save({k: v for k, v in network.state_dict().items() if not k.startswith("roi_heads.")}, partial)
    with pytest.raises(CheckpointError, match=r"partial\.pt.*missing"):
        build_detection_model(partial)
    with pytest.raises(ValueError, match="unknown torchvision detection architecture"):
        build_detection_model(weights, arch="not_a_detector")


# --- the same values, cheaper ------------------------------------------------------------------


def _skimage_entropy(image: np.ndarray, radius: int, footprint: str) -> float:
    """The rank filter on the uint8 grey image itself (what local_entropy computed before renumbering)."""
    from skimage.filters.rank import entropy as rank_entropy
    from skimage.morphology import disk, footprint_rectangle

    from dmc_mapping.core.memorability import ENTROPY_BITS, downscale

    grey = downscale(to_grey(image), 128)
    neighbourhood = disk(radius) if footprint == "disk" else footprint_rectangle((2 * radius + 1,) * 2)
    return float(np.clip(rank_entropy(grey, neighbourhood).mean() / ENTROPY_BITS, 0.0, 1.0))


@pytest.mark.parametrize("name", ["random", "mono", "large", "black", "one_pixel_high", "two_levels", "sample"])
@pytest.mark.parametrize(("radius", "footprint"), [(4, "disk"), (2, "square")])
def test_renumbered_grey_levels_give_the_rank_filters_entropy_bit_for_bit(name, radius, footprint, repo_root) -> None:
    if name == "two_levels":
        image = np.where(RNG.random((96, 128)) < 0.3, 17, 240).astype(np.uint8)
    elif name == "sample":
        from dmc_mapping.datasets.bag_io import iter_images

        image = next(rgb for _, rgb in iter_images(repo_root / "bags" / "traversal_0"))
    else:
        image = EDGE_IMAGES[name]
    assert local_entropy(image, radius, footprint) == _skimage_entropy(image, radius, footprint)


def _threads_meet(timeout_s: float = 10.0):
    """A ResMem stand-in and a detector that each wait for the other: they finish only if they overlap."""
    import threading

    resmem_started, detector_started = threading.Event(), threading.Event()

    def resmem() -> float:
        resmem_started.set()
        assert detector_started.wait(timeout_s), "the pixel components did not run beside ResMem"
        return 0.4

    def detector(image: np.ndarray) -> list:
        detector_started.set()
        assert resmem_started.wait(timeout_s), "ResMem did not run beside the pixel components"
        return [(0, 0, image.shape[1] / 2, image.shape[0])]

    return resmem, detector


def test_frame_scorer_overlaps_resmem_with_the_pixels_and_gives_score_frames_values() -> None:
    from dmc_mapping.core.memorability import FrameScorer

    scorer = FrameScorer()
    try:
        image = EDGE_IMAGES["random"]
        resmem, detector = _threads_meet()
        overlapped = scorer.score(image, MemorabilityParams(), resmem, detector)
        assert overlapped == score_frame(image, MemorabilityParams(), 0.4, box_detector((0, 0, 80, 120)))
        assert overlapped.staticity == pytest.approx(0.5)
        entropy_only = MemorabilityParams(w_memorability=0.0, w_staticity=0.0)
        alone = scorer.score(image, entropy_only, None)
        assert math.isnan(alone.memorability) and alone.entropy == local_entropy(image)
    finally:
        scorer.close()


def test_frame_scorer_passes_either_sides_error_on_once_both_are_done() -> None:
    from dmc_mapping.core.memorability import FrameScorer

    scorer = FrameScorer()
    try:
        image = EDGE_IMAGES["random"]
        with pytest.raises(ValueError, match="finite ResMem score"):
            scorer.score(image, MemorabilityParams(), lambda: float("nan"), box_detector())
        with pytest.raises(ValueError, match="needs a dynamic-object detector"):
            scorer.score(image, MemorabilityParams(), lambda: 0.5, None)
        with pytest.raises(ValueError, match="uint8"):
            scorer.score(image.astype(np.float32), MemorabilityParams(), lambda: 0.5, box_detector())
        assert scorer.score(image, MemorabilityParams(), lambda: 0.5, box_detector()).memorability == 0.5  # still serves
    finally:
        scorer.close()
