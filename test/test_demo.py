"""``dmc-mapping demo``: the four nodes in one process on synthetic bags, end to end.

The demo runs as a user runs it (the console script in a subprocess, inheriting the test's ROS
domain), so its exit codes and its JSON are what is checked. The metric helpers are unit-tested
without ROS.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dmc_mapping.apps.demo import DemoConfig, DemoError, distance_map_path
from dmc_mapping.datasets.ground_truth import TraversalTruth, read_truth, write_truth_map
from dmc_mapping.datasets.sample_bags import SampleError, find_sample
from dmc_mapping.datasets.synth import SynthConfig, generate
from dmc_mapping.evaluation.demo_figures import (
    distance_interval_selection,
    inclusion_fraction,
    paper_window_m,
    query_outcomes,
)

REQUIRED_KEYS = ("keyframes", "frames", "scene_class_inclusion", "distance_baseline_inclusion",
                 "recall_at_1_scene", "recall_at_1_undefined")  # fmt: skip


def demo_command(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("dmc-mapping")), "demo", *args]


def run_demo(tmp_path: Path, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(demo_command(*args), cwd=tmp_path, env=dict(os.environ), capture_output=True,
                          text=True, timeout=timeout, check=False)


@pytest.fixture(scope="module")
def small_bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short traversals (one pedestrian crossing each) and two references per class."""
    out = tmp_path_factory.mktemp("demo_bags") / "bags"
    generate(SynthConfig(out=out, traversals=2, frames=40, references_per_class=2), show_progress=False)
    return out


# --- metric helpers (no ROS) ----------------------------------------------------------------------

def test_distance_interval_selection_spaces_frames_evenly_along_the_path() -> None:
    path = np.arange(0.0, 101.0, 1.0)  # 101 frames 1 m apart
    assert distance_interval_selection(path, 5).tolist() == [0, 25, 50, 75, 100]
    uneven = np.array([0.0, 0.1, 0.2, 5.0, 9.9, 10.0])  # a stop, then driving on
    assert distance_interval_selection(uneven, 3).tolist() == [0, 3, 5]


def test_distance_interval_selection_skips_frames_without_odometry_and_caps_the_count() -> None:
    path = np.array([np.nan, 0.0, 1.0, np.nan, 3.0])
    assert distance_interval_selection(path, 10).tolist() == [1, 2, 4]
    assert distance_interval_selection(path, 0).size == 0
    assert distance_interval_selection(np.full(3, np.nan), 2).size == 0


def test_inclusion_is_a_fraction_and_nan_without_scene_frames() -> None:
    selected = np.array([True, False, True, False])
    is_scene = np.array([True, True, False, False])
    assert inclusion_fraction(selected, is_scene) == 0.5
    assert math.isnan(inclusion_fraction(selected, np.zeros(4, dtype=bool)))


def test_query_outcomes_judge_matches_by_position_and_count_unanswered_frames_as_failures() -> None:
    keyframes = [SimpleNamespace(id=k, position=(10.0 * (k - 1), 0.0, 0.0)) for k in (1, 2, 3, 4)]
    truth = TraversalTruth(
        stamps=np.array([100, 200, 300, 400], dtype=np.int64),
        labels=["undefined", "roundabout", "roundabout", "undefined"],
        positions=np.array([[1.0, 0, 0], [12.0, 0, 0], [29.0, 0, 0], [500.0, 0, 0]]),
        path=np.array([1.0, 12.0, 29.0, 500.0]),
        orientations=np.tile([0.0, 0.0, 0.0, 1.0], (4, 1)),
    )
    answers = {
        100: ("confident", {"keyframe_id": "1", "window": "global", "confident": "true"}),
        200: ("unconfident", {"keyframe_id": "4", "window": "1..4", "window_start_id": "1", "window_end_id": "4",
                              "confident": "false"}),  # 18 m off
        # 300 never answered; 400 matched but no keyframe lies within tolerance of it
        400: ("confident", {"keyframe_id": "4", "window": "3..4", "window_start_id": "3", "window_end_id": "4",
                            "confident": "true"}),
    }
    outcomes = query_outcomes(truth, answers, keyframes, tolerance_m=5.0)
    assert [o.correct for o in outcomes] == [True, False, False, False]
    assert [o.reachable for o in outcomes] == [True, True, True, False]
    assert [o.confident for o in outcomes] == [True, False, False, True]
    assert [o.global_search for o in outcomes] == [True, False, False, False]
    assert outcomes[1].chance == 0.25 and outcomes[0].chance == 0.25 and outcomes[3].chance == 0.0
    assert [o.label for o in outcomes] == truth.labels


def test_the_localization_window_is_the_papers_100_frames_in_metres() -> None:
    path = np.array([np.nan, 0.0, 1.5, 3.0, 4.5, np.nan])  # frames 1.5 m apart where odometry covers them
    truth = TraversalTruth(np.arange(6), ["undefined"] * 6, np.zeros((6, 3)), path, np.zeros((6, 4)))
    assert paper_window_m(truth) == pytest.approx(150.0)
    still = TraversalTruth(np.arange(3), ["undefined"] * 3, np.zeros((3, 3)), np.zeros(3), np.zeros((3, 4)))
    with pytest.raises(SampleError, match="odometry path"):
        paper_window_m(still)


def test_truth_of_a_synth_traversal_matches_its_labels_csv(small_bags: Path) -> None:
    truth = read_truth(small_bags / "traversal_0")
    rows = (small_bags / "traversal_0" / "labels.csv").read_text().splitlines()[1:]
    assert truth.labels == [row.split(",")[1] for row in rows]
    assert len(truth) == 40 and np.all(np.diff(truth.stamps) > 0)
    assert np.all(np.isfinite(truth.positions)) and np.all(np.diff(truth.path) > 0)
    assert 0 < int(truth.is_scene.sum()) < 40


def test_distance_map_holds_the_chosen_frames_with_their_poses_and_true_classes(tmp_path: Path,
                                                                              small_bags: Path) -> None:
    from dmc_mapping.core.visual_map import VisualMap

    truth = read_truth(small_bags / "traversal_0")
    chosen = distance_interval_selection(truth.path, 6)
    path = distance_map_path(tmp_path / "demo.db")
    assert path.name == "demo_distance.db"
    assert write_truth_map(path, small_bags / "traversal_0", truth, chosen) == 6
    with VisualMap.open(path, "read") as store:
        keyframes = list(store.iter_keyframes())
    assert [kf.stamp_ns for kf in keyframes] == truth.stamps[chosen].tolist()
    assert [kf.scene_class for kf in keyframes] == [truth.labels[i] for i in chosen]
    assert {kf.reason for kf in keyframes} == {"distance"}
    assert np.allclose([kf.position for kf in keyframes], truth.positions[chosen])
    assert keyframes[0].image.shape == (240, 320, 3)
    # written again, the map is replaced rather than appended to
    assert write_truth_map(path, small_bags / "traversal_0", truth, chosen[:2]) == 2


def test_find_sample_names_what_is_missing(tmp_path: Path, small_bags: Path) -> None:
    with pytest.raises(SampleError, match="does not exist"):
        find_sample(tmp_path / "nowhere", "traversal_0", "traversal_1")
    with pytest.raises(SampleError, match="no traversal traversal_5"):
        find_sample(small_bags, "traversal_0", "traversal_5")
    with pytest.raises(SampleError, match="must differ"):
        find_sample(small_bags, "traversal_0", "traversal_0")
    sample = find_sample(small_bags, "traversal_0", "traversal_1")
    assert sample.image_transport == "compressed" and sample.image_topic == "/camera/image_raw"


@pytest.mark.parametrize(("threshold_s", "reason"), [(-0.1, "must be >= 0"), (math.nan, "must be finite")])
def test_demo_refuses_the_threshold_the_mapper_would_refuse(threshold_s: float, reason: str) -> None:
    with pytest.raises(DemoError, match=f"threshold_s: .* {reason}"):
        DemoConfig(threshold_s=threshold_s).validate()


# --- the command ------------------------------------------------------------------------------------

@pytest.mark.ros
def test_demo_refuses_a_missing_or_incomplete_bags_folder(tmp_path: Path) -> None:
    missing = run_demo(tmp_path, "--bags", str(tmp_path / "absent"))
    assert missing.returncode == 2
    assert "does not exist" in missing.stderr and "Traceback" not in missing.stderr
    incomplete = tmp_path / "bags"
    (incomplete / "traversal_0").mkdir(parents=True)
    (incomplete / "traversal_0" / "metadata.yaml").write_text("not: a bag\n")
    broken = run_demo(tmp_path, "--bags", str(incomplete))
    assert broken.returncode == 2
    assert "traversal_0" in broken.stderr and "Traceback" not in broken.stderr


@pytest.mark.ros
def test_demo_stops_at_once_when_no_reference_image_is_readable(tmp_path: Path, small_bags: Path) -> None:
    bags = tmp_path / "bags"
    bags.mkdir()
    for name in ("traversal_0", "traversal_1"):
        (bags / name).symlink_to(small_bags / name)
    for cls in ("roundabout", "undefined"):
        (bags / "scene_classes" / cls).mkdir(parents=True)
        (bags / "scene_classes" / cls / "example.png").write_bytes(b"not a png")
    result = run_demo(tmp_path, "--bags", str(bags), "--map", str(tmp_path / "demo.db"), "--backbone", "tiny",
                      "--quiet")
    assert result.returncode == 2, result.stderr[-2000:]
    assert "no usable classes" in result.stderr and "Traceback" not in result.stderr
    assert "decisions" not in result.stdout  # stopped before replaying anything


@pytest.mark.ros
def test_demo_refuses_to_mix_its_replay_with_another_publisher(tmp_path: Path, small_bags: Path) -> None:
    from nav_msgs.msg import Odometry

    from dmc_mapping.ros.harness import RosHarness

    with RosHarness("odometry_intruder") as intruder:
        intruder.node.create_publisher(Odometry, "/odom", 10)
        result = run_demo(tmp_path, "--bags", str(small_bags), "--map", str(tmp_path / "demo.db"),
                          "--backbone", "tiny", "--quiet")
    assert result.returncode == 2, result.stderr[-2000:]
    assert "publishes /odom" in result.stderr and "ROS_DOMAIN_ID" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_demo_end_to_end_with_the_tiny_backbone(tmp_path: Path, small_bags: Path) -> None:
    out = tmp_path / "demo.json"
    map_path = tmp_path / "maps" / "demo.db"
    first = run_demo(tmp_path, "--bags", str(small_bags), "--map", str(map_path), "--backbone", "tiny",
                     "--json", str(out), "--quiet")
    assert first.returncode == 0, first.stderr[-3000:]
    figures = json.loads(out.read_text())
    for key in REQUIRED_KEYS:
        assert key in figures, key
    assert figures["frames"] == 40
    assert 0 < figures["keyframes"] <= figures["frames"]
    assert figures["decisions"] == 40 and figures["decision_timeouts"] == 0  # one decision per image
    assert figures["malformed_answers"] == 0
    assert figures["trunk_passes_per_frame"] == 1.0
    assert sum(figures["keyframes_by_reason"].values()) == figures["keyframes"]
    assert sum(figures["keyframes_by_true_class"].values()) == figures["keyframes"]
    for key in ("scene_class_inclusion", "distance_baseline_inclusion", "recall_at_1_scene",
                "recall_at_1_undefined", "recall_ceiling", "distance_baseline_recall_at_1_scene",
                "distance_baseline_recall_at_1_undefined"):
        assert 0.0 <= figures[key] <= 1.0, key
    assert figures["queries"] == 40 and figures["matches"] == 40 and figures["match_timeouts"] == 0
    assert figures["distance_baseline_matches"] == 40
    assert Path(figures["distance_baseline_map"]) == tmp_path / "maps" / "demo_distance.db"
    assert "R@1 scene-class frames" in first.stdout
    assert figures["localizer_window_m"] > 0 and "significant" in first.stdout
    comparison = figures["dmc_versus_distance"]
    assert {"5", "10", "20"} <= set(comparison)
    for row in comparison.values():
        low, high = row["recall_at_1_ci"]
        assert low <= row["recall_at_1"] <= high
        change_low, change_high = row["percent_change_ci"]
        if row["percent_change"] is not None:
            assert change_low <= row["percent_change"] <= change_high
            assert row["percent_change_significant"] == (change_low > 0 or change_high < 0)

    # the map is rebuilt, not appended to, on every run
    second = run_demo(tmp_path, "--bags", str(small_bags), "--map", str(map_path), "--backbone", "tiny",
                      "--json", str(out), "--quiet")
    assert second.returncode == 0, second.stderr[-3000:]
    assert json.loads(out.read_text())["keyframes"] == figures["keyframes"]


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.real_weights
def test_demo_with_the_real_weights_on_the_shipped_bags(tmp_path: Path, repo_root: Path) -> None:
    pytest.importorskip("resmem")
    bags = repo_root / "bags"
    if not (bags / "traversal_0").is_dir():
        pytest.skip("the shipped bags/ sample is absent (make bags)")
    out = tmp_path / "demo.json"
    result = run_demo(tmp_path, "--bags", str(bags), "--map", str(tmp_path / "demo.db"), "--json", str(out),
                      "--quiet", timeout=900.0)
    assert result.returncode == 0, result.stderr[-3000:]
    figures = json.loads(out.read_text())
    print(json.dumps(figures, indent=2))
    assert figures["decisions"] == figures["frames"] and figures["matches"] == figures["queries"]
    assert figures["keyframes"] > 0
    # ResNet-152 runs once per frame for both the scene classifier and ResMem (the shared engine)
    assert figures["trunk_passes_per_frame"] == 1.0
    # the real embedding must tell the synthetic classes apart far above chance (5 classes: 0.2)
    assert figures["scene_accuracy"] >= 0.5
