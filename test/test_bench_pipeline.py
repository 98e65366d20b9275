"""``dmc-mapping bench pipeline``: the bag copies it replays, and a whole run on the tiny network.

The figures themselves are speeds, so they are not asserted; what is asserted is that every frame
went through the pipeline, that each figure the issue asks for is written, and that it is sane.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dmc_mapping.benchmarks.end_to_end import copy_rounds
from dmc_mapping.datasets.bag_io import iter_images, open_reader, raw_header_stamp


def test_round_copies_continue_the_stamps_and_keep_the_frames(repo_root: Path, tmp_path: Path) -> None:
    topic, copies = copy_rounds(repo_root / "bags" / "traversal_0", tmp_path, frames=5, rounds=3)
    assert topic == "/camera/image_raw/compressed"
    stamps = [stamp for copy in copies for stamp in copy.stamps]
    assert len(stamps) == 15 and stamps == sorted(set(stamps))  # one increasing recording, no repeats
    pixels = [[rgb for _, rgb in iter_images(copy.path)] for copy in copies]
    for other in pixels[1:]:
        assert all((a == b).all() for a, b in zip(pixels[0], other, strict=True))
    for copy in copies:  # the header stamps inside the messages moved with the copy, odometry too
        reader = open_reader(copy.path)
        try:
            seen = {c.topic: [] for c in reader.connections}
            for connection, timestamp, raw in reader.messages():
                seen[connection.topic].append((timestamp, raw_header_stamp(raw)))
        finally:
            reader.close()
        assert set(seen) == {"/camera/image_raw/compressed", "/odom"}
        assert [stamp for _, stamp in seen["/camera/image_raw/compressed"]] == copy.stamps
        odometry = [stamp for _, stamp in seen["/odom"]]
        assert copy.stamps[0] - 1_000_000_000 <= odometry[0] <= copy.stamps[-1]


def test_too_short_a_bag_is_refused(repo_root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="fewer than the 500"):
        copy_rounds(repo_root / "bags" / "traversal_0", tmp_path, frames=500, rounds=2)


@pytest.mark.ros
@pytest.mark.slow
def test_bench_pipeline_runs_every_frame_through_the_nodes_and_writes_its_figures(repo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "pipeline.json"
    command = [sys.executable, "-m", "dmc_mapping.cli", "bench", "pipeline", "--backbone", "tiny", "--device", "cpu",
               "--frames", "3", "--warmup", "1", "--rounds", "2", "--threads", "1", "--timeout-s", "60",
               "--json", str(out)]  # fmt: skip
    done = subprocess.run(command, cwd=repo_root, env=os.environ.copy(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    figures = json.loads(out.read_text())
    for key in ("pipeline_fps", "network_fps", "overhead_ratio", "latency_ms_p50", "peak_rss_mb", "separate_fps"):
        assert figures[key] > 0, key
    one = figures["one_process"]
    assert one["frames"] == 2 * 3 and one["answered"] == 2 * 4 and one["timeouts"] == 0
    assert one["trunk_passes_per_frame"] == 1.0  # one pass per frame, however many nodes use it
    ratios = sorted(r["pipeline_fps"] / r["network_fps"] for r in figures["rounds"])
    assert len(ratios) == 2 and figures["overhead_ratio"] == pytest.approx(sum(ratios) / 2)  # their median
    separate = figures["separate_processes"]
    assert separate["answered"] == 4 and separate["timeouts"] == 0
    assert set(separate["peak_rss_mb_per_node"]) == {"scene_classifier_node", "memorability_node", "dmc_mapper_node",
                                                     "localizer_node"}


def test_networks_alone_run_on_the_chosen_backend(repo_root: Path, tmp_path: Path, monkeypatch) -> None:
    from dmc_mapping.benchmarks.end_to_end import BenchSettings, NetworksAlone

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg_cache"))
    _topic, (copy,) = copy_rounds(repo_root / "bags" / "traversal_0", tmp_path, frames=3, rounds=1)
    settings = BenchSettings(copy.path, repo_root / "bags" / "scene_classes", backbone="tiny", device="cpu", threads=1)
    networks = NetworksAlone(settings, "openvino")
    assert networks.engine.backend == "openvino"
    before = networks.engine.pass_count
    assert networks.measure(copy.path, warmup=1)["frames"] == 2
    assert networks.engine.pass_count - before == 3  # the warm-up frame and the two timed ones, on openvino


def _nodes_read_inference_backend() -> bool:
    from dmc_mapping.benchmarks.end_to_end import nodes_missing_backend_parameter

    return not nodes_missing_backend_parameter()


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.skipif(not _nodes_read_inference_backend(), reason="the network nodes declare no inference_backend yet")
def test_bench_pipeline_compares_torch_and_the_chosen_backend(repo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "pipeline.json"
    command = [sys.executable, "-m", "dmc_mapping.cli", "bench", "pipeline", "--backbone", "tiny", "--device", "cpu",
               "--frames", "3", "--warmup", "1", "--rounds", "2", "--threads", "1", "--timeout-s", "60",
               "--inference-backend", "openvino", "--no-separate", "--json", str(out)]  # fmt: skip
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg_cache")}
    done = subprocess.run(command, cwd=repo_root, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    figures = json.loads(out.read_text())
    assert figures["inference_backend"] == "openvino"
    assert figures["one_process"]["trunk_passes_per_frame"] == 1.0  # the nodes ran the openvino engine
    assert figures["torch"]["one_process"]["trunk_passes_per_frame"] == 1.0
    assert figures["pipeline_speedup_vs_torch"] > 0
