"""``dmc-mapping demo``: the whole system on the sample bags, in one process.

Phase 1 replays one traversal in lock-step through the scene classifier, the memorability node and
the mapper (one rclpy context, one multi-threaded executor, so the ResNet-152 pass of a frame is
shared) and builds ``maps/demo.db``. Phase 2 stops those three, starts the localizer on the finished
map and replays a second traversal in lock-step on ``/localizer/match``; phase 3 does the same
against a distance-interval map of the same size built from the first traversal. The summary
compares the two maps by the share of scene-class frames they include (the paper's inclusion
measure) and by localization R@1 against ground truth: a match is correct when the matched keyframe
lies within ``--tolerance-m`` of the query frame's odometry position (synthetic traversals share
one frame).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.sampling import UNDEFINED_CLASS
from dmc_mapping.models.inference_backends import BACKENDS

BACKBONES = ("resnet152_imagenet", "tiny")
DESCRIPTORS = ("patchnorm", "cnn")
DEVICES = ("auto", "cpu", "cuda")
DECISIONS_TOPIC = "/visual_map/decisions"
MATCH_TOPIC = "/localizer/match"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
#: seconds one frame may take through a phase before the replay goes on without its answer (counted)
ANSWER_TIMEOUT_S = 120.0
#: seconds the demo's own recorder may lag behind the replayer's lock-step subscription
RECORDER_SETTLE_S = 5.0
#: the mapper waits this long (wall time) for a frame's scene and memorability results
JOIN_TIMEOUT_S = 120.0
#: seconds to wait for a node's first /diagnostics (published once a second)
DIAGNOSTICS_WAIT_S = 5.0

#: Algorithm 1 thresholds of the demo, chosen on the shipped sample from the per-frame scores that
#: ``--details`` writes (docs/demo.md): there the biased scene distances of ResNet-152 lie in
#: 0.33..0.44 and the combined memorability in 0.67..0.76, so the node defaults (0.5, 0.7) would take
#: nearly every frame. threshold_S is ``--threshold-s``.
DEMO_SAMPLER = {"b_mem": -0.5, "threshold_mem": 0.75, "dist_min": 2.0, "dist_max": 20.0}
DEMO_THRESHOLD_S = 0.38
#: the paper's localization window, "approximately 100 nearby frames", turned into metres of route
PAPER_WINDOW_FRAMES = 100
#: tolerances of the localization figures besides --tolerance-m (metres)
TOLERANCE_SWEEP_M = (5.0, 10.0, 20.0)


class DemoError(RuntimeError):
    """A demo input that cannot be used (missing bags folder, incomplete sample); exit code 2."""


# ---------------------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class SampleSet:
    """The parts of a ``dmc-mapping synth`` output the demo uses."""

    map_bag: Path
    query_bag: Path
    scene_classes: Path
    image_transport: str  # raw | compressed, from the map bag's image topic
    image_topic: str      # the base topic the nodes subscribe to (without /compressed)


def find_sample(bags: Path, map_traversal: str, query_traversal: str) -> SampleSet:
    """Check the sample folder and name what is missing (DemoError)."""
    from dmc_mapping.datasets.bag_io import COMPRESSED_TYPE, BagError, summarize

    if not bags.is_dir():
        raise DemoError(f"bags folder {bags} does not exist (generate it with `make bags` or "
                        f"`dmc-mapping synth --out {bags}`)")
    if map_traversal == query_traversal:
        raise DemoError(f"the map and query traversals must differ (both are {map_traversal})")
    summaries = {}
    for name in (map_traversal, query_traversal):
        bag = bags / name
        if not bag.is_dir():
            found = sorted(p.name for p in bags.glob("traversal_*")) or ["none"]
            raise DemoError(f"{bags} has no traversal {name} (found: {', '.join(found)})")
        try:
            summaries[name] = summarize(bag)
        except BagError as exc:
            raise DemoError(str(exc)) from None
        if summaries[name].label_topic is None and not (bag / "labels.csv").is_file():
            raise DemoError(f"{bag} has neither /ground_truth/scene nor labels.csv: the demo needs ground truth")
    classes = bags / "scene_classes"
    usable = [d.name for d in sorted(classes.iterdir()) if d.is_dir() and _has_images(d)] if classes.is_dir() else []
    if not usable:
        raise DemoError(f"{classes} holds no class folder with example images (scene_classes/<class>/*.png)")
    if usable == [UNDEFINED_CLASS]:
        raise DemoError(f"{classes} holds only the {UNDEFINED_CLASS} class: scene retrieval needs scene classes")
    summary = summaries[map_traversal]
    image_type = summary.topics[summary.image_topic][0]  # type: ignore[index]
    query_type = summaries[query_traversal].topics[summaries[query_traversal].image_topic][0]  # type: ignore[index]
    if image_type != query_type:
        raise DemoError(f"the traversals carry different image types ({image_type} and {query_type})")
    compressed = image_type == COMPRESSED_TYPE
    topic = str(summary.image_topic)
    base = topic.removesuffix("/compressed") if compressed else topic
    return SampleSet(bags / map_traversal, bags / query_traversal, classes,
                     "compressed" if compressed else "raw", base)


def _has_images(folder: Path) -> bool:
    return any(p.suffix.lower() in IMAGE_SUFFIXES for p in folder.iterdir() if p.is_file())


@dataclass(frozen=True)
class TraversalTruth:
    """Per image of a traversal, in bag order: stamp, ground-truth class, odometry position, path length."""

    stamps: np.ndarray     # int64 [N]
    labels: list[str]
    positions: np.ndarray  # float [N, 3]; NaN where no odometry covers the stamp
    path: np.ndarray       # float [N]; metres along the odometry path, NaN likewise
    orientations: np.ndarray  # float [N, 4] quaternions x, y, z, w; NaN likewise

    def __len__(self) -> int:
        return int(self.stamps.size)

    @property
    def is_scene(self) -> np.ndarray:
        return np.array([label != UNDEFINED_CLASS for label in self.labels], dtype=bool)

    def index_of(self) -> dict[int, int]:
        return {int(s): i for i, s in enumerate(self.stamps)}


def read_truth(bag: Path) -> TraversalTruth:
    """Ground truth of a bag: labels from ``/ground_truth/scene`` (else ``labels.csv``; a frame without a
    label counts as undefined), positions and path length from the whole odometry (no glitch filter:
    ground truth is taken as recorded)."""
    from dmc_mapping.core.trajectory import PoseSample, Trajectory
    from dmc_mapping.datasets.bag_io import LABEL_TOPIC, BagError, iter_messages, stamp_of, summarize
    from dmc_mapping.datasets.labels import LabelError, read_labels

    try:
        summary = summarize(bag)
        odometry_count = summary.topics[str(summary.odom_topic)][1]
        topics = tuple(t for t in (summary.image_topic, summary.odom_topic, summary.label_topic) if t)
        stamps: list[int] = []
        bag_labels: dict[int, str] = {}
        trajectory = Trajectory(max_jump_m=1.0e9, max_samples=max(odometry_count, 2))
        for topic, _, msg in iter_messages(bag, topics):
            if topic == summary.image_topic:
                stamps.append(stamp_of(msg))
            elif topic == summary.odom_topic:
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                trajectory.add(PoseSample(stamp_of(msg), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)))
            elif topic == LABEL_TOPIC and msg.status:
                bag_labels[stamp_of(msg)] = msg.status[0].message
    except BagError as exc:
        raise DemoError(str(exc)) from None
    if bag_labels:
        labels = [bag_labels.get(s, UNDEFINED_CLASS) for s in stamps]
    else:
        try:
            csv_labels = read_labels(bag / "labels.csv")
        except LabelError as exc:
            raise DemoError(str(exc)) from None
        labels = [csv_labels.label_for(i, s) or UNDEFINED_CLASS for i, s in enumerate(stamps)]
    positions = np.full((len(stamps), 3), np.nan)
    orientations = np.full((len(stamps), 4), np.nan)
    path = np.full(len(stamps), np.nan)
    for i, stamp in enumerate(stamps):
        pose = trajectory.pose_at(stamp)
        if pose is not None:
            positions[i], orientations[i] = pose.position, pose.orientation
            path[i] = trajectory.path_position_at(stamp)
    return TraversalTruth(np.array(stamps, dtype=np.int64), labels, positions, path, orientations)


# --------------------------------------------------------------------------------------- metrics
def distance_interval_selection(path: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` frames evenly spaced along the path (the distance baseline of one size).

    Each of ``count`` equally spaced path positions from the first to the last frame takes the
    frame nearest to it; frames without odometry are never chosen.
    """
    valid = np.flatnonzero(np.isfinite(path))
    if count <= 0 or valid.size == 0:
        return np.zeros(0, dtype=np.int64)
    count = min(count, valid.size)
    targets = np.linspace(path[valid[0]], path[valid[-1]], count)
    chosen: list[int] = []
    for target in targets:
        order = valid[np.argsort(np.abs(path[valid] - target), kind="stable")]
        chosen.append(int(next((i for i in order if i not in chosen), order[0])))
    return np.array(sorted(set(chosen)), dtype=np.int64)


def paper_window_m(truth: TraversalTruth) -> float:
    """The paper's ~100-frame window in metres at the traversal's mean frame spacing: a window of
    100 keyframes would cover the whole of a map of 42 keyframes, i.e. a global search."""
    path = truth.path[np.isfinite(truth.path)]
    if path.size < 2 or not path[-1] > path[0]:
        raise DemoError("the query traversal has no odometry path to size the localization window")
    return PAPER_WINDOW_FRAMES * float(path[-1] - path[0]) / (path.size - 1)


def inclusion_fraction(selected: np.ndarray, is_scene: np.ndarray) -> float:
    """Share (0..1) of the scene-class frames that are in the map; NaN without scene-class frames."""
    scene = int(np.count_nonzero(is_scene))
    return float(np.count_nonzero(selected & is_scene)) / scene if scene else math.nan


def query_outcomes(truth: TraversalTruth, answers: Mapping[int, tuple[str, Mapping[str, str]]],
                   keyframes: Sequence[Any], tolerance_m: float) -> list[Any]:
    """One ``evaluation.localization.QueryOutcome`` per query frame from the localizer's match messages.

    A match is correct when the matched keyframe lies within ``tolerance_m`` of the query's odometry
    position; a frame the localizer never answered counts as a failure (not correct, not confident).
    """
    from dmc_mapping.evaluation.localization import QueryOutcome

    ordered = sorted(keyframes, key=lambda kf: int(kf.id))
    ids = np.array([int(kf.id) for kf in ordered], dtype=np.int64)
    positions = np.array([kf.position for kf in ordered], dtype=float).reshape(-1, 3)
    outcomes = []
    for i, stamp in enumerate(truth.stamps):
        within = np.linalg.norm(positions - truth.positions[i], axis=1) <= tolerance_m
        label = truth.labels[i]
        values = answers.get(int(stamp), ("", {}))[1]
        row = _row_of(ids, values.get("keyframe_id"))
        if row is None:
            outcomes.append(QueryOutcome(False, label, bool(within.any()), 0.0, False, False))
            continue
        global_search = values.get("window", "global") == "global"
        window = within
        if not global_search:
            start, end = _row_of(ids, values.get("window_start_id")), _row_of(ids, values.get("window_end_id"))
            window = within[start : end + 1] if start is not None and end is not None else within
        outcomes.append(QueryOutcome(bool(within[row]), label, bool(within.any()),
                                     float(window.mean()) if window.size else 0.0, global_search,
                                     values.get("confident") == "true"))
    return outcomes


def _row_of(ids: np.ndarray, text: str | None) -> int | None:
    """Row of a keyframe id given as text in a result message; None when absent or unknown."""
    try:
        keyframe_id = int(text or "")
    except ValueError:
        return None
    row = int(np.searchsorted(ids, keyframe_id))
    return row if row < ids.size and ids[row] == keyframe_id else None


# ------------------------------------------------------------------------------------- ROS side
@dataclass
class Recorder:
    """Answers seen on a result topic, by header stamp: (status message, key -> value)."""

    answers: dict[int, tuple[str, dict[str, str]]] = field(default_factory=dict)
    malformed: int = 0  # messages without a status, ignored
    lock: threading.Lock = field(default_factory=threading.Lock)

    def callback(self, msg: Any) -> None:
        from dmc_mapping.ros.conversions import stamp_to_ns
        from dmc_mapping.ros.diagnostics import result_values

        try:
            entry = result_values(msg)
        except ValueError:
            with self.lock:
                self.malformed += 1
            return
        with self.lock:
            self.answers[stamp_to_ns(msg.header.stamp)] = entry

    def wait_for(self, count: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.answers) >= count:
                    return
            time.sleep(0.02)


@dataclass
class DiagnosticsWatcher:
    """The latest ``/diagnostics`` values of each node, by status name (the node's full name)."""

    latest: dict[str, dict[str, str]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def callback(self, msg: Any) -> None:
        with self.lock:
            for status in msg.status:
                self.latest[status.name] = {kv.key: kv.value for kv in status.values}

    def wait_for(self, name: str, timeout_s: float) -> dict[str, str] | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if name in self.latest:
                    return dict(self.latest[name])
            time.sleep(0.05)
        return None


class Pipeline:
    """One rclpy context whose nodes a multi-threaded executor spins in a background thread.

    Entities are destroyed only while the executor is stopped (``paused``): rclpy's executor can
    fail on a publisher or subscription destroyed while it builds its wait set, so the phases
    change between two executors, never under a running one.
    """

    def __init__(self, ros_args: Sequence[str] = ()) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node

        self.context = Context()
        rclpy.init(args=["--ros-args", *ros_args] if ros_args else [], context=self.context)
        self.node = Node("dmc_demo", context=self.context)
        self._nodes: list[Any] = []
        self._clients: dict[str, Any] = {}
        self._executor: Any = None
        self._thread: threading.Thread | None = None
        self._start_executor()

    def _start_executor(self) -> None:
        from rclpy.executors import SingleThreadedExecutor

        # Single-threaded: the networks run in the nodes' worker threads; rclpy's multi-threaded
        # executor added about 0.9 s of dispatch latency per frame here (see nodes/pipeline.py).
        self._executor = SingleThreadedExecutor(context=self.context)
        for node in (self.node, *self._nodes):
            self._executor.add_node(node)
        self._thread = threading.Thread(target=self._spin, args=(self._executor,), name="dmc_demo_executor",
                                        daemon=True)
        self._thread.start()

    def _stop_executor(self) -> None:
        if self._executor is not None:
            self._executor.shutdown()
            self._executor = None
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None

    @staticmethod
    def _spin(executor: Any) -> None:
        from rclpy.executors import ExternalShutdownException

        with suppress(ExternalShutdownException):
            executor.spin()

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Stop spinning for the body (destroy entities there), then spin again."""
        self._stop_executor()
        try:
            yield
        finally:
            self._start_executor()

    def start(self, name: str, overrides: Mapping[str, object]) -> Any:
        """Construct the pipeline node ``name`` (see nodes.pipeline) with parameter overrides and spin it."""
        from rclpy.parameter import Parameter

        from dmc_mapping.nodes.pipeline import node_class

        parameters = [Parameter(key, value=value) for key, value in overrides.items()]
        node = node_class(name)(context=self.context, parameter_overrides=parameters)
        self._nodes.append(node)
        self._executor.add_node(node)
        return node

    @property
    def nodes(self) -> tuple[Any, ...]:
        """The pipeline nodes started and not yet stopped (the demo's own node aside)."""
        return tuple(self._nodes)

    def stop(self, nodes: Sequence[Any]) -> None:
        """Destroy nodes (in the order given), the executor stopped meanwhile."""
        with self.paused():
            for node in nodes:
                self._nodes.remove(node)
                node.destroy_node()

    def check_alone(self, bag: Path, answers_topic: str) -> None:
        """DemoError when another process on this ROS domain publishes what the demo replays or waits
        for: its messages would mix with the bag's (odometry going backwards, foreign decisions)."""
        from dmc_mapping.datasets.bag_io import summarize

        summary = summarize(bag)
        foreign = [t for t in (summary.image_topic, summary.odom_topic, summary.label_topic)
                   if t and self.node.count_publishers(t) > 0]
        if self.node.count_publishers(answers_topic) > 1:
            foreign.append(answers_topic)
        if foreign:
            raise DemoError(
                f"another process on ROS domain {self.context.get_domain_id()} publishes {', '.join(foreign)}: "
                "its messages would mix with the demo's; stop it or set ROS_DOMAIN_ID to a free domain")

    def watch_diagnostics(self) -> DiagnosticsWatcher:
        from diagnostic_msgs.msg import DiagnosticArray

        from dmc_mapping.ros.qos import DIAGNOSTICS_QOS

        watcher = DiagnosticsWatcher()
        self.node.create_subscription(DiagnosticArray, "/diagnostics", watcher.callback, DIAGNOSTICS_QOS)
        return watcher

    def record(self, topic: str) -> Recorder:
        from diagnostic_msgs.msg import DiagnosticArray

        from dmc_mapping.ros.qos import RESULT_QOS

        recorder = Recorder()
        self.node.create_subscription(DiagnosticArray, topic, recorder.callback, RESULT_QOS)
        return recorder

    def trigger(self, service: str, timeout_s: float = 60.0) -> tuple[bool, str]:
        """Call a std_srvs/Trigger service; (False, why) when it is absent or does not answer."""
        from std_srvs.srv import Trigger

        client = self._clients.get(service)
        if client is None:
            client = self._clients[service] = self.node.create_client(Trigger, service)
        if not client.wait_for_service(timeout_sec=timeout_s):
            return False, f"service {service} is not available"
        done = threading.Event()
        future = client.call_async(Trigger.Request())
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout_s):
            return False, f"service {service} did not answer within {timeout_s:.0f} s"
        response = future.result()
        return bool(response.success), str(response.message)

    def close(self) -> None:
        import rclpy

        self._stop_executor()
        for node in reversed(self._nodes):
            node.destroy_node()
        self._nodes.clear()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@contextmanager
def pipeline(ros_args: Sequence[str] = ()) -> Iterator[Pipeline]:
    pipe = Pipeline(ros_args)
    try:
        yield pipe
    finally:
        pipe.close()


@dataclass
class PhaseResult:
    images: int
    answered: int
    timeouts: int
    seconds: float
    answers: dict[int, tuple[str, dict[str, str]]]
    malformed: int = 0


def replay_phase(pipe: Pipeline, bag: Path, answers_topic: str, label: str, quiet: bool) -> PhaseResult:
    """Replay ``bag`` in lock-step on ``answers_topic`` with a progress bar; the answers by stamp."""
    from tqdm import tqdm

    from dmc_mapping.datasets.bag_io import BagError
    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions

    pipe.check_alone(bag, answers_topic)
    recorder = pipe.record(answers_topic)
    options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=ANSWER_TIMEOUT_S,
                            decisions_topic=answers_topic, publish_clock=False)
    with tqdm(desc=label, unit="frame", disable=quiet, leave=True) as bar:
        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        replayer = BagReplayer(bag, options, node=pipe.node, on_progress=progress)
        try:
            counts = replayer.run()
        except BagError as exc:
            raise DemoError(str(exc)) from None
        finally:
            with pipe.paused():
                replayer.close()
    recorder.wait_for(counts.answered, RECORDER_SETTLE_S)
    with recorder.lock:
        answers, malformed = dict(recorder.answers), recorder.malformed
    return PhaseResult(counts.images, counts.answered, counts.timeouts, counts.elapsed_s, answers, malformed)


# ------------------------------------------------------------------------------------- the demo
@dataclass(frozen=True)
class DemoConfig:
    bags: Path = Path("bags")
    map_path: Path = Path("maps/demo.db")
    json_path: Path | None = None
    backbone: str = "resnet152_imagenet"
    device: str = "auto"
    inference_backend: str = "auto"  # the nodes' inference_backend (models.inference_backends)
    descriptor: str = "patchnorm"
    tolerance_m: float = 10.0
    map_traversal: str = "traversal_0"
    query_traversal: str = "traversal_1"
    params_file: Path | None = None
    details_dir: Path | None = None
    threshold_s: float = DEMO_THRESHOLD_S
    quiet: bool = False

    def validate(self) -> None:
        if self.backbone not in BACKBONES:
            raise DemoError(f"backbone {self.backbone!r} is not one of {', '.join(BACKBONES)}")
        if self.descriptor not in DESCRIPTORS:
            raise DemoError(f"descriptor {self.descriptor!r} is not one of {', '.join(DESCRIPTORS)}")
        if self.device not in DEVICES:
            raise DemoError(f"device {self.device!r} is not one of {', '.join(DEVICES)}")
        if not (math.isfinite(self.threshold_s) and self.threshold_s >= 0):
            raise DemoError(f"--threshold-s {self.threshold_s} must be a number >= 0 (a scene distance)")
        if not (math.isfinite(self.tolerance_m) and self.tolerance_m > 0):
            raise DemoError(f"--tolerance-m {self.tolerance_m} must be a positive number of metres")
        if self.params_file is not None and not self.params_file.is_file():
            raise DemoError(f"parameters file {self.params_file} does not exist")
        if self.map_path.is_dir():
            raise DemoError(f"--map {self.map_path} is a directory, not a map file")


def sampler_settings(config: DemoConfig) -> dict[str, object]:
    return {"strategy": "dmc", "threshold_s": config.threshold_s, **DEMO_SAMPLER}


def node_overrides(config: DemoConfig, sample: SampleSet) -> dict[str, dict[str, object]]:
    """Parameters the demo sets on each node (everything else: the params file or the node default).

    ``tiny`` is a random test network: it replaces ResNet-152 for scene retrieval and the cnn
    descriptor, and ResMem (which needs ResNet-152) is switched off, leaving entropy and staticity.
    Where the installed OpenCV has no HOG people detector (OpenCV 5), staticity is switched off.
    """
    from dmc_mapping.core.dynamic_objects import hog_available

    inputs = {"image_topic": sample.image_topic, "image_transport": sample.image_transport}
    networks = {"device": config.device, "inference_backend": config.inference_backend}
    memorability: dict[str, object] = {**inputs, **networks}
    if config.backbone == "tiny":
        memorability["w_memorability"] = 0.0
    if config.params_file is None and not hog_available():
        memorability["detector"] = "none"  # staticity off, said once in the summary rather than as an error
    return {
        "scene_classifier_node": {**inputs, "scene_classes_dir": str(sample.scene_classes),
                                  "backbone": config.backbone, **networks},
        "memorability_node": memorability,
        "dmc_mapper_node": {**inputs, "map_path": str(config.map_path), "map_mode": "create",
                            "join_timeout_s": JOIN_TIMEOUT_S, "join_max_frames": 1000, **sampler_settings(config)},
        "localizer_node": {**inputs, "map_path": str(config.map_path), "descriptor": config.descriptor,
                           "cnn_backbone": config.backbone, **networks, "map_retry_s": 3600.0},
    }


def remove_map(path: Path) -> None:
    """The demo rebuilds its map every run: remove the file and its SQLite side files."""
    for suffix in ("", "-wal", "-shm", "-journal"):
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file() or candidate.is_symlink():
            candidate.unlink()


def distance_map_path(map_path: Path) -> Path:
    """Where the distance-interval map of the same size is written: ``maps/demo_distance.db``."""
    return map_path.with_name(f"{map_path.stem}_distance{map_path.suffix or '.db'}")


def write_distance_map(path: Path, bag: Path, truth: TraversalTruth, chosen: np.ndarray) -> int:
    """A map store holding the ``chosen`` frames of ``bag`` as keyframes (the distance baseline),
    labelled with their ground-truth class; returns the number of keyframes written."""
    from dmc_mapping.core.visual_map import Keyframe, MapStoreError, VisualMap
    from dmc_mapping.datasets.bag_io import BagError, iter_images

    wanted = {int(truth.stamps[i]): int(i) for i in chosen}
    remove_map(path)
    previous: float | None = None
    try:
        with VisualMap.open(path, "create") as store:
            for stamp, rgb in iter_images(bag):
                i = wanted.get(stamp)
                if i is None:
                    continue
                position, orientation = truth.positions[i], truth.orientations[i]
                store.append(Keyframe(
                    stamp_ns=stamp, frame_id="camera", position=tuple(position), orientation=tuple(orientation),
                    scene_class=truth.labels[i], score=math.nan, memorability=math.nan, reason="distance",
                    distance_since_last=0.0 if previous is None else float(truth.path[i]) - previous,
                    path_position=float(truth.path[i]), image=rgb,
                ))  # fmt: skip
                previous = float(truth.path[i])
            return len(store)
    except (BagError, MapStoreError, ValueError) as exc:
        raise DemoError(f"cannot write the distance-interval map {path}: {exc}") from None


def _startup_errors() -> tuple[type[Exception], ...]:
    from rclpy.exceptions import ParameterException

    # MapStoreError and CheckpointError are RuntimeErrors; a programming error keeps its traceback
    return (ValueError, RuntimeError, OSError, ParameterException)


def shared_engine(config: DemoConfig) -> Any:
    """The inference engine the scene classifier and the memorability node share, as they asked for it
    (same backbone, resmem preprocessing, device, inference backend), already built; None when a params file may have
    chosen other settings (asking would build another engine)."""
    if config.params_file is not None:
        return None
    from dmc_mapping.models.backbones import BackboneSpec
    from dmc_mapping.models.engine import get_engine

    return get_engine(BackboneSpec(config.backbone), "resmem", config.device, backend=config.inference_backend)


def check_classifier(diagnostics: DiagnosticsWatcher) -> None:
    """Fail fast when the scene classifier came up without classes (unreadable reference images): it
    would stay idle, and every frame would wait out the mapper's join timeout."""
    values = diagnostics.wait_for("/scene_classifier_node", DIAGNOSTICS_WAIT_S)
    state = (values or {}).get("state", "")
    if state.startswith("idle"):
        raise DemoError(f"the scene classifier has no usable classes: {state.removeprefix('idle: ')}")


def start_localizer(pipe: Pipeline, overrides: Mapping[str, object], map_path: Path) -> Any:
    """A localizer on ``map_path``, its ``~/reload_map`` answer confirming the map is in use."""
    try:
        node = pipe.start("localizer_node", {**overrides, "map_path": str(map_path)})
    except _startup_errors() as exc:
        raise DemoError(f"cannot start the localizer: {exc}") from exc
    loaded, message = pipe.trigger("/localizer_node/reload_map")
    if not loaded:
        raise DemoError(f"the localizer cannot use {map_path}: {message}")
    return node


def run_demo(config: DemoConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The three phases and the summary; DemoError for unusable inputs or a node that cannot start."""
    config.validate()
    sample = find_sample(config.bags, config.map_traversal, config.query_traversal)
    truth_map, truth_query = read_truth(sample.map_bag), read_truth(sample.query_bag)
    overrides = node_overrides(config, sample)
    overrides["localizer_node"].update(window=paper_window_m(truth_query), window_unit="metres")
    remove_map(config.map_path)
    config.map_path.parent.mkdir(parents=True, exist_ok=True)
    ros_args = ["--params-file", str(config.params_file)] if config.params_file else []
    timings: dict[str, float] = {}
    with pipeline(ros_args) as pipe:
        diagnostics = pipe.watch_diagnostics()
        started = time.monotonic()
        log(f"starting the scene classifier ({config.backbone}), memorability and mapper nodes ...")
        workers = []
        try:
            for name in ("scene_classifier_node", "memorability_node", "dmc_mapper_node"):
                workers.append(pipe.start(name, overrides[name]))
        except _startup_errors() as exc:  # a node refusing its parameters, a model or map that cannot load
            raise DemoError(f"cannot start the pipeline: {exc}") from exc
        check_classifier(diagnostics)
        timings["startup_s"] = time.monotonic() - started
        engine = shared_engine(config)
        passes_before = engine.pass_count if engine is not None else 0
        mapping = replay_phase(pipe, sample.map_bag, DECISIONS_TOPIC, f"map {sample.map_bag.name}", config.quiet)
        trunk_passes = engine.pass_count - passes_before if engine is not None else None
        pipe.stop(list(reversed(workers)))  # the mapper closes the map store when destroyed
        timings["mapping_s"] = mapping.seconds

        started = time.monotonic()
        start_localizer(pipe, overrides["localizer_node"], config.map_path)
        timings["localizer_startup_s"] = time.monotonic() - started
        localizing = replay_phase(pipe, sample.query_bag, MATCH_TOPIC, f"localize {sample.query_bag.name}",
                                  config.quiet)
        timings["localization_s"] = localizing.seconds

        # the same queries against a distance-interval map of the same size, built from the same traversal
        baseline_path = distance_map_path(config.map_path)
        chosen = distance_interval_selection(truth_map.path, len(_keyframes(config.map_path)))
        write_distance_map(baseline_path, sample.map_bag, truth_map, chosen)
        pipe.stop(list(pipe.nodes))
        start_localizer(pipe, overrides["localizer_node"], baseline_path)
        baseline = replay_phase(pipe, sample.query_bag, MATCH_TOPIC, "localize against the distance map",
                                config.quiet)
        timings["baseline_localization_s"] = baseline.seconds
    figures = summarize_demo(config, sample, truth_map, truth_query, mapping, localizing, timings)
    figures.update(baseline_figures(baseline_path, truth_query, baseline, config.tolerance_m))
    figures["localizer_window_m"] = overrides["localizer_node"]["window"]
    figures["dmc_versus_distance"] = dmc_versus_distance(
        truth_query, localizing, _keyframes(config.map_path), baseline, _keyframes(baseline_path),
        sorted({*TOLERANCE_SWEEP_M, config.tolerance_m}),
    )
    # scene retrieval and ResMem share one engine: one trunk pass per mapped frame, not two
    figures["trunk_passes_per_frame"] = (round(trunk_passes / mapping.images, 3)
                                         if trunk_passes is not None and mapping.images else None)
    if config.details_dir is not None:
        write_details(config.details_dir, config, truth_map, mapping, truth_query, localizing)
    return figures


def write_details(folder: Path, config: DemoConfig, truth_map: TraversalTruth, mapping: PhaseResult,
                  truth_query: TraversalTruth, localizing: PhaseResult) -> None:
    """Per-frame CSVs: ``mapping.csv`` (each decision with its inputs) and ``localization.csv`` (each match
    with its position error), for looking into a threshold or a failure beyond the summary figures."""
    import csv

    folder.mkdir(parents=True, exist_ok=True)
    decision_keys = ("accepted", "reason", "keyframe_id", "scene_class", "scene_score", "biased_score",
                     "memorability", "path_position", "missing")  # fmt: skip
    with (folder / "mapping.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("frame", "stamp_ns", "true_class", "outcome", *decision_keys))
        for i, stamp in enumerate(truth_map.stamps):
            message, values = mapping.answers.get(int(stamp), ("unanswered", {}))
            writer.writerow((i, int(stamp), truth_map.labels[i], message, *(values.get(k, "") for k in decision_keys)))
    positions = {int(kf.id): np.asarray(kf.position, dtype=float) for kf in _keyframes(config.map_path)}
    match_keys = ("keyframe_id", "distance", "margin", "confident", "scene_class", "window")
    with (folder / "localization.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("frame", "stamp_ns", "true_class", *match_keys, "error_m", "correct"))
        for i, stamp in enumerate(truth_query.stamps):
            message, values = localizing.answers.get(int(stamp), ("unanswered", {}))
            error = _match_error(values, positions, truth_query.positions[i])
            writer.writerow((i, int(stamp), truth_query.labels[i], *(values.get(k, "") for k in match_keys),
                             "" if error is None else f"{error:.3f}",
                             "" if error is None else int(error <= config.tolerance_m)))


def _match_error(values: Mapping[str, str], positions: Mapping[int, np.ndarray], query: np.ndarray) -> float | None:
    """Metres between a query's position and its matched keyframe's; None without a usable match."""
    try:
        position = positions.get(int(values.get("keyframe_id", "")))
    except ValueError:
        return None
    if position is None:
        return None
    error = float(np.linalg.norm(query - position))
    return error if math.isfinite(error) else None


def _keyframes(map_path: Path) -> list[Any]:
    from dmc_mapping.core.visual_map import VisualMap

    with VisualMap.open(map_path, "read") as store:
        return list(store.iter_keyframes(with_images=False))


def baseline_figures(path: Path, truth_query: TraversalTruth, localizing: PhaseResult,
                     tolerance_m: float) -> dict[str, Any]:
    """R@1 of the query traversal against the distance-interval map, and the change the DMC map makes."""
    from dmc_mapping.evaluation.localization import summarise

    outcomes = query_outcomes(truth_query, localizing.answers, _keyframes(path), tolerance_m)
    figures = summarise(outcomes)
    return {
        "distance_baseline_map": str(path),
        "distance_baseline_recall_at_1": figures["recall_at_1"],
        "distance_baseline_recall_at_1_scene": figures["recall_at_1_scene"],
        "distance_baseline_recall_at_1_undefined": figures["recall_at_1_undefined"],
        "distance_baseline_recall_ceiling": figures["recall_ceiling"],
        "distance_baseline_matches": sum(int(s) in localizing.answers for s in truth_query.stamps),
    }


def dmc_versus_distance(truth: TraversalTruth, localizing: PhaseResult, keyframes: Sequence[Any],
                        baseline: PhaseResult, baseline_keyframes: Sequence[Any],
                        tolerances_m: Sequence[float]) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Per tolerance (metres, as text): R@1 of the DMC map and of the distance map over all,
    scene-class and undefined queries with bootstrap 95 % intervals, and the % change with its
    paired interval and whether that interval excludes 0 (the same queries, resampled together)."""
    from dmc_mapping.evaluation.metrics import bootstrap_change, bootstrap_recall, relative_change, significant

    subsets = {"": lambda label: True, "_scene": lambda label: label != UNDEFINED_CLASS,
               "_undefined": lambda label: label == UNDEFINED_CLASS}  # fmt: skip
    result: dict[str, dict[str, Any]] = {}
    for tolerance in tolerances_m:
        ours = query_outcomes(truth, localizing.answers, keyframes, tolerance)
        theirs = query_outcomes(truth, baseline.answers, baseline_keyframes, tolerance)
        row: dict[str, Any] = {}
        for suffix, member in subsets.items():
            chosen = [i for i, o in enumerate(ours) if member(o.label)]
            hits = np.array([ours[i].correct for i in chosen], dtype=bool)
            base = np.array([theirs[i].correct for i in chosen], dtype=bool)
            if not chosen:
                continue
            interval = bootstrap_change(hits, base)
            row[f"recall_at_1{suffix}"] = float(hits.mean())
            row[f"recall_at_1{suffix}_ci"] = list(bootstrap_recall(hits))
            row[f"distance_recall_at_1{suffix}"] = float(base.mean())
            row[f"distance_recall_at_1{suffix}_ci"] = list(bootstrap_recall(base))
            row[f"percent_change{suffix}"] = _finite_or_none(relative_change(float(hits.mean()), float(base.mean())))
            row[f"percent_change{suffix}_ci"] = [_finite_or_none(v) for v in interval]
            row[f"percent_change{suffix}_significant"] = significant(interval)
        result[f"{tolerance:g}"] = row
    return result


def _share(hits: Sequence[bool]) -> float | None:
    return float(np.mean(hits)) if len(hits) else None


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def summarize_demo(config: DemoConfig, sample: SampleSet, truth_map: TraversalTruth, truth_query: TraversalTruth,
                   mapping: PhaseResult, localizing: PhaseResult, timings: dict[str, float]) -> dict[str, Any]:
    """The demo's figures (fractions in 0..1, NaN as None) from the map file and the recorded answers."""
    from dmc_mapping.evaluation.localization import summarise

    keyframes = _keyframes(config.map_path)
    map_index = truth_map.index_of()
    selected = np.zeros(len(truth_map), dtype=bool)
    true_class: Counter[str] = Counter()
    for kf in keyframes:
        i = map_index.get(kf.stamp_ns)
        if i is not None:
            selected[i] = True
            true_class[truth_map.labels[i]] += 1
    baseline = np.zeros(len(truth_map), dtype=bool)
    baseline[distance_interval_selection(truth_map.path, len(keyframes))] = True
    is_scene = truth_map.is_scene

    decision_outcomes: Counter[str] = Counter()
    classified = correct_class = 0
    for stamp, (message, values) in mapping.answers.items():
        decision_outcomes[message if message != "skipped" else f"skipped_{values.get('reason', '')}"] += 1
        i = map_index.get(stamp)
        predicted = values.get("scene_class", "")
        if i is not None and predicted:
            classified += 1
            correct_class += predicted == truth_map.labels[i]

    outcomes = query_outcomes(truth_query, localizing.answers, keyframes, config.tolerance_m)
    localization = summarise(outcomes)
    scene_outcomes = [o for o in outcomes if o.label != UNDEFINED_CLASS]
    undefined_outcomes = [o for o in outcomes if o.label == UNDEFINED_CLASS]
    figures: dict[str, Any] = {
        "keyframes": len(keyframes),
        "frames": len(truth_map),
        "scene_frames": int(np.count_nonzero(is_scene)),
        "scene_class_inclusion": inclusion_fraction(selected, is_scene),
        "distance_baseline_inclusion": inclusion_fraction(baseline, is_scene),
        "keyframes_by_reason": dict(sorted(Counter(kf.reason for kf in keyframes).items())),
        "keyframes_by_class": dict(sorted(Counter(kf.scene_class for kf in keyframes).items())),
        "keyframes_by_true_class": dict(sorted(true_class.items())),
        "decisions": mapping.answered,
        "decision_outcomes": dict(sorted(decision_outcomes.items())),
        "decision_timeouts": mapping.timeouts,
        "malformed_answers": mapping.malformed + localizing.malformed,
        "scene_accuracy": correct_class / classified if classified else math.nan,
        "queries": len(outcomes),
        "queries_scene": len(scene_outcomes),
        "matches": sum(int(stamp) in localizing.answers for stamp in truth_query.stamps),
        "match_timeouts": localizing.timeouts,
        "recall_at_1": localization["recall_at_1"],
        "recall_at_1_scene": localization["recall_at_1_scene"],
        "recall_at_1_undefined": localization["recall_at_1_undefined"],
        "recall_ceiling": localization["recall_ceiling"],
        "recall_ceiling_scene": _share([o.reachable for o in scene_outcomes]),
        "recall_ceiling_undefined": _share([o.reachable for o in undefined_outcomes]),
        "chance_rate": localization["chance_rate"],
        "confident_share": localization["confident_share"],
        "tolerance_m": config.tolerance_m,
        "backbone": config.backbone,
        "descriptor": config.descriptor,
        "map_path": str(config.map_path),
        "map_traversal": str(sample.map_bag),
        "query_traversal": str(sample.query_bag),
        "sampler": sampler_settings(config),
        "timings": {key: round(value, 3) for key, value in timings.items()},
    }
    if mapping.images:
        figures["timings"]["mapping_s_per_frame"] = round(timings["mapping_s"] / mapping.images, 4)
    if localizing.images:
        figures["timings"]["localization_s_per_frame"] = round(timings["localization_s"] / localizing.images, 4)
    return {key: _finite_or_none(value) if isinstance(value, float) else value for key, value in figures.items()}


def _interval_text(interval: Sequence[float | None] | None, scale: float = 100.0, signed: bool = False) -> str:
    if not interval or any(v is None or not math.isfinite(v) for v in interval):
        return "[n/a]"
    spec = "+.1f" if signed else ".1f"
    return f"[{scale * interval[0]:{spec}}, {scale * interval[1]:{spec}}]"  # type: ignore[operator]


def _comparison_lines(comparison: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """One line per tolerance and query subset of :func:`dmc_versus_distance`."""
    lines = []
    for tolerance, row in comparison.items():
        for suffix, name in (("", "all"), ("_scene", "scene-class"), ("_undefined", "undefined")):
            if f"recall_at_1{suffix}" not in row:
                continue
            change = row[f"percent_change{suffix}"]
            verdict = "significant" if row[f"percent_change{suffix}_significant"] else "not significant"
            lines.append(
                f"    {tolerance:>3} m {name:<11} DMC {_percent(row[f'recall_at_1{suffix}'])} "
                f"{_interval_text(row[f'recall_at_1{suffix}_ci'])}, distance "
                f"{_percent(row[f'distance_recall_at_1{suffix}'])} {_interval_text(row[f'distance_recall_at_1{suffix}_ci'])}"
                f", change {'n/a' if change is None else f'{change:+.1f}%'} "
                f"{_interval_text(row[f'percent_change{suffix}_ci'], 1.0, signed=True)} {verdict}"
            )
    return lines


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100.0 * value:.1f}%"


def format_summary(figures: Mapping[str, Any]) -> str:
    """The printed summary (the same figures as the JSON)."""
    def counts(mapping: Mapping[str, int]) -> str:
        return ", ".join(f"{name} {n}" for name, n in mapping.items()) or "none"

    t = figures["timings"]
    lines = [
        f"map {figures['map_path']}: {figures['keyframes']} keyframes from {figures['frames']} frames of "
        f"{figures['map_traversal']} ({figures['decisions']} decisions, {figures['decision_timeouts']} timed out)",
        f"  by reason: {counts(figures['keyframes_by_reason'])}",
        f"  by scene class (classifier): {counts(figures['keyframes_by_class'])}",
        f"  by scene class (ground truth): {counts(figures['keyframes_by_true_class'])}",
        f"  scene classifier accuracy on the mapped traversal: {_percent(figures['scene_accuracy'])}; "
        f"ResNet trunk passes per frame (scene retrieval and ResMem together): {figures['trunk_passes_per_frame']}",
        f"scene-class frames included: {_percent(figures['scene_class_inclusion'])} of {figures['scene_frames']} "
        f"(distance-interval map of the same size: {_percent(figures['distance_baseline_inclusion'])})",
        f"localization of {figures['query_traversal']} ({figures['descriptor']}, correct within "
        f"{figures['tolerance_m']:g} m): {figures['matches']} of {figures['queries']} frames matched",
        f"  R@1 scene-class frames: {_percent(figures['recall_at_1_scene'])} (ceiling "
        f"{_percent(figures['recall_ceiling_scene'])}), undefined frames: {_percent(figures['recall_at_1_undefined'])}"
        f" (ceiling {_percent(figures['recall_ceiling_undefined'])}), all: {_percent(figures['recall_at_1'])}",
        f"  against the distance-interval map of the same size: R@1 scene-class "
        f"{_percent(figures['distance_baseline_recall_at_1_scene'])}, undefined "
        f"{_percent(figures['distance_baseline_recall_at_1_undefined'])}, all "
        f"{_percent(figures['distance_baseline_recall_at_1'])}",
        f"  window {figures['localizer_window_m']:.0f} m (the paper's 100 frames at this route's frame spacing); "
        "DMC vs distance map, R@1 [95 % interval], % change [interval]:",
        *_comparison_lines(figures["dmc_versus_distance"]),
        f"time: start-up {t['startup_s']:.1f} s, mapping {t['mapping_s']:.1f} s, localizer start-up "
        f"{t['localizer_startup_s']:.1f} s, localization {t['localization_s']:.1f} s "
        f"(+ {t['baseline_localization_s']:.1f} s against the distance map)",
    ]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    parser.add_argument("--bags", type=Path, default=d.bags, help="sample folder from dmc-mapping synth "
                        "(traversal_<k>/ bags, scene_classes/) (default %(default)s)")
    parser.add_argument("--map", dest="map_path", type=Path, default=d.map_path,
                        help="map store to build; replaced on every run (default %(default)s)")
    parser.add_argument("--json", dest="json_path", type=Path, default=None, help="write the figures as JSON here")
    parser.add_argument("--backbone", choices=BACKBONES, default=d.backbone,
                        help="scene-retrieval network (tiny: random test network, ResMem off) (default %(default)s)")
    parser.add_argument("--device", choices=DEVICES, default=d.device, help="inference device (default %(default)s)")
    parser.add_argument("--inference-backend", choices=BACKENDS, default=d.inference_backend,
                        help="what runs the networks (default %(default)s: OpenVINO on a CPU; docs/inference.md)")
    parser.add_argument("--descriptor", choices=DESCRIPTORS, default=d.descriptor,
                        help="localization descriptor (default %(default)s)")
    parser.add_argument("--tolerance-m", type=float, default=d.tolerance_m,
                        help="a match is correct within this many metres of the query (default %(default)s)")
    parser.add_argument("--map-traversal", default=d.map_traversal, help="traversal that builds the map")
    parser.add_argument("--query-traversal", default=d.query_traversal, help="traversal localized against it")
    parser.add_argument("--threshold-s", type=float, default=d.threshold_s,
                        help="threshold_S of Algorithm 1: accept for context below this biased scene distance "
                        "(default %(default)s)")
    parser.add_argument("--details", dest="details_dir", type=Path, default=None,
                        help="write per-frame mapping.csv and localization.csv into this folder")
    parser.add_argument("--params-file", type=Path, default=None,
                        help="ROS 2 parameters YAML for the nodes (the demo's own settings take precedence)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    config = DemoConfig(bags=args.bags, map_path=args.map_path, json_path=args.json_path, backbone=args.backbone,
                        device=args.device, inference_backend=args.inference_backend, descriptor=args.descriptor,
                        tolerance_m=args.tolerance_m,
                        map_traversal=args.map_traversal, query_traversal=args.query_traversal,
                        params_file=args.params_file, threshold_s=args.threshold_s, details_dir=args.details_dir,
                        quiet=args.quiet)
    try:
        figures = run_demo(config)
        print(format_summary(figures))
        if config.json_path is not None:
            config.json_path.parent.mkdir(parents=True, exist_ok=True)
            config.json_path.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n", encoding="utf-8")
            print(f"figures written to {config.json_path}")
    except (DemoError, OSError) as exc:  # OSError: an output (map, --json, --details) cannot be written
        print(f"dmc-mapping demo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0
