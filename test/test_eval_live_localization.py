"""``evaluate live-localization`` and what it is built of: degraded odometry
(evaluation.odometry_errors), block-bootstrap intervals (evaluation.metrics), the robot's odometry
replayed to the node, the scoring of what the node published, and the whole command on the
sample bags through the real nodes."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dmc_mapping.core.trajectory import PoseSample, Trajectory
from dmc_mapping.datasets.bag_io import bag_trajectory, iter_messages, summarize
from dmc_mapping.evaluation.live_localization import (
    GAUSSIAN_2D,
    LiveSettings,
    MapKeyframes,
    PhaseRecord,
    error_ellipse,
    index_delays,
    plot_calibration,
    plot_path,
    robot_odometry,
    score_phase,
    write_query_bag,
)
from dmc_mapping.evaluation.metrics import block_bootstrap_mean, bootstrap_recall, default_block_length
from dmc_mapping.evaluation.odometry_errors import OdometryErrors, degrade_path, degrade_poses

BAGS = Path(__file__).resolve().parents[1] / "bags"


def line(n: int, step_m: float = 1.0) -> list[PoseSample]:
    return [PoseSample(i * 100_000_000, (i * step_m, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) for i in range(n)]


# ----------------------------------------------------------------------------- odometry errors


def test_a_scale_error_lengthens_every_step_and_noise_is_seeded():
    path = np.arange(11.0)
    assert degrade_path(path, OdometryErrors(scale=0.05))[-1] == pytest.approx(10.5)
    noisy = degrade_path(path, OdometryErrors(noise=0.3, seed=4))
    np.testing.assert_array_equal(noisy, degrade_path(path, OdometryErrors(noise=0.3, seed=4)))
    assert not np.array_equal(noisy, degrade_path(path, OdometryErrors(noise=0.3, seed=5)))
    assert noisy[0] == 0.0 and np.std(np.diff(noisy)) == pytest.approx(0.3, rel=0.6)


def test_dropped_samples_are_missing_and_drift_bends_poses_only():
    dropped = degrade_path(np.arange(1000.0), OdometryErrors(drop=0.2))
    assert not math.isnan(dropped[0]) and 150 < np.isnan(dropped).sum() < 250
    with pytest.raises(ValueError, match="needs poses"):
        degrade_path(np.arange(5.0), OdometryErrors(drift_deg_per_100m=5.0))
    bent = degrade_poses(line(101), OdometryErrors(drift_deg_per_100m=10.0))  # 100 m, drifting 10 degrees
    assert bent[-1].position[1] == pytest.approx(100.0 * math.sin(math.radians(10.0)) / 2, rel=0.05)
    assert len(degrade_poses(line(1000), OdometryErrors(drop=0.1))) == pytest.approx(900, abs=60)


@pytest.mark.parametrize("errors", [OdometryErrors(scale=-1.0), OdometryErrors(noise=-0.1), OdometryErrors(drop=1.0),
                                    OdometryErrors(scale=math.nan)])  # fmt: skip
def test_impossible_odometry_errors_are_refused(errors):
    with pytest.raises(ValueError):
        errors.validate()


# ----------------------------------------------------------------------------- block bootstrap


def test_the_block_bootstrap_of_a_correlated_series_is_wider_than_the_independent_one():
    runs = np.repeat(np.random.default_rng(0).random(15) < 0.8, 100)  # 15 runs of 100 queries each right or wrong
    independent = bootstrap_recall(runs)
    blocks = bootstrap_recall(runs, block=default_block_length(runs.size))
    assert blocks[1] - blocks[0] > 3 * (independent[1] - independent[0])
    assert independent == bootstrap_recall(runs, block=1)  # one query per block: the plain bootstrap
    assert default_block_length(1500) == 39 and default_block_length(150, sequence_length=20) == 20
    assert all(math.isnan(v) for v in block_bootstrap_mean([], 5))


# ----------------------------------------------------------------------------- replayed odometry and scoring


def test_the_robot_odometry_starts_at_its_own_origin_at_its_own_rate():
    truth = Trajectory()
    for sample in line(50, step_m=1.5):
        truth.add(PoseSample(sample.stamp_ns, (sample.position[0] + 100.0, 20.0, 0.0), sample.orientation))
    odometry = robot_odometry(truth, [0, 4_900_000_000], LiveSettings())
    assert odometry[0].position == pytest.approx((0.0, 0.0, 0.0), abs=0.2)  # its first pose: its origin
    stamps = np.array([s.stamp_ns for s in odometry])
    assert np.diff(stamps).mean() == pytest.approx(1e9 / 30, rel=0.01) and not set(stamps) & set(range(0, 5 * 10**9, 10**8))
    assert odometry[-1].position[0] == pytest.approx(73.5, abs=0.2)  # 49 steps of 1.5 m


def test_the_replayed_query_bag_has_the_robot_odometry_and_every_other_message(tmp_path):
    source = BAGS / "traversal_1"
    truth = bag_trajectory(source)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
              for _, _, m in iter_messages(source, (summarize(source).image_topic,))]  # fmt: skip
    odometry = robot_odometry(truth, stamps, LiveSettings())
    write_query_bag(source, tmp_path / "copy", odometry)
    copy = summarize(tmp_path / "copy")
    assert copy.topics["/odom"][1] == len(odometry) >= 2.9 * len(stamps)  # 30 Hz against 10 Hz images
    assert copy.topics[copy.image_topic][1] == len(stamps)
    frames = {(m.header.frame_id, m.child_frame_id) for _, _, m in iter_messages(tmp_path / "copy", ("/odom",))}
    assert frames == {("odom", "base_link")}


def _pose(stamp_ns: int, x: float, variance: float):
    """A PoseWithCovarianceStamped's fields as the scoring reads them."""
    covariance = [0.0] * 36
    covariance[0] = covariance[7] = variance
    stamp = SimpleNamespace(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    position = SimpleNamespace(x=x, y=0.0)
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp),
                           pose=SimpleNamespace(pose=SimpleNamespace(position=position), covariance=covariance))


def test_scoring_counts_calibration_r_at_1_carried_and_latency_from_what_was_published():
    truth = Trajectory()
    for sample in line(200):
        truth.add(sample)
    keyframes = MapKeyframes(np.arange(1, 21), np.array([[10.0 * i, 0.0, 0.0] for i in range(20)]))
    record = PhaseRecord()
    for i in range(10):
        stamp = (10 * i + 5) * 100_000_000  # the robot at 10 i + 5 m
        error = 1.0 if i < 8 else 30.0  # two gross errors
        record.published[stamp] = 100.0 + i
        values = {"keyframe_id": str(i + 1 if i < 8 else 20), "pose_stamp_ns": str(stamp), "carried": "true",
                  "map_keyframes": str(i + 1 if i < 8 else 3)}  # fmt: skip
        record.matches[stamp] = (100.05 + i, "confident" if i % 2 else "unconfident", values)
        record.poses.append(_pose(stamp, 10 * i + 5 + error, 4.0))  # sigma 2 m
    summary = score_phase(record, truth, keyframes, LiveSettings(), growing=True)
    assert summary["recall_at_1"]["share"] == pytest.approx(0.8)
    assert summary["calibration"]["1sigma"]["share"] == pytest.approx(0.8)  # 1 m in a 2 m sigma; 30 m outside 3
    assert summary["calibration"]["3sigma"]["share"] == pytest.approx(0.8)
    assert summary["carried"]["share"] == 1.0 and summary["latency_s_p50"] == pytest.approx(0.05)
    assert summary["confident_not_covered"] == 1  # the map held keyframes up to 10 i m: match 9 (at 95 m) was not covered
    assert summary["gaussian_2d"]["2sigma"] == pytest.approx(GAUSSIAN_2D[2])
    # the confident poses (odd i) on their own: 1, 3, 5, 7 within 1 sigma, 9 (30 m off) outside 3 sigma
    assert summary["calibration_confident"]["poses"] == 5 and summary["calibration"]["poses"] == 10
    assert summary["calibration_confident"]["1sigma"]["share"] == pytest.approx(0.8)
    assert summary["sigma_m_median_confident"] == pytest.approx(2.0) and summary["error_m_median_confident"] == 1.0
    assert summary["poses"][0]["sigma_minor_m"] == pytest.approx(2.0)


def _covariance(xx: float, xy: float, yy: float) -> list[float]:
    covariance = [0.0] * 36
    covariance[0], covariance[1], covariance[6], covariance[7] = xx, xy, xy, yy
    return covariance


def test_the_error_is_measured_in_the_published_ellipse_s_axes():
    # an ellipse of 5 m along the diagonal x = y and 1 m across it (what a confident pose on a diagonal road gets)
    ellipse = _covariance(13.0, 12.0, 13.0)
    along = error_ellipse(np.array([10.0, 10.0]) / math.sqrt(2.0), ellipse)  # 10 m along the road: 2 sigma
    assert along["sigma_m"] == pytest.approx(5.0) and along["sigma_minor_m"] == pytest.approx(1.0)
    assert along["mahalanobis"] == pytest.approx(2.0) and abs(along["error_major_m"]) == pytest.approx(10.0)
    across = error_ellipse(np.array([-3.0, 3.0]) / math.sqrt(2.0), ellipse)  # 3 m across it: 3 sigma, not 0.6
    assert across["mahalanobis"] == pytest.approx(3.0) and abs(across["error_minor_m"]) == pytest.approx(3.0)
    assert error_ellipse(np.array([1.0, 0.0]), _covariance(1.0, 2.0, 1.0))["mahalanobis"] == math.inf  # not a covariance


def test_the_calibration_plot_is_a_png_of_each_phase_s_poses(tmp_path):
    poses = [{"mahalanobis": d, "confident": d < 2.0} for d in (0.5, 1.0, 1.5, 2.5, math.inf)]
    results = {"map_bag": "bags/traversal_0", "query_bag": "bags/traversal_1", "full_map": {"poses": poses}}
    plot_calibration(results, tmp_path / "calibration.png")
    assert (tmp_path / "calibration.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    arguments = SimpleNamespace(plot=None, json=tmp_path / "live.json", work_dir=tmp_path / "work")
    assert plot_path(arguments) == tmp_path / "live_calibration.png"  # beside the figures
    assert plot_path(SimpleNamespace(plot=None, json=None, work_dir=tmp_path)) == tmp_path / "calibration.png"
    assert plot_path(SimpleNamespace(plot=tmp_path / "x.png", json=None, work_dir=None)) == tmp_path / "x.png"


def test_the_delay_until_a_keyframe_is_indexed_is_read_from_the_matches():
    record = PhaseRecord(keyframes=[10.0, 11.0])
    record.matches = {1: (10.5, "unconfident", {"map_keyframes": "0"}), 2: (10.8, "unconfident", {"map_keyframes": "1"}),
                      3: (12.5, "unconfident", {"map_keyframes": "2"})}  # fmt: skip
    assert index_delays(record) == pytest.approx([0.8, 1.5])


# ----------------------------------------------------------------------------- the command through the nodes


@pytest.mark.ros
@pytest.mark.slow
def test_the_command_runs_the_nodes_on_the_sample_bags(tmp_path):
    from dmc_mapping.cli import main

    output = tmp_path / "live.json"
    code = main(["evaluate", "live-localization", str(BAGS / "traversal_0"), str(BAGS / "traversal_1"),
                 "--work-dir", str(tmp_path / "work"), "--json", str(output), "--quiet"])  # fmt: skip
    assert code == 0, (tmp_path / "work" / "localizer_full.log").read_text()[-3000:]
    results = json.loads(output.read_text())
    full = results["full_map"]
    assert full["matches"] >= 100  # at real rate a loaded machine may drop a few (latest-only queue), counted
    assert full["carried"]["share"] > 0.9
    assert results["growing_map"]["confident_not_covered"] == 0
    assert results["growing_map"]["keyframe_to_index_s_max"] < 60.0  # each announced keyframe was indexed
    assert int(full["counters"]["map_keyframes"]) == results["map_keyframes"] > 10
    confident = [pose for pose in full["poses"] if pose["confident"]]
    assert full["calibration_confident"]["poses"] == len(confident) > 0
    assert all(pose["sigma_minor_m"] < pose["sigma_m"] for pose in confident)  # an ellipse along the route
    assert results["calibration_plot"] == str(tmp_path / "live_calibration.png")
    assert Path(results["calibration_plot"]).exists()
    assert (tmp_path / "work" / "mapper.log").exists() and sys.executable
