"""``dmc-mapping bench soak``: a live raw stream into the four nodes for minutes, as a robot gives it.

Another process publishes ``camera/image_raw`` (rgb8, default 640x480) and ``odom`` at the camera
rate (default 30 Hz) from a reliable publisher, stamped with the wall clock, for ``--minutes``.
The four nodes run with their default models, in one process (``dmc-mapping run``) and/or in
separate processes (their console scripts). This process listens as any client would, using
only the topic contract, and reports for each run:

* frames published, and per node frames received, ``lost_in_transport`` (gaps in the stamp
  cadence), ``dropped_by_queue`` (the latest-only queue of a network node: expected when the
  networks are slower than the camera), and for the mapper frames decided (every frame it
  received must get a decision: goal) and the decision latency p50/p95 (stamp to decision);
* the resident memory (RSS) of every node process every ``--rss-period`` seconds, and its growth
  from the end of the warm-up (a third of the run) to the end: once ``keyframe_history``
  keyframes are latched the mapper's memory must stop growing.

Goals: 0 frames lost in transport for a reliable publisher on one host; RSS flat after warm-up;
every received frame decided.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from dmc_mapping.benchmarks import process_memory_mb
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.datasets.convert import size_argument
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments

NODES = ("scene_classifier_node", "memorability_node", "dmc_mapper_node", "localizer_node")
DEFAULT_CLASSES = Path("bags/scene_classes")
DEFAULT_FRAMES_BAG = Path("bags/traversal_0")
#: seconds the nodes get to load their models before the stream starts, at most
STARTUP_TIMEOUT_S = 300.0
#: seconds after the stream ends for the last answers to come
DRAIN_S = 5.0
#: the nodes' default networks, two threads each
MODEL_DEFAULTS = replace(ModelSettings(), threads=2)


@dataclass(frozen=True)
class SoakSettings:
    minutes: float = 1.0
    width: int = 640
    height: int = 480
    rate_hz: float = 30.0
    speed_m_s: float = 10.0
    modes: tuple[str, ...] = ("one", "separate")
    backbone: str = MODEL_DEFAULTS.backbone
    scene_classes: Path = DEFAULT_CLASSES
    frames_bag: Path = DEFAULT_FRAMES_BAG
    rss_period_s: float = 10.0
    threads: int = MODEL_DEFAULTS.threads

    def validate(self) -> None:
        if not self.minutes > 0 or not self.rate_hz > 0 or not self.rss_period_s > 0:
            raise ValueError("--minutes, --rate and --rss-period must be positive")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"frame size {self.width}x{self.height} is too small")
        if not self.scene_classes.is_dir():
            raise ValueError(f"scene classes folder {self.scene_classes} does not exist")
        unknown = set(self.modes) - {"one", "separate"}
        if unknown or not self.modes:
            raise ValueError(f"--modes takes one and/or separate, not {sorted(unknown)}")


# --------------------------------------------------------------------------------- the stream


def stream_frames(settings: SoakSettings, count: int = 20) -> list[bytes]:
    """Real frames (the sample bag's, resized) as rgb8 rows, so the networks see real content."""
    import cv2

    from dmc_mapping.datasets.bag_io import iter_images

    frames = []
    for _, rgb in iter_images(settings.frames_bag):
        frames.append(cv2.resize(rgb, (settings.width, settings.height), interpolation=cv2.INTER_LINEAR).tobytes())
        if len(frames) == count:
            break
    return frames


def publish_stream(settings: SoakSettings, seconds: float) -> dict[str, Any]:
    """The publisher process: reliable camera and odometry at the camera rate, wall-clock stamps."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    frames = stream_frames(settings)
    rclpy.init()
    node = rclpy.create_node("soak_camera")
    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    images = node.create_publisher(Image, "camera/image_raw", reliable)
    odometry = node.create_publisher(Odometry, "odom", reliable)
    image = Image(height=settings.height, width=settings.width, encoding="rgb8", step=settings.width * 3)
    image.header.frame_id = "camera"
    odom = Odometry()
    odom.header.frame_id = "odom"
    odom.pose.pose.orientation.w = 1.0
    period = 1.0 / settings.rate_hz
    deadline = time.monotonic() + STARTUP_TIMEOUT_S  # a frame before discovery is not lost in transport:
    while images.get_subscription_count() < len(NODES) and time.monotonic() < deadline:  # it had nowhere to go
        rclpy.spin_once(node, timeout_sec=0.1)
    time.sleep(1.0)  # the subscribers' side of the match
    published = late = 0
    start = time.monotonic()
    try:
        while (now := time.monotonic()) - start < seconds:
            stamp = node.get_clock().now()
            odom.header.stamp = image.header.stamp = stamp.to_msg()
            odom.pose.pose.position.x = settings.speed_m_s * (now - start)
            odometry.publish(odom)
            image.data = frames[published % len(frames)]
            images.publish(image)
            published += 1
            delay = start + published * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late += 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return {"published": published, "late": late, "seconds": time.monotonic() - start}


# ------------------------------------------------------------------------------------ the nodes


def parameters_file(settings: SoakSettings, workdir: Path) -> Path:
    """One params file for every node, as ``ros2 run`` / ``dmc-mapping run`` read it."""
    map_path = workdir / "soak.db"
    sections = {
        "scene_classifier_node": {"scene_classes_dir": str(settings.scene_classes.resolve()),
                                  "backbone": settings.backbone, "threads": settings.threads},
        "memorability_node": {"threads": settings.threads},
        "dmc_mapper_node": {"map_path": str(map_path)},
        "localizer_node": {"map_path": str(map_path), "map_source": "topics"},
    }  # fmt: skip
    path = workdir / "soak_params.yaml"
    path.write_text(yaml.safe_dump({name: {"ros__parameters": values} for name, values in sections.items()}))
    return path


def start_nodes(mode: str, params: Path, workdir: Path) -> dict[str, subprocess.Popen]:
    """``one``: the four nodes in one ``dmc-mapping run``; ``separate``: one console script each."""
    bin_dir = Path(sys.executable).parent
    if mode == "one":
        commands = {"all four": [sys.executable, "-m", "dmc_mapping.cli", "run", "--params-file", str(params)]}
    else:
        commands = {name: [str(bin_dir / name), "--ros-args", "--params-file", str(params)] for name in NODES}
    processes = {}
    for name, command in commands.items():
        log = open(workdir / f"{mode}_{name.replace(' ', '_')}.log", "w")  # noqa: SIM115 - the child keeps it
        processes[name] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return processes


def stop(processes: dict[str, subprocess.Popen]) -> None:
    for process in processes.values():
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
    for process in processes.values():
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


# ---------------------------------------------------------------------------------- the listener


@dataclass
class Listener:
    """What a client of the topic contract sees: decisions and /diagnostics."""

    decisions: dict[int, float] = field(default_factory=dict)  # image stamp ns -> latency s
    reasons: dict[str, int] = field(default_factory=dict)  # decision reason -> frames
    diagnostics: dict[str, dict[str, str]] = field(default_factory=dict)  # node -> latest values
    levels: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.lock = threading.Lock()

    def on_decision(self, msg: Any) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        reason = next((kv.value for kv in msg.status[0].values if kv.key == "reason"), "") if msg.status else ""
        with self.lock:
            if stamp not in self.decisions:
                self.decisions[stamp] = time.time() - stamp / 1e9
                self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def on_diagnostics(self, msg: Any) -> None:
        with self.lock:
            for status in msg.status:
                name = status.name.rsplit("/", 1)[-1]
                if name in NODES:
                    self.diagnostics[name] = {kv.key: kv.value for kv in status.values}
                    self.levels[name] = ord(status.level) if isinstance(status.level, bytes) else int(status.level)

    def ready(self) -> bool:
        """Every node reports, and the scene classifier has its classes (the models are loaded)."""
        with self.lock:
            classifier = self.diagnostics.get(NODES[0], {}).get("state", "")
            return len(self.diagnostics) == len(NODES) and classifier == "classifying"

    def counter(self, node: str, key: str) -> int:
        with self.lock:
            return int(float(self.diagnostics.get(node, {}).get(key, 0)))


def listen(node: Any) -> Listener:
    """Subscribe ``node`` to the decisions and ``/diagnostics`` as a client of the topic contract."""
    from diagnostic_msgs.msg import DiagnosticArray

    from dmc_mapping.ros.qos import DECISIONS_QOS, DIAGNOSTICS_QOS

    listener = Listener()
    node.create_subscription(DiagnosticArray, "visual_map/decisions", listener.on_decision, DECISIONS_QOS)
    node.create_subscription(DiagnosticArray, "/diagnostics", listener.on_diagnostics, DIAGNOSTICS_QOS)
    return listener


def soak(settings: SoakSettings, mode: str, workdir: Path) -> dict[str, Any]:
    """One run: the nodes up, the stream for ``minutes``, RSS sampled throughout, the figures."""
    from dmc_mapping.ros.harness import RosHarness

    harness = RosHarness("soak_listener")
    listener = listen(harness.node)
    processes = start_nodes(mode, parameters_file(settings, workdir), workdir)
    rss: dict[str, list[tuple[float, float]]] = {name: [] for name in processes}
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not listener.ready():
            if time.monotonic() > deadline or any(p.poll() is not None for p in processes.values()):
                raise RuntimeError(f"the nodes did not come up ({mode}); see the logs in {workdir}")
            time.sleep(0.5)
        seconds = settings.minutes * 60.0
        publisher = subprocess.Popen(
            [sys.executable, "-m", "dmc_mapping.benchmarks.soak", "--publish", "--seconds", str(seconds),
             "--size", f"{settings.width}x{settings.height}", "--rate", str(settings.rate_hz)],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        started = time.monotonic()
        with tqdm(total=int(seconds), desc=f"soak {mode}", unit="s") as bar:
            while publisher.poll() is None:
                elapsed = time.monotonic() - started
                for name, process in processes.items():
                    rss[name].append((elapsed, process_memory_mb(process.pid)))
                bar.update(int(elapsed) - bar.n)
                time.sleep(min(settings.rss_period_s, max(seconds - elapsed, 0.5)))
        stream = json.loads(publisher.stdout.read().strip().splitlines()[-1])  # type: ignore[union-attr]
        time.sleep(DRAIN_S)
        for name, process in processes.items():
            rss[name].append((time.monotonic() - started, process_memory_mb(process.pid)))
    finally:
        stop(processes)
        harness.close()
    return figures(settings, mode, stream, listener, rss)


def figures(settings: SoakSettings, mode: str, stream: dict[str, Any], listener: Listener,
            rss: dict[str, list[tuple[float, float]]]) -> dict[str, Any]:  # fmt: skip
    latencies = np.array(list(listener.decisions.values())) * 1e3
    warm = settings.minutes * 60.0 / 3.0
    growth = {}
    for name, samples in rss.items():
        after_warmup = [mb for t, mb in samples if t >= warm] or [samples[-1][1]]
        growth[name] = {"warm_mb": round(after_warmup[0], 1), "end_mb": round(samples[-1][1], 1),
                        "growth_after_warmup_mb": round(samples[-1][1] - after_warmup[0], 1),
                        "samples": [(round(t, 1), round(mb, 1)) for t, mb in samples]}  # fmt: skip
    nodes = {name: {key: listener.counter(name, key) for key in
                    ("frames_in", "lost_in_transport", "dropped_by_queue", "processed", "skipped_bad_image")}
             for name in NODES}  # fmt: skip
    mapper_in = nodes["dmc_mapper_node"]["frames_in"]
    return {
        "mode": mode,
        "size": f"{settings.width}x{settings.height}",
        "rate_hz": settings.rate_hz,
        "published": stream["published"],
        "publisher_late": stream["late"],
        "nodes": nodes,
        "lost_in_transport_total": sum(n["lost_in_transport"] for n in nodes.values()),
        "mapper_received": mapper_in,
        "decided": len(listener.decisions),
        "decision_reasons": dict(sorted(listener.reasons.items())),
        "mapper_diagnostics": dict(listener.diagnostics.get("dmc_mapper_node", {})),
        "every_received_frame_decided": len(listener.decisions) >= mapper_in > 0,
        "decision_latency_ms_p50": float(np.percentile(latencies, 50)) if latencies.size else None,
        "decision_latency_ms_p95": float(np.percentile(latencies, 95)) if latencies.size else None,
        "diagnostics_levels": dict(listener.levels),
        "rss": growth,
    }


def print_figures(result: dict[str, Any]) -> None:
    print(f"\n{result['mode']} process(es), {result['size']} rgb8 at {result['rate_hz']:g} Hz: "
          f"{result['published']} frames published ({result['publisher_late']} late)")  # fmt: skip
    for name, counts in result["nodes"].items():
        rss = result["rss"].get(name) or result["rss"].get("all four", {})
        print(f"  {name:22s} in {counts['frames_in']:6d}  lost in transport {counts['lost_in_transport']:5d}  "
              f"dropped by queue {counts['dropped_by_queue']:6d}  processed {counts['processed']:6d}"
              + (f"  RSS {rss['warm_mb']:.0f} -> {rss['end_mb']:.0f} MB" if name in result["rss"] else ""))  # fmt: skip
    if "all four" in result["rss"]:
        rss = result["rss"]["all four"]
        print(f"  one process RSS after warm-up {rss['warm_mb']:.0f} MB -> end {rss['end_mb']:.0f} MB "
              f"({rss['growth_after_warmup_mb']:+.0f} MB)")
    print(f"  decisions by reason: {result['decision_reasons']}")
    print(f"  mapper: {result['decided']} decided of {result['mapper_received']} received "
          f"({'all' if result['every_received_frame_decided'] else 'NOT all'}); decision latency p50 "
          f"{result['decision_latency_ms_p50']:.0f} ms, p95 {result['decision_latency_ms_p95']:.0f} ms")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SoakSettings()
    parser.add_argument("--minutes", type=float, default=d.minutes, help="length of each run (default %(default)s)")
    parser.add_argument("--size", type=size_argument, default=(d.width, d.height), help="frame size WxH (default 640x480)")
    parser.add_argument("--rate", type=float, default=d.rate_hz, help="camera rate, Hz (default %(default)s)")
    parser.add_argument("--modes", default=",".join(d.modes), help="one and/or separate (default %(default)s)")
    parser.add_argument("--scene-classes", type=Path, default=d.scene_classes, help="scene classes folder")
    parser.add_argument("--rss-period", type=float, default=d.rss_period_s, help="seconds between RSS samples")
    # the scene classifier's backbone (tiny for a check) and the network nodes' threads
    add_model_arguments(parser, ModelOption.BACKBONE | ModelOption.THREADS, MODEL_DEFAULTS)
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--publish", action="store_true", help=argparse.SUPPRESS)  # the publisher process
    parser.add_argument("--seconds", type=float, default=60.0, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    width, height = args.size
    model = ModelSettings.from_args(args, MODEL_DEFAULTS)
    try:
        settings = SoakSettings(minutes=args.minutes, width=width, height=height, rate_hz=args.rate,
                                modes=tuple(m.strip() for m in args.modes.split(",") if m.strip()),
                                backbone=model.backbone, scene_classes=args.scene_classes,
                                rss_period_s=args.rss_period, threads=model.threads)  # fmt: skip
        settings.validate()
    except ValueError as error:
        print(f"dmc-mapping bench soak: {error}", file=sys.stderr)
        return 2
    if args.publish:
        print(json.dumps(publish_stream(settings, args.seconds)), flush=True)
        return 0
    results = []
    with tempfile.TemporaryDirectory(prefix="dmc_soak_") as folder:
        for mode in settings.modes:
            workdir = Path(folder) / mode
            workdir.mkdir()
            try:
                results.append(soak(settings, mode, workdir))
            except RuntimeError as error:
                print(f"dmc-mapping bench soak: {error}", file=sys.stderr)
                for log in sorted(workdir.glob("*.log")):
                    print(f"--- {log.name}\n{log.read_text()[-3000:]}", file=sys.stderr)
                return 1
            print_figures(results[-1])
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"runs": results}, indent=2) + "\n")
    return 0 if all(r["lost_in_transport_total"] == 0 and r["every_received_frame_decided"] for r in results) else 1


def main() -> int:
    parser = argparse.ArgumentParser(prog="dmc-mapping bench soak")
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
