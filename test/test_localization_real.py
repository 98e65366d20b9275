"""Localization on real recordings of ../shared/data (skipped when absent): Nordland summer as the
map and winter as queries (+-1 frame), and the VPR-Bench corridor set with its ground truth.
Each asserts recall@1 of at least three times the chance rate of the windows searched; on Nordland
the route filter (no prior) must reach at least 80 % of the known-prior figure (issue 13's goal)."""

from __future__ import annotations

import json

import pytest

from dmc_mapping.cli import main

pytestmark = pytest.mark.slow  # minutes of real recordings: not part of the quick run


def evaluate(tmp_path, *argv: str) -> dict:
    report = tmp_path / "figures.json"
    assert main(["evaluate", "localization", *argv, "--json", str(report), "--quiet"]) == 0
    figures = json.loads(report.read_text())
    print(f"R@1 {figures['recall_at_1']:.3f} (chance {figures['chance_rate']:.4f}) for {' '.join(argv[4:])}")
    return figures


@pytest.fixture
def nordland(shared_data):
    folder = shared_data / "nordland_thumbs"
    if not (folder / "summer").is_dir() or not (folder / "winter").is_dir():
        pytest.skip(f"{folder} lacks summer/ and winter/")
    return folder


@pytest.fixture
def corridor(shared_data):
    folder = shared_data / "vprbench_corridor"
    if not (folder / "ground_truth_new.npy").is_file():
        pytest.skip(f"{folder} lacks ground_truth_new.npy")
    return folder


@pytest.mark.parametrize("sequence", [1, 10])
def test_nordland_summer_map_winter_queries(tmp_path, nordland, sequence):
    figures = evaluate(
        tmp_path, "--frames", str(nordland / "summer"), "--query-frames", str(nordland / "winter"),
        "--tolerance-frames", "1", "--window", "100", "--sequence", str(sequence),
    )  # fmt: skip
    assert figures["n_queries"] == 1500 and figures["prior"] == "known" and figures["global_share"] == 0.0
    assert figures["recall_at_1"] >= 3 * figures["chance_rate"]
    if sequence > 1:  # SeqSLAM's point: sequences beat single frames across seasons
        single = evaluate(tmp_path, "--frames", str(nordland / "summer"), "--query-frames", str(nordland / "winter"),
                          "--tolerance-frames", "1", "--window", "100", "--sequence", "1")  # fmt: skip
        assert figures["recall_at_1"] > single["recall_at_1"]


def test_nordland_tracking_without_a_prior_keeps_most_of_the_known_prior_recall(tmp_path, nordland):
    common = ("--frames", str(nordland / "summer"), "--query-frames", str(nordland / "winter"),
              "--tolerance-frames", "1", "--window", "100", "--patchnorm", "64", "32", "16", "--patchnorm-clahe")
    known = evaluate(tmp_path, *common, "--prior", "known")
    tracking = evaluate(tmp_path, *common, "--prior", "tracking")
    assert tracking["prior"] == "tracking" and 0.0 < tracking["global_share"] < 1.0
    assert tracking["recall_at_1"] >= 0.8 * known["recall_at_1"]
    assert known["descriptor"] == "patchnorm-64x32-16-clahe"


def test_corridor_with_its_ground_truth(tmp_path, corridor):
    figures = evaluate(
        tmp_path, "--frames", str(corridor / "ref"), "--query-frames", str(corridor / "query"),
        "--ground-truth", str(corridor / "ground_truth_new.npy"), "--allow-pickle", "--window", "0",
    )  # fmt: skip
    assert figures["n_queries"] == 111 and figures["tolerance"] == "ground_truth"
    assert figures["recall_at_1"] >= 3 * figures["chance_rate"]


@pytest.mark.real_weights
def test_corridor_with_resnet152_gem(tmp_path, corridor):
    pytest.importorskip("resmem")
    figures = evaluate(
        tmp_path, "--frames", str(corridor / "ref"), "--query-frames", str(corridor / "query"),
        "--ground-truth", str(corridor / "ground_truth_new.npy"), "--allow-pickle", "--window", "0",
        "--descriptor", "cnn", "--device", "cpu", "--threads", "2",
    )  # fmt: skip
    assert figures["descriptor"] == "cnn-resnet152_imagenet-gem3-layer4"
    assert figures["recall_at_1"] >= 3 * figures["chance_rate"]
