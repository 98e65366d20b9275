"""Unit tests of dmc_mapping.core.localization: patchnorm, distances, window prediction, global
fallback, sequence matching, faiss/numpy agreement, map loading. No ROS, no torch."""

from __future__ import annotations

import sqlite3
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmc_mapping.core.descriptor_index import DescriptorIndex, build_index, load_map_descriptors
from dmc_mapping.core.localization import Localizer, Prior, SearchParams, WindowUnit, contrast_enhance
from dmc_mapping.core.place_descriptors import (
    Metric,
    PatchNormDescriber,
    PatchNormParams,
    PcaProjection,
    distances,
    patch_normalise,
    patchnorm_descriptor,
)
from dmc_mapping.core.route_filter import FilterParams
from dmc_mapping.core.visual_map import Keyframe, VisualMap

RNG = np.random.default_rng(7)


def random_index(n: int, dim: int = 32, metric: Metric = Metric.COSINE, path=None, **kwargs) -> DescriptorIndex:
    matrix = RNG.normal(size=(n, dim)).astype(np.float32)
    path = np.arange(n, dtype=float) if path is None else path
    return DescriptorIndex.build(metric, range(100, 100 + n), matrix, path, **kwargs)


# ----------------------------------------------------------------------------- patchnorm


def test_patchnorm_patches_are_zero_mean_unit_variance():
    image = RNG.integers(0, 256, size=(120, 160, 3), dtype=np.uint8)
    vector = patchnorm_descriptor(image)
    assert vector.shape == (64 * 32,) and vector.dtype == np.float32
    patches = vector.reshape(4, 8, 8, 8).transpose(0, 2, 1, 3).reshape(-1, 64)
    np.testing.assert_allclose(patches.mean(axis=1), 0.0, atol=1e-5)
    np.testing.assert_allclose(patches.std(axis=1), 1.0, atol=1e-4)


def test_patchnorm_flat_patches_become_zeros_not_nan():
    image = np.full((32, 64), 17, dtype=np.uint8)
    image[:8, :8] = np.arange(64, dtype=np.uint8).reshape(8, 8)  # one patch with texture
    grey = patch_normalise(image.astype(np.float32), 8)
    assert np.all(np.isfinite(grey))
    assert np.count_nonzero(grey[8:, :]) == 0 and np.count_nonzero(grey[:8, 8:]) == 0
    assert np.count_nonzero(grey[:8, :8]) > 0


def test_patchnorm_is_invariant_to_brightness_and_contrast_per_patch():
    image = RNG.integers(40, 120, size=(32, 64), dtype=np.uint8)
    brighter = (image.astype(np.int32) * 2 + 10).astype(np.uint8)
    np.testing.assert_allclose(patchnorm_descriptor(image), patchnorm_descriptor(brighter), atol=1e-4)


def test_patchnorm_same_for_mono_and_equivalent_rgb():
    grey = RNG.integers(0, 256, size=(48, 96), dtype=np.uint8)
    rgb = np.repeat(grey[:, :, None], 3, axis=2)
    np.testing.assert_allclose(patchnorm_descriptor(grey), patchnorm_descriptor(rgb), atol=1e-3)


@pytest.mark.parametrize(
    "image", [np.zeros((0, 10, 3), np.uint8), np.zeros(5, np.uint8), np.full((32, 64), np.nan, np.float32)]
)
def test_patchnorm_rejects_malformed_images(image):
    with pytest.raises(ValueError):
        patchnorm_descriptor(image)


def test_patchnorm_params_validate_patch_grid():
    with pytest.raises(ValueError, match="whole number"):
        PatchNormDescriber(PatchNormParams(width=60, height=32, patch=8))
    assert PatchNormParams().name == "patchnorm-64x32-8"


def test_mad_distance_is_mean_absolute_difference():
    a, b = RNG.normal(size=16).astype(np.float32), RNG.normal(size=(3, 16)).astype(np.float32)
    np.testing.assert_allclose(distances(a, b, Metric.MAD), np.abs(b - a).mean(axis=1), rtol=1e-6)


def test_cosine_and_euclidean_on_unit_vectors():
    index = random_index(20, metric=Metric.COSINE)
    query = index.matrix[3]
    d = index.distances(query)
    assert int(np.argmin(d)) == 3 and d[3] == pytest.approx(0.0, abs=1e-6)
    euclid = distances(query, index.matrix, Metric.EUCLIDEAN)
    np.testing.assert_allclose(euclid, np.linalg.norm(index.matrix - query, axis=1), atol=1e-5)


def test_contrast_enhance_is_a_local_z_score():
    values = np.array([5.0, 5.0, 5.0, 5.0])
    assert np.all(contrast_enhance(values, 2) == 0.0)
    values = np.array([1.0, 2.0, 3.0, 10.0, 3.0, 2.0, 1.0])
    enhanced = contrast_enhance(values, 1)
    window = values[2:5]
    assert enhanced[3] == pytest.approx((10.0 - window.mean()) / window.std())


def test_pca_reduces_and_normalises():
    matrix = RNG.normal(size=(50, 20)).astype(np.float32)
    pca = PcaProjection.fit(matrix, 8, whiten=True)
    projected = pca.apply(matrix)
    assert projected.shape == (50, 8)
    np.testing.assert_allclose(np.linalg.norm(projected, axis=1), 1.0, atol=1e-5)
    with pytest.raises(ValueError):
        PcaProjection.fit(matrix[:1], 8)


# ----------------------------------------------------------------------------- search


def test_known_prior_centres_the_window_on_the_true_place():
    index = random_index(500)
    localizer = Localizer(index, SearchParams(prior=Prior.KNOWN, window=50))
    result = localizer.localize(index.matrix[300], path_position=None, known_path=310.0)
    assert not result.global_search and result.row == 300 and result.n_candidates == 50
    assert result.window_start_id == 100 + 285 and result.window_end_id == 100 + 334
    # the true place is outside the window of another known place: the best candidate there is reported
    elsewhere = localizer.localize(index.matrix[300], known_path=100.0)
    assert 75 <= elsewhere.row < 125


def test_known_prior_needs_the_true_place():
    localizer = Localizer(random_index(50), SearchParams(prior=Prior.KNOWN, window=10))
    with pytest.raises(ValueError, match="known_path"):
        localizer.localize(localizer.index.matrix[3], path_position=3.0)


def test_window_rows_follow_path_positions_on_uneven_keyframe_spacing():
    path = np.cumsum(RNG.uniform(0.5, 20.0, size=300))
    localizer = Localizer(random_index(300, path=path), SearchParams(window=20))
    rows = localizer.window_rows(float(path[160]) + 0.1)
    assert rows[0] == 150 and rows[-1] == 169


def test_window_in_metres_selects_keyframes_by_path_distance():
    path = np.arange(0, 1000, 5.0)  # one keyframe every 5 m
    localizer = Localizer(random_index(len(path), path=path), SearchParams(window=100.0, window_unit=WindowUnit.METRES))
    rows = localizer.window_rows(250.0)
    assert rows[0] == 40 and rows[-1] == 60  # +-50 m


def test_window_in_metres_over_a_gap_in_the_map_searches_globally():
    path = np.concatenate([np.arange(0, 100, 5.0), np.arange(500, 600, 5.0)])  # no keyframe in 100..500 m
    localizer = Localizer(random_index(len(path), path=path), SearchParams(window=40.0, window_unit=WindowUnit.METRES))
    assert localizer.window_rows(295.0) is None  # nothing within 20 m
    assert localizer.window_rows(105.0).tolist() == [17, 18, 19]  # 85..125 m: the map stops at 95 m


def walk(localizer: Localizer, index: DescriptorIndex, rows, noise: float, start_path: float = 0.0, seed: int = 0):
    """Query the given map rows in order, 1 m of odometry per row, with noisy descriptors."""
    rng = np.random.default_rng(seed)
    results = []
    for step, row in enumerate(rows):
        query = index.matrix[row] + rng.normal(scale=noise, size=index.dim).astype(np.float32)
        results.append(localizer.localize(query, start_path + step))
    return results


def test_tracking_acquires_globally_then_follows_the_route_in_a_window():
    index = random_index(1000)
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING, window=50))
    results = walk(localizer, index, range(300, 340), noise=0.15)
    assert results[0].global_search and results[0].spread_m > 10.0  # one frame: the belief is still wide
    assert all(r.row == 300 + i for i, r in enumerate(results[5:], start=5))
    assert not any(r.global_search for r in results[5:] if localizer.params.route_filter.global_interval == 0)
    windowed = [r for r in results[5:] if not r.global_search]
    assert windowed and all(r.n_candidates == 50 for r in windowed)
    assert results[-1].confident and results[-1].spread_m < 5.0 and localizer.tracking


def test_tracking_keeps_its_place_through_frames_that_match_elsewhere():
    index = random_index(1000)
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING, window=50))
    walk(localizer, index, range(300, 330), noise=0.15)
    wrong = [localizer.localize(index.matrix[700], 30.0 + i) for i in range(3)]  # look like another place
    assert all(abs(r.row - (330 + i)) <= 1 for i, r in enumerate(wrong))
    back = walk(localizer, index, range(333, 340), noise=0.15, start_path=33.0)
    assert back[-1].row == 339


def test_tracking_relocalizes_after_a_kidnapping():
    index = random_index(1000)
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING, window=50))
    walk(localizer, index, range(100, 130), noise=0.15)
    after = walk(localizer, index, range(700, 760), noise=0.15, start_path=30.0)  # carried 570 m away
    assert after[-1].row == 759 and after[-1].confident
    assert any(r.global_search for r in after)


def test_tracking_without_odometry_stays_put_and_still_matches():
    index = random_index(300)
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING, window=40))
    results = [localizer.localize(index.matrix[120], None) for _ in range(5)]
    assert results[-1].row == 120


def test_narrowing_the_belief_with_a_pose_prior():
    index = random_index(400)
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING, window=40))
    localizer.narrow(index.positions[0] + 0.0, 5.0)  # positions are all zero here: the first row wins the tie
    result = localizer.localize(index.matrix[3], 0.0)
    assert not result.global_search and result.row == 3


def test_prior_none_and_window_zero_are_always_global():
    index = random_index(100)
    for params in (SearchParams(prior=Prior.NONE, window=10), SearchParams(prior=Prior.KNOWN, window=0)):
        localizer = Localizer(index, params)
        assert all(localizer.localize(index.matrix[i], float(i), float(i)).global_search for i in range(5))


def test_sequence_matching_resolves_an_aliased_place_single_frames_get_wrong():
    rng = np.random.default_rng(3)
    map_matrix = rng.normal(size=(400, 64)).astype(np.float32)
    queries = {t: map_matrix[t] + rng.normal(scale=0.3, size=64).astype(np.float32) for t in range(290, 305)}
    map_matrix[104] = queries[304]  # a look-alike elsewhere on the route, closer than the true place
    index = DescriptorIndex.build(Metric.COSINE, range(400), map_matrix, np.arange(400.0))
    single = Localizer(index, SearchParams(prior=Prior.NONE, sequence_length=1))
    sequence = Localizer(index, SearchParams(prior=Prior.NONE, sequence_length=8))
    for t in range(290, 305):
        single_result = single.localize(queries[t], float(t))
        sequence_result = sequence.localize(queries[t], float(t))
    assert single_result.keyframe_id == 104
    assert sequence_result.keyframe_id == 304
    assert sequence_result.velocity == pytest.approx(1.0, abs=0.15)


def test_sequence_matching_without_odometry_uses_frames_as_steps():
    rng = np.random.default_rng(4)
    map_matrix = rng.normal(size=(200, 32)).astype(np.float32)
    index = DescriptorIndex.build(Metric.COSINE, range(200), map_matrix, np.arange(200.0))
    params = SearchParams(prior=Prior.NONE, sequence_length=5, velocity_min=1.5, velocity_max=2.5)
    localizer = Localizer(index, params)
    for t in range(50, 60):  # the map advances 2 rows per query frame
        query = map_matrix[2 * t] + rng.normal(scale=0.5, size=32).astype(np.float32)
        result = localizer.localize(query, None)
    assert result.row == 118 and result.velocity == pytest.approx(2.0)


@pytest.mark.parametrize("metric", [Metric.COSINE, Metric.EUCLIDEAN, Metric.MAD])
def test_faiss_and_numpy_agree_on_the_top_match(metric):
    index_np = random_index(3000, dim=64, metric=metric)
    index_faiss = DescriptorIndex.build(metric, index_np.ids, index_np.matrix, index_np.path_positions, faiss_threshold=1)
    assert index_faiss.uses_faiss() and not index_np.uses_faiss()
    for i in range(0, 3000, 250):
        query = index_np.matrix[i] + RNG.normal(scale=0.3, size=64).astype(np.float32)
        a = Localizer(index_np, SearchParams(prior=Prior.NONE)).localize(query)
        b = Localizer(index_faiss, SearchParams(prior=Prior.NONE)).localize(query)
        assert a.keyframe_id == b.keyframe_id
        assert a.distance == pytest.approx(b.distance, rel=1e-3, abs=1e-4)


def test_faiss_sq8_candidates_are_reranked_exactly():
    index_np = random_index(3000, dim=64)
    index_sq8 = DescriptorIndex.build(
        Metric.COSINE, index_np.ids, index_np.matrix, index_np.path_positions, faiss_threshold=1, faiss_index="sq8"
    )
    for i in range(0, 3000, 300):
        query = index_np.matrix[i] + RNG.normal(scale=0.3, size=64).astype(np.float32)
        a = Localizer(index_np, SearchParams(prior=Prior.NONE)).localize(query)
        b = Localizer(index_sq8, SearchParams(prior=Prior.NONE)).localize(query)
        assert a.keyframe_id == b.keyframe_id
        assert a.distance == pytest.approx(b.distance, abs=1e-6)  # exact distances, not quantised ones
    assert index_sq8.memory_bytes() < 2 * index_np.memory_bytes()
    with pytest.raises(ValueError, match="faiss_index"):
        DescriptorIndex(Metric.COSINE, 4, faiss_index="hnsw")


def test_live_index_grows_and_faiss_sees_new_rows():
    index = DescriptorIndex(Metric.COSINE, 16, faiss_threshold=1)
    vectors = RNG.normal(size=(70, 16)).astype(np.float32)
    for i in range(60):
        index.append(i, vectors[i], float(i))
    localizer = Localizer(index, SearchParams(prior=Prior.NONE))
    assert localizer.localize(vectors[59]).keyframe_id == 59
    for i in range(60, 70):
        index.append(i, vectors[i], float(i))
    assert len(index) == 70
    assert localizer.localize(vectors[65]).keyframe_id == 65


def test_bad_queries_and_empty_map():
    index = random_index(10, dim=8)
    localizer = Localizer(index)
    with pytest.raises(ValueError, match="8"):
        localizer.localize(np.zeros(9, np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        localizer.localize(np.full(8, np.nan, np.float32))
    # NaN odometry is treated as unknown, not propagated
    assert localizer.localize(index.matrix[2], float("nan")).row == 2
    assert Localizer(DescriptorIndex(Metric.MAD, 8)).localize(np.zeros(8, np.float32)) is None


def test_margin_is_nan_without_a_runner_up_and_then_not_confident():
    index = random_index(3, dim=8)
    result = Localizer(index, SearchParams(prior=Prior.NONE, exclusion=2)).localize(index.matrix[1])
    assert np.isnan(result.margin) and not result.confident


@settings(max_examples=60, deadline=None)
@given(
    size=st.integers(1, 60),
    window=st.integers(0, 80),
    sequence=st.integers(1, 4),
    steps=st.lists(st.floats(-3.0, 10.0), min_size=1, max_size=8),
    seed=st.integers(0, 1000),
    prior=st.sampled_from(list(Prior)),
)
def test_every_result_is_consistent_with_the_window_it_reports(size, window, sequence, steps, seed, prior):
    rng = np.random.default_rng(seed)
    matrix = rng.normal(size=(size, 8)).astype(np.float32)
    path_positions = np.cumsum(rng.uniform(0, 3, size))
    index = DescriptorIndex.build(Metric.COSINE, range(10, 10 + size), matrix, path_positions)
    localizer = Localizer(index, SearchParams(prior=prior, window=float(window), sequence_length=sequence, min_margin=0.0))
    path = 0.0
    for step in steps:  # odometry may even run backwards: results must stay consistent
        path += step
        result = localizer.localize(rng.normal(size=8).astype(np.float32), path, known_path=path)
        assert result.keyframe_id == int(index.ids[result.row])
        if not result.global_search:
            assert result.n_candidates <= max(window, 1)
        if prior is Prior.TRACKING:  # the belief's peak, which the measurement may not favour
            assert np.isfinite(result.spread_m) and result.spread_m > 0.0
        else:
            assert result.window_start_id <= result.keyframe_id <= result.window_end_id
            assert np.isnan(result.margin) or result.margin >= 0.0
            assert np.isnan(result.spread_m)


@pytest.mark.parametrize(
    "change", [{"window": -1}, {"sequence_length": 0}, {"velocity_min": 2.0, "velocity_max": 1.0}, {"prior": "gps"},
               {"route_filter": FilterParams(kidnap_probability=1.0)}],
)
def test_invalid_search_params_are_refused(change):
    with pytest.raises(ValueError):
        SearchParams().replace(**change)


# ----------------------------------------------------------------------------- map loading


def make_map(path, count: int = 6) -> None:
    with VisualMap.open(path, "create") as store:
        for i in range(count):
            image = RNG.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
            store.append(
                Keyframe(
                    stamp_ns=1_000 + i, frame_id="camera", position=(float(i), 0.0, 0.0), orientation=(0, 0, 0, 1),
                    scene_class="tunnel" if i % 2 else "station", score=0.1, memorability=0.5, reason="distance",
                    distance_since_last=1.0, path_position=float(i), image=image,
                )
            )


def test_descriptors_missing_from_the_map_are_computed_and_stored(tmp_path):
    path = tmp_path / "map.db"
    make_map(path)
    describer = PatchNormDescriber()
    with VisualMap.open(path, "append") as store:
        rows = load_map_descriptors(store, describer, batch_size=4, progress=False)
        assert rows.computed == 6 and rows.stored == 6 and len(rows) == 6
        assert describer.name in store.descriptor_names()
        again = load_map_descriptors(store, describer, progress=False)
        assert again.computed == 0
        np.testing.assert_array_equal(again.matrix, rows.matrix)
    assert rows.scene_classes[:2] == ["station", "tunnel"]
    index = build_index(rows, describer.metric)
    assert Localizer(index).localize(rows.matrix[4]).keyframe_id == int(rows.ids[4])


def test_a_keyframe_image_the_describer_refuses_is_skipped(tmp_path):
    class PickyDescriber(PatchNormDescriber):
        """Refuses the keyframe whose top-left pixel is odd, like a network refusing a mono16 image."""

        def describe(self, images):
            if any(int(image[0, 0, 0]) % 2 for image in images):
                raise ValueError("refused")
            return super().describe(images)

    path = tmp_path / "map.db"
    make_map(path, 8)
    with VisualMap.open(path, "read") as store:
        odd = {kf.id for kf in store.iter_keyframes() if int(kf.image[0, 0, 0]) % 2}
        rows = load_map_descriptors(store, PickyDescriber(), batch_size=4, progress=False)
    assert odd and set(rows.ids.tolist()) == set(range(1, 9)) - odd
    assert len(rows.skipped) == len(odd)


def test_read_only_map_computes_without_storing(tmp_path):
    path = tmp_path / "map.db"
    make_map(path, 3)
    with VisualMap.open(path, "read") as store:
        rows = load_map_descriptors(store, PatchNormDescriber(), progress=False)
        assert rows.computed == 3 and rows.stored == 0
        assert store.descriptor_names() == []


def test_keyframe_with_corrupt_image_is_skipped_with_a_reason(tmp_path):
    path = tmp_path / "map.db"
    make_map(path, 4)
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE keyframes SET image = x'00ff' WHERE id = 2")
    with VisualMap.open(path, "append") as store:
        rows = load_map_descriptors(store, PatchNormDescriber(), progress=False)
    assert rows.ids.tolist() == [1, 3, 4]
    assert len(rows.skipped) == 1 and "keyframe 2" in rows.skipped[0]


def test_empty_map_gives_an_empty_index(tmp_path):
    path = tmp_path / "map.db"
    VisualMap.open(path, "create").close()
    with VisualMap.open(path, "read") as store:
        rows = load_map_descriptors(store, PatchNormDescriber(), progress=False)
    index = build_index(rows, Metric.MAD)
    assert len(index) == 0 and Localizer(index).localize(np.zeros(2048, np.float32)) is None


# ----------------------------------------------------------------------------- evaluate localization


def map_from_bag(bag, map_path, every: int = 3) -> int:
    """A map store of every ``every``-th frame of a synthetic traversal, posed by its odometry."""
    from dmc_mapping.core.trajectory import stamp_to_ns
    from dmc_mapping.datasets.bag_io import bag_trajectory, decode_image, iter_messages, read_labels_from_bag

    trajectory = bag_trajectory(bag)
    labels = read_labels_from_bag(bag)
    topics = ("/camera/image_raw", "/camera/image_raw/compressed")
    count = 0
    with VisualMap.open(map_path, "create") as store:
        for i, (_, _, msg) in enumerate(iter_messages(bag, topics)):
            stamp = stamp_to_ns(msg.header.stamp)
            pose = trajectory.pose_at(stamp)
            if i % every or pose is None:
                continue
            store.append(
                Keyframe(
                    stamp_ns=stamp, frame_id="camera", position=pose.position, orientation=pose.orientation,
                    scene_class=labels.get(stamp, "undefined"), score=float("nan"), memorability=float("nan"),
                    reason="distance", distance_since_last=0.0, path_position=trajectory.path_position_at(stamp),
                    image=decode_image(msg),
                )
            )
            count += 1
    return count


@pytest.fixture(scope="module")
def synth_route(tmp_path_factory):
    from dmc_mapping.cli import main

    out = tmp_path_factory.mktemp("synth")
    assert main(["synth", "--out", str(out), "--traversals", "2", "--frames", "60", "--size", "160x120", "--quiet"]) == 0
    map_path = out / "map.db"
    assert map_from_bag(out / "traversal_0", map_path) == 20
    sparse = out / "sparse.db"
    map_from_bag(out / "traversal_0", sparse, every=12)
    return out, map_path, sparse


def test_evaluate_localization_on_a_synthetic_route(synth_route, tmp_path):
    import json

    from dmc_mapping.cli import main

    out, map_path, sparse = synth_route
    report = tmp_path / "loc.json"
    argv = ["evaluate", "localization", "--map", str(map_path), "--queries", str(out / "traversal_1"),
            "--tolerance-m", "3", "--window", "10", "--baseline", str(sparse), "--json", str(report), "--quiet"]
    assert main(argv) == 0
    figures = json.loads(report.read_text())
    for key in ("recall_at_1", "recall_at_1_scene", "recall_at_1_undefined", "recall_ceiling", "n_queries",
                "descriptor", "window"):
        assert key in figures
    assert figures["n_queries"] == 60 and figures["n_scene"] + figures["n_undefined"] == 60
    assert figures["descriptor"] == "patchnorm-64x32-16-clahe" and figures["window"] == 10
    # dense map (keyframes 4.5 m apart): nearly every query has a keyframe within 3 m (not the route's very end)
    assert figures["recall_ceiling"] >= 0.95
    assert figures["recall_at_1"] >= 3 * figures["chance_rate"]
    # the sparse baseline (18 m apart) cannot reach most queries
    assert figures["baseline"]["recall_ceiling"] < 0.5
    assert set(figures["percent_change"]) == {"recall_at_1", "recall_at_1_scene", "recall_at_1_undefined"}
    assert figures["prior"] == "known"
    low, high = figures["recall_at_1_ci"]
    assert low <= figures["recall_at_1"] <= high
    change_low, change_high = figures["percent_change_ci"]["recall_at_1"]
    assert change_low <= figures["percent_change"]["recall_at_1"] <= change_high
    assert figures["percent_change_significant"]["recall_at_1"] == (change_low > 0 or change_high < 0)
    with VisualMap.open(map_path) as store:  # computed on load and written back
        assert "patchnorm-64x32-16-clahe" in store.descriptor_names()


def test_evaluate_localization_refuses_bad_inputs(tmp_path, capsys):
    from dmc_mapping.cli import main

    assert main(["evaluate", "localization", "--frames", str(tmp_path)]) == 2
    assert main(["evaluate", "localization", "--map", str(tmp_path / "none.db"), "--queries", str(tmp_path)]) == 2
    assert "no such map" in capsys.readouterr().err
    folder = tmp_path / "frames"
    folder.mkdir()
    assert main(["evaluate", "localization", "--frames", str(folder), "--query-frames", str(folder)]) == 2
    assert "no images" in capsys.readouterr().err


def test_evaluate_localization_prints_what_it_left_out_and_degrades_the_odometry(synth_route, tmp_path, capsys):
    import json

    from dmc_mapping.cli import main

    out, _, _ = synth_route
    corrupt = tmp_path / "corrupt.db"
    map_from_bag(out / "traversal_0", corrupt)
    with sqlite3.connect(corrupt) as conn:
        conn.execute("UPDATE keyframes SET image = x'00ff' WHERE id = 5")
    report = tmp_path / "loc.json"
    argv = ["evaluate", "localization", "--map", str(corrupt), "--queries", str(out / "traversal_1"), "--prior",
            "tracking", "--odom-scale", "0.05", "--odom-noise", "0.1", "--odom-drift", "2", "--odom-seed", "3",
            "--json", str(report), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "left out: map keyframe 5:" in printed and "against 19 keyframes" in printed
    assert "blocks of 8 queries" in printed  # ceil(sqrt(60))
    figures = json.loads(report.read_text())
    assert figures["map_keyframes_left_out"] == 1 and figures["bootstrap_block"] == 8
    assert figures["odometry"] == "scale +5.0%, noise 0.1 per step, drift 2 deg/100 m (seed 3)"
    assert main([*argv[:-3], "--odom-drop", "1.5"]) == 2  # refused, in one line
    assert "drop share" in capsys.readouterr().err


def test_evaluate_frames_with_tolerance_and_ground_truth(tmp_path):
    import json

    import cv2

    from dmc_mapping.cli import main

    ref, query = tmp_path / "ref", tmp_path / "query"
    ref.mkdir()
    query.mkdir()
    rng = np.random.default_rng(5)
    for i in range(30):
        image = rng.integers(0, 256, size=(32, 64, 3), dtype=np.uint8)
        cv2.imwrite(str(ref / f"{i:04d}.png"), image)
        noisy = np.clip(image.astype(int) + rng.integers(-20, 21, size=image.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(query / f"{i:04d}.png"), noisy)
    (query / "0007.png").write_bytes(b"not a png")  # counted, not fatal
    truth = np.empty((30, 2), dtype=object)
    for i in range(30):
        truth[i] = [i, [max(i - 1, 0), i]]
    np.save(tmp_path / "gt.npy", truth, allow_pickle=True)
    report = tmp_path / "r.json"
    argv = ["evaluate", "localization", "--frames", str(ref), "--query-frames", str(query), "--window", "0",
            "--ground-truth", str(tmp_path / "gt.npy"), "--allow-pickle", "--json", str(report), "--quiet",
            "--per-query", str(tmp_path / "q.csv")]
    assert main(argv) == 0
    lines = (tmp_path / "q.csv").read_text().splitlines()
    assert lines[0] == "query,label,keyframe_id,correct,reachable,distance,margin,confident,window"
    assert len(lines) == 30 and lines[8].startswith("8,,")  # query 7 was unreadable
    figures = json.loads(report.read_text())
    assert figures["n_queries"] == 29 and figures["unreadable_images"] == 1
    assert figures["left_out"] == ["query 0007.png: does not decode"]
    assert figures["recall_at_1"] == 1.0 and figures["tolerance"] == "ground_truth"
    assert figures["chance_rate"] == pytest.approx(np.mean([1 / 30 if i == 0 else 2 / 30 for i in range(30) if i != 7]))


def test_bench_localizer_runs_and_writes_figures(tmp_path):
    import json

    from dmc_mapping.cli import main

    out = tmp_path / "bench.json"
    argv = ["bench", "localizer", "--sizes", "300", "--queries", "5", "--window", "20", "--sequence", "3",
            "--dim", "32", "--json", str(out)]
    assert main(argv) == 0
    figures = json.loads(out.read_text())
    cases = {(c["search"], c["backend"]) for c in figures["cases"]}
    assert cases == {("windowed", "numpy"), ("windowed_seq3", "numpy"), ("tracking", "numpy"), ("global", "numpy"),
                     ("global", "faiss"), ("global", "faiss-sq8"), ("route_filter", "numpy")}
    searches = [c for c in figures["cases"] if c["search"] != "route_filter"]
    assert all(c["top1_correct"] == 1.0 and c["bytes_per_keyframe"] > 32 * 4 for c in searches)
    assert all(c["median_ms"] > 0 for c in figures["cases"])
    assert "patchnorm-64x32-8" in figures["descriptor_ms"]


# ----------------------------------------------------------------------------- confidence and reach


def test_a_map_too_small_to_tell_places_apart_is_never_confident():
    index = random_index(6)  # with exclusion 2 a confident match needs 10 keyframes
    for prior in (Prior.TRACKING, Prior.NONE):
        localizer = Localizer(index, SearchParams(prior=prior))
        results = walk(localizer, index, [1, 2, 3, 4], noise=0.01)
        assert not any(r.confident for r in results)
        assert results[-1].reason == "map too small for a confident match: 6 keyframes, 10 needed"


def test_every_match_says_why_it_is_or_is_not_confident():
    index = random_index(200)
    tracking = Localizer(index, SearchParams(prior=Prior.TRACKING))
    results = walk(tracking, index, range(50, 80), noise=0.1)
    assert results[0].reason.startswith("belief") and "<" in results[0].reason  # one frame: not yet
    assert results[-1].confident and results[-1].reason.startswith("belief") and ">=" in results[-1].reason
    single = Localizer(index, SearchParams(prior=Prior.NONE)).localize(index.matrix[7])
    assert single.reason.startswith("margin") and ">= min_margin" in single.reason


def test_driving_past_the_end_of_the_map_is_never_confident_and_reports_how_far():
    index = random_index(200)
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING))
    walk(localizer, index, range(160, 200), noise=0.1)  # tracked to the last keyframe (path 199 m)
    rng = np.random.default_rng(3)
    for step in range(1, 16):  # then on, where nothing is mapped: the frames look like no keyframe
        result = localizer.localize(rng.normal(size=index.dim).astype(np.float32), 39.0 + step)
    assert not result.confident and "beyond the map" in result.reason
    assert result.off_map_m > 5.0 and result.row == 199
    assert result.route_position == pytest.approx(tuple(index.positions[199]))  # held at the end


def test_a_track_whose_peak_does_not_follow_the_odometry_is_not_confident():
    index = random_index(400)
    images_win = FilterParams(measurement_gain=3.0, motion_noise=0.5)  # a filter that trusts the camera most
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING, window=50, route_filter=images_win))
    results = walk(localizer, index, range(100, 130), noise=0.05)
    assert results[-1].confident
    # the camera sees one keyframe per frame, while the odometry says 3 m (3 keyframes) per frame
    for step in range(1, 13):
        result = localizer.localize(index.matrix[129 + step], 29.0 + 3.0 * step)
    assert result.row == 141  # the images win
    assert not result.confident and "odometry" in result.reason


def test_the_tracked_place_is_the_route_between_the_keyframes_at_the_peak():
    path = np.arange(0.0, 300.0, 3.0)  # keyframes 3 m apart; the grid is 3 m
    index = DescriptorIndex.build(Metric.COSINE, range(len(path)), RNG.normal(size=(len(path), 16)).astype(np.float32),
                                  path, positions=np.stack([path, np.zeros_like(path), np.zeros_like(path)], axis=1))
    localizer = Localizer(index, SearchParams(prior=Prior.TRACKING, window=30))
    result = localizer.localize(index.matrix[40], 0.0)
    assert result.route_position == pytest.approx((result.peak_path, 0.0, 0.0))
    assert result.keyframe_spacing_m == pytest.approx(3.0)


def test_on_a_growing_map_a_peak_far_behind_the_frontier_is_not_confident():
    from dmc_mapping.core.localization import frontier_refusal

    index = random_index(200)
    result = Localizer(index, SearchParams(prior=Prior.TRACKING)).localize(index.matrix[5], 0.0)
    result = replace(result, spread_m=2.0, keyframe_spacing_m=1.0)
    assert frontier_refusal(result, 9.0) is None  # within 3 x (spread + spacing): at the frontier
    assert "frontier" in frontier_refusal(result, 90.0)
