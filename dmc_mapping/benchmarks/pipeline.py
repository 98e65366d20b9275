"""``dmc-mapping bench pipeline``: the four nodes as a whole against the networks alone.

A bag is replayed in lock-step (each image only after the mapper's decision on the previous one,
so no frame is lost and the figure is throughput, not drops) through the scene classifier, the
memorability node, the mapper and the localizer (following the live map):

* in **one process** (one executor, one shared inference engine: one trunk pass per frame);
* in **separate processes** (``python -m dmc_mapping.nodes.<node>``, DDS between them), where each
  node runs the networks it needs itself.

Figures: ``pipeline_fps`` (frames per second of the lock-step replay), ``network_fps`` (the same
frames through the same computations with the nodes' default settings, called directly in a
loop: trunk, ResMem head, scene embedding and classification, entropy, HOG staticity, patchnorm;
run before and after the one-process pipeline, the faster of the two), ``overhead_ratio`` =
pipeline / network (goal at least 0.9), ``latency_ms_p50`` (image publication to its keyframe's arrival on
``/visual_map/keyframes``), ``peak_rss_mb`` (this process; for separate processes the sum of the
nodes' peaks) and, in one process, ``trunk_passes_per_frame`` (1.0 when the scene classifier and
the memorability node share the pass). All measured in one run.

A warm-up replay of the first frames precedes each timed replay, so model loading and reference
embedding are not timed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

OVERHEAD_GOAL = 0.9
NODE_MODULES = {
    "scene_classifier_node": "dmc_mapping.nodes.scene_classifier_node",
    "memorability_node": "dmc_mapping.nodes.memorability_node",
    "dmc_mapper_node": "dmc_mapping.nodes.dmc_mapper_node",
    "localizer_node": "dmc_mapping.nodes.localizer_node",
}


@dataclass(frozen=True)
class BenchSettings:
    bag: Path
    scene_classes: Path
    frames: int = 30
    warmup: int = 3
    backbone: str = "resnet152_imagenet"
    device: str = "auto"
    threads: int = 2
    #: torch threads of each network node in the separate-process run; 0: ``threads`` shared out
    #: between the two nodes that run a network on every frame at the same time
    separate_threads: int = 0
    separate: bool = True
    timeout_s: float = 120.0

    def validate(self) -> None:
        if self.frames < 2:
            raise ValueError(f"--frames must be at least 2, got {self.frames}")
        if self.warmup < 1:
            raise ValueError(f"--warmup must be at least 1, got {self.warmup}")
        if self.threads < 1 or self.separate_threads < 0:
            raise ValueError(f"--threads must be >= 1 and --separate-threads >= 0, got {self.threads}, "
                             f"{self.separate_threads}")
        if not self.scene_classes.is_dir():
            raise ValueError(f"scene classes folder {self.scene_classes} does not exist")

    @property
    def threads_per_separate_node(self) -> int:
        """Two processes that each spin a full OpenMP team on every core starve each other (measured
        on 2 cores: 0.7 fps against 2.9 with one thread each), so by default they share the cores."""
        return self.separate_threads or max(1, self.threads // 2)


# ------------------------------------------------------------------------------------ bags


def truncate_bag(bag: Path, out: Path, frames: int) -> tuple[Path, str, list[int]]:
    """Copy the first ``frames`` frames (raw CDR; each keeps the odometry and labels written before
    its image). Returns the copy, its image topic and the image stamps in order."""
    from rosbags.rosbag2 import Writer

    from dmc_mapping.datasets.bag_io import open_reader, summarize, typestore

    image_topic = summarize(bag).image_topic
    assert image_topic is not None
    path = out / "frames"
    writer = Writer(path, version=9)
    writer.open()
    connections: dict[str, Any] = {}
    stamps: list[int] = []
    reader = open_reader(bag)
    try:
        for connection, timestamp, raw in reader.messages():
            if len(stamps) >= frames:
                break
            if connection.topic not in connections:
                connections[connection.topic] = writer.add_connection(connection.topic, connection.msgtype,
                                                                      typestore=typestore())
            writer.write(connections[connection.topic], timestamp, raw)
            if connection.topic == image_topic:
                stamps.append(_image_stamp(raw))
    finally:
        reader.close()
        writer.close()
    if len(stamps) < frames:
        raise ValueError(f"bag {bag} has {len(stamps)} images, fewer than the {frames} asked for (warm-up included)")
    return path, image_topic, stamps


def _image_stamp(raw: bytes | memoryview) -> int:
    from dmc_mapping.datasets.replay import BagReplayer

    return BagReplayer._image_stamp(raw)


# ------------------------------------------------------------------------------------ nodes


def node_parameters(settings: BenchSettings, transport: str, map_path: Path, threads: int) -> dict[str, dict[str, Any]]:
    """Per node: parameters for a lock-step benchmark (every frame processed, nothing timed out)."""
    common = {"image_transport": transport}
    network = {"device": settings.device, "threads": threads}
    resmem = settings.backbone == "resnet152_imagenet"
    return {
        "scene_classifier_node": {**common, **network, "scene_classes_dir": str(settings.scene_classes),
                                  "backbone": settings.backbone},
        "memorability_node": {**common, **network, "w_memorability": 1.0 if resmem else 0.0},
        "dmc_mapper_node": {**common, "map_path": str(map_path), "require_all_results": True,
                            "join_timeout_s": settings.timeout_s},
        "localizer_node": {**common, "follow_live_map": True, "descriptor": "patchnorm"},
    }


class Probe:
    """Keyframe arrival times (by header stamp) on the node that also carries the replayer, so the
    replayer's publishers live in a participant that has already discovered every node."""

    def __init__(self, node: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Image

        from dmc_mapping.ros.qos import DIAGNOSTICS_QOS, latched_qos

        self.node = node
        self.keyframes: dict[int, float] = {}
        self.node_latencies: dict[str, list[float]] = {}  # node -> per-period p50 of its own latency
        self.recording = False
        self._lock = threading.Lock()
        node.create_subscription(Image, "/visual_map/keyframes", self._keyframe, latched_qos(1000))
        node.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostics, DIAGNOSTICS_QOS)

    def _diagnostics(self, msg: Any) -> None:
        """Each node's own latency (its processing time; the mapper's: image receipt to decision)."""
        if not self.recording:
            return
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "latency_ms_p50" in values:
                with self._lock:
                    self.node_latencies.setdefault(status.name.lstrip("/"), []).append(float(values["latency_ms_p50"]))

    def _keyframe(self, msg: Any) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self._lock:
            self.keyframes.setdefault(stamp, time.perf_counter())

    def wait_for_nodes(self, image_topic: str, timeout_s: float) -> bool:
        """Until the four nodes' image subscriptions and result publishers are discovered."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            node = self.node
            if (node.count_subscribers(image_topic) >= 4 and node.count_publishers("/visual_map/decisions") >= 1
                    and node.count_publishers("/scene_classifier/scene") >= 1
                    and node.count_publishers("/memorability/score") >= 1):
                return True
            time.sleep(0.1)
        return False

    def arrival(self, stamp: int) -> float | None:
        with self._lock:
            return self.keyframes.get(stamp)


def measure(bag: Path, image_topic: str, stamps: Sequence[int], warmup: int, probe: Probe, timeout_s: float,
            ) -> dict[str, Any]:
    """Replay ``bag`` in lock-step; time the frames after ``warmup``.

    The replayer's progress callback runs right after it publishes an image: that is the image's
    publication time for the latency. In lock-step the replay returns once the mapper has decided
    on the last image, so the timed span runs from image ``warmup``'s publication to that decision."""
    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions

    if not probe.wait_for_nodes(image_topic, timeout_s):
        raise RuntimeError(f"the nodes did not come up within {timeout_s:.0f} s (see their logs)")
    options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=timeout_s, wait_for_subscribers_s=timeout_s,
                            publish_clock=False)
    published: list[float] = []
    with BagReplayer(bag, options, node=probe.node,
                     on_progress=lambda done, total: published.append(time.perf_counter())) as replayer:
        time.sleep(1.0)  # endpoint matching of the replayer's fresh publishers
        probe.recording = True
        counts = replayer.run()
        finished = time.perf_counter()
    time.sleep(1.0)  # the last keyframe's arrival; one more statistics period
    probe.recording = False
    latencies = []
    for k in range(warmup, len(stamps)):
        arrival = probe.arrival(stamps[k])
        if arrival is not None:
            latencies.append(1e3 * (arrival - published[k]))
    timed = len(stamps) - warmup
    elapsed = finished - published[warmup]
    return {
        "frames": timed,
        "answered": counts.answered,
        "timeouts": counts.timeouts,
        "fps": timed / elapsed if elapsed > 0 else float("nan"),
        "keyframes": len(latencies),
        "latency_ms_p50": statistics.median(latencies) if latencies else float("nan"),
        "latency_ms_max": max(latencies) if latencies else float("nan"),
        "node_latency_ms_p50": {name: statistics.median(values) for name, values in sorted(probe.node_latencies.items())},
    }


def run_one_process(settings: BenchSettings, bag: Path, image_topic: str, stamps: Sequence[int], workdir: Path,
                    ) -> dict[str, Any]:
    """The four nodes and a probe on one executor, as ``dmc-mapping run`` does."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from dmc_mapping.models.backbones import BackboneSpec
    from dmc_mapping.models.engine import get_engine
    from dmc_mapping.nodes.pipeline import node_class

    transport = "compressed" if image_topic.endswith("/compressed") else "raw"
    context = Context()
    rclpy.init(context=context)
    nodes = []
    executor = SingleThreadedExecutor(context=context)  # as dmc-mapping run (see nodes/pipeline.py)
    try:
        for name, values in node_parameters(settings, transport, workdir / "one_process.db", settings.threads).items():
            overrides = [Parameter(key, value=value) for key, value in values.items()]
            nodes.append(node_class(name)(context=context, parameter_overrides=overrides))
        probe_node = Node("bench_probe", context=context)
        nodes.append(probe_node)
        probe = Probe(probe_node)
        for node in nodes:
            executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        engine = get_engine(BackboneSpec(settings.backbone), "resmem", settings.device)  # the nodes' shared engine
        passes = engine.pass_count
        result = measure(bag, image_topic, stamps, settings.warmup, probe, settings.timeout_s)
        # one pass per frame when the scene classifier and memorability share the trunk
        result["trunk_passes_per_frame"] = (engine.pass_count - passes) / len(stamps)
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return result


def _peak_rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def run_separate_processes(settings: BenchSettings, bag: Path, image_topic: str, stamps: Sequence[int],
                           workdir: Path) -> dict[str, Any]:
    """Each node in its own ``python -m`` process; replayer and probe here."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    transport = "compressed" if image_topic.endswith("/compressed") else "raw"
    processes: dict[str, subprocess.Popen] = {}
    logs = contextlib.ExitStack()
    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    probe_node = Node("bench_probe", context=context)
    try:
        for name, values in node_parameters(settings, transport, workdir / "separate.db",
                                             settings.threads_per_separate_node).items():
            command = [sys.executable, "-m", NODE_MODULES[name], "--ros-args"]
            for key, value in values.items():  # ROS parses -p values as YAML: true/false, numbers, strings
                command += ["-p", f"{key}:={json.dumps(value) if isinstance(value, bool) else value}"]
            log = logs.enter_context(open(workdir / f"{name}.log", "w"))  # noqa: SIM115 - closed by the ExitStack
            processes[name] = subprocess.Popen(command, env=os.environ.copy(), stdout=subprocess.DEVNULL, stderr=log)
        probe = Probe(probe_node)
        executor.add_node(probe_node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        result = measure(bag, image_topic, stamps, settings.warmup, probe, settings.timeout_s)
        peaks = {name: _peak_rss_mb(p.pid) for name, p in processes.items()}
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in processes.values():
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        executor.shutdown()
        probe_node.destroy_node()
        rclpy.try_shutdown(context=context)
        logs.close()
    result["peak_rss_mb_per_node"] = peaks
    result["peak_rss_mb"] = sum(peaks.values())
    return result


# ------------------------------------------------------------------------------------ networks


def run_networks(settings: BenchSettings, bag: Path) -> dict[str, Any]:
    """The per-frame computations of the nodes with their default settings, called directly on the
    same frames: one trunk pass, the ResMem head, the scene embedding and classification, entropy,
    HOG staticity, the patchnorm descriptor."""
    from dmc_mapping.core.dynamic_objects import HogPeopleDetector, hog_available
    from dmc_mapping.core.localization import PatchNormDescriber
    from dmc_mapping.core.memorability import MemorabilityParams, score_frame
    from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassifier
    from dmc_mapping.datasets.bag_io import iter_images
    from dmc_mapping.models.backbones import BackboneSpec
    from dmc_mapping.models.engine import get_engine
    from dmc_mapping.models.heads import SceneEmbedder
    from dmc_mapping.models.resmem import ResMemScorer, load_resmem_head

    engine = get_engine(BackboneSpec(settings.backbone), "resmem", settings.device, settings.threads)
    embedder = SceneEmbedder(None, engine.device)
    classifier = SceneClassifier(ReferenceClasses.from_folder(settings.scene_classes,
                                                              lambda images: embedder(engine.trunk(images).pooled)))
    resmem = ResMemScorer(engine, load_resmem_head()) if settings.backbone == "resnet152_imagenet" else None
    detector = HogPeopleDetector() if hog_available() else None  # the memorability node's default detector
    params = MemorabilityParams(w_memorability=MemorabilityParams().w_memorability if resmem else 0.0,
                                w_staticity=MemorabilityParams().w_staticity if detector else 0.0)
    patchnorm = PatchNormDescriber()
    frames = [rgb for _, rgb in iter_images(bag)]
    for rgb in frames[: settings.warmup]:  # warm-up, as in the replays
        engine.trunk([rgb], batch_size=1)
    frames = frames[settings.warmup :]
    started = time.perf_counter()
    for rgb in frames:
        trunk = engine.trunk([rgb], batch_size=1)
        memorability = float(resmem.score_trunk(trunk)[0]) if resmem else None
        classifier.classify_batch(embedder(trunk.pooled))
        score_frame(rgb, params, memorability, detector)
        patchnorm.describe([rgb])
    elapsed = time.perf_counter() - started
    return {"frames": len(frames), "fps": len(frames) / elapsed, "ms_per_frame": 1e3 * elapsed / len(frames)}


# ------------------------------------------------------------------------------------ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", type=Path, default=Path("bags/traversal_0"), help="bag to replay (default %(default)s)")
    parser.add_argument("--scene-classes", type=Path, default=Path("bags/scene_classes"))
    parser.add_argument("--frames", type=int, default=30, help="timed frames (default %(default)s)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames replayed first (default %(default)s)")
    parser.add_argument("--backbone", default="resnet152_imagenet", help="resnet152_imagenet | tiny (ResMem off)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--threads", type=int, default=2,
                        help="torch threads of the one-process run and the networks alone (default %(default)s)")
    parser.add_argument("--separate-threads", type=int, default=0,
                        help="torch threads of each network node in separate processes (default: --threads / 2)")
    parser.add_argument("--no-separate", action="store_true", help="skip the separate-process run")
    parser.add_argument("--timeout-s", type=float, default=120.0, help="lock-step and result-join timeout per frame")
    parser.add_argument("--json", type=Path, help="write the figures here")


def run(args: argparse.Namespace) -> int:
    import torch

    from dmc_mapping.datasets.bag_io import BagError
    from dmc_mapping.models.torch_thread import set_torch_threads

    settings = BenchSettings(args.bag, args.scene_classes, args.frames, args.warmup, args.backbone, args.device,
                             args.threads, args.separate_threads, not args.no_separate, args.timeout_s)
    try:
        settings.validate()
        set_torch_threads(max(1, settings.threads))
        with tempfile.TemporaryDirectory(prefix="dmc_bench_pipeline_") as tmp:
            workdir = Path(tmp)
            bag, image_topic, stamps = truncate_bag(settings.bag, workdir, settings.warmup + settings.frames)
            # the networks alone before and after the pipeline: on a shared machine the load moves,
            # and bracketing the pipeline shows how much. Both are reported; the faster (the less
            # disturbed) is the reference, which makes the overhead ratio conservative.
            before = run_networks(settings, bag)
            one = run_one_process(settings, bag, image_topic, stamps, workdir)
            after = run_networks(settings, bag)
            networks = {"frames": before["frames"], "fps": max(before["fps"], after["fps"]),
                        "fps_before": before["fps"], "fps_after": after["fps"]}
            networks["ms_per_frame"] = 1e3 / networks["fps"]
            separate = run_separate_processes(settings, bag, image_topic, stamps, workdir) if settings.separate else None
    except (BagError, ValueError, RuntimeError) as exc:
        print(f"bench pipeline: {exc}", file=sys.stderr)
        return 2
    figures: dict[str, Any] = {
        "pipeline_fps": one["fps"],
        "network_fps": networks["fps"],
        "overhead_ratio": one["fps"] / networks["fps"],
        "overhead_goal": OVERHEAD_GOAL,
        "latency_ms_p50": one["latency_ms_p50"],
        "peak_rss_mb": one["peak_rss_mb"],
        "one_process": one,
        "networks": networks,
        "device": str(torch.device("cuda" if torch.cuda.is_available() and settings.device != "cpu" else "cpu")),
        "settings": {"bag": str(settings.bag), "frames": settings.frames, "warmup": settings.warmup,
                     "backbone": settings.backbone, "threads": settings.threads,
                     "separate_threads": settings.threads_per_separate_node, "cpus": os.cpu_count()},
    }
    if separate is not None:
        figures["separate_processes"] = separate
        figures["separate_fps"] = separate["fps"]
        figures["separate_overhead_ratio"] = separate["fps"] / networks["fps"]
        figures["separate_latency_ms_p50"] = separate["latency_ms_p50"]
        figures["separate_peak_rss_mb"] = separate["peak_rss_mb"]
    print(f"frames: {one['frames']} timed after {settings.warmup} warm-up ({settings.backbone}, {figures['device']})")
    print(f"networks alone      {networks['fps']:7.2f} fps ({networks['ms_per_frame']:.0f} ms/frame; "
          f"{networks['fps_before']:.2f} before, {networks['fps_after']:.2f} after the pipeline)")
    print(f"one process         {one['fps']:7.2f} fps  overhead ratio {figures['overhead_ratio']:.2f} "
          f"(goal >= {OVERHEAD_GOAL})  latency p50 {one['latency_ms_p50']:.0f} ms  peak RSS {one['peak_rss_mb']:.0f} MB"
          f"  trunk passes/frame {one['trunk_passes_per_frame']:.2f}")
    if separate is not None:
        print(f"separate processes  {separate['fps']:7.2f} fps  overhead ratio {figures['separate_overhead_ratio']:.2f}  "
              f"latency p50 {separate['latency_ms_p50']:.0f} ms  peak RSS {separate['peak_rss_mb']:.0f} MB (sum)")
    for label, run in (("one process", one), ("separate", separate)):
        if run is not None and run["node_latency_ms_p50"]:
            parts = ", ".join(f"{name} {ms:.0f}" for name, ms in run["node_latency_ms_p50"].items())
            print(f"  {label}: per-node latency p50 (ms): {parts}")
    if one["timeouts"] or (separate and separate["timeouts"]):
        print("warning: some frames timed out in lock-step; raise --timeout-s", file=sys.stderr)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.json}")
    return 0
