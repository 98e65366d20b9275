"""``dmc-mapping bench pipeline``: the four nodes end to end against the networks alone.

A bag is replayed in lock-step (each image only after the mapper's decision on the previous one,
so no frame is lost and the figure is throughput, not drops) through the scene classifier, the
memorability node, the mapper and the localizer (following the live map):

* in **one process** (one executor, one shared inference engine: one trunk pass per frame);
* in **separate processes** (``python -m dmc_mapping.nodes.<node>``, DDS between them), where each
  node runs the networks it needs itself.

In one process the nodes stay up for ``rounds`` rounds; each round runs the networks alone (the
nodes' per-frame computations with their default settings, called directly in a loop on the
nodes' own engine: trunk, ResMem head, scene embedding and classification, entropy, HOG staticity,
patchnorm) and then replays the same frames through the pipeline. Alternating keeps a load that
moves on a shared machine from favouring either side, and the medians over the rounds are the
figures: ``pipeline_fps``, ``network_fps``, ``overhead_ratio`` (the median of the rounds' pipeline /
network ratios; goal at least 0.9), ``latency_ms_p50`` (an image's publication to its
keyframe's arrival on ``/visual_map/keyframes``), ``peak_rss_mb`` (this process; for separate
processes the sum of the nodes' peaks) and ``trunk_passes_per_frame`` (1.0 when the scene
classifier and the memorability node share the pass). All measured in one run.

With ``--inference-backend X`` (not torch) the one-process rounds run twice in the same run, first
with the nodes on torch, then on X (the nodes' ``inference_backend`` parameter), and
``pipeline_speedup_vs_torch`` compares the two; the top-level figures are X's. The separate-process
run uses X.

Each round's copy of the frames continues the previous copy's stamps, so the running nodes see one
recording. The first ``warmup`` frames of every replay and every networks-alone loop are run but
not timed, so model loading and reference embedding are not timed either.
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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dmc_mapping.benchmarks import process_memory_mb
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE
from dmc_mapping.models.model_options import TORCH_REFERENCE, ModelOption, ModelSettings, add_model_arguments

OVERHEAD_GOAL = 0.9
#: torch first (the reference of every run), two torch threads for the one-process run and the networks alone
MODEL_DEFAULTS = replace(TORCH_REFERENCE, threads=2)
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
    frames: int = 20
    warmup: int = 3
    backbone: str = DEFAULT_BACKBONE
    device: str = "auto"
    threads: int = 2
    rounds: int = 5
    #: torch threads of each network node in the separate-process run; 0: ``threads`` shared out
    #: between the two nodes that run a network on every frame at the same time
    separate_threads: int = 0
    separate: bool = True
    timeout_s: float = 120.0
    inference_backend: str = "torch"

    def validate(self) -> None:
        if self.frames < 2:
            raise ValueError(f"--frames must be at least 2, got {self.frames}")
        if self.warmup < 1:
            raise ValueError(f"--warmup must be at least 1, got {self.warmup}")
        if self.rounds < 1:
            raise ValueError(f"--rounds must be at least 1, got {self.rounds}")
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


@dataclass(frozen=True)
class BagCopy:
    path: Path
    stamps: list[int]  # image header stamps, in order


def copy_rounds(bag: Path, out: Path, frames: int, rounds: int) -> tuple[str, list[BagCopy]]:
    """The first ``frames`` images of ``bag`` with their odometry (raw CDR), ``rounds`` times.

    Each copy's stamps continue one frame period after the previous copy's last, so the nodes, kept
    running from round to round, see one continuous recording: no time jump, and no frame key the
    engine has already cached. Returns the image topic and the copies."""
    from rosbags.rosbag2 import Writer

    from dmc_mapping.datasets.bag_io import open_reader, raw_header_stamp, summarize, typestore, with_raw_header_stamp

    summary = summarize(bag)
    if summary.image_topic is None:
        raise ValueError(f"bag {bag} has no image topic")
    topics = {summary.image_topic, *([summary.odom_topic] if summary.odom_topic else [])}
    messages: list[tuple[str, str, int, bytes]] = []
    image_stamps: list[int] = []
    reader = open_reader(bag)
    try:
        for connection, timestamp, raw in reader.messages():
            if connection.topic not in topics:
                continue
            if connection.topic == summary.image_topic:
                if len(image_stamps) == frames:
                    break
                image_stamps.append(raw_header_stamp(raw))
            messages.append((connection.topic, connection.msgtype, timestamp, bytes(raw)))
    finally:
        reader.close()
    if len(image_stamps) < max(frames, 2):
        raise ValueError(f"bag {bag} has {len(image_stamps)} images, fewer than the {frames} asked for (warm-up included)")
    period = (image_stamps[-1] - image_stamps[0]) // (len(image_stamps) - 1)
    recorded = max(m[2] for m in messages) - min(m[2] for m in messages)  # bag time
    step = max(recorded, image_stamps[-1] - image_stamps[0]) + period  # stamps may differ from bag time
    copies = []
    for index in range(rounds):
        offset = index * step
        path = out / f"frames_{index}"
        writer = Writer(path, version=9)
        writer.open()
        connections: dict[str, Any] = {}
        try:
            for topic, msgtype, timestamp, raw in messages:
                if topic not in connections:
                    connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore())
                writer.write(connections[topic], timestamp + offset,
                             with_raw_header_stamp(raw, raw_header_stamp(raw) + offset))
        finally:
            writer.close()
        copies.append(BagCopy(path, [stamp + offset for stamp in image_stamps]))
    return summary.image_topic, copies


# ------------------------------------------------------------------------------------ nodes


def node_parameters(
    settings: BenchSettings, transport: str, map_path: Path, threads: int, backend: str = "torch"
) -> dict[str, dict[str, Any]]:
    """Per node: parameters for a lock-step benchmark (every frame processed, nothing timed out)."""
    common = {"image_transport": transport}
    network = {"device": settings.device, "threads": threads, "inference_backend": backend}
    resmem = settings.backbone == DEFAULT_BACKBONE
    return {
        "scene_classifier_node": {**common, **network, "scene_classes_dir": str(settings.scene_classes),
                                  "backbone": settings.backbone},
        "memorability_node": {**common, **network, "w_memorability": 1.0 if resmem else 0.0},
        "dmc_mapper_node": {**common, "map_path": str(map_path), "require_all_results": True,
                            "join_timeout_s": settings.timeout_s},
        "localizer_node": {**common, "map_source": "topics", "descriptor": "patchnorm"},
    }


#: the harness's own node carries the probe and the replayer: the camera side, not one of the four
#: nodes, so it has no parameter services or rosout (entities the executor would scan on every wake-up)
PROBE_NODE_OPTIONS = {"start_parameter_services": False, "enable_rosout": False}


def probe_harness() -> Any:
    """A ``ros.harness.RosHarness`` whose own node is the probe's."""
    from dmc_mapping.ros.harness import RosHarness

    return RosHarness("bench_probe", node_options=PROBE_NODE_OPTIONS)


class Probe:
    """Keyframe arrival times (by header stamp) on the harness's node, which also carries the
    replayer, so the replayer's publishers live in a participant that has already discovered every
    node."""

    def __init__(self, harness: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Image

        from dmc_mapping.ros.qos import DIAGNOSTICS_QOS, latched_qos

        self.harness = harness
        self.node = node = harness.node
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
        stamp = stamp_to_ns(msg.header.stamp)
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


def measure(copy: BagCopy, image_topic: str, warmup: int, probe: Probe, timeout_s: float) -> dict[str, Any]:
    """Replay a bag copy in lock-step; time the frames after ``warmup``.

    The replayer's progress callback runs right after it publishes an image: that is the image's
    publication time for the latency. In lock-step the replay returns once the mapper has decided
    on the last image, so the timed span runs from image ``warmup``'s publication to that decision."""
    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions

    if not probe.wait_for_nodes(image_topic, timeout_s):
        raise RuntimeError(f"the nodes did not come up within {timeout_s:.0f} s (see their logs)")
    options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=timeout_s, wait_for_subscribers_s=timeout_s,
                            image_subscribers=len(NODE_MODULES), publish_clock=False)
    published: list[float] = []
    replayer = BagReplayer(copy.path, options, node=probe.node,
                           on_progress=lambda done, total: published.append(time.perf_counter()))
    try:
        probe.recording = True  # the replayer itself waits for its publishers' matches before the first image
        counts = replayer.run()
        finished = time.perf_counter()
    finally:
        with probe.harness.paused():  # its publishers go while nothing spins (ros.harness)
            replayer.close()
    time.sleep(1.0)  # the last keyframe's arrival; one more statistics period
    probe.recording = False
    latencies = []
    for k in range(warmup, len(copy.stamps)):
        arrival = probe.arrival(copy.stamps[k])
        if arrival is not None:
            latencies.append(1e3 * (arrival - published[k]))
    timed = len(copy.stamps) - warmup
    elapsed = finished - published[warmup]
    return {
        "frames": timed,
        "answered": counts.answered,
        "timeouts": counts.timeouts,
        "fps": timed / elapsed if elapsed > 0 else float("nan"),
        "latencies_ms": latencies,
    }


def summarise_replays(replays: Sequence[dict[str, Any]], probe: Probe) -> dict[str, Any]:
    """One figure set for several replays: the median fps, the latency over all their keyframes."""
    latencies = [ms for replay in replays for ms in replay["latencies_ms"]]
    return {
        "frames": sum(replay["frames"] for replay in replays),
        "answered": sum(replay["answered"] for replay in replays),
        "timeouts": sum(replay["timeouts"] for replay in replays),
        "fps": statistics.median(replay["fps"] for replay in replays),
        "fps_per_replay": [replay["fps"] for replay in replays],
        "keyframes": len(latencies),
        "latency_ms_p50": statistics.median(latencies) if latencies else float("nan"),
        "latency_ms_max": max(latencies) if latencies else float("nan"),
        "node_latency_ms_p50": {name: statistics.median(values) for name, values in sorted(probe.node_latencies.items())},
    }


def nodes_missing_backend_parameter() -> list[str]:
    """The network nodes that do not declare ``inference_backend`` (they would silently run torch)."""
    from dmc_mapping.nodes import memorability_node, scene_classifier_node

    return [module.__name__.rsplit(".", 1)[-1] for module in (scene_classifier_node, memorability_node)
            if "inference_backend" not in {spec.name for spec in module.PARAMETERS}]  # fmt: skip


def run_one_process(settings: BenchSettings, image_topic: str, copies: Sequence[BagCopy], workdir: Path,
                    networks: NetworksAlone, backend: str = "torch") -> tuple[dict[str, Any], dict[str, Any]]:
    """The four nodes and a probe on one single-threaded executor, as ``dmc-mapping run`` has them;
    in each round the networks alone, then the four nodes, on the round's copy of the frames.
    Returns the nodes' figures and the networks-alone figures."""
    from dmc_mapping.nodes.one_process import node_class

    transport = "compressed" if image_topic.endswith("/compressed") else "raw"
    with probe_harness() as harness:
        database = workdir / f"one_process_{backend}.db"
        for name, values in node_parameters(settings, transport, database, settings.threads, backend).items():
            harness.add_node(node_class(name), values)
        probe = Probe(harness)
        engine = networks.engine  # the nodes' shared engine (the registry hands every node the same one)
        alone, replays, passes = [], [], 0
        for copy in tqdm(copies, desc="bench pipeline rounds", unit="round"):
            alone.append(networks.measure(copy.path, settings.warmup))
            before = engine.pass_count
            replays.append(measure(copy, image_topic, settings.warmup, probe, settings.timeout_s))
            passes += engine.pass_count - before
        result = summarise_replays(replays, probe)
        # one pass per frame when the scene classifier and memorability share the trunk
        result["trunk_passes_per_frame"] = passes / sum(len(copy.stamps) for copy in copies)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    fps = [block["fps"] for block in alone]
    return result, {"frames": alone[0]["frames"], "fps": statistics.median(fps), "fps_per_round": fps,
                    "ms_per_frame": 1e3 / statistics.median(fps)}


def run_separate_processes(settings: BenchSettings, image_topic: str, copy: BagCopy, workdir: Path) -> dict[str, Any]:
    """Each node in its own ``python -m`` process; replayer and probe here."""
    transport = "compressed" if image_topic.endswith("/compressed") else "raw"
    processes: dict[str, subprocess.Popen] = {}
    logs = contextlib.ExitStack()
    harness = probe_harness()
    try:
        for name, values in node_parameters(settings, transport, workdir / "separate.db",
                                             settings.threads_per_separate_node, settings.inference_backend).items():
            command = [sys.executable, "-m", NODE_MODULES[name], "--ros-args"]
            for key, value in values.items():  # ROS parses -p values as YAML: true/false, numbers, strings
                command += ["-p", f"{key}:={json.dumps(value) if isinstance(value, bool) else value}"]
            log = logs.enter_context(open(workdir / f"{name}.log", "w"))  # noqa: SIM115 - closed by the ExitStack
            processes[name] = subprocess.Popen(command, env=os.environ.copy(), stdout=subprocess.DEVNULL, stderr=log)
        probe = Probe(harness)
        result = summarise_replays([measure(copy, image_topic, settings.warmup, probe, settings.timeout_s)], probe)
        peaks = {name: process_memory_mb(p.pid, "VmHWM") for name, p in processes.items()}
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
        harness.close()
        logs.close()
    result["peak_rss_mb_per_node"] = peaks
    result["peak_rss_mb"] = sum(peaks.values())
    return result


# ------------------------------------------------------------------------------------ networks


class NetworksAlone:
    """The per-frame computations of the nodes with their default settings, called directly in a
    loop on the nodes' own engine: one trunk pass, the ResMem head, the scene embedding and
    classification, entropy, HOG staticity, the patchnorm descriptor."""

    def __init__(self, settings: BenchSettings, backend: str = "torch") -> None:
        from dmc_mapping.core.dynamic_objects import HogPeopleDetector, hog_available
        from dmc_mapping.core.memorability import MemorabilityParams
        from dmc_mapping.core.place_descriptors import PatchNormDescriber
        from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassifier
        from dmc_mapping.models.backbones import BackboneSpec
        from dmc_mapping.models.engine import get_engine
        from dmc_mapping.models.heads import SceneEmbedder
        from dmc_mapping.models.resmem import get_resmem_scorer

        self.engine = get_engine(BackboneSpec(settings.backbone), "resmem", settings.device, settings.threads, backend)
        self.embedder = SceneEmbedder(None, self.engine.device)
        self.classifier = SceneClassifier(ReferenceClasses.from_folder(
            settings.scene_classes, lambda images: self.embedder(self.engine.trunk(images).pooled)))
        resmem = settings.backbone == DEFAULT_BACKBONE  # the memorability node's scorer, not a second head
        self.resmem = get_resmem_scorer(settings.device, settings.threads, backend=backend) if resmem else None
        self.detector = HogPeopleDetector() if hog_available() else None  # the memorability node's default
        defaults = MemorabilityParams()
        self.params = MemorabilityParams(w_memorability=defaults.w_memorability if self.resmem else 0.0,
                                         w_staticity=defaults.w_staticity if self.detector else 0.0)
        self.patchnorm = PatchNormDescriber()

    def measure(self, bag: Path, warmup: int) -> dict[str, Any]:
        """fps over the frames of ``bag`` after ``warmup`` (those run first, untimed, as in the replays)."""
        from dmc_mapping.core.memorability import score_frame
        from dmc_mapping.datasets.bag_io import iter_images

        frames = [rgb for _, rgb in iter_images(bag)]
        for rgb in frames[:warmup]:
            self.engine.trunk([rgb], batch_size=1)
        frames = frames[warmup:]
        started = time.perf_counter()
        for rgb in frames:
            trunk = self.engine.trunk([rgb], batch_size=1)
            memorability = float(self.resmem.score_trunk(trunk)[0]) if self.resmem else None
            self.classifier.classify_batch(self.embedder(trunk.pooled))
            score_frame(rgb, self.params, memorability, self.detector)
            self.patchnorm.describe([rgb])
        elapsed = time.perf_counter() - started
        return {"frames": len(frames), "fps": len(frames) / elapsed}


# ------------------------------------------------------------------------------------ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", type=Path, default=Path("bags/traversal_0"), help="bag to replay (default %(default)s)")
    parser.add_argument("--scene-classes", type=Path, default=Path("bags/scene_classes"))
    parser.add_argument("--frames", type=int, default=20, help="timed frames per round (default %(default)s)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames replayed first (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=5,
                        help="rounds of networks alone then pipeline, alternating (default %(default)s)")
    # --threads: of the one-process run and the networks alone; --inference-backend not torch: the
    # one-process rounds run on torch, then on this backend; --backbone tiny: ResMem off
    add_model_arguments(parser, ModelOption.BACKBONE | ModelOption.DEVICE | ModelOption.THREADS
                        | ModelOption.INFERENCE_BACKEND, MODEL_DEFAULTS)  # fmt: skip
    parser.add_argument("--separate-threads", type=int, default=0,
                        help="torch threads of each network node in separate processes (default: --threads / 2)")
    parser.add_argument("--no-separate", action="store_true", help="skip the separate-process run")
    parser.add_argument("--timeout-s", type=float, default=120.0, help="lock-step and result-join timeout per frame")
    parser.add_argument("--json", type=Path, help="write the figures here")


def run(args: argparse.Namespace) -> int:
    import torch

    from dmc_mapping.datasets.bag_io import BagError
    from dmc_mapping.models.engine import resolve_device
    from dmc_mapping.models.inference_backends import resolve_backend
    from dmc_mapping.models.torch_thread import set_torch_threads

    model = ModelSettings.from_args(args, MODEL_DEFAULTS)
    try:
        backend = resolve_backend(model.inference_backend, resolve_device(model.device).type)
        settings = BenchSettings(args.bag, args.scene_classes, args.frames, args.warmup, model.backbone, model.device,
                                 model.threads, args.rounds, args.separate_threads, not args.no_separate,
                                 args.timeout_s, backend)  # fmt: skip
        settings.validate()
        if backend != "torch" and (missing := nodes_missing_backend_parameter()):
            raise ValueError(f"{', '.join(missing)} declare no inference_backend parameter: they would run torch, "
                             f"so a {backend} figure would be torch's")  # fmt: skip
        set_torch_threads(max(1, settings.threads))
        by_backend: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {}
        with tempfile.TemporaryDirectory(prefix="dmc_bench_pipeline_") as tmp:
            workdir = Path(tmp)
            image_topic, copies = copy_rounds(settings.bag, workdir, settings.warmup + settings.frames, settings.rounds)
            for run_backend in dict.fromkeys(("torch", backend)):
                # built before the nodes, so its reference embedding is not in the pipeline's peak memory
                reference = NetworksAlone(settings, run_backend)
                by_backend[run_backend] = run_one_process(settings, image_topic, copies, workdir, reference, run_backend)
            separate = run_separate_processes(settings, image_topic, copies[0], workdir) if settings.separate else None
    except (BagError, ValueError, RuntimeError) as exc:
        print(f"bench pipeline: {exc}", file=sys.stderr)
        return 2
    one, networks = by_backend[backend]
    rounds = [{"network_fps": alone, "pipeline_fps": piped, "overhead_ratio": piped / alone}
              for alone, piped in zip(networks["fps_per_round"], one["fps_per_replay"], strict=True)]
    figures: dict[str, Any] = {
        "pipeline_fps": one["fps"],
        "network_fps": networks["fps"],
        # each round compares the two side by side in time: the median of those pairs, not a ratio
        # of medians taken at different moments of a moving load
        "overhead_ratio": statistics.median(r["overhead_ratio"] for r in rounds),
        "overhead_goal": OVERHEAD_GOAL,
        "latency_ms_p50": one["latency_ms_p50"],
        "peak_rss_mb": one["peak_rss_mb"],
        "rounds": rounds,
        "one_process": one,
        "networks": networks,
        "device": str(torch.device("cuda" if torch.cuda.is_available() and settings.device != "cpu" else "cpu")),
        "inference_backend": backend,
        "settings": {"bag": str(settings.bag), "frames": settings.frames, "warmup": settings.warmup,
                     "rounds": settings.rounds,
                     "backbone": settings.backbone, "threads": settings.threads,
                     "separate_threads": settings.threads_per_separate_node, "cpus": os.cpu_count()},
    }
    if backend != "torch":
        torch_one, torch_networks = by_backend["torch"]
        figures["torch"] = {"pipeline_fps": torch_one["fps"], "network_fps": torch_networks["fps"],
                            "one_process": torch_one, "networks": torch_networks}  # fmt: skip
        figures["pipeline_speedup_vs_torch"] = one["fps"] / torch_one["fps"]
    if separate is not None:
        figures["separate_processes"] = separate
        figures["separate_fps"] = separate["fps"]
        figures["separate_overhead_ratio"] = separate["fps"] / networks["fps"]
        figures["separate_latency_ms_p50"] = separate["latency_ms_p50"]
        figures["separate_peak_rss_mb"] = separate["peak_rss_mb"]
    print(f"{settings.rounds} rounds of {settings.frames} frames timed after {settings.warmup} warm-up "
          f"({settings.backbone}, {figures['device']}, inference backend {backend}); medians over the rounds:")
    if backend != "torch":
        print(f"torch, one process  {figures['torch']['pipeline_fps']:7.2f} fps (networks alone "
              f"{figures['torch']['network_fps']:.2f}); {backend}: {figures['pipeline_speedup_vs_torch']:.2f}x torch")
    print("  rounds, networks alone / one process: "
          + "; ".join(f"{r['network_fps']:.2f} / {r['pipeline_fps']:.2f} fps ({r['overhead_ratio']:.2f})" for r in rounds))
    print(f"networks alone      {networks['fps']:7.2f} fps ({networks['ms_per_frame']:.0f} ms/frame)")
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
