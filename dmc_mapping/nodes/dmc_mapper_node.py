"""dmc_mapper_node: builds the contextual visual map online (Algorithm 1, DMC, and its baselines).

Images, odometry and the scene / memorability results are paired by image stamp
(``ros.stamp_join``); each joined frame gets one decision from ``core.sampling.KeyframeSampler``.
A frame whose scene or memorability result does not come is still decided by the branches it has
inputs for (distance coverage never depends on the networks), unless ``require_all_results``.
Decisions and map writes run in stamp order on one worker thread (``ros.frame_worker.OrderedWorker``),
so a map file locked by another process holds up neither the executor nor the other frames' answers.
An accepted keyframe is written to the map store first and announced afterwards, so everything
this node publishes as accepted is already durable (committed to the file, or on the server of a
``postgresql://`` map store, docs/fleet.md). A map file takes one mapper (its writer lock), and a
file deleted or replaced underneath fails every later write (ERROR on /diagnostics) until
``~/reset`` re-creates it. A mapper that joins a map other robots built holds its keyframes until
its localizer's confident matches fit where it is (``core.map_frame``). Every frame that comes in gets exactly
one message on ``visual_map/decisions`` (accepted, rejected or skipped with its reason), which is
what lets a bag replay run in lock-step with the mapper. Every name is relative (``__ns`` moves them).

Context is off by design when the scene classifier says so on its latched ``scene_classifier/classes``
(no ``scene_classes_dir``: the default): frames then do not wait for scene results, and /diagnostics
says "context off" at OK. A result channel nobody publishes is off too (the mapper run alone); only
results that should come and do not are a warning.
"""

from __future__ import annotations

import copy
import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Header
from std_srvs.srv import SetBool, Trigger

from dmc_mapping.core.map_frame import (
    DEFAULT_AGREEMENT_M,
    DEFAULT_CONFIRMATIONS,
    DEFAULT_HEADING_STDDEV_RAD,
    DEFAULT_MAX_HELD,
    DEFAULT_TRAVEL_M,
    CorrectionJoin,
    FramePair,
    FrameState,
    MapFrameAlignment,
    MatchedCorrection,
    confident_match,
)
from dmc_mapping.core.map_views import UNCLASSIFIED
from dmc_mapping.core.parameters import Rule
from dmc_mapping.core.rigid_transform import RigidTransform
from dmc_mapping.core.sampling import (
    Decision,
    KeyframeSampler,
    Observation,
    SamplerParams,
)
from dmc_mapping.core.trajectory import DEFAULT_MAX_JUMP_M, PoseSample, Trajectory, odometry_to_pose, stamp_to_ns
from dmc_mapping.core.visual_map import (
    IMAGE_FORMATS,
    METADATA_POSE_FRAME,
    Keyframe,
    MapBusyError,
    MapFileChangedError,
    MapStore,
    MapStoreError,
    is_store_url,
    map_location,
    open_map,
)
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import (
    CONTEXT_OFF,
    CONTEXT_OFF_STATE,
    ERROR,
    OK,
    UNCONFIGURED,
    WARN,
    Health,
    NodeStatistics,
    Period,
    combined,
    result_array,
    result_values,
    transport_health,
)
from dmc_mapping.ros.diagnostics import PAUSED as PAUSED_STATE
from dmc_mapping.ros.frame_worker import OrderedWorker
from dmc_mapping.ros.image_conversion import DEFAULT_MAX_IMAGE_PIXELS
from dmc_mapping.ros.image_input import IMAGE_DEPTH, TRANSPORTS, ImageInput
from dmc_mapping.ros.map_topics import MapTopics
from dmc_mapping.ros.mapper_results import (
    MemorabilityResult,
    SceneResult,
    ScoredClasses,
    memorability_result,
    scene_result,
)
from dmc_mapping.ros.node_main import run_node
from dmc_mapping.ros.parameters import DataclassParameters, ParameterSet, ParamSpec, StartUpParameters
from dmc_mapping.ros.qos import DECISIONS_QOS, RESULT_QOS, SERVICE_QOS, latched_qos
from dmc_mapping.ros.sensor_subscription import SensorSubscription
from dmc_mapping.ros.stamp_join import Channel, JoinedFrame, SkipReason, StampJoin, required_channels
from dmc_mapping.ros.time_jump import TimeJumpDetector, Verdict, stamp_problem

NODE_NAME = "dmc_mapper_node"
#: skip reasons decided by the node itself (the join adds no_pose, no_scene, evicted, ...)
BAD_IMAGE = "bad_image"
PAUSED = "paused"
BAD_STAMP = "bad_stamp"
FUTURE_STAMP = str(SkipReason.FUTURE_STAMP)
MAP_WRITE_FAILED = "map_write_failed"
MAP_BUSY = "map_busy"
#: a keyframe kept until the localizer places this robot in the shared map frame (core.map_frame)
HELD_FOR_MAP_FRAME = "held_for_map_frame"
#: metadata key of the session whose odometry frame is the map's frame (the first mapper on it)
METADATA_FRAME_SESSION = "map_frame_session"
#: the deadline timer fires this long after a deadline, so the deadline has passed on the join's clock
DEADLINE_MARGIN_S = 0.002
#: a result channel whose last result is older than this does not come (WARN); one newer answers the
#: frames its node has time for (a network slower than the camera: a note)
RESULTS_COME_S = 10.0

#: Algorithm 1's thresholds: parameters named, described and ranged by SamplerParams's fields
SAMPLER = DataclassParameters(SamplerParams)

PARAMETERS: tuple[ParamSpec, ...] = (
    # --- inputs (fixed while mapping: topics are subscribed once) ---
    ParamSpec("image_topic", "camera/image_raw", "Camera topic (the compressed transport adds /compressed).",
              read_only=True),
    ParamSpec("image_transport", "auto", "auto: whichever of raw and compressed has publishers; raw: "
              "sensor_msgs/Image; compressed: sensor_msgs/CompressedImage.", choices=TRANSPORTS, read_only=True),
    ParamSpec("max_image_pixels", DEFAULT_MAX_IMAGE_PIXELS, "Frames larger than this (width x height, read from "
              "the header before decoding) are refused as bad_image.", min=1, max=2**31 - 1),
    ParamSpec("odom_topic", "odom", "nav_msgs/Odometry interpolated at each image stamp.", read_only=True),
    ParamSpec("scene_topic", "scene_classifier/scene", "Per-frame scene results (DiagnosticArray).", read_only=True),
    ParamSpec("memorability_topic", "memorability/score", "Per-frame memorability results (DiagnosticArray).",
              read_only=True),
    ParamSpec("scene_classes_topic", "scene_classifier/classes", "The scene classifier's latched state: 'context "
              "off' (no scene classes configured) means frames do not wait for scene results.", read_only=True),
    # --- map store ---
    ParamSpec("map_path", "maps/visual_map.db", "Map store written keyframe by keyframe: an SQLite file (one "
              "mapper each), or postgresql://user@host:port/db?map=NAME, one map shared by a fleet.", read_only=True),
    ParamSpec("save_path", "", "Where ~/save_map writes a consistent copy of the map (an SQLite map file, while "
              "mapping goes on); empty: fold the write-ahead log into map_path itself."),
    ParamSpec("save_overwrite", False, "~/save_map may replace an existing file at save_path that is not a map "
              "(a map there is always replaced; devices and the live map's own files never are)."),
    ParamSpec("reset_discards", False, "~/reset deletes the map's keyframes for good; false keeps the old map "
              "beside map_path as <name>.<time>.db."),
    ParamSpec("map_mode", "append", "append: open or create the map and add to it; create: refuse an existing "
              "non-empty map.", choices=("append", "create"), read_only=True),
    ParamSpec("image_format", "zstd", "How keyframe images are stored: zstd (lossless, fastest to write), "
              "png (lossless, viewable as a file), jpeg (lossy).",
              choices=IMAGE_FORMATS, read_only=True),
    ParamSpec("keyframe_history", 100, "Keyframes a late subscriber of visual_map/keyframes receives "
              "(transient local depth); the map store keeps them all.", min=1, max=10000, read_only=True),
    ParamSpec("map_queue_size", 100, "Frames that may wait for their decision while the map file is busy; "
              "beyond this a frame is answered map_busy at once.", min=1, max=100000, read_only=True),
    ParamSpec("map_busy_timeout_s", 2.0, "Seconds a keyframe write waits for another process's lock on the map "
              "file (or for a map store server to come back, reconnecting) before the frame is answered map_busy.",
              min=0.01, max=600.0, read_only=True),
    ParamSpec("map_frame_policy", "auto", "Where keyframe poses go. odometry: as they come (this robot's odometry "
              "is the map frame); localize: when the map already holds another session's keyframes, hold new "
              "ones until the localizer's confident matches fit one map <- odom, then write them in the map frame; "
              "auto: localize for a postgresql:// map, odometry for a file.", choices=("auto", "localize", "odometry"),
              read_only=True),
    ParamSpec("map_frame_topic", "localizer/map_to_odom", "The localizer's confident map->odom corrections "
              "(geometry_msgs/TransformStamped) that place a joining robot in the map frame.", read_only=True),
    ParamSpec("map_frame_match_topic", "localizer/match", "The localizer's matches (DiagnosticArray): a "
              "correction is used with its match (the image's stamp, the keyframe matched).", read_only=True),
    ParamSpec("map_frame_confirmations", DEFAULT_CONFIRMATIONS, "Confident matches at least that the fitted "
              "map <- odom must agree with (within map_frame_agreement_m) before a joining robot writes keyframes.",
              min=2, max=1000, read_only=True),
    ParamSpec("map_frame_agreement_m", DEFAULT_AGREEMENT_M, "Metres within which a match's position agrees with "
              "the fit (an inlier), and which a refinement may move an inlier by.", min=0.01, max=1000.0,
              read_only=True),
    ParamSpec("map_frame_travel_m", DEFAULT_TRAVEL_M, "Metres of driving the agreeing matches must span (a "
              "localizer stuck on one keyframe gives positions that stay put while the robot drives).",
              min=0.0, max=10000.0, read_only=True),
    ParamSpec("map_frame_heading_stddev_rad", DEFAULT_HEADING_STDDEV_RAD, "The fit's heading standard deviation "
              "(the position error over the matches' baseline) at most before keyframes are written.",
              min=0.0001, max=3.2, read_only=True),
    ParamSpec("map_frame_max_held", DEFAULT_MAX_HELD, "Keyframes held while waiting for the map frame; beyond "
              "this the oldest is dropped (counted held_dropped).", min=1, max=100000, read_only=True),
    # --- Algorithm 1 ---
    *SAMPLER.specs(),
    # --- joining and robustness ---
    ParamSpec("join_timeout_s", 2.0, "Wall seconds a frame waits for its results and pose (wall time, so any "
              "replay rate works); then it is decided by the branches it has inputs for, or skipped without a "
              "pose.", min=0.05, max=600.0),
    ParamSpec("join_pose_wait_s", 0.1, "Wall seconds a frame with all its results waits for odometry past its "
              "stamp (an interpolated pose) before it takes the last pose held; lock-step replays rely on it.",
              min=0.0, max=60.0),
    ParamSpec("join_max_frames", 60, "Frames that may wait for results at once; beyond this the oldest stops "
              "waiting (decided, or skipped as evicted without a pose).", min=1, max=10000),
    ParamSpec("require_all_results", False, "Strict: wait for both scene and memorability results whatever "
              "the strategy and skip a frame that lacks one; false decides such a frame by the branches it has "
              "inputs for (distance coverage never depends on the networks)."),
    ParamSpec("max_future_s", 10.0, "Images and results stamped further ahead of the newest odometry (odometry: "
              "of the node's clock) are refused as future_stamp; 0 disables.", min=0.0, max=1.0e9),
    ParamSpec("max_jump_m", DEFAULT_MAX_JUMP_M, "Odometry steps longer than this (m) are skipped as glitches.",
              min=0.001, max=1.0e6),
    ParamSpec("time_jump_reset_s", 2.0, "Image or odometry stamps this many seconds older than the newest, "
              "three in a row, mean time restarted (a looped bag): trajectory, join and sampler restart; a "
              "lone one is stale and skipped. Stamps (results' too) this far ahead wait until three agree (time "
              "leapt); a lone one is refused as future_stamp.", min=0.1, max=1.0e6),
    # --- visualisation ---
    ParamSpec("marker_scale", 1.0, "Diameter (m) of the keyframe spheres on visual_map/markers.",
              min=0.001, max=1000.0),
)  # fmt: skip
#: what the map and the subscriptions are made from: fixed while the node maps
START_UP = StartUpParameters(PARAMETERS)
#: the rules between the node's own parameters (Algorithm 1's come with SAMPLER)
RULES: tuple[Rule, ...] = (
    Rule("join_pose_wait_s <= join_timeout_s (a frame waits for odometry within its timeout)",
         ("join_pose_wait_s", "join_timeout_s"), lambda pose_wait, timeout: pose_wait <= timeout),
)


@dataclass(frozen=True)
class _Held:
    """An input held while its stamp is stale or far ahead: applied if time restarted (or leapt),
    dropped if it was stale, refused if it was a lone stamp ahead."""

    apply: Callable[[], None]
    drop: Callable[[], None]
    refuse: Callable[[], None]


@dataclass(frozen=True)
class CameraFrame:
    header: Header
    rgb: np.ndarray
    received_s: float  # monotonic arrival time: the decision latency on /diagnostics counts from here


class DmcMapperNode(Node):
    """Keyframe selection over joined frames, written to the map store, announced after the write."""

    #: a managed (lifecycle) node starts unconfigured and maps only between configure and cleanup
    MANAGED: ClassVar[bool] = False

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self._stats = NodeStatistics(self, rules=(transport_health, mapper_health, self._inputs_health))
        self._running = False
        self._context_off = False  # the scene classifier has no scene classes configured
        self._last_result_s: dict[Channel, float] = {}  # monotonic time of each channel's last result
        self._active = not self.MANAGED  # a managed node decides only while active
        self._params = ParameterSet(self, START_UP.specs(self.MANAGED), on_change=self._apply_parameters,
                                    validate=self._refusal, rules=RULES)  # fmt: skip
        if not self.MANAGED:
            self._start()
        else:
            self._stats.set_state("lifecycle", UNCONFIGURED)

    def _start(self) -> None:
        """Open the map and make the node's entities (at construction, or on configure)."""
        values = self._params.values
        self._sampler = KeyframeSampler(SAMPLER.build(values))
        self._trajectory = Trajectory(max_jump_m=float(values["max_jump_m"]))
        self._join: StampJoin[CameraFrame] = StampJoin(
            self._trajectory,
            self._required_channels(values, self._context_off),
            max_frames=int(values["join_max_frames"]),
            timeout_s=float(values["join_timeout_s"]),
            pose_wait_s=float(values["join_pose_wait_s"]),
            degrade=not values["require_all_results"],
            max_future_s=float(values["max_future_s"]),
            now_ns=self._clock_ns,
        )
        self._paused = False
        self._classes = ScoredClasses()  # what the scene classifier scores, learnt from its results
        self._odom_frame_id = "odom"
        # One clock for every input: a bag played again sends its odometry, images and results back together.
        self._time: TimeJumpDetector[_Held] = TimeJumpDetector(lambda: float(self._params["time_jump_reset_s"]),  # type: ignore[arg-type]
                                                               hold_ahead=True)  # fmt: skip
        self._map_path = map_location(str(values["map_path"]))
        self._session = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        self._map = self._open_map(values)
        try:
            self._alignment = self._map_frame_alignment(values)
        except BaseException:
            self._map.close()  # its writer lock with it: the node did not start
            raise
        # The sampler and the store belong to the decision worker; services take this lock to use them.
        self._decide_lock = threading.Lock()
        self._decisions = OrderedWorker(self._stats, f"{self.get_name()}_decisions", int(values["map_queue_size"]))
        self._map_topics = MapTopics(self, int(values["keyframe_history"]))
        self._load_existing_keyframes()
        self._decision_pub = self.create_publisher(DiagnosticArray, "visual_map/decisions", DECISIONS_QOS)

        self._image_input = ImageInput(
            self, str(values["image_topic"]), str(values["image_transport"]), self._on_image, self._stats,
            on_bad_image=lambda header, _reason: self._publish_skip(header, BAD_IMAGE, counted=True),
            max_image_pixels=lambda: int(self._params["max_image_pixels"]),  # type: ignore[call-overload]
        )  # fmt: skip
        self._odom_input = SensorSubscription(
            self, Odometry, str(values["odom_topic"]), self._on_odometry, IMAGE_DEPTH, on_change=self.get_logger().info
        )
        self._result_subscriptions = [
            self.create_subscription(DiagnosticArray, str(values["scene_topic"]), self._on_scene, RESULT_QOS),
            self.create_subscription(DiagnosticArray, str(values["memorability_topic"]), self._on_memorability,
                                     RESULT_QOS),
            self.create_subscription(DiagnosticArray, str(values["scene_classes_topic"]), self._on_scene_classes,
                                     latched_qos()),
        ]  # fmt: skip
        if self._alignment.state is not FrameState.OWN:
            self._corrections = CorrectionJoin()
            self._result_subscriptions += [
                self.create_subscription(TransformStamped, str(values["map_frame_topic"]), self._on_map_to_odom,
                                         RESULT_QOS),
                self.create_subscription(DiagnosticArray, str(values["map_frame_match_topic"]), self._on_match,
                                         RESULT_QOS),
            ]  # fmt: skip
        self._map_services = [
            self.create_service(Trigger, "~/save_map", self._on_save_map, qos_profile=SERVICE_QOS),
            self.create_service(Trigger, "~/reset", self._on_reset, qos_profile=SERVICE_QOS),
            self.create_service(SetBool, "~/pause", self._on_pause, qos_profile=SERVICE_QOS),
            self.create_service(Trigger, "~/republish_keyframes", self._on_republish_keyframes, qos_profile=SERVICE_QOS),
        ]
        # Armed only for the next deadline (a waiting frame's timeout or pose wait, a throttled view
        # update), so an idle mapper never wakes. Timeouts are wall time: the steady clock, even
        # under use_sim_time.
        self._deadline_timer = self.create_timer(
            1.0, self._drain, clock=Clock(clock_type=ClockType.STEADY_TIME), autostart=False
        )
        # The decision worker wakes the executor this way when it has new keyframes for the views.
        self._views_changed = self.create_guard_condition(self._drain)

        self._running = True
        self._publish_map_views()
        self._stats.set("keyframes", len(self._map))
        self._stats.set("map_frame", str(self._alignment.state))
        joining = (f"; holding keyframes until {values['map_frame_topic']} places this robot in the map's frame"
                   if self._alignment.state is FrameState.WAITING else "")  # fmt: skip
        self.get_logger().info(
            f"mapping {', '.join(self._image_input.topics)} + {self._odom_input.topic} into {self._map.location} "
            f"({len(self._map)} keyframes already there), strategy {self._sampler.params.strategy}{joining}"
        )

    # --- parameters -----------------------------------------------------------------------

    @staticmethod
    def _required_channels(values: dict[str, object], context_off: bool) -> frozenset[Channel]:
        """The results a frame waits for: the strategy's, less the scene when context is off by design
        (all of them under ``require_all_results``)."""
        if values["require_all_results"]:
            return frozenset(Channel)
        required = required_channels(str(values["strategy"]))
        return required - {Channel.SCENE} if context_off else required

    def _refusal(self, candidate: dict[str, object]) -> str | None:
        try:
            SAMPLER.build(candidate)
        except ValueError as error:
            return str(error)
        if getattr(self, "_running", False):  # a managed node between cleanup and configure may change these
            return START_UP.refusal(candidate, self._params.values)
        return None

    def _apply_parameters(self, changed: dict[str, object]) -> None:
        if not self._running:
            return  # read when the node is configured
        values = self._params.values
        if changed.keys() & SAMPLER.parameter_names:
            self._sampler.params = SAMPLER.build(values)
        self._join.required = self._required_channels(values, self._context_off)
        self._join.timeout_s = float(values["join_timeout_s"])
        self._join.pose_wait_s = float(values["join_pose_wait_s"])
        self._join.max_frames = int(values["join_max_frames"])
        self._join.degrade = not values["require_all_results"]
        self._join.max_future_s = float(values["max_future_s"])
        self._trajectory.max_jump_m = float(values["max_jump_m"])
        self._decisions.submit(self._store_parameters, always=True)
        self._drain()  # a shorter timeout or fewer required results may release waiting frames now

    def _store_parameters(self) -> None:
        self._record_metadata("parameters", dict(self._params.values))

    def _record_metadata(self, key: str, value: object) -> None:
        """Metadata describes the map; failing to write it must not stop the mapping."""
        try:
            self._map.set_metadata(key, value)
        except MapStoreError as error:
            self._stats.count("metadata_errors")
            self._stats.warn_throttled("metadata", f"could not record {key} in {self._map.location}: {error}")

    def _clock_ns(self) -> int:
        """The node's clock (sim time under use_sim_time): 0 until a sim clock has ticked."""
        return self.get_clock().now().nanoseconds

    # --- map store ------------------------------------------------------------------------

    def _open_map(self, values: dict[str, object], mode: str | None = None) -> MapStore:
        """The map store (this node its file's one writer); refused in one line (MapStoreError)."""
        store = open_map(
            self._map_path,
            mode=mode or str(values["map_mode"]),  # type: ignore[arg-type]
            image_format=str(values["image_format"]),
            busy_timeout_s=float(values["map_busy_timeout_s"]),  # type: ignore[arg-type]
            writer_lock=True,
        )
        try:
            store.set_metadata("parameters", dict(values))
        except BaseException:
            store.close()
            raise
        return store

    def _map_frame_alignment(self, values: dict[str, object]) -> MapFrameAlignment:
        """Whether this robot's odometry is the map's frame: it is on an empty map (the first mapper
        to claim the frame) or with map_frame_policy odometry; otherwise it waits for the localizer."""
        policy = str(values["map_frame_policy"])
        if policy == "auto":
            policy = "localize" if is_store_url(self._map_path) else "odometry"
        if policy == "odometry":
            join = False
        elif len(self._map) == 0:  # of two mappers starting on one empty map at once, one claims the frame
            join = self._map.set_metadata_once(METADATA_FRAME_SESSION, self._session) != self._session
        else:
            join = True
        return MapFrameAlignment(
            join_existing=join, confirmations=int(values["map_frame_confirmations"]),  # type: ignore[call-overload]
            agreement_m=float(values["map_frame_agreement_m"]),  # type: ignore[arg-type]
            travel_m=float(values["map_frame_travel_m"]),  # type: ignore[arg-type]
            heading_stddev_rad=float(values["map_frame_heading_stddev_rad"]),  # type: ignore[arg-type]
            max_held=int(values["map_frame_max_held"]),  # type: ignore[call-overload]
        )

    def _load_existing_keyframes(self) -> None:
        """An appended map shows its earlier keyframes on visual_map/path and markers too."""
        self._odom_frame_id = str(self._map.metadata().get(METADATA_POSE_FRAME, self._odom_frame_id))
        for keyframe in self._map.iter_keyframes(with_images=False):
            self._map_topics.remember(keyframe, self._odom_frame_id)

    # --- inputs ---------------------------------------------------------------------------

    def _on_image(self, header: Header, rgb: np.ndarray) -> None:
        stamp_ns = stamp_to_ns(header.stamp)
        if self._paused or not self._active:
            self._publish_skip(header, PAUSED)
            return
        if problem := stamp_problem(header.stamp):
            self._stats.warn_throttled(BAD_STAMP, f"skipping an image: {problem}")
            self._publish_skip(header, BAD_STAMP)
            return
        frame = CameraFrame(header, rgb, time.monotonic())
        self._in_time("image", stamp_ns, lambda: self._join.add_image(stamp_ns, frame),
                      lambda: self._publish_skip(header, str(SkipReason.OUT_OF_ORDER)),
                      lambda: self._refuse_ahead("image", header))  # fmt: skip

    def _on_odometry(self, msg: Odometry) -> None:
        self._stats.count("odom_in")
        if problem := stamp_problem(msg.header.stamp):
            self._stats.count(f"odom_skipped_{BAD_STAMP}")
            self._stats.warn_throttled("odom_stamp", f"skipping odometry: {problem}")
            return
        sample = odometry_to_pose(msg)
        clock_ns = self._clock_ns()
        max_future_s = float(self._params["max_future_s"])  # type: ignore[arg-type]
        if max_future_s > 0 and clock_ns and sample.stamp_ns - clock_ns > max_future_s * 1e9:
            self._stats.count("odom_skipped_future_stamp")
            self._stats.warn_throttled(
                "odom_future", f"odometry stamped {(sample.stamp_ns - clock_ns) / 1e9:.1f} s ahead of this node's clock "
                "skipped (max_future_s; with a bag's clock, set use_sim_time)"
            )  # fmt: skip
            return
        self._in_time("odometry", sample.stamp_ns, lambda: self._add_odometry(msg.header.frame_id, sample),
                      lambda: self._stats.count("odom_skipped_stale"),
                      lambda: self._refuse_ahead("odom"))  # fmt: skip

    def _add_odometry(self, frame_id: str, sample: PoseSample) -> None:
        if self._join.add_pose(sample):
            if frame_id and frame_id != self._odom_frame_id and self._alignment.state is FrameState.OWN:
                self._odom_frame_id = frame_id
                self._decisions.submit(lambda: self._record_metadata(METADATA_POSE_FRAME, frame_id), always=True)
        else:
            skipped = dict(self._trajectory.skipped)
            for reason, count in skipped.items():
                self._stats.set(f"odom_skipped_{reason}", count)
            self._stats.warn_throttled("odometry", f"skipping odometry samples on {frame_id!r}: {skipped}")

    def _on_scene(self, msg: DiagnosticArray) -> None:
        self._on_result(Channel.SCENE, msg, lambda message, values: self._classes.checked(scene_result(message, values)))

    def _on_memorability(self, msg: DiagnosticArray) -> None:
        self._on_result(Channel.MEMORABILITY, msg, memorability_result)

    def _on_scene_classes(self, msg: DiagnosticArray) -> None:
        """The scene classifier's latched state: context off by design stops frames waiting for scene results."""
        try:
            state, values = result_values(msg)
        except ValueError:
            return
        if scored := frozenset(key.removeprefix("class/") for key in values if key.startswith("class/")):
            self._classes.announce(scored)  # the classes its results must score
        context_off = state == CONTEXT_OFF_STATE
        if context_off == self._context_off:
            return
        self._context_off = context_off
        source = msg.status[0].name
        if context_off:
            self.get_logger().info(f"{CONTEXT_OFF.message} ({source}): keyframes are chosen without context")
        else:
            self.get_logger().info(f"context on: {source} {state}")
        self._join.required = self._required_channels(self._params.values, context_off)
        self._drain()  # frames waiting for a scene result that will not come go now

    def _inputs_health(self, period: Period) -> Health | None:
        """What the inputs say: paused, context off by design, a result channel nobody publishes (off,
        OK: the mapper was started without that node), one whose node answers only the frames it has
        time for (OK: a network slower than the camera; its node reports its queue) or one whose
        results do not come (WARN)."""
        if not self._running:
            return None
        findings = [PAUSED_STATE] if self._paused else []
        topics = {Channel.SCENE: str(self._params["scene_topic"]),
                  Channel.MEMORABILITY: str(self._params["memorability_topic"])}  # fmt: skip
        for channel in Channel:
            if channel is Channel.SCENE and self._context_off:
                findings.append(CONTEXT_OFF)
            elif count := period.deltas.get(f"decided_without_{channel}", 0):
                if time.monotonic() - self._last_result_s.get(channel, -math.inf) < RESULTS_COME_S:
                    findings.append(Health(OK, f"{count} frames decided without a {channel} result (its node "
                                               "answers the frames it has time for)"))  # fmt: skip
                elif self.count_publishers(topics[channel]):
                    findings.append(Health(WARN, f"{count} frames decided without a {channel} result: none came"))
                else:
                    findings.append(Health(OK, f"{'context' if channel is Channel.SCENE else channel} off: nothing "
                                               f"publishes {self.resolve_topic_name(topics[channel])}"))  # fmt: skip
        return combined(findings) if findings else None

    def _on_result(self, channel: Channel, msg: DiagnosticArray, parse) -> None:
        """A result checked at the boundary (``bad_<channel>_result``, logged at most every few seconds)."""
        try:
            result = parse(*result_values(msg))
        except ValueError as error:
            self._stats.count(f"bad_{channel}_result")
            self._stats.warn_throttled(f"bad_{channel}", f"ignoring a {channel} result: {error}")
            return
        if problem := stamp_problem(msg.header.stamp):
            self._stats.count(f"bad_{channel}_result")
            self._stats.warn_throttled(f"bad_{channel}", f"ignoring a {channel} result: {problem}")
            return
        self._stats.count(f"{channel}_results")
        self._last_result_s[channel] = time.monotonic()
        stamp_ns = stamp_to_ns(msg.header.stamp)
        apply = lambda: self._join.add_result(channel, stamp_ns, result)  # noqa: E731
        if self._time.pending or self._time.ahead(stamp_ns, "image"):
            # a bag played again: its results go back with its images and odometry; a result far ahead
            # of every image is held like such an image, and refused unless time really leapt
            self._in_time("image", stamp_ns, apply, lambda: self._stats.count("stale_result"),
                          lambda: self._refuse_ahead(f"{channel}_result"))  # fmt: skip
        else:  # a result describes a frame already seen: seconds late under load is late, not time going back
            apply()
            self._drain()

    def _in_time(self, stream: str, stamp_ns: int, apply: Callable[[], None], drop: Callable[[], None],
                 refuse: Callable[[], None]) -> None:  # fmt: skip
        """Apply an input now, or hold it while its stamp is stale or far ahead (``ros.time_jump``): a
        restart of time applies what was held in the new time, a leap ahead applies what agreed with
        it, and the next current stamp drops what was stale and refuses what was alone ahead. A stamp
        beyond ``max_future_s`` goes to the join, which refuses it, and never becomes the newest."""
        if self._join.too_far_ahead(stamp_ns):
            apply()
        else:
            outcome = self._time.observe(stamp_ns, _Held(apply, drop, refuse), stream)
            for held in outcome.dropped:
                held.drop()
            for held in outcome.refused:
                held.refuse()
            if outcome.verdict is Verdict.RESTART:
                self._restart_time()
            if outcome.verdict in (Verdict.RESTART, Verdict.LEAP):
                for held in outcome.released:
                    held.apply()
            elif outcome.verdict is Verdict.CURRENT:
                apply()
        self._drain()

    def _refuse_ahead(self, kind: str, header: Header | None = None) -> None:
        """A lone stamp far ahead of its stream (a clock error, a bogus message): refused and counted
        (an image answered ``future_stamp``, else ``<kind>_skipped_future_stamp``), so it neither
        becomes the newest stamp nor is decided before the real frames after it."""
        self._stats.warn_throttled(FUTURE_STAMP, f"refused {kind.replace('_', ' ')} stamped more than time_jump_reset_s "
                                                 "ahead of its stream (no stamps after it agreed)")  # fmt: skip
        if header is not None:
            self._publish_skip(header, FUTURE_STAMP)
        else:
            self._stats.count(f"{kind}_skipped_{FUTURE_STAMP}")

    def _restart_time(self) -> None:
        """Time restarted: start the join and the sampler afresh; the map keeps its keyframes."""
        self._stats.count("time_jumps")
        self.get_logger().warning("time jumped back (a bag played again?): restarting the trajectory and the join "
                                  "(the map keeps its keyframes)")  # fmt: skip
        for frame in self._join.flush():
            self._submit(frame)
        self._join.reset()
        self._decisions.submit(self._sampler.reset, always=True)
        self._decisions.submit(self._restart_map_frame, always=True)

    # --- decisions ------------------------------------------------------------------------

    def _drain(self) -> None:
        """Hand what the join releases to the decision worker, publish the views if due, and wake
        again at the next deadline."""
        for frame in self._join.drain():
            self._submit(frame)
        self._stats.set("pending", len(self._join))
        for key, count in self._join.counters.items():  # overtaken, timeout, held_pose, late_result, ...
            self._stats.set(f"join_{key}", count)
        self._map_topics.publish_views_if_due(self._odom_frame_id, float(self._params["marker_scale"]))  # type: ignore[arg-type]
        self._arm_deadline_timer()

    def _submit(self, frame: JoinedFrame[CameraFrame]) -> None:
        """Queue a frame for its decision; a full queue (the map file is busy) answers it at once."""
        if not frame.ready:
            self._publish_skip(frame.image.header, str(frame.skip_reason), frame.missing)
        elif not self._decisions.submit(lambda: self._process(frame)):
            self._stats.warn_throttled(MAP_BUSY, f"{self._map_path} is busy: frames answered {MAP_BUSY}")
            self._publish_skip(frame.image.header, MAP_BUSY)

    def _arm_deadline_timer(self) -> None:
        """Wake when something falls due without new input, or cancel the timer if nothing will."""
        deadlines = [self._join.next_deadline_s(), self._map_topics.views_due_s]
        due = [deadline for deadline in deadlines if deadline is not None]
        if not due:
            self._deadline_timer.cancel()
            return
        delay_s = max(min(due) - time.monotonic(), 0.0) + DEADLINE_MARGIN_S
        self._deadline_timer.timer_period_ns = int(delay_s * 1e9)
        self._deadline_timer.reset()

    def _process(self, frame: JoinedFrame[CameraFrame]) -> None:
        """Decide one ready frame and write it if accepted (decision worker thread)."""
        header = frame.image.header
        scene: SceneResult | None = frame.result(Channel.SCENE)
        memorability: MemorabilityResult | None = frame.result(Channel.MEMORABILITY)
        observation = Observation(
            path_position=float(frame.path_position),
            memorability=memorability.score if memorability else None,
            scene_class=scene.label if scene else None,
            scene_score=scene.score if scene else None,
        )
        with self._decide_lock:
            before = copy.copy(self._sampler)
            decision = self._sampler.decide(observation)
            keyframe_id: int | None = None
            if decision.accepted:
                keyframe = self._keyframe(frame, observation, decision)
                if self._alignment.state is FrameState.WAITING:
                    self._hold_keyframe(frame, keyframe)
                    self._publish_skip(header, HELD_FOR_MAP_FRAME, frame.missing)
                    return
                try:
                    keyframe_id = self._store_keyframe(keyframe)
                except (MapStoreError, ValueError) as error:
                    self._sampler = before  # the frame never became a keyframe: distances count from the last one
                    self._publish_skip(header, self._write_failure(error))
                    return
        self._stats.count("processed")
        for name in frame.missing:  # decided by the branches that had their inputs
            self._stats.count(f"decided_without_{name}")
        if keyframe_id is not None:
            self._announce_keyframe(frame, keyframe, keyframe_id)
        self._stats.count("accepted" if decision.accepted else "rejected")
        self._publish_decision(header, observation, decision, keyframe_id, frame.missing)
        self._stats.record_latency(time.monotonic() - frame.image.received_s)

    def _keyframe(self, frame: JoinedFrame[CameraFrame], observation: Observation, decision: Decision) -> Keyframe:
        pose = frame.pose
        return Keyframe(
            stamp_ns=frame.stamp_ns,
            frame_id=frame.image.header.frame_id,
            position=pose.position,
            orientation=pose.orientation,
            scene_class=observation.scene_class or UNCLASSIFIED,
            score=math.nan if observation.scene_score is None else observation.scene_score,
            memorability=math.nan if observation.memorability is None else observation.memorability,
            reason=str(decision.reason),
            distance_since_last=decision.distance_since_last,
            path_position=observation.path_position,
            image=frame.image.rgb,
            robot=self.get_namespace(),
            session=self._session,
        )

    def _store_keyframe(self, keyframe: Keyframe) -> int:
        """Write a keyframe in the map frame (decision worker, under the decide lock); store counters to /diagnostics."""
        keyframe.position, keyframe.orientation = self._alignment.to_map(keyframe.position, keyframe.orientation)
        try:
            keyframe_id = self._map.append(keyframe)
            self._alignment.wrote(keyframe_id)  # the localizer matching it is this robot's own fit fed back
            return keyframe_id
        finally:
            for key, count in self._map.counters().items():  # a server store's reconnects, as counters
                self._stats.count(f"store_{key}", count - self._stats.get(f"store_{key}"))

    def _write_failure(self, error: Exception) -> str:
        """The skip reason of a keyframe that was not written, logged (a changed file as an error, once per change)."""
        if isinstance(error, MapFileChangedError):
            if not self._stats.get("map_file_changed"):
                self.get_logger().error(str(error))
            self._stats.count("map_file_changed")
            return MAP_WRITE_FAILED
        reason = MAP_BUSY if isinstance(error, MapBusyError) else MAP_WRITE_FAILED
        self._stats.warn_throttled(reason, f"could not write a keyframe to {self._map.location}: {error}")
        return reason

    # --- one map frame for the fleet ------------------------------------------------------

    def _hold_keyframe(self, frame: JoinedFrame[CameraFrame], keyframe: Keyframe) -> None:
        """Keep a keyframe until the localizer places this robot in the map frame (decision worker)."""
        if self._alignment.hold((frame, keyframe)) is not None:
            self._stats.count("held_dropped")
            self._stats.warn_throttled("held_dropped", f"no map frame yet: dropping the oldest held keyframe "
                                       f"(map_frame_max_held {self._alignment.max_held})")  # fmt: skip
        self._stats.set("held", self._alignment.held)

    def _on_map_to_odom(self, msg: TransformStamped) -> None:
        t, q = msg.transform.translation, msg.transform.rotation
        try:
            correction = RigidTransform((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))
        except ValueError as error:
            self._stats.count("bad_map_to_odom")
            self._stats.warn_throttled("bad_map_to_odom", f"ignoring a map->odom correction: {error}")
            return
        self._use_match(self._corrections.add_correction(stamp_to_ns(msg.header.stamp), correction))

    def _on_match(self, msg: DiagnosticArray) -> None:
        query_stamp_ns = stamp_to_ns(msg.header.stamp)
        for status in msg.status:
            try:
                match = confident_match({kv.key: kv.value for kv in status.values})
            except ValueError as error:
                self._stats.count("bad_localizer_match")
                self._stats.warn_throttled("bad_localizer_match", f"ignoring a localizer match: {error}")
                continue
            if match is not None:
                self._use_match(self._corrections.add_match(match[0], query_stamp_ns, match[1]))

    def _use_match(self, matched: MatchedCorrection | None) -> None:
        """A confident match with its correction: where this robot was in its odometry at the matched
        image's stamp and in the map then, a pair for the fit."""
        if matched is None:
            return
        pose = self._trajectory.pose_at(matched.query_stamp_ns)
        travelled = self._trajectory.path_position_at(matched.query_stamp_ns)
        if pose is None or travelled is None:
            self._stats.count("map_frame_match_without_odometry")
            return
        in_map = matched.map_to_odom.compose(RigidTransform(pose.position)).translation
        pair = FramePair(pose.position, in_map, travelled)
        self._decisions.submit(lambda: self._observe_match(pair, matched.keyframe_id), always=True)

    def _observe_match(self, pair: FramePair, keyframe_id: int) -> None:
        """A pair for the fit (decision worker): once it is good enough, the held keyframes are written."""
        with self._decide_lock:
            aligned = self._alignment.observe(pair, keyframe_id)
            self._map_frame_diagnostics()
            if not aligned:
                return
            held = self._alignment.release()
            fit = self._alignment.fit
            self.get_logger().info(f"localized in the map's frame ({fit.inliers} matches over {fit.travel_m:.0f} m, "
                                   f"heading +-{fit.heading_stddev_rad:.3f} rad): writing the {len(held)} held "
                                   "keyframes")  # fmt: skip
            written = []
            for frame, keyframe in held:
                try:
                    written.append((frame, keyframe, self._store_keyframe(keyframe)))
                except (MapStoreError, ValueError) as error:
                    self._stats.count("held_write_failed")
                    self._write_failure(error)
            self._stats.set("held", 0)
        for frame, keyframe, keyframe_id in written:
            self._announce_keyframe(frame, keyframe, keyframe_id)

    def _restart_map_frame(self) -> None:
        """Time restarted (decision worker): the fit was of the odometry before; a joining robot waits again."""
        with self._decide_lock:
            self._alignment.restart()
            self._map_frame_diagnostics()

    def _map_frame_diagnostics(self) -> None:
        for key, value in self._alignment.diagnostics().items():
            self._stats.set(key, value)

    def _announce_keyframe(self, frame: JoinedFrame[CameraFrame], keyframe: Keyframe, keyframe_id: int) -> None:
        self._map_topics.announce(frame.image.header, keyframe, self._odom_frame_id)
        self._stats.set("keyframes", len(self._map_topics))
        self._views_changed.trigger()  # the executor publishes the views when they are due

    def _publish_decision(
        self,
        header: Header,
        observation: Observation,
        decision: Decision,
        keyframe_id: int | None,
        missing: tuple[str, ...] = (),
    ) -> None:
        values = {
            "accepted": decision.accepted,
            "reason": str(decision.reason),
            "keyframe_id": "" if keyframe_id is None else keyframe_id,
            "distance_since_last": decision.distance_since_last,
            "path_position": observation.path_position,
            "scene_class": observation.scene_class or "",
            "scene_score": "" if observation.scene_score is None else observation.scene_score,
            "biased_score": "" if decision.biased_score is None else decision.biased_score,
            "memorability": "" if observation.memorability is None else observation.memorability,
            "strategy": str(self._sampler.params.strategy),
            "missing": ",".join(missing),  # results the decision was made without
        }
        message = "accepted" if decision.accepted else "rejected"
        self._decision_pub.publish(result_array(header, NODE_NAME, message, values))

    def _publish_skip(self, header: Header, reason: str, missing: tuple[str, ...] = (), counted: bool = False) -> None:
        """A frame that was not decided still gets its decision message (a replay waits for it);
        ``counted``: its ``skipped_<reason>`` was counted where it was refused."""
        if not counted:
            self._stats.count(f"skipped_{reason}")
        values = {"accepted": False, "reason": reason, "keyframe_id": "", "missing": ",".join(missing)}
        self._decision_pub.publish(result_array(header, NODE_NAME, "skipped", values))

    # --- map views ------------------------------------------------------------------------

    def _publish_map_views(self) -> None:
        self._map_topics.publish_views(self._odom_frame_id, float(self._params["marker_scale"]))  # type: ignore[arg-type]

    # --- services -------------------------------------------------------------------------

    @contextmanager
    def _store_turn(self) -> Iterator[None]:
        """The store for a service call, or MapBusyError after ``map_busy_timeout_s``: a keyframe write
        waiting for another process's lock must not hold the executor, and every request after this
        one, behind it."""
        if not self._decide_lock.acquire(timeout=float(self._params["map_busy_timeout_s"])):  # type: ignore[arg-type]
            raise MapBusyError(f"{self._map_path} is busy (a keyframe write waits for the file); try again")
        try:
            yield
        finally:
            self._decide_lock.release()

    def _on_save_map(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Every keyframe is already committed. Saving records the parameters and then either folds the
        WAL into the map file (``save_path`` empty: a plain copy of the file is then complete) or writes
        a consistent copy to ``save_path`` with SQLite's backup API while mapping goes on."""
        save_path = str(self._params["save_path"])
        try:
            with self._store_turn():
                self._map.set_metadata("parameters", dict(self._params.values))
                if save_path:
                    self._map.backup_to(Path(save_path).expanduser(), overwrite=bool(self._params["save_overwrite"]))
                else:
                    self._map.checkpoint()
                count = len(self._map)
        except (MapStoreError, OSError) as error:
            response.success = False
            response.message = str(error)
            return response
        response.success = True
        response.message = f"{count} keyframes in {save_path or self._map.location}"
        return response

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Start the map again; the old one is kept as a timestamped backup unless ``reset_discards``. A map
        file deleted or replaced underneath is re-created at ``map_path`` (the backup keeps what had been
        committed to it). A fleet's map on a server is not one robot's to clear: refused."""
        if is_store_url(self._map_path):
            response.success = False
            response.message = f"{self._map.location} is a fleet's shared map: one robot does not reset it"
            return response
        backup = None if self._params["reset_discards"] else reset_backup_path(self._map_path)  # type: ignore[arg-type]
        try:
            with self._store_turn():
                if backup is not None:
                    self._map.backup_to(backup, replace=False)
                if self._map.identity_changed():
                    self._map.close()
                    self._map = self._open_map(self._params.values, mode="append")
                    self._stats.count("map_recreated")
                else:
                    self._map.clear()
                self._map.set_metadata(METADATA_FRAME_SESSION, self._session)  # this run's odometry defines the frame
                self._sampler.reset()
        except (MapStoreError, OSError) as error:
            response.success = False
            response.message = f"could not reset {self._map_path}: {error}"
            return response
        self._map_topics.clear()
        self._map_topics.forget_keyframes()
        self._publish_map_views()
        self._stats.count("resets")
        self._stats.set("keyframes", 0)
        response.success = True
        kept = f"the old map is kept in {backup}" if backup else "the old map is discarded (reset_discards)"
        response.message = f"cleared {self._map_path} ({kept}); the next frame starts the map again"
        self.get_logger().info(response.message)
        return response

    def _on_republish_keyframes(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Every stored keyframe again on the three keyframe topics, oldest first, for a consumer that
        needs the whole map (a late subscriber gets only the last ``keyframe_history``)."""
        count = 0
        try:
            for keyframe in self._map.iter_keyframes():
                header = Header(stamp=ns_to_stamp(keyframe.stamp_ns), frame_id=keyframe.frame_id)
                self._map_topics.publish_keyframe(header, keyframe, self._odom_frame_id)
                count += 1
        except MapStoreError as error:
            response.success, response.message = False, f"after {count} keyframes: {error}"
            return response
        response.success, response.message = True, f"republished {count} keyframes"
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        """Pause or resume an active node; an inactive managed node is its lifecycle's to start."""
        if not self._active:
            response.success = False
            response.message = "refused: the node is inactive (lifecycle); activate it to map, then ~/pause applies"
            self.get_logger().warning(f"~/pause {str(bool(request.data)).lower()} {response.message}")
            return response
        self._paused = bool(request.data)
        response.success = True
        response.message = "paused: frames are counted, not decided" if self._paused else "mapping"
        self.get_logger().info(response.message)
        return response

    def _stop(self) -> None:
        """Close the store and remove the node's entities (destroy, or cleanup). Frames still waiting are
        decided first while they can still be announced; after a shutdown (Ctrl-C) nothing can be
        published, so they are dropped, never stored unannounced."""
        self._running = False
        pending = [frame for frame in self._join.flush() if frame.ready]
        if self.context.ok():
            self._decisions.stop()
            try:
                for frame in pending:
                    self._process(frame)
                self._publish_map_views()
            except Exception as error:  # Ctrl-C can close the context under us (rclpy's private RCLError)
                self.get_logger().info(f"shutting down: could not announce the last frames: {error}")
        else:
            dropped = self._decisions.discard() + len(pending)
            self._decisions.stop()
            if dropped:
                self.get_logger().info(f"shutting down: {dropped} frames were still waiting for their decision")
        with self._decide_lock:
            self._map.close()
            if self._alignment.held:
                self.get_logger().warning(f"stopping before the localizer placed this robot in the map's frame: "
                                          f"{self._alignment.held} held keyframes were never written")  # fmt: skip
        if not self.context.ok():
            return  # the node goes with its context
        self._image_input.destroy()
        self._odom_input.destroy()
        for subscription in self._result_subscriptions:
            self.destroy_subscription(subscription)
        for service in self._map_services:
            self.destroy_service(service)
        self._map_topics.destroy()
        self.destroy_publisher(self._decision_pub)
        self.destroy_timer(self._deadline_timer)
        self.destroy_guard_condition(self._views_changed)

    def destroy_node(self) -> None:
        if self._running:
            self._stop()
        super().destroy_node()


def reset_backup_path(map_path: Path) -> Path:
    """Where ``~/reset`` keeps the map it clears: beside it, named by the time of the reset, with a
    number added when that name is taken (two resets in one second keep both maps)."""
    stem = f"{map_path.stem}.{time.strftime('%Y%m%d-%H%M%S')}"
    suffix = map_path.suffix or ".db"
    candidate, number = map_path.with_name(stem + suffix), 1
    while candidate.exists():
        number += 1
        candidate = map_path.with_name(f"{stem}-{number}{suffix}")
    return candidate


def mapper_health(period: Period) -> Health | None:
    """The mapper's findings about its map and poses: write failures are errors; a busy map and frames
    without odometry are warnings (the result channels are the node's ``_inputs_health``)."""
    deltas = period.deltas
    if deltas.get("map_file_changed", 0):
        return Health(ERROR, "the map file was deleted or replaced: nothing is written (~/reset re-creates it)")
    if deltas.get(f"skipped_{MAP_WRITE_FAILED}", 0):
        return Health(ERROR, f"{deltas[f'skipped_{MAP_WRITE_FAILED}']} keyframes could not be written")
    findings = []
    if count := deltas.get("store_reconnects", 0):
        findings.append(f"reconnected to the map store {count} times")
    if count := deltas.get("held_dropped", 0):
        findings.append(f"not localized in the map's frame: {count} held keyframes dropped")
    if count := deltas.get(f"skipped_{HELD_FOR_MAP_FRAME}", 0):
        findings.append(f"{count} keyframes held until the localizer places this robot in the map's frame")
    if deltas.get(f"skipped_{MAP_BUSY}", 0):
        findings.append(f"map file busy: {deltas[f'skipped_{MAP_BUSY}']} frames answered {MAP_BUSY}")
    if count := deltas.get(f"skipped_{SkipReason.NO_POSE}", 0):
        findings.append(f"{count} frames without odometry")
    return Health(WARN, "; ".join(findings)) if findings else None


def main(args: list[str] | None = None) -> int:
    return run_node(DmcMapperNode, NODE_NAME, args, refused=(MapStoreError,))


if __name__ == "__main__":
    raise SystemExit(main())
