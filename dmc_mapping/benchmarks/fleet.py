"""``dmc-mapping bench fleet``: N mappers writing one map on one PostgreSQL server, localizers following it live.

N ``dmc_mapper_node`` processes in the namespaces ``/robot1`` .. ``/robotN`` (strategy ``distance``,
every frame a keyframe: ``--rate`` keyframes per second each) are fed at real rate (wall-clock
stamps) with frames of a sample traversal and odometry of their own. ``localizer_node`` processes
in the same namespaces (``--localizers``, default one per robot) follow the map by the server's
notifications, as a fleet's robots do; they are given no camera frames, so what they do is follow.
Each reports on /diagnostics the follow latency of the keyframes it indexed (commit, the writer's
wall clock in the notification, to in its index, its own wall clock: one machine here) as p50/p95/max
over the run, and its index size. Mid-run one mapper is killed with SIGKILL and started again (a
new session), and the server is crashed (``pg_ctl stop -m immediate``) and restarted.

Reported: keyframes committed per second (all robots, and per robot), keyframes acknowledged
(``visual_map/decisions`` accepted with an id: published only after the commit) against stored
(the server's rows of each robot): acknowledged and not stored must be 0; each localizer's follow
latency p50/p95/max, reconnects and whether its index holds every stored keyframe at the end;
each mapper's store reconnects. The machine's own server binaries run the server unless ``--url``
names one (a server you run; it is not restarted then).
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
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_BAG = Path("bags/traversal_0")
STARTUP_TIMEOUT_S = 120.0
#: after the run: how long the localizers get to index the last keyframes (a bound on a hang)
CATCH_UP_TIMEOUT_S = 60.0
#: metres each robot's odometry moves per frame: past dist_max, so every frame is a keyframe
STEP_M = 0.5


@dataclass
class FleetSettings:
    robots: int = 4
    seconds: float = 60.0
    rate_hz: float = 10.0
    localizers: int | None = None  # localizer processes in /robot1../robotK (None: one per robot)
    width: int = 160
    height: int = 120
    frames_bag: Path = DEFAULT_BAG
    kill: bool = True  # SIGKILL one mapper mid-run and start it again
    server_restart: bool = True  # crash and restart the server mid-run (own server only)
    url: str | None = None

    @property
    def localizer_count(self) -> int:
        return self.robots if self.localizers is None else self.localizers

    def validate(self) -> None:
        if self.robots < 1 or not self.seconds > 0 or not self.rate_hz > 0:
            raise ValueError("--robots must be at least 1, --seconds and --rate positive")
        if not 0 <= self.localizer_count <= self.robots:
            raise ValueError("--localizers must be between 0 and --robots (one per robot's namespace)")
        if self.width < 8 or self.height < 8:
            raise ValueError("--size must be at least 8x8")


@dataclass
class Acknowledged:
    """Accepted decisions with their keyframe id, per robot, as the bench's subscriber heard them."""

    ids: dict[str, set[int]] = field(default_factory=lambda: defaultdict(set))
    decisions: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    reconnects: dict[str, int] = field(default_factory=lambda: defaultdict(int))  # the mappers' store_reconnects
    localizers: dict[str, dict[str, str]] = field(default_factory=dict)  # each localizer's latest /diagnostics
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_diagnostics(self, msg: Any) -> None:
        """A mapper's /diagnostics: its store reconnects (a restarted mapper counts from 0 again); a
        localizer's: its latest values (index size, follow latency, reconnects)."""
        for status in msg.status:
            robot = status.name.rsplit("/", 1)[0]
            values = {kv.key: kv.value for kv in status.values}
            with self.lock:
                if status.name.endswith("dmc_mapper_node") and "store_reconnects" in values:
                    self.reconnects[robot] = max(self.reconnects[robot], int(values["store_reconnects"]))
                elif status.name.endswith("localizer_node"):
                    self.localizers[robot] = values

    def localizer(self, robot: str) -> dict[str, str]:
        with self.lock:
            return dict(self.localizers.get(robot, {}))

    def on_decision(self, robot: str, msg: Any) -> None:
        values = {kv.key: kv.value for status in msg.status for kv in status.values}
        with self.lock:
            self.decisions[robot] += 1
            if values.get("accepted") == "true" and values.get("keyframe_id"):
                self.ids[robot].add(int(values["keyframe_id"]))


def sample_frames(settings: FleetSettings, count: int = 30) -> list[bytes]:
    """Frames of the sample traversal, resized, as rgb8 rows (a synthetic pattern without the bag)."""
    import cv2

    frames: list[bytes] = []
    if settings.frames_bag.exists():
        from dmc_mapping.datasets.bag_io import iter_images

        for _, rgb in iter_images(settings.frames_bag):
            frames.append(cv2.resize(rgb, (settings.width, settings.height)).tobytes())
            if len(frames) == count:
                break
    rng = np.random.default_rng(0)
    while len(frames) < count:
        frames.append(rng.integers(0, 256, (settings.height, settings.width, 3), dtype=np.uint8).tobytes())
    return frames


def mapper_command(robot: str, url: str) -> list[str]:
    parameters = {
        "map_path": url, "strategy": "distance", "distance_interval": STEP_M / 2, "dist_max": 0.0,
        "map_frame_policy": "odometry",
        "image_format": "zstd", "map_busy_timeout_s": 30.0, "map_queue_size": 1000, "max_jump_m": 100.0,
    }  # fmt: skip
    arguments = [f"{key}:={value}" for key, value in parameters.items()]
    return [sys.executable, "-m", "dmc_mapping.nodes.dmc_mapper_node", "--ros-args", "-r", f"__ns:={robot}",
            *[part for argument in arguments for part in ("-p", argument)]]  # fmt: skip


def start(command: list[str], log: Path) -> subprocess.Popen:
    output = log.open("a")
    try:
        return subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        output.close()


def stop(process: subprocess.Popen, sig: int = signal.SIGINT) -> None:
    if process.poll() is None:
        os.killpg(process.pid, sig)
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def localizer_command(robot: str, url: str) -> list[str]:
    """A localizer following the server map in the robot's namespace; its camera topic has no publisher."""
    parameters = {"map_path": url, "map_source": "file", "publish_tf": False, "image_topic": "follow_only/image_raw"}
    arguments = [f"{key}:={value}" for key, value in parameters.items()]
    return [sys.executable, "-m", "dmc_mapping.nodes.localizer_node", "--ros-args", "-r", f"__ns:={robot}",
            *[part for argument in arguments for part in ("-p", argument)]]  # fmt: skip


def wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


# --- the run -------------------------------------------------------------------------------------


def drive(settings: FleetSettings, url: str, workdir: Path, server: Any) -> dict[str, Any]:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from dmc_mapping.core.visual_map import open_map
    from dmc_mapping.ros.qos import DECISIONS_QOS

    robots = [f"/robot{k + 1}" for k in range(settings.robots)]
    frames = sample_frames(settings)
    open_map(url, "append").close()  # the localizers load the map (empty) before its first keyframe
    localizers = {robot: start(localizer_command(robot, url), workdir / f"{robot[1:]}_localizer.log")
                  for robot in robots[: settings.localizer_count]}  # fmt: skip
    mappers: dict[str, subprocess.Popen] = {}
    acknowledged = Acknowledged()
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("fleet_bench", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    images = {r: node.create_publisher(Image, f"{r}/camera/image_raw", reliable) for r in robots}
    odometry = {r: node.create_publisher(Odometry, f"{r}/odom", reliable) for r in robots}
    for robot in robots:
        node.create_subscription(DiagnosticArray, f"{robot}/visual_map/decisions",
                                 lambda msg, robot=robot: acknowledged.on_decision(robot, msg), DECISIONS_QOS)  # fmt: skip
    node.create_subscription(DiagnosticArray, "/diagnostics", acknowledged.on_diagnostics, 100)
    events: list[str] = []
    try:
        if not wait_until(lambda: all("map" in acknowledged.localizer(r) for r in localizers), STARTUP_TIMEOUT_S):
            raise RuntimeError("the localizers did not load the map in time (see their logs)")
        mappers.update({robot: start(mapper_command(robot, url), workdir / f"{robot[1:]}.log") for robot in robots})
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while any(p.get_subscription_count() == 0 for p in images.values()) and time.monotonic() < deadline:
            time.sleep(0.1)
        if any(p.get_subscription_count() == 0 for p in images.values()):
            raise RuntimeError("the mappers did not subscribe in time (see their logs)")
        time.sleep(1.0)
        message = Image(height=settings.height, width=settings.width, encoding="rgb8", step=settings.width * 3)
        message.header.frame_id = "camera"
        odom = Odometry()
        odom.header.frame_id = "odom"
        odom.pose.pose.orientation.w = 1.0
        period, published = 1.0 / settings.rate_hz, 0
        kill_at = settings.seconds * 0.4 if settings.kill else None
        crash_at = settings.seconds * 0.7 if settings.server_restart and server is not None else None
        begin = time.monotonic()
        while (elapsed := time.monotonic() - begin) < settings.seconds:
            stamp = node.get_clock().now().to_msg()
            for k, robot in enumerate(robots):
                odom.header.stamp = message.header.stamp = stamp
                odom.pose.pose.position.x = STEP_M * published
                odom.pose.pose.position.y = 10.0 * k
                odometry[robot].publish(odom)
                message.data = frames[(published + 7 * k) % len(frames)]
                images[robot].publish(message)
            published += 1
            if kill_at is not None and elapsed >= kill_at:
                kill_at = None
                stop(mappers[robots[0]], signal.SIGKILL)
                events.append(f"{elapsed:.1f} s: SIGKILL {robots[0]}'s mapper, started again")
                mappers[robots[0]] = start(mapper_command(robots[0], url), workdir / f"{robots[0][1:]}.log")
            if crash_at is not None and elapsed >= crash_at:
                crash_at = None
                crash = time.monotonic()
                server.restart("immediate")
                events.append(f"{elapsed:.1f} s: server crashed and restarted ({time.monotonic() - crash:.1f} s)")
            delay = begin + published * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        run_seconds = time.monotonic() - begin
        time.sleep(3.0)  # the last decisions
        for process in mappers.values():
            stop(process)
        with open_map(url) as store:
            total = len(store)
        def caught_up() -> bool:
            return all(int(acknowledged.localizer(r).get("map_keyframes", 0)) >= total for r in localizers)

        if not wait_until(caught_up, CATCH_UP_TIMEOUT_S):
            events.append(f"after the run: not every localizer indexed the {total} stored keyframes")
        time.sleep(2.0)  # one more /diagnostics of each, with the figures of the last keyframes
        followed = {robot: acknowledged.localizer(robot) for robot in localizers}
    finally:
        for process in [*mappers.values(), *localizers.values()]:
            stop(process)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return figures(settings, url, robots, acknowledged, followed, run_seconds, published, events)


def localizer_figures(values: dict[str, str], stored: int) -> dict[str, Any]:
    """What a localizer's last /diagnostics said about following the map."""

    def number(key: str) -> float | None:
        return float(values[key]) if key in values else None

    return {"indexed": int(values.get("map_keyframes", 0)), "indexed_all": int(values.get("map_keyframes", 0)) >= stored,
            "follow_latency_ms_p50": number("map_follow_latency_ms_p50"),
            "follow_latency_ms_p95": number("map_follow_latency_ms_p95"),
            "follow_latency_ms_max": number("map_follow_latency_ms_max"),
            "latency_keyframes": int(values.get("map_follow_latency_keyframes", 0)),
            "store_reconnects": int(values.get("store_reconnects", 0))}  # fmt: skip


def figures(settings: FleetSettings, url: str, robots: list[str], acknowledged: Acknowledged,
            followed: dict[str, dict[str, str]], seconds: float, published: int,
            events: list[str]) -> dict[str, Any]:  # fmt: skip
    from dmc_mapping.core.visual_map import open_map

    with open_map(url) as store:
        stored: dict[str, set[int]] = defaultdict(set)
        for kf in store.iter_keyframes(with_images=False):
            stored[kf.robot].add(int(kf.id))
    total = sum(len(s) for s in stored.values())
    localizers = {robot: localizer_figures(values, total) for robot, values in followed.items()}

    def worst(key: str) -> float | None:
        found = [f[key] for f in localizers.values() if f[key] is not None]
        return max(found) if found else None

    per_robot = {}
    for robot in robots:
        acked, kept = acknowledged.ids[robot], stored[robot]
        per_robot[robot] = {"acknowledged": len(acked), "stored": len(kept), "lost": len(acked - kept),
                            "stored_not_acknowledged": len(kept - acked), "decisions": acknowledged.decisions[robot],
                            "keyframes_per_s": len(kept) / seconds,
                            "store_reconnects": acknowledged.reconnects[robot]}  # fmt: skip
    return {
        "settings": {**asdict(settings), "frames_bag": str(settings.frames_bag), "url": url},
        "seconds": seconds,
        "frames_published_per_robot": published,
        "keyframes_committed_per_s": sum(len(s) for s in stored.values()) / seconds,
        "acknowledged": sum(r["acknowledged"] for r in per_robot.values()),
        "stored": sum(r["stored"] for r in per_robot.values()),
        "lost": sum(r["lost"] for r in per_robot.values()),
        "stored_not_acknowledged": sum(r["stored_not_acknowledged"] for r in per_robot.values()),
        "follow_latency_ms_p50_worst": worst("follow_latency_ms_p50"),
        "follow_latency_ms_p95_worst": worst("follow_latency_ms_p95"),
        "follow_latency_ms_max": worst("follow_latency_ms_max"),
        "localizers_indexed_all": all(f["indexed_all"] for f in localizers.values()),
        "localizers": localizers,
        "robots": per_robot,
        "events": events,
    }


def print_figures(result: dict[str, Any]) -> None:
    s = result["settings"]
    print(f"fleet: {s['robots']} mappers at {s['rate_hz']:g} keyframes/s each for {result['seconds']:.0f} s, "
          f"{len(result['localizers'])} localizers following, frames {s['width']}x{s['height']}")  # fmt: skip
    for event in result["events"]:
        print(f"  {event}")
    print(f"keyframes committed per second: {result['keyframes_committed_per_s']:.1f}")
    print(f"acknowledged {result['acknowledged']}, stored {result['stored']}, acknowledged but lost "
          f"{result['lost']}, stored but not acknowledged {result['stored_not_acknowledged']}")  # fmt: skip
    for robot, r in result["robots"].items():
        print(f"  {robot}: acknowledged {r['acknowledged']}, stored {r['stored']}, lost {r['lost']}, "
              f"{r['keyframes_per_s']:.1f} keyframes/s, {r['decisions']} decisions, "
              f"{r['store_reconnects']} store reconnects")  # fmt: skip
    stored = result["stored"]
    for robot, f in result["localizers"].items():
        latency = ("no latency measured" if f["follow_latency_ms_p50"] is None else
                   f"follow latency p50 {f['follow_latency_ms_p50']:.0f} ms, p95 {f['follow_latency_ms_p95']:.0f} ms, "
                   f"max {f['follow_latency_ms_max']:.0f} ms over {f['latency_keyframes']} keyframes")  # fmt: skip
        print(f"  {robot}/localizer_node: {f['indexed']} of {stored} stored keyframes in its index; {latency}; "
              f"{f['store_reconnects']} store reconnects")  # fmt: skip
    if result["follow_latency_ms_p95_worst"] is not None:
        print(f"follow latency (committed by a mapper -> in a localizer's index), the slowest localizer's: "
              f"p50 {result['follow_latency_ms_p50_worst']:.0f} ms, p95 {result['follow_latency_ms_p95_worst']:.0f} ms, "
              f"max {result['follow_latency_ms_max']:.0f} ms")  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = FleetSettings()
    parser.add_argument("--robots", type=int, default=d.robots, help="mapper processes (default %(default)s)")
    parser.add_argument("--seconds", type=float, default=d.seconds, help="length of the run (default %(default)s)")
    parser.add_argument("--rate", type=float, default=d.rate_hz, help="frames = keyframes per second per robot")
    parser.add_argument("--localizers", type=int, default=None,
                        help="localizer processes following the map, in /robot1../robotK (default: one per robot)")
    parser.add_argument("--size", default=f"{d.width}x{d.height}", help="frame size WxH (default %(default)s)")
    parser.add_argument("--bag", type=Path, default=d.frames_bag, help="sample traversal the frames come from")
    parser.add_argument("--url", help="postgresql://...?map=NAME of a server you run (default: a throwaway one)")
    parser.add_argument("--no-kill", action="store_true", help="no SIGKILL of a mapper mid-run")
    parser.add_argument("--no-server-restart", action="store_true", help="no server crash mid-run")
    parser.add_argument("--json", type=Path, help="write the figures here")


def run(args: argparse.Namespace) -> int:
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
        settings = FleetSettings(robots=args.robots, seconds=args.seconds, rate_hz=args.rate, localizers=args.localizers,
                                 width=width, height=height, frames_bag=args.bag, kill=not args.no_kill,
                                 server_restart=not args.no_server_restart, url=args.url)  # fmt: skip
        settings.validate()
    except ValueError as error:
        print(f"dmc-mapping bench fleet: {error}", file=sys.stderr)
        return 2
    from dmc_mapping.benchmarks.postgres_server import PostgresServer, ServerError

    with tempfile.TemporaryDirectory(prefix="dmc_fleet_") as folder:
        try:
            if settings.url:
                result = drive(settings, settings.url, Path(folder), None)
            else:
                with PostgresServer() as server:
                    result = drive(settings, server.url("fleet_bench"), Path(folder), server)
        except (ServerError, RuntimeError) as error:
            print(f"dmc-mapping bench fleet: {error}", file=sys.stderr)
            for log in sorted(Path(folder).glob("*.log")):
                print(f"--- {log.name}\n{log.read_text()[-2000:]}", file=sys.stderr)
            return 1
    print_figures(result)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    return 0 if result["lost"] == 0 and result["localizers_indexed_all"] else 1


def main() -> int:
    parser = argparse.ArgumentParser(prog="dmc-mapping bench fleet")
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
