"""The score cache: built from bags made in the test (H5's synth, the `tiny` backbone), round trips,
refuses to mix settings, and reports bad files and bad bags clearly."""

from __future__ import annotations

import numpy as np
import pytest
from test_eval_mapping import FINGERPRINT, synthetic_cache

from dmc_mapping.cli import main
from dmc_mapping.datasets import bag_io
from dmc_mapping.datasets.labels import read_labels
from dmc_mapping.datasets.synth import SynthConfig, generate
from dmc_mapping.evaluation.cache_format import CacheError, ScoreCache

TINY = ["--backbone", "tiny", "--no-resmem", "--device", "cpu", "--threads", "1"]


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    out = tmp_path_factory.mktemp("route")
    generate(SynthConfig(out=out, traversals=2, frames=40, size=(64, 48), references_per_class=2), show_progress=False)
    return out


@pytest.fixture(scope="module")
def built(route, tmp_path_factory):
    """A cache of traversal_0, then traversal_1 appended with the same settings."""
    path = tmp_path_factory.mktemp("cache") / "cache.npz"
    common = ["--out", str(path), "--scene-classes", str(route / "scene_classes"), *TINY]
    assert main(["evaluate", "cache", str(route / "traversal_0"), *common]) == 0
    assert main(["evaluate", "cache", str(route / "traversal_1"), *common, "--append"]) == 0
    return path


def test_the_cache_holds_every_frame_with_its_scores(route, built):
    cache = ScoreCache.load(built)
    assert cache.traversal_names == ["traversal_0", "traversal_1"]
    assert cache.classes == sorted(p.name for p in (route / "scene_classes").iterdir())
    assert set(cache.descriptor_metrics) == {"patchnorm-64x32-8", "cnn-tiny-gem3-layer4"}
    for name in cache.traversal_names:
        frames = cache.traversal(name)
        labels = read_labels(route / name / "labels.csv")
        assert len(frames) == 40
        assert list(frames.labels) == [labels.by_key[i] for i in range(40)]
        assert frames.scene_distances.shape == (40, len(cache.classes))
        assert np.isfinite(frames.scene_distances).all() and (frames.scene_distances >= 0).all()
        assert np.allclose(np.linalg.norm(frames.scene_embedding, axis=1), 1.0, atol=1e-4)
        assert np.all(np.diff(frames.path_position) > 0)
        assert np.all(np.diff(frames.stamp_ns) > 0)
        assert ((frames.memorability_score >= 0) & (frames.memorability_score <= 1)).all()
        assert np.isnan(frames.memorability).all()  # ResMem was switched off
        for matrix in frames.descriptors.values():
            assert matrix.shape[0] == 40 and np.isfinite(matrix).all()
        assert frames.thumbnails.shape[1:] == (72, 96, 3)
    assert cache.fingerprint["backbone"] == "tiny"
    assert cache.fingerprint["reference_classes"] != "none"


def test_the_stored_distances_are_the_mean_distance_rule_on_the_stored_embeddings(route, built):
    """Recomputing from the cache must agree with what the classifier computed while building it."""
    from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassifier
    from dmc_mapping.models.backbones import BackboneSpec
    from dmc_mapping.models.engine import get_engine
    from dmc_mapping.models.heads import SceneEmbedder

    engine = get_engine(BackboneSpec("tiny"), "resmem", "cpu")
    embedder = SceneEmbedder()
    refs = ReferenceClasses.from_folder(route / "scene_classes", lambda images: embedder(engine.trunk(images).pooled))
    frames = ScoreCache.load(built).traversal("traversal_1")
    results = SceneClassifier(refs).classify_batch(frames.scene_embedding)
    expected = np.asarray([[r.distances[c] for c in refs.classes] for r in results])
    assert np.allclose(frames.scene_distances, expected, atol=1e-4)


def test_save_and_load_round_trip(tmp_path):
    cache = synthetic_cache(traversals=2)
    path = tmp_path / "c.npz"
    cache.save(path)
    loaded = ScoreCache.load(path)
    assert loaded.header == cache.header
    assert set(loaded.arrays) == set(cache.arrays)
    for name, array in cache.arrays.items():
        assert np.array_equal(loaded.arrays[name], array), name
    assert list(loaded.traversal("t1").labels) == list(cache.traversal("t1").labels)


def test_merging_refuses_other_settings():
    a = synthetic_cache()
    b = synthetic_cache(fingerprint={**FINGERPRINT, "backbone": "resnet152_imagenet"})
    with pytest.raises(CacheError, match="backbone: 'synthetic' != 'resnet152_imagenet'"):
        a.merge(b)
    with pytest.raises(CacheError, match="already holds a traversal named 't0'"):
        a.merge(synthetic_cache())


def test_appending_with_another_model_is_refused_and_leaves_the_cache_alone(route, built, capsys):
    before = built.read_bytes()
    code = main(["evaluate", "cache", str(route / "traversal_1"), "--out", str(built), "--append",
                 "--scene-classes", str(route / "scene_classes"), *TINY, "--descriptors", "patchnorm"])
    assert code == 2
    err = capsys.readouterr().err
    assert "cannot be mixed" in err and "descriptors" in err
    assert built.read_bytes() == before


def test_an_existing_cache_is_not_overwritten_by_default(route, built, capsys):
    assert main(["evaluate", "cache", str(route / "traversal_0"), "--out", str(built), *TINY]) == 2
    assert "--append" in capsys.readouterr().err


def test_corrupt_and_foreign_files_are_reported(tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(CacheError, match="cannot be read"):
        ScoreCache.load(garbage)
    good = tmp_path / "good.npz"
    synthetic_cache().save(good)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CacheError, match=str(truncated)):
        ScoreCache.load(truncated)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.zeros(3))
    with pytest.raises(CacheError, match="no header"):
        ScoreCache.load(foreign)
    cache = synthetic_cache()
    cache.header["version"] = 99
    with pytest.raises(CacheError, match="version 99"):
        ScoreCache(cache.header, cache.arrays)
    with pytest.raises(CacheError, match="does not exist"):
        ScoreCache.load(tmp_path / "absent.npz")


def test_a_bag_without_odometry_is_a_clear_error(tmp_path, capsys):
    bag = tmp_path / "no_odom"
    with bag_io.BagWriter(bag) as writer:
        writer.write_image(1_000, np.zeros((24, 32, 3), np.uint8))
    assert main(["evaluate", "cache", str(bag), "--out", str(tmp_path / "c.npz"), *TINY]) == 2
    assert "odometry" in capsys.readouterr().err
    assert not (tmp_path / "c.npz").exists()


def test_a_corrupt_image_is_skipped_and_counted(tmp_path):
    bag = tmp_path / "one_bad"
    rng = np.random.default_rng(0)
    with bag_io.BagWriter(bag, compressed=True) as writer:
        for i in range(6):
            stamp = 1_000_000_000 + i * 100_000_000
            writer.write_odometry(stamp, (1.5 * i, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
            if i == 3:
                bad = bag_io.compressed_message(np.zeros((24, 32, 3), np.uint8), stamp, "camera")
                bad.data = np.frombuffer(b"\xff\xd8broken jpeg", dtype=np.uint8)
                writer.write(bag_io.COMPRESSED_IMAGE_TOPIC, bag_io.COMPRESSED_TYPE, stamp, bad)
            else:
                writer.write_image(stamp, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    out = tmp_path / "c.npz"
    assert main(["evaluate", "cache", str(bag), "--out", str(out), *TINY, "--descriptors", "patchnorm"]) == 0
    cache = ScoreCache.load(out)
    assert len(cache) == 5
    assert cache.traversal_info("one_bad")["skipped"] == {"bad_image": 1}
    assert cache.traversal_info("one_bad")["labels_source"] == ""
    assert set(cache.traversal("one_bad").labels) == {""}


@pytest.mark.real_weights
@pytest.mark.slow
def test_real_weights_cache_scores_resmem_on_the_shared_trunk(tmp_path):
    """ResNet-152 + ResMem from the resmem package: ResMem scores lie in (0, 1) and the fingerprint
    names the checkpoint (skips when resmem is not installed)."""
    pytest.importorskip("resmem")
    route = tmp_path / "route"
    generate(SynthConfig(out=route, traversals=1, frames=10, size=(64, 48), references_per_class=1), show_progress=False)
    out = tmp_path / "c.npz"
    assert main(["evaluate", "cache", str(route / "traversal_0"), "--out", str(out), "--scene-classes",
                 str(route / "scene_classes"), "--device", "cpu", "--threads", "2", "--descriptors", "patchnorm"]) == 0
    cache = ScoreCache.load(out)
    frames = cache.traversal("traversal_0")
    assert ((frames.memorability > 0) & (frames.memorability < 1)).all()
    assert frames.scene_embedding.shape == (10, 2048)
    assert cache.fingerprint["checkpoint"] != "none"
    assert cache.fingerprint["memorability"].startswith("resmem ")


def test_a_setting_added_later_enters_the_fingerprint_unless_declared_neutral():
    """A setting the fingerprint does not name yet (a later inference backend, say) enters it as its
    value, so every engine that builds from the settings stamps it and caches of two values never mix."""
    import dataclasses

    from dmc_mapping.evaluation.cache_producers import (
        FINGERPRINTED_SETTINGS,
        SETTINGS_OUTSIDE_FINGERPRINT,
        CacheSettings,
        NetworkProducers,
    )

    assert {f.name for f in dataclasses.fields(CacheSettings)} >= FINGERPRINTED_SETTINGS | SETTINGS_OUTSIDE_FINGERPRINT
    later = dataclasses.make_dataclass("Later", [("inference_backend", str, "openvino")], bases=(CacheSettings,),
                                       frozen=True)
    settings = later(backbone="tiny", resmem=False, device="cpu", threads=1, staticity="none", descriptors=("patchnorm",))
    fingerprint = NetworkProducers(settings).fingerprint(None)
    assert fingerprint["inference_backend"] == "openvino"
    assert not SETTINGS_OUTSIDE_FINGERPRINT & set(fingerprint)
    assert fingerprint["backbone"] == "tiny"
