"""``evaluate cache --engine ray``: the chunks' plan, files and merge (no Ray), then runs on a local
Ray cluster that this module starts (2 CPUs on 127.0.0.1): the sample bags' cache equals the local
engine's exactly (tiny backbone; real ResNet-152 + ResMem on a few frames), a killed run resumes
without scoring its finished chunks again, and a worker that raises is one clear error."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from test_eval_mapping import FINGERPRINT, synthetic_cache

from dmc_mapping.cli import main
from dmc_mapping.datasets import bag_io
from dmc_mapping.evaluation.cache_chunks import (
    ChunkResult,
    ChunkStore,
    TraversalPlan,
    aligned_chunk_frames,
    merge_chunks,
    plan_chunks,
)
from dmc_mapping.evaluation.cache_format import CacheError, ScoreCache
from dmc_mapping.evaluation.cache_producers import CacheSettings

REPO = Path(__file__).resolve().parents[1]
BAGS = [REPO / "bags" / f"traversal_{i}" for i in range(3)]
SCENE_CLASSES = REPO / "bags" / "scene_classes"
TINY = ["--backbone", "tiny", "--no-resmem", "--device", "cpu", "--threads", "1"]
TINY_SETTINGS = CacheSettings(backbone="tiny", resmem=False, device="cpu", threads=1)


def assert_same_cache(a: ScoreCache, b: ScoreCache) -> None:
    """Same arrays bit for bit, same header (as JSON text, so in the same order) but its creation time."""
    header_a, header_b = dict(a.header), dict(b.header)
    header_a.pop("created")
    header_b.pop("created")
    assert json.dumps(header_a) == json.dumps(header_b)
    assert set(a.arrays) == set(b.arrays)
    for name, array in a.arrays.items():
        assert array.dtype == b.arrays[name].dtype, name
        assert np.array_equal(array, b.arrays[name], equal_nan=True), name


# ------------------------------------------------------------------------------------ no Ray


def test_chunks_are_whole_batches_and_cover_every_image_once():
    assert aligned_chunk_frames(10, 8) == 16
    assert aligned_chunk_frames(16, 8) == 16
    chunks = plan_chunks(1, "t", "bag|1|2", 37, 16)
    assert [(c.start, c.stop) for c in chunks] == [(0, 16), (16, 32), (32, 37)]
    assert [c.chunk for c in chunks] == [0, 1, 2] and {c.traversal for c in chunks} == {1}
    assert plan_chunks(0, "t", "bag", 0, 16) == []
    with pytest.raises(ValueError, match="chunk_frames"):
        aligned_chunk_frames(0, 8)


def _chunk(spec, rows_from: ScoreCache, start: int, stop: int, identity: dict) -> ChunkResult:
    rows = {k: v[start:stop] for k, v in rows_from.arrays.items() if k not in ("traversal_index", "label_index")}
    rows["image_index"] = np.arange(start, stop, dtype=np.int64)
    return ChunkResult(spec, rows, {"bad_image": 1} if spec.chunk == 0 else {}, identity)


def _identity(cache: ScoreCache) -> dict:
    return {"fingerprint": cache.fingerprint, "classes": cache.classes,
            "descriptor_metrics": cache.descriptor_metrics, "notes": []}


def test_the_merge_concatenates_chunks_in_frame_order_and_sums_the_skips():
    source = synthetic_cache()
    frames = len(source)
    specs = plan_chunks(0, "t0", "bag", frames, 4)
    identity = _identity(source)
    results = {s: _chunk(s, source, s.start, s.stop, identity) for s in reversed(specs)}  # arrival order is free
    labels = list(source.traversal("t0").labels)
    plan = TraversalPlan("t0", "bag", specs, Counter({"odometry_jump": 2}), lambda i, _: labels[i], "csv")
    merged = merge_chunks([plan], results, {"notes": ["old"], "x": 1}, source.arrays["thumbnails"].shape[1:3])
    for name in source.arrays:
        assert np.array_equal(merged.arrays[name], source.arrays[name], equal_nan=True), name
    assert merged.traversal_info("t0")["skipped"] == {"odometry_jump": 2, "bad_image": 1}
    assert list(merged.traversal("t0").labels) == labels
    assert merged.settings == {"notes": [], "x": 1}  # the producers' notes replace the placeholder in place


def test_the_merge_refuses_chunks_of_other_producers():
    source = synthetic_cache()
    specs = plan_chunks(0, "t0", "bag", len(source), 4)
    identity = _identity(source)
    other = {**identity, "fingerprint": {**FINGERPRINT, "backbone": "resnet152_imagenet"}}
    results = {s: _chunk(s, source, s.start, s.stop, other if s.chunk == 1 else identity) for s in specs}
    with pytest.raises(CacheError, match=r"t0 chunk 1 \(images 4\.\.7\) was scored with other producers.*backbone"):
        merge_chunks([TraversalPlan("t0", "bag", specs)], results, {"notes": []}, (8, 8))


def test_a_chunk_store_keeps_its_run_and_distrusts_damaged_or_foreign_chunks(tmp_path):
    source = synthetic_cache()
    spec = plan_chunks(0, "t0", "bag|1|2", len(source), 4)[0]
    store = ChunkStore(tmp_path / "chunks", {"settings": {"backbone": "tiny"}})
    assert store.load(spec) is None
    store.save(_chunk(spec, source, 0, 4, _identity(source)))
    loaded = ChunkStore(tmp_path / "chunks", {"settings": {"backbone": "tiny"}}).load(spec)
    assert loaded is not None and loaded.skipped == {"bad_image": 1}
    assert np.array_equal(loaded.rows["scene_embedding"], source.arrays["scene_embedding"][:4])
    rewritten_bag = plan_chunks(0, "t0", "bag|1|3", len(source), 4)[0]
    assert store.load(rewritten_bag) is None  # the bag changed: score again
    store.path(spec).write_bytes(store.path(spec).read_bytes()[:100])
    assert store.load(spec) is None  # damaged: score again
    with pytest.raises(CacheError, match=r"other settings \(settings differ\)"):
        ChunkStore(tmp_path / "chunks", {"settings": {"backbone": "resnet152_imagenet"}})


def test_ray_options_only_go_with_the_ray_engine(tmp_path, capsys):
    assert main(["evaluate", "cache", str(BAGS[0]), "--out", str(tmp_path / "c.npz"), *TINY, "--workers", "2"]) == 2
    assert "--workers only apply with --engine ray" in capsys.readouterr().err


def test_without_ray_installed_the_error_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an environment without the extra sees
    assert main(["evaluate", "cache", str(BAGS[0]), "--out", str(tmp_path / "c.npz"), *TINY, "--engine", "ray"]) == 2
    assert "pip install 'dmc_mapping[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "c.npz").exists()


# ------------------------------------------------------------------------------------ on Ray


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray cluster for the module: 2 CPUs, no dashboard, on 127.0.0.1; its address."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", logging_level="warning")
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def local_cache(tmp_path_factory) -> Path:
    """The sample bags' cache by the local engine (tiny backbone)."""
    out = tmp_path_factory.mktemp("local") / "local.npz"
    assert main(["evaluate", "cache", *map(str, BAGS), "--out", str(out), "--scene-classes", str(SCENE_CLASSES),
                 *TINY]) == 0
    return out


@pytest.mark.slow
def test_the_ray_cache_of_the_sample_bags_equals_the_local_one(ray_cluster, local_cache, tmp_path, capsys):
    out = tmp_path / "ray.npz"
    assert main(["evaluate", "cache", *map(str, BAGS), "--out", str(out), "--scene-classes", str(SCENE_CLASSES),
                 *TINY, "--engine", "ray", "--workers", "2", "--chunk-frames", "40"]) == 0
    assert "ray: 12 chunks, 12 scored by 2 workers, 0 resumed" in capsys.readouterr().out  # 40 -> 48 frames a chunk
    assert_same_cache(ScoreCache.load(local_cache), ScoreCache.load(out))
    assert not (tmp_path / "ray.npz.chunks").exists()  # the chunks are in the cache now


@pytest.mark.slow
def test_a_killed_run_resumes_without_scoring_its_finished_chunks_again(ray_cluster, local_cache, tmp_path):
    from dmc_mapping.evaluation.ray_engine import RayOptions, build_cache_on_ray

    out = tmp_path / "ray.npz"
    chunks = tmp_path / "ray.npz.chunks"
    command = [sys.executable, "-m", "dmc_mapping.cli", "evaluate", "cache", *map(str, BAGS), "--out", str(out),
               "--scene-classes", str(SCENE_CLASSES), *TINY, "--engine", "ray", "--address", ray_cluster,
               "--workers", "1", "--chunk-frames", "8"]
    log = tmp_path / "killed_run.log"
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log.open("wb"))
    deadline = time.monotonic() + 300  # start-up of a second Python with torch and Ray on shared cores
    while len(list(chunks.glob("*-*.npz"))) < 2 and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    run.send_signal(signal.SIGKILL)
    run.wait()
    assert run.returncode == -signal.SIGKILL, f"the run ended before it was killed: {log.read_text()[-2000:]}"
    finished = {p.name: p.stat().st_mtime_ns for p in chunks.glob("*-*.npz")}
    assert len(finished) >= 2 and not out.exists()

    cache, stats = build_cache_on_ray(BAGS, TINY_SETTINGS, out, SCENE_CLASSES,
                                      options=RayOptions(workers=1, chunk_frames=8), progress=False)
    assert stats.chunks == 57  # 3 bags of 150 images, 8 a chunk
    assert stats.resumed == len(finished) and stats.computed == 57 - len(finished)
    assert {p.name: p.stat().st_mtime_ns for p in chunks.glob("*-*.npz") if p.name in finished} == finished
    assert_same_cache(ScoreCache.load(local_cache), cache)


@pytest.mark.slow
def test_a_worker_that_cannot_build_its_networks_is_one_clear_error(ray_cluster, tmp_path, capsys):
    head = tmp_path / "head.pt"
    head.write_bytes(b"not a checkpoint")
    out = tmp_path / "c.npz"
    assert main(["evaluate", "cache", str(BAGS[0]), "--out", str(out), *TINY, "--head", str(head),
                 "--engine", "ray", "--workers", "2"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("evaluate cache:")]
    assert len(errors) == 1 and "a Ray worker could not build its networks: CheckpointError" in errors[0]
    assert str(head) in errors[0] and not out.exists()


@pytest.mark.slow
def test_workers_the_cluster_cannot_place_are_waited_for_a_while_then_left_out(ray_cluster, tmp_path, capsys):
    """Two workers of 2 CPUs on the module's 2-CPU cluster: one is placed, the other never is (no
    autoscaler). The run waits placement_timeout_s for it, says so, and finishes with one."""
    from dmc_mapping.evaluation.ray_engine import RayOptions, build_cache_on_ray

    settings = CacheSettings(backbone="tiny", resmem=False, device="cpu", threads=2)
    options = RayOptions(workers=2, chunk_frames=64, placement_timeout_s=20.0)
    cache, stats = build_cache_on_ray(BAGS[:1], settings, tmp_path / "c.npz", options=options, progress=False)
    err = capsys.readouterr().err
    assert "2 workers asked, the cluster's resources (CPU 2) fit 1 of 2 CPU(s) each" in err
    assert "1 of 2 workers were not ready within 20 s: going on with 1" in err
    assert stats.workers == 1 and stats.computed == stats.chunks and len(cache.arrays["path_position"]) == 150


@pytest.mark.slow
def test_no_worker_ready_within_the_placement_timeout_is_one_clear_error(ray_cluster, tmp_path):
    import ray

    from dmc_mapping.evaluation.ray_engine import RayOptions, build_cache_on_ray

    class Holder:  # defined here, so Ray ships it by value (the workers cannot import a test module)
        """Holds the CPUs it was placed with, so no other actor can be placed meanwhile."""

        def ready(self) -> bool:
            return True

    holder = ray.remote(num_cpus=2)(Holder).remote()  # the cluster's 2 CPUs, taken
    try:
        assert ray.get(holder.ready.remote(), timeout=120)
        options = RayOptions(workers=1, placement_timeout_s=2.0)
        with pytest.raises(CacheError, match=r"no Ray worker \(1 CPU\(s\) each\) was ready within 2 s"):
            build_cache_on_ray(BAGS[:1], TINY_SETTINGS, tmp_path / "c.npz", options=options, progress=False)
    finally:
        ray.kill(holder)


@pytest.mark.slow
def test_a_private_instance_starts_the_workers_its_cores_fit_and_finishes(tmp_path):
    """No --address: the run's own Ray instance on this machine's cores cannot grow, so asking for
    more workers than fit starts those that fit (a 2-CPU machine with the default 2 threads: one)."""
    import os

    cores = os.cpu_count() or 1
    command = [sys.executable, "-m", "dmc_mapping.cli", "evaluate", "cache", str(BAGS[0]), "--out",
               str(tmp_path / "c.npz"), "--backbone", "tiny", "--no-resmem", "--device", "cpu", "--threads",
               str(cores), "--engine", "ray", "--workers", "2"]  # fmt: skip
    run = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert f"2 workers asked, this machine's resources (CPU {cores}) fit 1 of {cores} CPU(s) each: starting 1" in run.stderr
    assert "scored by 1 workers" in run.stdout


def _bag_with_a_corrupt_image(path: Path, corrupt: int) -> None:
    """Six frames with odometry; image ``corrupt`` keeps its header but loses the rest of its bytes."""
    from rosbags.rosbag2 import Writer

    store = bag_io.typestore()
    rng = np.random.default_rng(0)
    with Writer(path, version=9) as writer:
        images = writer.add_connection(bag_io.IMAGE_TOPIC, bag_io.IMAGE_TYPE, typestore=store)
        odometry = writer.add_connection(bag_io.ODOM_TOPIC, bag_io.ODOM_TYPE, typestore=store)
        for i in range(6):
            stamp = 1_000_000_000 + i * 100_000_000
            odom = bag_io.odometry_message(stamp, (1.5 * i, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), "map")
            writer.write(odometry, stamp, store.serialize_cdr(odom, bag_io.ODOM_TYPE))
            image = bag_io.image_message(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), stamp, "camera")
            raw = store.serialize_cdr(image, bag_io.IMAGE_TYPE)
            writer.write(images, stamp, raw[:40] if i == corrupt else raw)


@pytest.mark.slow
def test_a_chunk_that_raises_on_its_worker_is_one_clear_error_and_the_others_are_kept(ray_cluster, tmp_path, capsys):
    bag = tmp_path / "corrupt"
    _bag_with_a_corrupt_image(bag, corrupt=5)
    out = tmp_path / "c.npz"
    assert main(["evaluate", "cache", str(bag), "--out", str(out), *TINY, "--descriptors", "patchnorm",
                 "--batch-size", "2", "--engine", "ray", "--workers", "1", "--chunk-frames", "2"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("evaluate cache:")]
    assert len(errors) == 1, errors
    assert "corrupt chunk 2 (images 4..5) failed on a Ray worker: BagError" in errors[0]
    assert "image 5 is corrupt" in errors[0]
    assert sorted(p.name for p in (tmp_path / "c.npz.chunks").glob("*-*.npz")) == ["000-000000.npz", "000-000001.npz"]
    assert not out.exists()


def _first_frames(source: Path, out: Path, images: int) -> Path:
    """A copy of a bag up to its ``images``-th image (every topic, in bag order)."""
    summary = bag_io.summarize(source)
    stamps = [t for _, t, _ in bag_io.iter_messages(source, (summary.image_topic,))]
    with bag_io.BagWriter(out) as writer:
        for topic, stamp, msg in bag_io.iter_messages(source, tuple(summary.topics)):
            if stamp <= stamps[images - 1]:
                writer.write(topic, summary.topics[topic][0], stamp, msg)
    return out


@pytest.mark.slow
@pytest.mark.real_weights
def test_the_real_backbone_cache_on_ray_equals_the_local_one(ray_cluster, tmp_path):
    """ResNet-152 + ResMem, HOG staticity, both descriptors: 8 frames of each of two sample bags."""
    pytest.importorskip("resmem")
    bags = [_first_frames(b, tmp_path / b.name, 8) for b in BAGS[:2]]
    real = ["--device", "cpu", "--threads", "1", "--batch-size", "4"]
    common = [*map(str, bags), "--scene-classes", str(SCENE_CLASSES), *real]
    assert main(["evaluate", "cache", *common, "--out", str(tmp_path / "local.npz")]) == 0
    assert main(["evaluate", "cache", *common, "--out", str(tmp_path / "ray.npz"), "--engine", "ray",
                 "--workers", "2", "--chunk-frames", "4"]) == 0
    local = ScoreCache.load(tmp_path / "local.npz")
    assert local.fingerprint["memorability"].startswith("resmem ") and len(local) == 16
    assert_same_cache(local, ScoreCache.load(tmp_path / "ray.npz"))


@pytest.mark.slow
def test_bench_datasets_times_the_cache_on_ray_against_local_and_keeps_the_callers_cluster(ray_cluster, tmp_path):
    import ray

    out = tmp_path / "bench.json"
    assert main(["bench", "datasets", "--frames", "16", "--no-replay", "--engine", "ray", "--backbone", "tiny",
                 "--device", "cpu", "--chunk-frames", "8", "--rounds", "1", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["cache_frames"] == 16 and figures["cache_local_fps"] > 0
    for workers in (1, 2):
        assert figures[f"cache_ray{workers}_chunks"] == 2
        assert figures[f"cache_ray{workers}_vs_local"] > 0 and len(figures[f"cache_ray{workers}_vs_local_rounds"]) == 1
    assert figures["cache_ray1_max_abs_diff"] == 0.0  # one worker: the local run's thread count, the same bits
    assert figures["cache_ray2_max_abs_diff"] < 1e-3  # half the threads each: other summation orders at most
    assert ray.is_initialized()  # the bench joined this module's cluster and left it running
