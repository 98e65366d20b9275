"""``dmc-mapping evaluate live-localization MAP_BAG QUERY_BAG``: the localizer's figures measured
through the real nodes, as a robot runs them.

The library call (``evaluate localization``) measures the search; a robot gets what the node
publishes, after DDS, a latest-only queue, a map that grows while it drives and odometry that
arrives when it arrives. So this command runs the real ``dmc_mapper_node`` and ``localizer_node``
in processes of their own (as the launch file does) and replays both traversals at their real rate
(not in lock-step):

1. *growing map* (unless ``--no-growing``): the mapper builds the map from MAP_BAG while the
   localizer, started on the same map file (``map_source: auto`` finds it), localizes QUERY_BAG,
   replayed at the same time: every query is near the end of a map that is still growing, where
   no pose may be confident unless the map already covers its place;
2. *full map*: a new localizer process localizes QUERY_BAG again against the finished map.

QUERY_BAG's odometry is what a robot's wheel odometry would give: moved into an ``odom`` frame that
starts at the robot's first pose, resampled at ``--odom-rate`` (30 Hz) at stamps that never equal
an image's, and degraded on request (``--odom-scale``, ``--odom-noise``, ``--odom-drift``,
``--odom-drop``; ``evaluation.odometry_errors``). The truth is the bag's own odometry (the
traversals share one ENU frame with the map).

Reported per phase: R@1 (the matched keyframe within ``--tolerance-m`` of the truth at the image
stamp), the position error of the published pose against the truth at the pose's stamp (median,
p95) against the σ of its covariance's axes, the calibration of that covariance (the share of poses
whose x-y error lies within the 1, 2 and 3 σ ellipse; a 2-D Gaussian gives 39.3 / 86.5 / 98.9 %),
each for the confident poses and for all, with a plot of the errors' Mahalanobis distances against
chi-square(2) (``--plot``), the share of poses carried by odometry
to a sample at or past the image, the latency from publishing an image to receiving its match
(p50, p95), confident poses from a map that did not yet cover their place, and the nodes' counters.
Block-bootstrap 95 % intervals (``evaluation.metrics``) say how far each share would move on
another drive.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.rigid_transform import RigidTransform
from dmc_mapping.core.trajectory import PoseSample, Trajectory, stamp_to_ns
from dmc_mapping.core.visual_map import VisualMap
from dmc_mapping.datasets.bag_io import (
    BagError,
    bag_trajectory,
    odometry_message,
    open_reader,
    summarize,
    typestore,
)
from dmc_mapping.evaluation.metrics import block_bootstrap_mean, default_block_length
from dmc_mapping.evaluation.odometry_errors import (
    OdometryErrors,
    add_odometry_arguments,
    degrade_poses,
    odometry_errors_from_args,
)

DEFAULT_TOLERANCE_M = 10.0
#: the k-sigma ellipses the calibration is reported for, and the share a 2-D Gaussian puts in each
SIGMAS = (1, 2, 3)
GAUSSIAN_2D = {k: 1.0 - math.exp(-0.5 * k * k) for k in SIGMAS}
ODOM_TYPE = "nav_msgs/msg/Odometry"
#: the mapper's inputs, beside the localizer's camera and odometry in the same namespace
MAP_CAMERA_TOPIC = "map_camera/image_raw"
MAP_ODOM_TOPIC = "map_odom"


class LiveEvaluationError(RuntimeError):
    """The evaluation cannot run (bags, nodes that do not come up); the message says why."""


@dataclass(frozen=True)
class LiveSettings:
    tolerance_m: float = DEFAULT_TOLERANCE_M
    odom_rate_hz: float = 30.0
    #: odometry stamps sit this far after a 1/odom_rate grid anchored at the first image
    odom_phase_s: float = 0.007
    odometry: OdometryErrors = field(default_factory=OdometryErrors)
    growing: bool = True
    rate: float = 1.0
    #: the map: the mapper's distance strategy (the networks' branches need their nodes)
    mapper_params: tuple[tuple[str, str], ...] = (("strategy", "distance"),)
    localizer_params: tuple[tuple[str, str], ...] = ()
    start_timeout_s: float = 120.0
    #: after the last query image, seconds to wait for the last answers (and a /diagnostics period)
    settle_s: float = 4.0
    block_length: int | None = None  # None: default_block_length of the number of poses

    def validate(self) -> None:
        if not (math.isfinite(self.tolerance_m) and self.tolerance_m > 0):
            raise ValueError(f"tolerance {self.tolerance_m} m must be a positive distance")
        if not (math.isfinite(self.odom_rate_hz) and self.odom_rate_hz > 0):
            raise ValueError(f"odometry rate {self.odom_rate_hz} Hz must be > 0")
        if not self.rate > 0:
            raise ValueError(f"replay rate {self.rate} must be > 0 (the evaluation replays in real time)")
        if self.block_length is not None and self.block_length < 1:
            raise ValueError(f"block length {self.block_length} must be >= 1")
        self.odometry.validate()


# ----------------------------------------------------------------------------- the query's odometry


def robot_odometry(truth: Trajectory, image_stamps: Sequence[int], settings: LiveSettings) -> list[PoseSample]:
    """What the robot's odometry would publish during the query: the truth resampled at the
    odometry rate (from the first image to 0.5 s past the last), in an ``odom`` frame that starts at
    the first pose, with the settings' errors."""
    first = truth.pose_at(image_stamps[0])
    if first is None:
        raise LiveEvaluationError("the query bag has no odometry at its first image")
    start = RigidTransform(first.position, first.orientation).inverse()
    period = int(1e9 / settings.odom_rate_hz)
    stamps = range(image_stamps[0] + int(settings.odom_phase_s * 1e9), image_stamps[-1] + 500_000_000, period)
    samples = []
    for stamp in stamps:
        pose = truth.pose_at(stamp)
        if pose is not None:
            local = start.compose(RigidTransform(pose.position, pose.orientation))
            samples.append(PoseSample(stamp, local.translation, local.rotation))
    return degrade_poses(samples, settings.odometry)


def write_query_bag(source: Path, target: Path, odometry: Sequence[PoseSample]) -> None:
    """A copy of ``source`` whose odometry is ``odometry`` (frame odom -> base_link); every other
    message is copied byte for byte, the whole in time order."""
    from rosbags.rosbag2 import Writer

    summary = summarize(source)
    reader = open_reader(source)
    entries: list[tuple[int, str, str, bytes]] = []
    try:
        connections = [c for c in reader.connections if c.topic != summary.odom_topic]
        for connection, timestamp, raw in reader.messages(connections=connections):
            entries.append((int(timestamp), connection.topic, connection.msgtype, bytes(raw)))
    finally:
        reader.close()
    store = typestore()
    for sample in odometry:
        message = odometry_message(sample.stamp_ns, sample.position, sample.orientation, frame_id="odom")
        entries.append((sample.stamp_ns, summary.odom_topic, ODOM_TYPE, bytes(store.serialize_cdr(message, ODOM_TYPE))))
    entries.sort(key=lambda entry: entry[0])
    writer = Writer(target, version=9)
    writer.open()
    added: dict[str, Any] = {}
    try:
        for timestamp, topic, msgtype, raw in entries:
            if topic not in added:
                added[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(added[topic], timestamp, raw)
    finally:
        writer.close()


# ----------------------------------------------------------------------------- node processes


class NodeProcess:
    """One node in a process of its own, as ``ros2 run`` starts it; its log goes to a file."""

    def __init__(self, module: str, namespace: str, parameters: Sequence[tuple[str, str]], log: Path) -> None:
        arguments = [sys.executable, "-m", module, "--ros-args", "-r", f"__ns:={namespace}"]
        for key, value in parameters:
            arguments += ["-p", f"{key}:={value}"]
        self.log = log
        self._handle = log.open("w")
        self.process = subprocess.Popen(arguments, stdout=self._handle, stderr=subprocess.STDOUT, env=dict(os.environ))

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout_s: float = 60.0) -> int:
        """Ctrl-C, as a user stops it; killed if it does not exit within ``timeout_s``. Again: its code."""
        if self._handle.closed:
            return int(self.process.returncode)
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        try:
            code = self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        self._handle.close()
        return code

    def tail(self, lines: int = 20) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])


# ----------------------------------------------------------------------------- what the node published


@dataclass
class PhaseRecord:
    """What one phase published, with arrival times (monotonic seconds, this process)."""

    published: dict[int, float] = field(default_factory=dict)  # query image stamp -> publication time
    matches: dict[int, tuple[float, str, dict[str, str]]] = field(default_factory=dict)  # image stamp -> (arrival, ...)
    poses: list[Any] = field(default_factory=list)
    diagnostics: dict[str, str] = field(default_factory=dict)  # the localizer's last /diagnostics values
    keyframes: list[float] = field(default_factory=list)  # arrival of each keyframe the mapper announced


class Observer:
    """The evaluation's own subscriptions: the localizer's pose, match and /diagnostics, per phase."""

    def __init__(self, node: Any, namespace: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped

        from dmc_mapping.ros.qos import DIAGNOSTICS_QOS, RESULT_QOS, latched_qos

        self.lock = threading.Lock()
        self.record = PhaseRecord()
        self._localizer = f"{namespace}/localizer_node"
        node.create_subscription(PoseWithCovarianceStamped, f"{namespace}/localizer/pose", self._on_pose, RESULT_QOS)
        node.create_subscription(DiagnosticArray, f"{namespace}/localizer/match", self._on_match, RESULT_QOS)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, DIAGNOSTICS_QOS)
        node.create_subscription(DiagnosticArray, f"{namespace}/visual_map/keyframe_info", self._on_keyframe,
                                 latched_qos(1000))  # fmt: skip

    def start_phase(self) -> PhaseRecord:
        with self.lock:
            self.record = PhaseRecord()
            return self.record

    def _on_pose(self, msg: Any) -> None:
        with self.lock:
            self.record.poses.append(msg)

    def _on_match(self, msg: Any) -> None:
        from dmc_mapping.ros.diagnostics import result_values

        arrived = time.monotonic()
        message, values = result_values(msg)
        with self.lock:
            self.record.matches[stamp_to_ns(msg.header.stamp)] = (arrived, message, values)

    def _on_keyframe(self, msg: Any) -> None:
        with self.lock:
            self.record.keyframes.append(time.monotonic())

    def _on_diagnostics(self, msg: Any) -> None:
        for status in msg.status:
            if status.name == self._localizer:
                with self.lock:
                    self.record.diagnostics = {kv.key: kv.value for kv in status.values}

    def published(self, stamp_ns: int) -> None:
        with self.lock:
            self.record.published[stamp_ns] = time.monotonic()

    def answered(self) -> int:
        with self.lock:
            return len(self.record.matches)


# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class MapKeyframes:
    ids: np.ndarray  # in id order: the order the localizer indexes them
    positions: np.ndarray  # [N, 3]

    @classmethod
    def read(cls, path: Path) -> MapKeyframes:
        with VisualMap.open(path, "read") as store:
            keyframes = list(store.iter_keyframes(with_images=False))
        return cls(np.array([kf.id for kf in keyframes], dtype=np.int64),
                   np.array([kf.position for kf in keyframes], dtype=np.float64).reshape(-1, 3))  # fmt: skip


def _share(flags: Sequence[bool], block: int) -> dict[str, object]:
    values = np.asarray(flags, dtype=np.float64)
    if values.size == 0:
        return {"share": None, "ci": None}
    low, high = block_bootstrap_mean(values, block)
    return {"share": float(values.mean()), "ci": [low, high]}


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def score_phase(record: PhaseRecord, truth: Trajectory, keyframes: MapKeyframes, settings: LiveSettings,
                growing: bool) -> dict[str, object]:  # fmt: skip
    """The figures of one phase (see the module docstring)."""
    poses: dict[int, list[Any]] = {}
    for pose in record.poses:
        poses.setdefault(stamp_to_ns(pose.header.stamp), []).append(pose)
    id_row = {int(kid): row for row, kid in enumerate(keyframes.ids)}
    rows: list[dict[str, object]] = []
    for stamp in sorted(record.matches):
        arrived, message, values = record.matches[stamp]
        true_then = truth.pose_at(stamp)
        waiting = poses.get(int(values.get("pose_stamp_ns", -1)), [])
        pose = waiting.pop(0) if waiting else None
        true_now = truth.pose_at(stamp_to_ns(pose.header.stamp)) if pose is not None else None
        if true_then is None or pose is None or true_now is None:
            continue
        keyframe = id_row.get(int(values["keyframe_id"]))
        here = np.asarray(true_then.position)
        offset = float(np.linalg.norm(keyframes.positions[keyframe] - here)) if keyframe is not None else math.inf
        correct = offset <= settings.tolerance_m
        indexed = keyframes.positions[: int(values.get("map_keyframes", len(keyframes.ids)))]
        covered = bool(indexed.size) and float(np.min(np.linalg.norm(indexed - here, axis=1))) <= settings.tolerance_m
        p = pose.pose.pose.position
        error = np.array([p.x - true_now.position[0], p.y - true_now.position[1]])
        ellipse = error_ellipse(error, pose.pose.covariance)
        published = record.published.get(stamp)
        rows.append({
            "stamp": stamp, "confident": message == "confident", "correct": correct, "covered": covered,
            "error_m": float(np.linalg.norm(error)), **ellipse, "carried": values.get("carried") == "true",
            "not_carried": values.get("not_carried", ""),
            "latency_s": arrived - published if published is not None else None,
            "reason": values.get("reason", ""), "map_keyframes": int(values.get("map_keyframes", 0)),
            **{key: float(value) for key, value in values.items() if key.startswith("stddev_")},
        })  # fmt: skip
    block = settings.block_length or default_block_length(len(rows))
    confident = [r for r in rows if r["confident"]]
    latencies = [float(r["latency_s"]) for r in rows if r["latency_s"] is not None]
    summary: dict[str, object] = {
        "images_published": len(record.published),
        "matches": len(record.matches),
        "scored": len(rows),
        "block_length": block,
        "recall_at_1": _share([bool(r["correct"]) for r in rows], block),
        "confident_share": _share([bool(r["confident"]) for r in rows], block),
        "recall_at_1_confident": _share([bool(r["correct"]) for r in confident], block),
        **error_figures(rows, ""),
        **error_figures(confident, "_confident"),
        "calibration": calibration(rows, block),
        "calibration_confident": calibration(confident, block),
        "gaussian_2d": {f"{k}sigma": GAUSSIAN_2D[k] for k in SIGMAS},
        "carried": _share([bool(r["carried"]) for r in rows], block),
        "not_carried_reasons": _counts(str(r["not_carried"]) for r in rows if not r["carried"]),
        "latency_s_p50": _percentile(latencies, 50),
        "latency_s_p95": _percentile(latencies, 95),
        "counters": {key: record.diagnostics[key] for key in sorted(record.diagnostics)},
        "poses": rows,
    }
    if growing:
        summary["confident_not_covered"] = sum(1 for r in confident if not r["covered"])
        summary["not_covered"] = sum(1 for r in rows if not r["covered"])
        delays = index_delays(record)
        summary["keyframe_to_index_s_p50"] = _percentile(delays, 50)
        summary["keyframe_to_index_s_max"] = max(delays) if delays else None
    return summary


def error_ellipse(error: np.ndarray, covariance: Sequence[float]) -> dict[str, float]:
    """A pose's x-y ``error`` against its published covariance (row-major 6x6): the standard
    deviations along the ellipse's axes (``sigma_m`` the major one: along the route for a confident
    pose), the error's components along them, and its Mahalanobis distance (the ellipse it lies on,
    in σ); a covariance that is not positive definite gives an infinite distance."""
    sigma = np.array([[covariance[0], covariance[1]], [covariance[6], covariance[7]]], dtype=np.float64)
    variances, axes = np.linalg.eigh(0.5 * (sigma + sigma.T))  # ascending: minor, major
    components = axes.T @ error  # [minor, major]
    if not (np.all(np.isfinite(variances)) and variances[0] > 0.0):
        return {"sigma_m": math.nan, "sigma_minor_m": math.nan, "error_major_m": float(components[1]),
                "error_minor_m": float(components[0]), "mahalanobis": math.inf}  # fmt: skip
    return {"sigma_m": float(math.sqrt(variances[1])), "sigma_minor_m": float(math.sqrt(variances[0])),
            "error_major_m": float(components[1]), "error_minor_m": float(components[0]),
            "mahalanobis": float(math.sqrt(float(np.sum(components**2 / variances))))}  # fmt: skip


def error_figures(rows: Sequence[dict[str, object]], suffix: str) -> dict[str, float | None]:
    """Error median and p95 against the σ medians (major and minor axis) of these poses, as
    ``error_m_median<suffix>``, ...: a calibrated 2-D Gaussian has its median error at 1.18 σ, a
    1-D one (an ellipse much longer than wide) at 0.67 σ of its major axis."""
    errors = [float(r["error_m"]) for r in rows]
    return {f"error_m_median{suffix}": _percentile(errors, 50), f"error_m_p95{suffix}": _percentile(errors, 95),
            f"sigma_m_median{suffix}": _percentile([float(r["sigma_m"]) for r in rows], 50),
            f"sigma_minor_m_median{suffix}": _percentile([float(r["sigma_minor_m"]) for r in rows], 50)}  # fmt: skip


def calibration(rows: Sequence[dict[str, object]], block: int) -> dict[str, object]:
    """The share of these poses within the 1, 2, 3 σ ellipse (block-bootstrap intervals), and how many."""
    shares: dict[str, object] = {f"{k}sigma": _share([float(r["mahalanobis"]) <= k for r in rows], block) for k in SIGMAS}
    return {**shares, "poses": len(rows)}


def index_delays(record: PhaseRecord) -> list[float]:
    """Per keyframe the mapper announced: seconds until the first match that searched an index
    holding it (``map_keyframes`` at least its rank), an upper bound on the follow's delay (it
    includes the wait for the next camera frame and the match's latency)."""
    matches = sorted((arrived, int(values.get("map_keyframes", 0))) for arrived, _, values in record.matches.values())
    delays = []
    for rank, announced in enumerate(sorted(record.keyframes), start=1):
        first = next((arrived for arrived, size in matches if size >= rank and arrived >= announced), None)
        if first is not None:
            delays.append(first - announced)
    return delays


def _counts(items: Iterator[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for item in items:
        counts[item] = counts.get(item, 0) + 1
    return counts


# ----------------------------------------------------------------------------- the run


class LiveEvaluation:
    """Runs the phases (see the module docstring) in ``work_dir``."""

    def __init__(self, map_bag: Path, query_bag: Path, settings: LiveSettings, work_dir: Path,
                 progress: bool = True) -> None:  # fmt: skip
        settings.validate()
        self.map_bag, self.query_bag, self.settings, self.work_dir = map_bag, query_bag, settings, work_dir
        self.progress = progress
        self.namespace = f"/live_eval_{os.getpid()}"
        self.map_path = work_dir / "map.db"
        self._processes: list[NodeProcess] = []
        try:
            self.map_summary = summarize(map_bag)
            query_summary = summarize(query_bag)
            self.truth = bag_trajectory(query_bag)
            from dmc_mapping.datasets.bag_io import iter_messages

            self.query_stamps = [stamp_to_ns(msg.header.stamp)
                                 for _, _, msg in iter_messages(query_bag, (query_summary.image_topic,))]  # fmt: skip
        except BagError as exc:
            raise LiveEvaluationError(str(exc)) from exc
        if len(self.query_stamps) < 2:
            raise LiveEvaluationError(f"{query_bag} has fewer than two images")
        self.replayed_query = work_dir / "query_robot_odometry"
        write_query_bag(query_bag, self.replayed_query, robot_odometry(self.truth, self.query_stamps, settings))

    def _say(self, text: str) -> None:
        if self.progress:
            print(text, file=sys.stderr, flush=True)

    def run(self) -> dict[str, object]:
        from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions
        from dmc_mapping.ros.harness import RosHarness

        settings = self.settings
        image_topic = self.map_summary.image_topic or ""
        suffix = "/compressed" if image_topic.endswith("/compressed") else ""
        map_remaps = {image_topic: f"{self.namespace}/{MAP_CAMERA_TOPIC}{suffix}",
                      self.map_summary.odom_topic: f"{self.namespace}/{MAP_ODOM_TOPIC}"}  # fmt: skip
        map_remaps.update({t: f"{self.namespace}/map_bag{t}" for t in self.map_summary.topics if t not in map_remaps})
        mapper_params = (("map_path", str(self.map_path)), ("image_topic", MAP_CAMERA_TOPIC),
                         ("odom_topic", MAP_ODOM_TOPIC), *settings.mapper_params)  # fmt: skip
        localizer_params = (("map_path", str(self.map_path)), *settings.localizer_params)
        results: dict[str, object] = {}
        with RosHarness("live_localization_eval") as harness:
            observer = Observer(harness.node, self.namespace)
            map_replay = BagReplayer(self.map_bag, ReplayOptions(rate=settings.rate, remaps=map_remaps,
                                                                 publish_clock=False, wait_for_subscribers_s=0.0),
                                     node=harness.node)  # fmt: skip
            stamps = self.query_stamps

            def on_query_image(done: int, _total: int) -> None:  # counts go on across the replayer's runs
                observer.published(stamps[(done - 1) % len(stamps)])

            query_options = ReplayOptions(rate=settings.rate, namespace=self.namespace.strip("/"), publish_clock=False,
                                          wait_for_subscribers_s=0.0)  # fmt: skip
            query_replay = BagReplayer(self.replayed_query, query_options, node=harness.node, on_progress=on_query_image)
            mapper = self._start("dmc_mapping.nodes.dmc_mapper_node", mapper_params, "mapper.log")
            try:
                self._wait_for(harness, lambda: map_replay.wait_for_subscribers(0.0) and self.map_path.exists(),
                               mapper, "the mapper")  # fmt: skip
                if settings.growing:
                    localizer = self._start_localizer(harness, query_replay, localizer_params, "growing")
                    self._say("growing map: mapping and localizing at once")
                    record = observer.start_phase()
                    mapping = threading.Thread(target=map_replay.run, name="map-replay", daemon=True)
                    mapping.start()
                    query_replay.run()
                    mapping.join()
                    self._settle(harness, observer)
                    localizer.stop()
                else:
                    self._say("building the map")
                    map_replay.run()
                    harness.spin_for(settings.settle_s)
                mapper.stop()
                keyframes = MapKeyframes.read(self.map_path)
                if settings.growing:
                    results["growing_map"] = score_phase(record, self.truth, keyframes, settings, growing=True)
                localizer = self._start_localizer(harness, query_replay, localizer_params, "full")
                self._say(f"full map of {len(keyframes.ids)} keyframes: localizing")
                record = observer.start_phase()
                query_replay.run()
                self._settle(harness, observer)
                localizer.stop()
                results["full_map"] = score_phase(record, self.truth, keyframes, settings, growing=False)
            finally:
                for process in self._processes:  # stopped already unless the run failed part-way
                    process.stop()
        results.update(
            map_bag=str(self.map_bag), query_bag=str(self.query_bag), map_keyframes=len(keyframes.ids),
            tolerance_m=settings.tolerance_m, odometry=settings.odometry.describe(), odom_rate_hz=settings.odom_rate_hz,
            mapper_params=dict(settings.mapper_params), localizer_params=dict(settings.localizer_params),
            replay_rate=settings.rate,
        )  # fmt: skip
        return results

    def _start_localizer(self, harness: Any, query_replay: Any, parameters: Sequence[tuple[str, str]],
                         phase: str) -> NodeProcess:  # fmt: skip
        localizer = self._start("dmc_mapping.nodes.localizer_node", parameters, f"localizer_{phase}.log")
        pose_topic = f"{self.namespace}/localizer/pose"
        ready = lambda: query_replay.wait_for_subscribers(0.0) and harness.node.count_publishers(pose_topic) > 0  # noqa: E731
        self._wait_for(harness, ready, localizer, "the localizer")
        harness.spin_for(1.0)  # its side of the matches settles (a reliable frame sent before it is not lost, but late)
        return localizer

    def _start(self, module: str, parameters: Sequence[tuple[str, str]], log: str) -> NodeProcess:
        process = NodeProcess(module, self.namespace, parameters, self.work_dir / log)
        self._processes.append(process)
        return process

    def _wait_for(self, harness: Any, condition: Any, process: NodeProcess, what: str) -> None:
        deadline = time.monotonic() + self.settings.start_timeout_s
        while not condition():
            if not process.alive() or time.monotonic() > deadline:
                raise LiveEvaluationError(f"{what} did not come up (log {process.log}):\n{process.tail()}")
            harness.spin_for(0.1)

    def _settle(self, harness: Any, observer: Observer) -> None:
        """Wait for the answers still in flight: until none came for ``settle_s`` (and /diagnostics reported)."""
        last, count = time.monotonic(), observer.answered()
        while time.monotonic() - last < self.settings.settle_s:
            harness.spin_for(0.2)
            if observer.answered() != count:
                last, count = time.monotonic(), observer.answered()


# ----------------------------------------------------------------------------- command


def _parameter(text: str) -> tuple[str, str]:
    key, sep, value = text.partition(":=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME:=VALUE")
    return key, value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = LiveSettings()
    parser.add_argument("map_bag", type=Path, help="traversal the mapper builds the map from")
    parser.add_argument("query_bag", type=Path, help="traversal the localizer localizes (real rate)")
    parser.add_argument("--tolerance-m", type=float, default=d.tolerance_m, help="R@1: matched keyframe within this")
    parser.add_argument("--odom-rate", type=float, default=d.odom_rate_hz, help="odometry rate of the query (Hz)")
    add_odometry_arguments(parser)
    parser.add_argument("--no-growing", dest="growing", action="store_false",
                        help="build the map first, without localizing while it grows")
    parser.add_argument("--rate", type=float, default=d.rate, help="replay rate (1 = real time)")
    parser.add_argument("--mapper-param", type=_parameter, action="append", default=None, metavar="NAME:=VALUE",
                        help="mapper parameter (default strategy:=distance; repeat)")
    parser.add_argument("--localizer-param", type=_parameter, action="append", default=[], metavar="NAME:=VALUE",
                        help="localizer parameter (default: the node's defaults; repeat)")
    parser.add_argument("--block-length", type=int, default=None,
                        help="block bootstrap block length (default: sqrt of the number of poses)")
    parser.add_argument("--work-dir", type=Path, help="keep the map, the replayed bag and the node logs here")
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--plot", type=Path, help="calibration plot (PNG: the error's Mahalanobis distance against "
                        "chi-square(2)); default beside --json (<name>_calibration.png), else in --work-dir")
    parser.add_argument("--quiet", action="store_true")


def _format_share(entry: object) -> str:
    if not isinstance(entry, dict) or entry.get("share") is None:
        return "n/a"
    text = f"{100 * entry['share']:.1f} %"
    ci = entry.get("ci")
    return text + (f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci and all(math.isfinite(v) for v in ci) else "")


def _format_m(value: object, unit: str = "m", scale: float = 1.0) -> str:
    return "n/a" if value is None else f"{scale * float(value):.2f} {unit}"  # type: ignore[arg-type]


def print_phase(name: str, summary: dict[str, object]) -> None:
    print(f"{name}: {summary['scored']} poses scored of {summary['images_published']} images "
          f"({summary['matches']} matches; block bootstrap, block {summary['block_length']})")  # fmt: skip
    print(f"  R@1                {_format_share(summary['recall_at_1'])}   "
          f"confident {_format_share(summary['confident_share'])}")  # fmt: skip
    for label, suffix in (("all", ""), ("confident", "_confident")):
        shares: dict = summary[f"calibration{suffix}"]  # type: ignore[assignment]
        error, p95, along, across = (_format_m(summary[name + suffix]) for name in (
            "error_m_median", "error_m_p95", "sigma_m_median", "sigma_minor_m_median"))  # fmt: skip
        print(f"  {label + ' poses':<18} {shares['poses']}: error median {error}, p95 {p95}; "
              f"sigma median {along} along, {across} across")  # fmt: skip
        sigmas = ", ".join(f"{k}σ {_format_share(shares[f'{k}sigma'])}" for k in SIGMAS)
        print(f"    within           {sigmas}   (2-D Gaussian: 39.3 / 86.5 / 98.9 %)")
    reasons = summary["not_carried_reasons"] or {}
    print(f"  carried            {_format_share(summary['carried'])}" + (f"   not carried: {reasons}" if reasons else ""))
    print(f"  latency            p50 {_format_m(summary['latency_s_p50'], 'ms', 1000)}, "
          f"p95 {_format_m(summary['latency_s_p95'], 'ms', 1000)}")  # fmt: skip
    if "confident_not_covered" in summary:
        print(f"  not yet mapped     {summary['not_covered']} poses, {summary['confident_not_covered']} of them confident")
        print(f"  keyframe indexed   p50 {_format_m(summary['keyframe_to_index_s_p50'], 's')}, "
              f"max {_format_m(summary['keyframe_to_index_s_max'], 's')} after the mapper announced it")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    try:
        errors = odometry_errors_from_args(args)
    except ValueError as exc:
        print(f"evaluate live-localization: {exc}", file=sys.stderr)
        return 2
    mapper = tuple(args.mapper_param) if args.mapper_param is not None else LiveSettings().mapper_params
    settings = LiveSettings(tolerance_m=args.tolerance_m, odom_rate_hz=args.odom_rate, odometry=errors,
                            growing=args.growing, rate=args.rate, mapper_params=mapper,
                            localizer_params=tuple(args.localizer_param), block_length=args.block_length)  # fmt: skip
    try:
        settings.validate()
        with tempfile.TemporaryDirectory(prefix="live_localization_") as scratch:
            work_dir = args.work_dir or Path(scratch)
            work_dir.mkdir(parents=True, exist_ok=True)
            for stale in ("map.db", "map.db-wal", "map.db-shm"):
                (work_dir / stale).unlink(missing_ok=True)
            if (work_dir / "query_robot_odometry").exists():
                import shutil

                shutil.rmtree(work_dir / "query_robot_odometry")
            results = LiveEvaluation(args.map_bag, args.query_bag, settings, work_dir, not args.quiet).run()
    except (LiveEvaluationError, ValueError, OSError) as exc:
        print(f"evaluate live-localization: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(f"map {results['map_bag']} ({results['map_keyframes']} keyframes), queries {results['query_bag']}, "
          f"odometry {results['odometry']} at {results['odom_rate_hz']:g} Hz, "
          f"tolerance {results['tolerance_m']:g} m")  # fmt: skip
    if "growing_map" in results:
        print_phase("growing map", results["growing_map"])  # type: ignore[arg-type]
    print_phase("full map", results["full_map"])  # type: ignore[arg-type]
    plot = plot_path(args)
    if plot is not None:
        plot.parent.mkdir(parents=True, exist_ok=True)
        plot_calibration(results, plot)
        results["calibration_plot"] = str(plot)
        print(f"calibration plot: {plot}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2, default=str) + "\n")
    return 0


def plot_path(args: argparse.Namespace) -> Path | None:
    """Where the calibration plot goes: ``--plot``, else beside ``--json``, else in ``--work-dir``."""
    if args.plot is not None:
        return args.plot
    if args.json is not None:
        return args.json.with_name(f"{args.json.stem}_calibration.png")
    return args.work_dir / "calibration.png" if args.work_dir is not None else None


def plot_calibration(results: dict[str, object], path: Path) -> None:
    """The Mahalanobis distances of each phase's confident and of all its poses against chi-square(2)."""
    from dmc_mapping.evaluation.plots import calibration_cdf

    curves: dict[str, list[float]] = {}
    for phase, label in (("growing_map", "growing map"), ("full_map", "full map")):
        rows = results.get(phase, {}).get("poses", [])  # type: ignore[union-attr]
        curves[f"{label}, confident"] = [float(r["mahalanobis"]) for r in rows if r["confident"]]
        curves[f"{label}, all"] = [float(r["mahalanobis"]) for r in rows]
    calibration_cdf(curves, path, f"{Path(str(results['map_bag'])).name} -> {Path(str(results['query_bag'])).name}: "
                    "position covariance calibration")  # fmt: skip
