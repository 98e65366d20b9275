"""``dmc-mapping bench datasets``: conversion and replay throughput.

Conversion: a 640x480 St. Lucia-format video (MJPG .avi, rendered synthetic road frames) and its
fGPS file are converted to a raw rgb8 bag and to a JPEG bag; the figure is frames per second of
the whole converter (video decode, ENU, serialisation, write). Replay: the raw bag is published
as fast as a reliable subscriber in another context takes it, then in lock-step with a stand-in
decision responder (the per-image round trip the mapper adds). All figures come from one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

WIDTH, HEIGHT = 640, 480


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=150, help="video frames to convert and replay (default 150)")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    parser.add_argument("--no-replay", action="store_true", help="conversion only (no DDS)")


def _make_stlucia(folder: Path, frames: int) -> tuple[Path, Path]:
    import cv2

    from dmc_mapping.datasets import synth

    world = synth.build_world(1, synth.route_length(frames))
    appearance = synth.Appearance.sample(1, 0)
    video = folder / "webcam_video.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (WIDTH, HEIGHT))
    for i in range(frames):
        rgb = synth.render_frame(world, appearance, i * 1.0, (WIDTH, HEIGHT), np.random.default_rng(i))
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    gps = folder / "fGPS.txt"
    gps.write_text("".join(f"{27.4975 + 1e-5 * i:.7f},{153.0140:.7f}\n" for i in range(frames)))
    return video, gps


def _convert(video: Path, gps: Path, out: Path, compressed: bool) -> tuple[float, int]:
    from dmc_mapping.datasets.convert import ConvertOptions, convert_stlucia

    start = time.perf_counter()
    report = convert_stlucia(video, gps, ConvertOptions(out=out, compressed=compressed, progress=False))
    elapsed = time.perf_counter() - start
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return report.frames_written / elapsed, size


def _replay(bag: Path, lockstep: bool) -> dict[str, float]:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions
    from dmc_mapping.ros.qos import RESULT_QOS, SENSOR_QOS

    context = Context()
    rclpy.init(context=context)
    node = Node("bench_replay_listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    received: list[int] = []
    decisions = node.create_publisher(DiagnosticArray, "/visual_map/decisions", RESULT_QOS)

    def on_image(data: bytes) -> None:
        received.append(len(data))

    def answer(msg: Image) -> None:
        decisions.publish(DiagnosticArray(header=msg.header))

    if lockstep:
        node.create_subscription(Image, "/camera/image_raw", answer, SENSOR_QOS)
    else:
        node.create_subscription(Image, "/camera/image_raw", on_image,
                                 QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE), raw=True)

    def spin() -> None:
        try:
            executor.spin()
        except ExternalShutdownException:
            return

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        options = ReplayOptions(rate=0.0, lockstep=lockstep, reliable=True, wait_for_subscribers_s=10.0)
        with BagReplayer(bag, options) as replayer:
            counts = replayer.run()
        if not lockstep:
            deadline = time.monotonic() + 10.0
            while len(received) < counts.images and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        thread.join(timeout=5.0)
    result = {"images_per_s": counts.images / counts.elapsed_s, "images": float(counts.images)}
    if lockstep:
        result["answered"] = float(counts.answered)
    else:
        result["received"] = float(len(received))
        result["mb_per_s"] = sum(received) / counts.elapsed_s / 1e6
    return result


def run(args: argparse.Namespace) -> int:
    if args.frames < 2:
        print("dmc-mapping bench datasets: --frames must be at least 2", file=sys.stderr)
        return 2
    figures: dict[str, object] = {"frames": args.frames, "size": f"{WIDTH}x{HEIGHT}"}
    with tempfile.TemporaryDirectory(prefix="dmc_bench_datasets_") as tmp:
        folder = Path(tmp)
        print(f"rendering a {args.frames}-frame {WIDTH}x{HEIGHT} St. Lucia-format video ...", flush=True)
        video, gps = _make_stlucia(folder, args.frames)
        for name, compressed in (("raw", False), ("compressed", True)):
            fps, size = _convert(video, gps, folder / name, compressed)
            figures[f"convert_{name}_fps"] = round(fps, 1)
            figures[f"convert_{name}_bytes_per_frame"] = size // args.frames
            print(f"convert stlucia {name:<10}: {fps:7.1f} frames/s  ({size / args.frames / 1024:.0f} KiB/frame)")
        if not args.no_replay:
            free = _replay(folder / "raw", lockstep=False)
            figures["replay_raw_images_per_s"] = round(free["images_per_s"], 1)
            figures["replay_raw_mb_per_s"] = round(free["mb_per_s"], 1)
            figures["replay_raw_received"] = int(free["received"])
            print(f"replay raw, as fast as possible : {free['images_per_s']:7.1f} images/s  ({free['mb_per_s']:.1f} MB/s, "
                  f"{int(free['received'])}/{int(free['images'])} received)")
            step = _replay(folder / "raw", lockstep=True)
            figures["replay_lockstep_images_per_s"] = round(step["images_per_s"], 1)
            print(f"replay raw, lock-step (stand-in): {step['images_per_s']:7.1f} images/s  "
                  f"({int(step['answered'])}/{int(step['images'])} answered)")
            figures["lockstep_vs_free_ratio"] = round(step["images_per_s"] / free["images_per_s"], 3)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0
