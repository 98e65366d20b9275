"""``dmc-mapping bench transport``: how many raw camera frames from a best-effort publisher reach
their subscribers in other processes, with Fast DDS's defaults and with a profile.

Most camera drivers publish sensor-data QoS (best effort, keep last 5). A best-effort sample that
DDS cannot deliver whole at once is lost, and nothing resends it. This benchmark measures that loss
as a camera gives it: one process publishes rgb8 frames of each ``--sizes`` at each ``--rates``
with ``qos_profile_sensor_data``; ``--subscribers`` processes each receive them, either with a plain
best-effort subscription (``--receiver plain``: the loss in DDS alone) or as a real
``dmc_mapper_node`` (``--receiver mapper``: what reaches the mapper, whose camera subscription
follows the publisher's best effort). Every process of a run gets the same Fast DDS environment:
``default`` (no profile) or a profile file (``--profiles default,config/fastdds_large_frames.xml``).

Each run prints frames published and, per subscriber, frames received; the share received is the
figure. Loss depends on the machine's load: say how loaded it was.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dmc_mapping.datasets.convert import size_argument

IMAGE_TOPIC = "camera/image_raw"
DONE_TOPIC = "transport_bench/done"
#: seconds a listener waits after the publisher said it is done, for the last frames in flight
DRAIN_S = 2.0
#: seconds the processes get to start and match before a run is given up
MATCH_TIMEOUT_S = 120.0
DEFAULT_PROFILE = "default"
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


@dataclass(frozen=True)
class TransportSettings:
    sizes: tuple[tuple[int, int], ...] = ((640, 480), (1280, 720))
    rates_hz: tuple[float, ...] = (10.0, 30.0)
    subscribers: tuple[int, ...] = (1, 4)
    profiles: tuple[str, ...] = (DEFAULT_PROFILE,)
    seconds: float = 10.0
    receiver: str = "plain"

    def validate(self) -> None:
        if not self.seconds > 0 or not all(rate > 0 for rate in self.rates_hz):
            raise ValueError("--seconds and --rates must be positive")
        if not all(count >= 1 for count in self.subscribers):
            raise ValueError("--subscribers must be at least 1")
        if self.receiver not in ("plain", "mapper"):
            raise ValueError(f"--receiver is plain or mapper, not {self.receiver!r}")
        for profile in self.profiles:
            if profile != DEFAULT_PROFILE and not Path(profile).is_file():
                raise ValueError(f"profile {profile} is not a file")


# ------------------------------------------------------------------------------ the processes


def publish(width: int, height: int, rate_hz: float, seconds: float, subscribers: int, token: str) -> dict[str, Any]:
    """The camera: best-effort rgb8 frames (sensor-data QoS), then how many went out on a reliable topic."""
    import numpy as np
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import Image
    from std_msgs.msg import UInt32

    rclpy.init()
    node = rclpy.create_node("transport_bench_camera")
    images = node.create_publisher(Image, IMAGE_TOPIC, qos_profile_sensor_data)
    done = node.create_publisher(UInt32, DONE_TOPIC, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    image = Image(height=height, width=width, encoding="rgb8", step=width * 3)
    image.header.frame_id = token  # a listener counts this run's frames only
    pattern = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8).tobytes()
    deadline = time.monotonic() + MATCH_TIMEOUT_S
    while (images.get_subscription_count() < subscribers or done.get_subscription_count() < subscribers) and (
        time.monotonic() < deadline
    ):
        rclpy.spin_once(node, timeout_sec=0.1)
    time.sleep(1.0)  # the subscribers' side of the match
    period = 1.0 / rate_hz
    published = late = 0
    start = time.monotonic()
    try:
        while published < round(seconds * rate_hz):
            image.header.stamp = node.get_clock().now().to_msg()
            image.data = pattern
            images.publish(image)
            published += 1
            delay = start + published * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late += 1
        elapsed = time.monotonic() - start
        for _ in range(10):  # reliable, but a listener must have it before this process ends
            done.publish(UInt32(data=published))
            time.sleep(0.2)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return {"published": published, "late": late, "seconds": elapsed}


def listen(index: int, receiver: str, workdir: Path, token: str) -> dict[str, Any]:
    """One subscriber until the camera says it is done: frames received (and, as the mapper, its counters)."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import UInt32

    from dmc_mapping.ros.image_input import IMAGE_DEPTH

    rclpy.init()
    probe = rclpy.create_node(f"transport_bench_listener_{index}")
    stamps: set[tuple[int, int]] = set()
    published: list[int] = []
    probe.create_subscription(UInt32, DONE_TOPIC, lambda msg: published.append(msg.data),
                              QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))  # fmt: skip
    nodes = [probe]
    if receiver == "plain":
        from rclpy.qos import qos_profile_sensor_data

        best_effort = QoSProfile(depth=IMAGE_DEPTH, reliability=qos_profile_sensor_data.reliability)

        def received(msg: Image) -> None:
            if msg.header.frame_id == token:
                stamps.add((msg.header.stamp.sec, msg.header.stamp.nanosec))

        probe.create_subscription(Image, IMAGE_TOPIC, received, best_effort)
    else:
        from rclpy.parameter import Parameter

        from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode

        mapper = DmcMapperNode(f"transport_bench_mapper_{index}", parameter_overrides=[
            Parameter("map_path", value=str(workdir / f"map_{index}.db")),
            Parameter("strategy", value="distance"),
            Parameter("image_transport", value="raw"),
        ])  # fmt: skip
        nodes.append(mapper)
    executor = rclpy.executors.SingleThreadedExecutor()
    for node in nodes:
        executor.add_node(node)
    figures: dict[str, Any] = {}
    try:
        while not published:
            executor.spin_once(timeout_sec=0.1)
        end = time.monotonic() + DRAIN_S
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        if receiver == "plain":
            figures = {"received": len(stamps)}
        else:
            statistics = nodes[1]._stats  # type: ignore[attr-defined]
            figures = {"received": statistics.get("frames_in"), "lost_in_transport": statistics.get("lost_in_transport"),
                       "image_reliability": statistics.snapshot().get("image_reliability")}  # fmt: skip
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return {**figures, "published": published[0]}


# ------------------------------------------------------------------------------ the runs


def profile_environment(profile: str) -> dict[str, str]:
    """This process's environment with exactly ``profile`` as the Fast DDS profile (none for default)."""
    env = {key: value for key, value in os.environ.items() if key not in PROFILE_VARIABLES}
    if profile != DEFAULT_PROFILE:
        path = str(Path(profile).resolve())
        env.update(dict.fromkeys(PROFILE_VARIABLES, path))
    return env


def run_once(size: tuple[int, int], rate_hz: float, subscribers: int, profile: str, settings: TransportSettings,
             workdir: Path) -> dict[str, Any]:  # fmt: skip
    env = profile_environment(profile)
    command = [sys.executable, "-m", "dmc_mapping.benchmarks.transport", "--token", f"transport_bench_{uuid.uuid4().hex}"]
    listeners = [
        subprocess.Popen([*command, "--listen", str(index), "--receiver", settings.receiver, "--workdir", str(workdir)],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for index in range(subscribers)
    ]  # fmt: skip
    camera = subprocess.run(
        [*command, "--publish", f"{size[0]}x{size[1]}", "--rate", str(rate_hz), "--seconds", str(settings.seconds),
         "--expect", str(subscribers)], env=env, capture_output=True, text=True, timeout=MATCH_TIMEOUT_S * 2)  # fmt: skip
    received = []
    for listener in listeners:
        try:
            output, errors = listener.communicate(timeout=MATCH_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            listener.kill()
            output, errors = listener.communicate()
        received.append(_last_json(output, errors))
    published = _last_json(camera.stdout, camera.stderr)
    counts = [int(r.get("received", 0)) for r in received]
    total = int(published.get("published", 0))
    return {
        "size": f"{size[0]}x{size[1]}", "rate_hz": rate_hz, "subscribers": subscribers, "profile": Path(profile).name,
        "receiver": settings.receiver, "published": total, "late": published.get("late"), "received": counts,
        "share": (sum(counts) / (total * subscribers)) if total else float("nan"),
        "listeners": received,
    }  # fmt: skip


def _last_json(output: str, errors: str) -> dict[str, Any]:
    for line in reversed(output.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {"error": errors.strip().splitlines()[-1] if errors.strip() else "no output"}


def run_bench(settings: TransportSettings) -> list[dict[str, Any]]:
    settings.validate()
    combos = [(size, rate, count, profile) for profile in settings.profiles for size in settings.sizes
              for rate in settings.rates_hz for count in settings.subscribers]  # fmt: skip
    results = []
    with tempfile.TemporaryDirectory(prefix="dmc_transport_") as folder:
        for size, rate, count, profile in tqdm(combos, desc="transport runs", unit="run"):
            result = run_once(size, rate, count, profile, settings, Path(folder))
            results.append(result)
            tqdm.write(format_row(result))
    return results


def format_row(result: dict[str, Any]) -> str:
    return (f"{result['size']:>9} {result['rate_hz']:5.0f} Hz  {result['subscribers']} sub  {result['profile']:<26} "
            f"{result['receiver']:<6} published {result['published']:4d}  received {result['received']}  "
            f"{100.0 * result['share']:5.1f} %")  # fmt: skip


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(value) for value in text.split(",") if value)


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(value) for value in text.split(",") if value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="640x480,1280x720", help="frame sizes WxH, comma-separated")
    parser.add_argument("--rates", default="10,30", help="camera rates in Hz, comma-separated")
    parser.add_argument("--subscribers", default="1,4", help="subscriber processes per run, comma-separated")
    parser.add_argument("--profiles", default=DEFAULT_PROFILE,
                        help="Fast DDS profiles, comma-separated: 'default' (none) or XML files")
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds of camera per run")
    parser.add_argument("--receiver", choices=("plain", "mapper"), default="plain",
                        help="plain: a best-effort subscription; mapper: a dmc_mapper_node")
    parser.add_argument("--json", type=Path, help="write every run's figures here")


def run(args: argparse.Namespace) -> int:
    settings = TransportSettings(
        sizes=tuple(size_argument(size) for size in args.sizes.split(",")), rates_hz=_floats(args.rates),
        subscribers=_ints(args.subscribers), profiles=tuple(p for p in args.profiles.split(",") if p),
        seconds=args.seconds, receiver=args.receiver,
    )  # fmt: skip
    try:
        results = run_bench(settings)
    except ValueError as error:
        print(f"dmc-mapping bench transport: {error}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


def _child(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--publish", type=size_argument)
    parser.add_argument("--rate", type=float)
    parser.add_argument("--seconds", type=float)
    parser.add_argument("--expect", type=int)
    parser.add_argument("--listen", type=int)
    parser.add_argument("--receiver", default="plain")
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--token", required=True)
    args = parser.parse_args(argv)
    if args.publish is not None:
        result = publish(*args.publish, args.rate, args.seconds, args.expect, args.token)
    else:
        result = listen(args.listen, args.receiver, args.workdir, args.token)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(_child(sys.argv[1:]))
