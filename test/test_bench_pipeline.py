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

from dmc_mapping.benchmarks.pipeline_replay import copy_rounds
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


def test_a_later_copy_starts_after_the_given_stamp(repo_root: Path, tmp_path: Path) -> None:
    _topic, (first,) = copy_rounds(repo_root / "bags" / "traversal_0", tmp_path, frames=4, rounds=1)
    _topic, (later,) = copy_rounds(repo_root / "bags" / "traversal_0", tmp_path, frames=6, rounds=1,
                                   after_ns=first.stamps[-1], name="later")  # fmt: skip
    reader = open_reader(later.path)
    try:
        stamps = [raw_header_stamp(raw) for _connection, _timestamp, raw in reader.messages()]
    finally:
        reader.close()
    assert min(stamps) > first.stamps[-1] and len(later.stamps) == 6  # odometry too: one recording goes on
    assert later.period_s == pytest.approx(first.period_s) and later.period_s > 0


def _bench(repo_root: Path, tmp_path: Path, *extra: str) -> dict:
    out = tmp_path / "pipeline.json"
    command = [sys.executable, "-m", "dmc_mapping.cli", "bench", "pipeline", "--backbone", "tiny", "--device", "cpu",
               "--frames", "3", "--warmup", "1", "--rounds", "2", "--threads", "1", "--timeout-s", "60",
               "--json", str(out), *extra]  # fmt: skip
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg_cache")}
    done = subprocess.run(command, cwd=repo_root, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.ros
@pytest.mark.slow
def test_bench_pipeline_runs_every_frame_through_the_nodes_and_writes_its_figures(repo_root: Path, tmp_path: Path) -> None:
    figures = _bench(repo_root, tmp_path, "--rates", "10", "--real-rate-frames", "12")
    for key in ("pipeline_fps", "network_fps", "overhead_ratio", "latency_ms_p50", "peak_rss_mb", "separate_fps"):
        assert figures[key] > 0, key
    one = figures["one_process"]
    assert one["frames"] == 2 * 3 and one["answered"] == 2 * 4 and one["timeouts"] == 0
    assert one["trunk_passes_per_frame"] == 1.0  # one pass per frame, however many nodes use it
    ratios = sorted(r["pipeline_fps"] / r["network_fps"] for r in figures["rounds"])
    assert len(ratios) == 2 and figures["overhead_ratio"] == pytest.approx(sum(ratios) / 2)  # their median
    # what runs: the nodes' defaults, resolved on this host, and the host named by the library
    assert figures["settings"]["requested"] == {"inference_backend": "auto", "precision": "auto"}
    assert (figures["inference_backend"], figures["precision"]) == ("openvino", figures["inference"]["precision"])
    assert figures["precision"] in ("fp32", "bf16") and figures["inference"]["detail"]
    assert figures["cpu"]["openvino"]["capabilities"] and figures["cpu"]["cpus"] >= 1
    assert set(figures["stages_ms"]) == {"trunk", "head", "scene", "entropy", "staticity", "descriptor", "executor"}
    assert figures["stages_ms"]["trunk"] > 0 and figures["stages_ms"]["head"] == 0.0  # tiny: ResMem is off
    (real,) = figures["real_rate"].values()
    assert real["rate_hz"] == 10.0 and real["published"] == 12
    assert real["decided_with_both"] + real["decided_without_a_result"] + real["skipped"] + real["unanswered"] == 12
    assert real["unanswered"] == 0 and real["decided_with_both"] > 0
    assert real["mapper"] == {"require_all_results": False, "join_timeout_s": 2.0}  # the mapper's own joining
    separate = figures["separate_processes"]
    assert separate["answered"] == 4 and separate["timeouts"] == 0
    assert set(separate["peak_rss_mb_per_node"]) == {"scene_classifier_node", "memorability_node", "dmc_mapper_node",
                                                     "localizer_node"}


def test_networks_alone_run_on_the_chosen_backend_and_time_each_stage(repo_root: Path, tmp_path: Path,
                                                                      monkeypatch) -> None:  # fmt: skip
    from dmc_mapping.benchmarks.end_to_end import BenchSettings
    from dmc_mapping.benchmarks.networks_alone import STAGES, NetworksAlone

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg_cache"))
    _topic, (copy,) = copy_rounds(repo_root / "bags" / "traversal_0", tmp_path, frames=3, rounds=1)
    settings = BenchSettings(copy.path, repo_root / "bags" / "scene_classes", backbone="tiny", device="cpu", threads=1)
    networks = NetworksAlone(settings, "openvino", "fp32")
    assert (networks.engine.backend, networks.engine.precision) == ("openvino", "fp32")
    before = networks.engine.pass_count
    figures = networks.measure(copy.path, warmup=1)
    assert figures["frames"] == 2 and set(figures["stages_ms"]) == set(STAGES)
    assert networks.engine.pass_count - before == 3  # the warm-up frame and the two timed ones, on openvino
    assert all(figures["stages_ms"][stage] > 0 for stage in ("trunk", "scene", "entropy", "descriptor"))


@pytest.mark.ros
@pytest.mark.slow
def test_bench_pipeline_compares_the_default_with_fp32(repo_root: Path, tmp_path: Path) -> None:
    figures = _bench(repo_root, tmp_path, "--compare", "fp32", "--rates", "", "--no-separate")
    assert figures["one_process"]["trunk_passes_per_frame"] == 1.0
    compared = figures["fp32"]
    assert compared["inference"]["precision"] == "fp32" and compared["inference"]["backend"] == "openvino"
    assert compared["one_process"]["trunk_passes_per_frame"] == 1.0  # the nodes ran that engine
    assert figures["pipeline_speedup_vs_fp32"] > 0 and figures["real_rate"] == {}
