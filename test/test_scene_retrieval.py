"""core.scene_retrieval: class folders, the three aggregations, open-set rejection (no torch, no ROS)."""

from __future__ import annotations

import math
import pathlib

import cv2
import numpy as np
import pytest

from dmc_mapping.core.scene_retrieval import (
    Aggregation,
    ReferenceClasses,
    Rejection,
    RetrievalParams,
    SceneClassesError,
    SceneClassifier,
    pairwise_distances,
    read_class_folders,
)
from dmc_mapping.evaluation.scenes import LabelledEmbeddings, SceneEvaluation, evaluate, evenly_spaced, sequential_sections


def _refs(**classes: list[tuple[float, ...]]) -> ReferenceClasses:
    return ReferenceClasses({name: np.array(points, dtype=float) for name, points in classes.items()})


def _write_png(path: pathlib.Path, colour: tuple[int, int, int]) -> None:
    image = np.zeros((8, 12, 3), np.uint8)
    image[:] = colour[::-1]  # cv2 writes BGR
    assert cv2.imwrite(str(path), image)


def _mean_colour(images: list[np.ndarray]) -> np.ndarray:
    return np.stack([im.reshape(-1, 3).mean(0) for im in images])


def test_pairwise_distances_match_numpy() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 7)), rng.normal(size=(5, 7))
    expected = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    assert np.allclose(pairwise_distances(a, b), expected)
    assert np.all(pairwise_distances(a, a).diagonal() >= 0)


def test_class_folders_skip_bad_files_and_keep_order(tmp_path: pathlib.Path) -> None:
    (tmp_path / "tunnel").mkdir()
    (tmp_path / "railway").mkdir()
    _write_png(tmp_path / "tunnel" / "a.png", (5, 5, 5))
    _write_png(tmp_path / "railway" / "b.png", (200, 180, 90))
    _write_png(tmp_path / "railway" / "c.JPG", (190, 170, 80))
    (tmp_path / "railway" / "notes.txt").write_text("not an image")
    (tmp_path / "railway" / "broken.png").write_bytes(b"\x89PNG but truncated")
    (tmp_path / "railway" / "empty.jpg").write_bytes(b"")
    (tmp_path / ".hidden").mkdir()
    folders = read_class_folders(tmp_path)
    assert list(folders.images) == ["railway", "tunnel"]
    assert len(folders.images["railway"]) == 2
    assert folders.images["railway"][0][0, 0].tolist() == [200, 180, 90]  # RGB, not BGR
    reasons = {s.path.name: s.reason for s in folders.skipped}
    assert reasons["notes.txt"] == "not an image file" and reasons.keys() == {"notes.txt", "broken.png", "empty.jpg"}
    assert reasons["broken.png"].startswith("unreadable image (")
    assert reasons["empty.jpg"] == "unreadable image (no image data)"


def test_a_class_without_usable_images_is_skipped_naming_it_and_the_others_kept(tmp_path: pathlib.Path) -> None:
    (tmp_path / "station").mkdir()
    _write_png(tmp_path / "station" / "a.png", (1, 2, 3))
    (tmp_path / "bridge").mkdir()
    (tmp_path / "bridge" / "readme.md").write_text("x")
    (tmp_path / "tunnel").mkdir()
    folders = read_class_folders(tmp_path)
    assert list(folders.images) == ["station"]
    reasons = {skipped.path.name: skipped.reason for skipped in folders.skipped}
    assert reasons["bridge"] == "class 'bridge' skipped: no usable image"
    assert reasons["tunnel"] == "class 'tunnel' skipped: no usable image"


def test_a_folder_where_no_class_has_a_usable_image_is_an_error(tmp_path: pathlib.Path) -> None:
    (tmp_path / "bridge").mkdir()
    (tmp_path / "bridge" / "readme.md").write_text("x")
    with pytest.raises(SceneClassesError, match="no scene class"):
        read_class_folders(tmp_path)


def test_missing_or_flat_class_folders_are_errors(tmp_path: pathlib.Path) -> None:
    with pytest.raises(SceneClassesError, match="does not exist"):
        read_class_folders(tmp_path / "absent")
    _write_png(tmp_path / "loose.png", (1, 1, 1))
    with pytest.raises(SceneClassesError, match="no class sub-folders"):
        read_class_folders(tmp_path)


def test_from_folder_embeds_every_class(tmp_path: pathlib.Path) -> None:
    for name, colour in {"red": (250, 0, 0), "blue": (0, 0, 250)}.items():
        (tmp_path / name).mkdir()
        for i in range(2):
            _write_png(tmp_path / name / f"{i}.png", (abs(colour[0] - i), colour[1], abs(colour[2] - i)))
    (tmp_path / "red" / "junk.bin").write_bytes(b"\x00")
    references = ReferenceClasses.from_folder(tmp_path, _mean_colour)
    assert references.classes == ("blue", "red")
    assert references.counts() == {"blue": 2, "red": 2}
    assert [s.path.name for s in references.skipped] == ["junk.bin"]
    result = SceneClassifier(references).classify(np.array([240.0, 10.0, 0.0]))
    assert result.label == "red"


def test_embed_function_returning_the_wrong_shape_is_refused() -> None:
    with pytest.raises(SceneClassesError, match="returned shape"):
        ReferenceClasses.from_images({"a": [np.zeros((2, 2, 3), np.uint8)] * 2}, lambda ims: np.zeros((1, 4)))


def test_mean_distance_is_the_papers_rule() -> None:
    classifier = SceneClassifier(_refs(a=[(0, 0), (2, 0)], b=[(10, 0)]))
    result = classifier.classify(np.array([1.0, 0.0]))
    assert result.label == "a"
    assert result.score == pytest.approx(1.0)
    assert result.distances == pytest.approx({"a": 1.0, "b": 9.0})
    assert not result.rejected and result.nearest == "a"


def test_prototype_and_mean_distance_disagree_where_they_should() -> None:
    """A wide class whose centre is the query: far on average, but its prototype is exact."""
    refs = _refs(wide=[(-5, 0), (5, 0)], tight=[(0, 3), (0, 3)])
    query = np.array([0.0, 0.0])
    assert SceneClassifier(refs, RetrievalParams(Aggregation.MEAN_DISTANCE)).classify(query).label == "tight"
    prototype = SceneClassifier(refs, RetrievalParams(Aggregation.PROTOTYPE)).classify(query)
    assert prototype.label == "wide"
    assert prototype.distances == pytest.approx({"wide": 0.0, "tight": 3.0})


def test_knn_votes_among_the_k_nearest() -> None:
    refs = _refs(a=[(0, 0), (10, 0), (10, 1)], b=[(3, 0), (3, 1)])
    query = np.array([1.0, 0.0])
    one = SceneClassifier(refs, RetrievalParams(Aggregation.KNN, knn_k=1)).classify(query)
    assert one.label == "a" and one.score == pytest.approx(1.0)
    three = SceneClassifier(refs, RetrievalParams(Aggregation.KNN, knn_k=3)).classify(query)
    assert three.label == "b"
    # per-class distance: mean of that class's k nearest (b has only two)
    assert three.distances["b"] == pytest.approx((2.0 + math.hypot(2, 1)) / 2)


def test_global_rejection_makes_far_frames_undefined() -> None:
    classifier = SceneClassifier(
        _refs(a=[(0, 0), (2, 0)], b=[(10, 0)]), RetrievalParams(rejection=Rejection.GLOBAL, rejection_threshold=2.0)
    )
    near, far = classifier.classify_batch(np.array([[1.0, 0.0], [1.0, 50.0]]))
    assert near.label == "a" and not near.rejected
    assert far.label == "undefined" and far.rejected and far.nearest == "a"
    assert far.score == pytest.approx(far.distances["a"])


def test_per_class_thresholds_by_leave_one_out() -> None:
    circle = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    classifier = SceneClassifier(
        _refs(ring=circle, lone=[(100, 0)]), RetrievalParams(rejection=Rejection.PER_CLASS, rejection_percentile=100.0)
    )
    # each ring point's mean distance to the other three: (sqrt2 + sqrt2 + 2) / 3
    assert classifier.thresholds["ring"] == pytest.approx((2 * math.sqrt(2) + 2) / 3)
    assert classifier.uncalibrated == ("lone",) and math.isinf(classifier.thresholds["lone"])
    centre, outside, by_lone = classifier.classify_batch(np.array([[0.0, 0.0], [3.0, 0.0], [130.0, 0.0]]))
    assert centre.label == "ring"
    assert outside.label == "undefined" and outside.nearest == "ring"
    assert by_lone.label == "lone"  # a class leave-one-out cannot calibrate is never rejected


@pytest.mark.parametrize("aggregation", list(Aggregation))
def test_per_class_calibration_accepts_typical_references(aggregation: Aggregation) -> None:
    rng = np.random.default_rng(3)
    refs = ReferenceClasses({"a": rng.normal(0, 1, (20, 8)), "b": rng.normal(6, 1, (20, 8))})
    classifier = SceneClassifier(refs, RetrievalParams(aggregation, knn_k=3, rejection=Rejection.PER_CLASS))
    inliers = classifier.classify_batch(rng.normal(0, 1, (50, 8)))
    outliers = classifier.classify_batch(rng.normal(0, 1, (50, 8)) + np.r_[30.0, np.zeros(7)])
    assert sum(r.label == "a" for r in inliers) >= 40
    assert all(r.label == "undefined" for r in outliers)


def test_the_undefined_class_is_ordinary_and_never_counted_as_rejected() -> None:
    classifier = SceneClassifier(
        _refs(undefined=[(50, 50)], a=[(0, 0)]), RetrievalParams(rejection=Rejection.GLOBAL, rejection_threshold=1.0)
    )
    result = classifier.classify(np.array([48.0, 50.0]))
    assert result.label == "undefined" and not result.rejected and result.nearest == "undefined"


def test_batch_equals_single() -> None:
    rng = np.random.default_rng(5)
    refs = ReferenceClasses({c: rng.normal(i, 1, (6, 4)) for i, c in enumerate("abc")})
    queries = rng.normal(1, 1.5, (10, 4))
    for aggregation in Aggregation:
        classifier = SceneClassifier(refs, RetrievalParams(aggregation))
        for batched, single in zip(classifier.classify_batch(queries), map(classifier.classify, queries), strict=True):
            assert batched.label == single.label
            assert batched.distances == pytest.approx(single.distances, rel=1e-12)


def test_bad_queries_and_parameters_raise() -> None:
    classifier = SceneClassifier(_refs(a=[(0, 0)], b=[(1, 1)]))
    with pytest.raises(ValueError, match="dimensions"):
        classifier.classify(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        classifier.classify(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="classify_batch"):
        classifier.classify(np.zeros((2, 2)))
    for bad, field in [
        (RetrievalParams(knn_k=0), "knn_k"),
        (RetrievalParams(rejection_threshold=-1.0), "rejection_threshold"),
        (RetrievalParams(rejection_percentile=0.0), "rejection_percentile"),
    ]:
        with pytest.raises(ValueError, match=field):
            SceneClassifier(_refs(a=[(0, 0)]), bad)
    with pytest.raises(ValueError):
        RetrievalParams(aggregation="vote").validate()  # type: ignore[arg-type]
    with pytest.raises(SceneClassesError, match="different sizes"):
        ReferenceClasses({"a": np.zeros((1, 2)), "b": np.zeros((1, 3))})


# --- the evaluation protocol (dmc-mapping evaluate scenes) -------------------------------------


def _traversal(labels: list[str], seed: int = 0) -> LabelledEmbeddings:
    """Embeddings clustered by class (class i around 10*e_i), in the order the labels give."""
    rng = np.random.default_rng(seed)
    names = sorted(set(labels))
    centres = {name: 10.0 * np.eye(len(names))[i] for i, name in enumerate(names)}
    vectors = np.stack([centres[name] + rng.normal(0, 0.5, len(names)) for name in labels])
    return LabelledEmbeddings(vectors, tuple(labels), tuple(range(len(labels))))


def test_sections_are_sequential_per_class() -> None:
    parts = sequential_sections(["a", "b", "a", "a", "b", "a", "b", "b", "a"], 2)
    assert [p.tolist() for p in parts["a"]] == [[0, 2, 3], [5, 8]]
    assert [p.tolist() for p in parts["b"]] == [[1, 4], [6, 7]]
    assert evenly_spaced(np.arange(10), 3).tolist() == [0, 4, 9]
    assert evenly_spaced(np.arange(3), 0).tolist() == [0, 1, 2]


def test_protocol_queries_never_include_the_fold_references() -> None:
    labels = ["tunnel"] * 8 + ["railway"] * 12
    result = evaluate(_traversal(labels), RetrievalParams(), sections=4)
    # each fold: a quarter of each class is the references, the rest are queries; over 4 folds every
    # frame is a query 3 times
    assert result.confusion.sum() == 3 * len(labels)
    assert result.per_class_accuracy == {"railway": 1.0, "tunnel": 1.0}
    assert result.average_accuracy == 1.0 and result.macro_f1 == 1.0
    assert result.undefined_accuracy is None


def test_metrics_of_a_known_confusion_matrix() -> None:
    result = SceneEvaluation(
        "mean_distance",
        classes=("a", "b", "undefined"),
        predicted_labels=("a", "b", "undefined"),
        confusion=np.array([[8, 2, 0], [4, 4, 0], [0, 5, 5]]),
    )
    assert result.per_class_accuracy == {"a": 0.8, "b": 0.5, "undefined": 0.5}
    assert result.average_accuracy == pytest.approx(0.65)  # defined classes only
    assert result.undefined_accuracy == 0.5
    assert result.overall_accuracy == pytest.approx(17 / 28)
    f1 = {"a": 2 * (8 / 12) * 0.8 / (8 / 12 + 0.8), "b": 2 * (4 / 11) * 0.5 / (4 / 11 + 0.5), "undefined": 2 / 3}
    assert result.macro_f1 == pytest.approx(np.mean(list(f1.values())))


def test_protocol_undefined_sample_exclusions_and_rejection_column() -> None:
    labels = ["a"] * 8 + ["undefined"] * 40 + ["b"] * 8 + ["tiny_class"] * 3
    data = _traversal(labels)
    result = evaluate(data, RetrievalParams(), sections=4, undefined_max=8)
    assert result.excluded == {"tiny_class": "3 labelled frames, fewer than the 4 sections"}
    assert result.confusion[result.classes.index("undefined")].sum() == 3 * 8
    assert result.undefined_accuracy == 1.0
    rejecting = evaluate(
        _traversal(["a"] * 8 + ["b"] * 8), RetrievalParams(rejection=Rejection.GLOBAL, rejection_threshold=1e-3)
    )
    assert rejecting.predicted_labels == ("a", "b", "undefined")
    assert rejecting.average_accuracy == 0.0  # every query rejected
    with pytest.raises(ValueError, match="two classes"):
        evaluate(_traversal(["a"] * 8), RetrievalParams())
    with pytest.raises(ValueError, match="sections"):
        evaluate(data, RetrievalParams(), sections=1)


def test_evaluate_scenes_command_on_a_frames_folder(tmp_path: pathlib.Path) -> None:
    import argparse
    import json

    from dmc_mapping.evaluation import scenes as command

    frames = tmp_path / "frames"
    frames.mkdir()
    rows = ["frame,class"]
    colours = {"red": (230, 20, 20), "blue": (20, 20, 230)}
    for i in range(16):
        name = "red" if i < 8 else "blue"
        _write_png(frames / f"f{i:03d}.png", colours[name])
        rows.append(f"{i},{name}")
    (frames / "f999.png").write_bytes(b"broken")
    rows += ["16,red", "oops", "17,"]
    (tmp_path / "labels.csv").write_text("\n".join(rows) + "\n")
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(
        ["--frames", str(frames), "--labels", str(tmp_path / "labels.csv"), "--backbone", "tiny", "--device", "cpu",
         "--aggregation", "all", "--json", str(tmp_path / "out.json"), "--plot", str(tmp_path / "cm.png"), "--quiet"]
    )  # fmt: skip
    assert command.run(args) == 0
    report = json.loads((tmp_path / "out.json").read_text())
    assert [r["rule"] for r in report["results"]] == ["mean_distance", "prototype", "knn"]
    assert report["frames"] == {"blue": 8, "red": 8}
    assert report["unreadable_frames"] == 1  # f999.png is frame 16, labelled red
    assert all(r["average_accuracy"] == 1.0 for r in report["results"])
    for rule in ("mean_distance", "prototype", "knn"):
        assert (tmp_path / f"cm_{rule}.png").stat().st_size > 1000
    bad = parser.parse_args(["--frames", str(tmp_path / "absent"), "--labels", str(tmp_path / "labels.csv")])
    assert command.run(bad) == 2


@pytest.mark.parametrize("compressed", [False, True])
def test_evaluate_scenes_command_on_a_bag_with_its_label_topic(tmp_path: pathlib.Path, compressed: bool) -> None:
    import argparse
    import json

    from dmc_mapping.datasets.bag_io import BagWriter
    from dmc_mapping.evaluation import scenes as command

    colours = {"red": (230, 20, 20), "blue": (20, 20, 230), "undefined": (120, 120, 120)}
    order = ["red"] * 4 + ["undefined"] * 6 + ["blue"] * 4 + ["unlabelled"] * 2
    bag = tmp_path / "traversal"
    with BagWriter(bag, compressed=compressed) as writer:
        for i, name in enumerate(order):
            stamp_ns = 1_000_000_000 + i * 100_000_000
            if name != "unlabelled":
                writer.write_label(stamp_ns, name)
            image = np.zeros((24, 32, 3), np.uint8)
            image[:] = colours.get(name, (0, 0, 0))
            writer.write_image(stamp_ns, image)
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    out = tmp_path / "out.json"
    args = parser.parse_args(["--bag", str(bag), "--backbone", "tiny", "--device", "cpu", "--json", str(out), "--quiet"])
    assert command.run(args) == 0
    report = json.loads(out.read_text())
    assert report["frames"] == {"blue": 4, "red": 4, "undefined": 6}
    assert report["labels"].endswith("/ground_truth/scene")
    (result,) = report["results"]
    assert result["average_accuracy"] == 1.0 and result["undefined_accuracy"] == 1.0
    assert command.run(parser.parse_args(["--frames", str(tmp_path), "--backbone", "tiny"])) == 2  # needs --labels
