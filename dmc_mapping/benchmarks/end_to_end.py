"""``dmc-mapping bench pipeline``: the four nodes end to end against the networks alone, as they run.

A bag is replayed in lock-step (each image only after the mapper's decision on the previous one,
so no frame is lost and the figure is throughput, not drops) through the scene classifier, the
memorability node, the mapper and the localizer (following the live map):

* in **one process** (one executor, one shared inference engine: one trunk pass per frame);
* in **separate processes** (``python -m dmc_mapping.nodes.<node>``, DDS between them), where each
  node runs the networks it needs itself.

The nodes run with their own defaults for what runs the networks (``--inference-backend`` and
``--precision``, both ``auto``: OpenVINO, in BF16 where the CPU has it within the accuracy budget),
and the JSON says what that resolved to on this host (backend, precision and why, the CPU as
OpenVINO reports it, its precision flags). In one process the nodes stay up for ``rounds`` rounds;
each round runs the networks alone (the nodes' per-frame computations with their default settings,
called directly in a loop on the nodes' own engine, each stage timed: trunk, ResMem head, scene
embedding and classification, entropy, HOG staticity, the patchnorm descriptor) and then replays the
same frames through the pipeline. Alternating keeps a load that moves on a shared machine from
favouring either side, and the medians over the rounds are the figures: ``pipeline_fps``,
``network_fps``, ``overhead_ratio`` (the median of the rounds' pipeline / network ratios; goal at
least 0.9), ``stages_ms`` (per frame; ``executor`` is the pipeline's time per frame less the
networks alone: transport, decoding, callbacks, the mapper and the localizer), ``latency_ms_p50``
(an image's publication to its keyframe's arrival on ``/visual_map/keyframes``), ``peak_rss_mb``
(this process; for separate processes the sum of the nodes' peaks) and ``trunk_passes_per_frame``
(1.0 when the scene classifier and the memorability node share the pass).

Then, still in one process, the bag is replayed at a camera's real rate (``--rates``, 10 and 30 Hz
by default) with the mapper's own joining (``require_all_results`` false, its ``join_timeout_s``):
``real_rate[hz].decided_with_both_share`` is the share of the published frames whose decision had
both the scene and the memorability result (goal at 10 Hz: at least 0.9); the rest were dropped by
a busy network node and decided without, or skipped.

``--compare torch`` (or ``fp32``) runs the one-process rounds a second time in the same run with
the nodes on torch (or on the same backend in FP32: the FP32 path of a host without BF16), and
``pipeline_speedup_vs_<it>`` compares the two; the top-level figures stay the defaults'.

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
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dmc_mapping.benchmarks import cpu_conditions, process_memory_mb
from dmc_mapping.benchmarks.networks_alone import STAGES, NetworksAlone
from dmc_mapping.benchmarks.pipeline_replay import (
    BagCopy,
    Probe,
    copy_rounds,
    measure,
    measure_real_rate,
    probe_harness,
    summarise_replays,
)
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments

OVERHEAD_GOAL = 0.9
REAL_RATE_GOAL = 0.9  # at 10 Hz: the share of frames decided with scene and memorability
#: the nodes' defaults (auto backend, auto precision), two threads for the one-process run and the networks alone
MODEL_DEFAULTS = replace(ModelSettings(), threads=2)
COMPARISONS = ("none", "torch", "fp32")
NODE_MODULES = {
    "scene_classifier_node": "dmc_mapping.nodes.scene_classifier_node",
    "memorability_node": "dmc_mapping.nodes.memorability_node",
    "dmc_mapper_node": "dmc_mapping.nodes.dmc_mapper_node",
    "localizer_node": "dmc_mapping.nodes.localizer_node",
}


@dataclass(frozen=True)
class Networks:
    """What runs the networks: the nodes' ``inference_backend`` and ``precision`` parameters."""

    backend: str = "auto"
    precision: str = "auto"

    def parameters(self) -> dict[str, str]:
        return {"inference_backend": self.backend, "precision": self.precision}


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
    #: threads of each network node in the separate-process run; 0: ``threads`` shared out
    #: between the two nodes that run a network on every frame at the same time
    separate_threads: int = 0
    separate: bool = True
    timeout_s: float = 120.0
    networks: Networks = Networks()
    compare: str = "none"
    rates_hz: tuple[float, ...] = (10.0, 30.0)
    real_rate_frames: int = 100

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
        if self.compare not in COMPARISONS:
            raise ValueError(f"--compare must be one of {', '.join(COMPARISONS)}, not {self.compare!r}")
        if any(not rate > 0 for rate in self.rates_hz) or (self.rates_hz and self.real_rate_frames < 2):
            raise ValueError(f"--rates must be > 0 Hz and --real-rate-frames >= 2, got {self.rates_hz}, "
                             f"{self.real_rate_frames}")
        if not self.scene_classes.is_dir():
            raise ValueError(f"scene classes folder {self.scene_classes} does not exist")

    @property
    def threads_per_separate_node(self) -> int:
        """Two processes that each spin a full OpenMP team on every core starve each other (measured
        on 2 cores: 0.7 fps against 2.9 with one thread each), so by default they share the cores."""
        return self.separate_threads or max(1, self.threads // 2)

    @property
    def compared(self) -> Networks | None:
        """The second configuration of the one-process rounds, or None."""
        if self.compare == "torch":
            return Networks("torch", "fp32")
        if self.compare == "fp32":
            return replace(self.networks, precision="fp32")
        return None


# ------------------------------------------------------------------------------------ nodes


def node_parameters(settings: BenchSettings, transport: str, map_path: Path, threads: int,
                    networks: Networks) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Per node: parameters for a lock-step benchmark (every frame processed, nothing timed out)."""
    common = {"image_transport": transport}
    network = {"device": settings.device, "threads": threads, **networks.parameters()}
    resmem = settings.backbone == DEFAULT_BACKBONE
    return {
        "scene_classifier_node": {**common, **network, "scene_classes_dir": str(settings.scene_classes),
                                  "backbone": settings.backbone},
        "memorability_node": {**common, **network, "w_memorability": 1.0 if resmem else 0.0},
        "dmc_mapper_node": {**common, "map_path": str(map_path), "require_all_results": True,
                            "join_timeout_s": settings.timeout_s},
        "localizer_node": {**common, "map_source": "topics", "descriptor": "patchnorm"},
    }


def real_rate_joining() -> dict[str, Any]:
    """The mapper's own joining (its parameter defaults), which a real-rate replay measures."""
    from dmc_mapping.nodes.dmc_mapper_node import PARAMETERS

    return {spec.name: spec.default for spec in PARAMETERS if spec.name in ("require_all_results", "join_timeout_s")}


def _set_parameters(node: Any, values: dict[str, Any]) -> None:
    from rclpy.parameter import Parameter

    results = node.set_parameters([Parameter(name, value=value) for name, value in values.items()])
    refused = [result.reason for result in results if not result.successful]
    if refused:
        raise RuntimeError(f"{node.get_name()} refused {values}: {refused}")


def run_one_process(settings: BenchSettings, image_topic: str, copies: Sequence[BagCopy], workdir: Path,
                    networks: Networks, real_rate: Sequence[BagCopy] = ()) -> dict[str, Any]:  # fmt: skip
    """The four nodes and a probe on one single-threaded executor, as ``dmc-mapping run`` has them;
    in each round the networks alone, then the four nodes, on the round's copy of the frames; then
    the ``real_rate`` copies at ``settings.rates_hz``. Returns the figures, the networks alone's
    under ``networks``."""
    from dmc_mapping.nodes.one_process import node_class

    # built before the nodes, so its reference embedding is not in the pipeline's peak memory
    alone = NetworksAlone(settings, networks.backend, networks.precision)
    engine = alone.engine  # the nodes' shared engine (the registry hands every node the same one)
    transport = "compressed" if image_topic.endswith("/compressed") else "raw"
    with probe_harness() as harness:
        database = workdir / f"one_process_{networks.backend}_{networks.precision}.db"
        nodes = {name: harness.add_node(node_class(name), values)
                 for name, values in node_parameters(settings, transport, database, settings.threads, networks).items()}
        probe = Probe(harness)
        rounds, replays, passes = [], [], 0
        for copy in tqdm(copies, desc="bench pipeline rounds", unit="round"):
            rounds.append(alone.measure(copy.path, settings.warmup))
            before = engine.pass_count
            replays.append(measure(copy, image_topic, settings.warmup, probe, settings.timeout_s))
            passes += engine.pass_count - before
        result = summarise_replays(replays, probe)
        # one pass per frame when the scene classifier and memorability share the trunk
        result["trunk_passes_per_frame"] = passes / sum(len(copy.stamps) for copy in copies)
        result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        if real_rate:
            joining = real_rate_joining()
            _set_parameters(nodes["dmc_mapper_node"], joining)
            probe.record_decisions()
            result["real_rate"] = {}
            for rate, copy in zip(settings.rates_hz, real_rate, strict=True):
                replay = measure_real_rate(copy, image_topic, rate, probe, joining["join_timeout_s"], settings.timeout_s)
                result["real_rate"][f"{rate:g}"] = {**replay, "mapper": joining}
    result["inference"] = {"backend": engine.backend, "precision": engine.precision, "detail": engine.precision_detail}
    fps = [block["fps"] for block in rounds]
    result["networks"] = {
        "frames": rounds[0]["frames"], "fps": statistics.median(fps), "fps_per_round": fps,
        "ms_per_frame": 1e3 / statistics.median(fps),
        "stages_ms": {stage: statistics.median(block["stages_ms"][stage] for block in rounds) for stage in STAGES},
    }  # fmt: skip
    pairs = list(zip(fps, result["fps_per_replay"], strict=True))
    result["rounds"] = [{"network_fps": a, "pipeline_fps": p, "overhead_ratio": p / a} for a, p in pairs]
    result["overhead_ratio"] = statistics.median(r["overhead_ratio"] for r in result["rounds"])
    # what the ROS side adds to a frame: the pipeline's time per frame less the networks' in the same round
    result["networks"]["stages_ms"]["executor"] = statistics.median(1e3 / p - 1e3 / a for a, p in pairs)
    return result


def run_separate_processes(settings: BenchSettings, image_topic: str, copy: BagCopy, workdir: Path) -> dict[str, Any]:
    """Each node in its own ``python -m`` process; replayer and probe here."""
    transport = "compressed" if image_topic.endswith("/compressed") else "raw"
    processes: dict[str, subprocess.Popen] = {}
    logs = contextlib.ExitStack()
    harness = probe_harness()
    try:
        for name, values in node_parameters(settings, transport, workdir / "separate.db",
                                             settings.threads_per_separate_node, settings.networks).items():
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


# ------------------------------------------------------------------------------------ CLI


def _rates(text: str) -> tuple[float, ...]:
    return tuple(float(part) for part in text.split(",") if part.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", type=Path, default=Path("bags/traversal_0"), help="bag to replay (default %(default)s)")
    parser.add_argument("--scene-classes", type=Path, default=Path("bags/scene_classes"))
    parser.add_argument("--frames", type=int, default=20, help="timed frames per round (default %(default)s)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames replayed first (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=5,
                        help="rounds of networks alone then pipeline, alternating (default %(default)s)")
    # --threads: of the one-process run and the networks alone; --inference-backend and --precision:
    # the nodes' parameters (default: theirs); --backbone tiny: ResMem off
    add_model_arguments(parser, ModelOption.BACKBONE | ModelOption.DEVICE | ModelOption.THREADS
                        | ModelOption.INFERENCE, MODEL_DEFAULTS)  # fmt: skip
    parser.add_argument("--compare", choices=COMPARISONS, default="none",
                        help="also run the one-process rounds on torch, or on the same backend in FP32, in the same "
                        "run, for a speed-up against it (default: %(default)s)")
    parser.add_argument("--rates", type=_rates, default=(10.0, 30.0), metavar="HZ[,HZ...]",
                        help="camera rates of the real-rate replays, comma-separated; empty: none (default 10,30)")
    parser.add_argument("--real-rate-frames", type=int, default=100,
                        help="frames of each real-rate replay (default %(default)s)")
    parser.add_argument("--separate-threads", type=int, default=0,
                        help="threads of each network node in separate processes (default: --threads / 2)")
    parser.add_argument("--no-separate", action="store_true", help="skip the separate-process run")
    parser.add_argument("--timeout-s", type=float, default=120.0, help="lock-step and result-join timeout per frame")
    parser.add_argument("--json", type=Path, help="write the figures here")


def run(args: argparse.Namespace) -> int:
    from dmc_mapping.datasets.bag_io import BagError
    from dmc_mapping.models.torch_thread import set_torch_threads

    model = ModelSettings.from_args(args, MODEL_DEFAULTS)
    try:
        settings = BenchSettings(args.bag, args.scene_classes, args.frames, args.warmup, model.backbone, model.device,
                                 model.threads, args.rounds, args.separate_threads, not args.no_separate,
                                 args.timeout_s, Networks(model.inference_backend, model.precision), args.compare,
                                 args.rates, args.real_rate_frames)  # fmt: skip
        settings.validate()
        set_torch_threads(max(1, settings.threads))
        with tempfile.TemporaryDirectory(prefix="dmc_bench_pipeline_") as tmp:
            workdir = Path(tmp)
            image_topic, copies = copy_rounds(settings.bag, workdir, settings.warmup + settings.frames, settings.rounds)
            real_rate: list[BagCopy] = []
            if settings.rates_hz:
                _topic, real_rate = copy_rounds(settings.bag, workdir, settings.real_rate_frames, len(settings.rates_hz),
                                                after_ns=copies[-1].stamps[-1], name="real_rate")  # fmt: skip
            one = run_one_process(settings, image_topic, copies, workdir, settings.networks, real_rate)
            compared = None
            if settings.compared is not None:
                _topic, later = copy_rounds(settings.bag, workdir, settings.warmup + settings.frames, settings.rounds,
                                            after_ns=(real_rate or copies)[-1].stamps[-1], name="compared")  # fmt: skip
                compared = run_one_process(settings, image_topic, later, workdir, settings.compared)
            separate = run_separate_processes(settings, image_topic, copies[0], workdir) if settings.separate else None
    except (BagError, ValueError, RuntimeError) as exc:
        print(f"bench pipeline: {exc}", file=sys.stderr)
        return 2
    figures = report(settings, one, compared, separate)
    print_report(figures)
    if one["timeouts"] or (separate and separate["timeouts"]):
        print("warning: some frames timed out in lock-step; raise --timeout-s", file=sys.stderr)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.json}")
    return 0


def report(settings: BenchSettings, one: dict[str, Any], compared: dict[str, Any] | None,
           separate: dict[str, Any] | None) -> dict[str, Any]:  # fmt: skip
    """The JSON figures: the default configuration's at the top, the comparison's and the separate
    processes' beside them, and the conditions they were measured in."""
    networks = one["networks"]
    figures: dict[str, Any] = {
        "pipeline_fps": one["fps"],
        "network_fps": networks["fps"],
        # each round compares the two side by side in time: the median of those pairs, not a ratio
        # of medians taken at different moments of a moving load
        "overhead_ratio": one["overhead_ratio"],
        "overhead_goal": OVERHEAD_GOAL,
        "stages_ms": networks["stages_ms"],
        "latency_ms_p50": one["latency_ms_p50"],
        "peak_rss_mb": one["peak_rss_mb"],
        "rounds": one["rounds"],
        "one_process": one,
        "networks": networks,
        "inference_backend": one["inference"]["backend"],
        "precision": one["inference"]["precision"],
        "inference": one["inference"],
        "real_rate": one.get("real_rate", {}),
        "real_rate_goal": REAL_RATE_GOAL,
        "cpu": cpu_conditions(),
        "settings": {"bag": str(settings.bag), "frames": settings.frames, "warmup": settings.warmup,
                     "rounds": settings.rounds, "backbone": settings.backbone, "threads": settings.threads,
                     "separate_threads": settings.threads_per_separate_node, "device": settings.device,
                     "requested": settings.networks.parameters(), "compare": settings.compare,
                     "rates_hz": list(settings.rates_hz), "real_rate_frames": settings.real_rate_frames},
    }  # fmt: skip
    if compared is not None:
        name = settings.compare
        figures[name] = {"pipeline_fps": compared["fps"], "network_fps": compared["networks"]["fps"],
                         "inference": compared["inference"], "one_process": compared}  # fmt: skip
        figures[f"pipeline_speedup_vs_{name}"] = one["fps"] / compared["fps"]
    if separate is not None:
        figures["separate_processes"] = separate
        figures["separate_fps"] = separate["fps"]
        figures["separate_overhead_ratio"] = separate["fps"] / networks["fps"]
        figures["separate_latency_ms_p50"] = separate["latency_ms_p50"]
        figures["separate_peak_rss_mb"] = separate["peak_rss_mb"]
    return figures


def print_report(figures: dict[str, Any]) -> None:
    s, one, inference = figures["settings"], figures["one_process"], figures["inference"]
    cpu = figures["cpu"]
    print(f"{s['rounds']} rounds of {s['frames']} frames timed after {s['warmup']} warm-up ({s['backbone']}, "
          f"{inference['backend']} {inference['precision']}: {inference['detail']}); on {cpu['openvino']['device']} "
          f"({cpu['cpus']} CPUs, flags {' '.join(cpu['cpu_flags']) or 'none'}, load {cpu['load_average']}); "
          "medians over the rounds:")  # fmt: skip
    print("  rounds, networks alone / one process: " + "; ".join(
        f"{r['network_fps']:.2f} / {r['pipeline_fps']:.2f} fps ({r['overhead_ratio']:.2f})" for r in figures["rounds"]))
    stages = figures["stages_ms"]
    print("  per frame (ms): " + ", ".join(f"{stage} {stages[stage]:.1f}" for stage in (*STAGES, "executor")))
    print(f"networks alone      {figures['network_fps']:7.2f} fps ({figures['networks']['ms_per_frame']:.0f} ms/frame)")
    print(f"one process         {one['fps']:7.2f} fps  overhead ratio {figures['overhead_ratio']:.2f} "
          f"(goal >= {OVERHEAD_GOAL})  latency p50 {one['latency_ms_p50']:.0f} ms  peak RSS {one['peak_rss_mb']:.0f} MB"
          f"  trunk passes/frame {one['trunk_passes_per_frame']:.2f}")
    for rate, replay in figures["real_rate"].items():
        print(f"real rate {rate:>4} Hz   {replay['decided_with_both']}/{replay['published']} frames decided with scene "
              f"and memorability ({replay['decided_with_both_share']:.0%}; goal at 10 Hz >= {REAL_RATE_GOAL:.0%}), "
              f"{replay['decided_without_a_result']} without one, {replay['skipped']} skipped")
    compare = s["compare"]
    if compare != "none":
        other = figures[compare]
        print(f"{compare:<19} {other['pipeline_fps']:7.2f} fps (networks alone {other['network_fps']:.2f}; "
              f"{other['inference']['backend']} {other['inference']['precision']}); the default: "
              f"{figures[f'pipeline_speedup_vs_{compare}']:.2f}x")
    separate = figures.get("separate_processes")
    if separate is not None:
        print(f"separate processes  {separate['fps']:7.2f} fps  overhead ratio {figures['separate_overhead_ratio']:.2f}  "
              f"latency p50 {separate['latency_ms_p50']:.0f} ms  peak RSS {separate['peak_rss_mb']:.0f} MB (sum)")
    for label, run in (("one process", one), ("separate", separate)):
        if run is not None and run["node_latency_ms_p50"]:
            parts = ", ".join(f"{name} {ms:.0f}" for name, ms in run["node_latency_ms_p50"].items())
            print(f"  {label}: per-node latency p50 (ms): {parts}")
