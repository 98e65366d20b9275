"""localizer_node: matches live camera frames against the visual map, which it follows as it grows.

The map comes from the mapper (``map_source``): ``file`` follows the map store at ``map_path`` (the
file the mapper writes: new keyframes are indexed within ``map_poll_s``; or a map store server's
URL, followed by its commit notifications; a replaced file or a ``~/reset`` is noticed and the map
reloaded; ``~/reload_map`` reloads at once); ``topics`` follows
the mapper's latched ``visual_map/keyframes`` + ``visual_map/keyframe_info`` (and
``visual_map/path``, which tells a reset); ``auto`` (default) takes the file when ``map_path``
exists at start-up (``dmc-mapping run``, the launch file: one map for both nodes) and the topics
otherwise (a mapper on another machine). ``follow_live_map`` is the deprecated name of
``map_source: topics``. Keyframes with non-finite or absurd poses are refused where they enter.

Each processed frame gives ``localizer/match`` (id, distance, margin, class, window, why the match
is or is not confident, the covariance's terms; stamped with the query image) and what a
navigation stack reads (``core.pose_estimate``): ``localizer/pose``, the robot's pose in
``map_frame`` carried by odometry to the newest odometry sample (the node waits up to
``odom_wait_s`` for odometry at or past the image stamp; a pose that cannot be carried is counted
with the reason), with a covariance that accounts for the keyframe offset, the tracking belief's
spread, the distance past the map's end and the distance driven; ``localizer/map_to_odom``, the
correction of a confident match; and, where ``tf2_ros`` is importable (a full ROS install), the
same map→odom broadcast on /tf (``publish_tf``), re-sent with every frame.
``initialpose`` (RViz's 2D Pose Estimate) restarts tracking around the keyframe nearest it, when
it lies on the map (within its own σ plus the keyframe spacing of a keyframe). Every name is
relative (``__ns`` moves them). With ``prior: tracking`` (default) a route filter over the map's
path follows the robot from its odometry; ``prior: none`` searches globally.

``localizer_lifecycle_node`` is the managed variant (``LocalizerLifecycleNode``, its own module): configure loads
the descriptor and the map and subscribes, activate starts localizing, deactivate pauses (frames are
dropped, counted ``skipped_inactive``), cleanup lets the map go; ``map_path`` and the other start-up
parameters may change between cleanup and configure.

Frames go through a latest-only queue: the node always works on the newest frame, drops counted.
A missing, empty or unreadable map never stops the node: /diagnostics says it is waiting for a map.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from dmc_mapping.core.descriptor_index import (
    FAISS_INDEXES,
    DescriptorIndex,
    MapDescriptors,
    build_index,
    keyframe_refusal,
)
from dmc_mapping.core.localization import (
    Localizer,
    Prior,
    SearchParams,
    WindowUnit,
    frontier_refusal,
    min_confident_keyframes,
)
from dmc_mapping.core.map_follow import Change, FollowLatency, MapStoreFollower, follower_for
from dmc_mapping.core.parameters import Rule
from dmc_mapping.core.place_descriptors import (
    LOCALIZATION_PATCHNORM,
    Describer,
    Metric,
    PatchNormParams,
    PcaProjection,
)
from dmc_mapping.core.pose_estimate import PoseEstimate, UncertaintyParams, estimate_pose
from dmc_mapping.core.postgres_map import display_url
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import is_store_url, map_location
from dmc_mapping.models.backbone_spec import BACKBONE_NAMES, DEFAULT_BACKBONE, TORCHVISION_PREFIX
from dmc_mapping.models.inference_backends import BACKENDS, PRECISIONS
from dmc_mapping.models.model_options import DEVICE_HELP, PREPROCESSINGS, device_refusal
from dmc_mapping.ros.diagnostics import (
    OK,
    Health,
    NodeStatistics,
    Period,
    map_too_small,
    result_values,
    transport_health,
    waiting_for_map,
)
from dmc_mapping.ros.frame_worker import LatestFrameWorker
from dmc_mapping.ros.image_conversion import DEFAULT_MAX_IMAGE_PIXELS, ImageConversionError, image_to_rgb
from dmc_mapping.ros.image_input import IMAGE_DEPTH, TRANSPORTS, create_image_subscription
from dmc_mapping.ros.live_keyframes import KeyframeRefused, LiveKeyframes, keyframe_pose_values
from dmc_mapping.ros.localizer_outputs import TF2_AVAILABLE, LocalizerOutputs, match_values, not_carried_reason
from dmc_mapping.ros.node_main import run_node
from dmc_mapping.ros.odometry_input import Motion, OdometryTracker, frame_key
from dmc_mapping.ros.parameters import DataclassParameters, ParameterSet, ParamSpec, StartUpParameters
from dmc_mapping.ros.qos import INITIAL_POSE_QOS, SERVICE_QOS, latched_qos
from dmc_mapping.ros.sensor_subscription import SensorSubscription

NODE_NAME = "localizer_node"
#: map_source: where the map comes from
MAP_SOURCES = ("auto", "file", "topics")
#: the map counts as growing (a mapper is adding keyframes: the robot may be at its frontier) this long
#: after keyframes were last appended while following it
MAP_GROWING_S = 30.0
#: REP 105 frame names, used when the odometry does not name its own frames
DEFAULT_ODOM_FRAME = "odom"
DEFAULT_BASE_FRAME = "base_link"
#: the priors a live robot has: the paper's known place exists only in evaluations
LIVE_PRIORS = (Prior.TRACKING.value, Prior.NONE.value)
#: a dummy frame described at load to learn the descriptor's length (a map of another length is refused)
PROBE_IMAGE_SHAPE = (64, 64, 3)

#: the search settings a live robot tunes, named, described and ranged by SearchParams's fields
SEARCH = DataclassParameters(
    SearchParams,
    fields=("prior", "window", "window_unit", "sequence_length", "velocity_min", "velocity_max", "min_margin",
            "exclusion", "contrast_radius"),
    overrides={"prior": {"choices": LIVE_PRIORS}},
)  # fmt: skip
#: the patchnorm thumbnail, from PatchNormParams's fields, with the localization defaults
PATCHNORM = DataclassParameters(PatchNormParams, prefix="patchnorm_", overrides={
    "patch": {"default": LOCALIZATION_PATCHNORM.patch}, "clahe": {"default": LOCALIZATION_PATCHNORM.clahe}})
#: the pose covariance's terms a user sets (the inflation keeps its default)
UNCERTAINTY = DataclassParameters(UncertaintyParams, names={"keyframe_stddev_m": "pose_stddev_m"},
                                  fields=("keyframe_stddev_m", "odom_drift"))  # fmt: skip
#: parameters that change the stored descriptor or its index: a change re-describes the map
DESCRIPTOR_FIELDS = ("descriptor", *sorted(PATCHNORM.parameter_names), "cnn_backbone", "cnn_checkpoint", "cnn_layers",
                     "gem_p", "preprocessing", "metric", "pca_dim", "pca_whiten", "device", "inference_backend",
                     "precision", "faiss_threshold", "faiss_index")  # fmt: skip


@dataclass(frozen=True)
class Deprecated:
    """An old parameter name, still declared (a params file or launch file that sets it keeps working)."""

    spec: ParamSpec
    replacement: str
    translate: Callable[[object], object | None]  # its value as the replacement's (None: nothing to apply)


#: old parameter names: accepted with a warning naming what replaced them
DEPRECATED = (
    Deprecated(ParamSpec("follow_live_map", False, "Deprecated: map_source topics.", read_only=True),
               "map_source", lambda value: "topics" if value else None),
    Deprecated(ParamSpec("map_retry_s", 5.0, "Deprecated: map_poll_s (the map file is followed).", min=0.1,
                         max=3600.0), "map_poll_s", float),
)  # fmt: skip


def effective_values(values: dict[str, object], defaults: dict[str, object]) -> tuple[dict[str, object], list[str]]:
    """The values with each deprecated parameter that was set (differs from its default) applied to
    its replacement, unless that was set too; and one warning per deprecated parameter set."""
    effective, warnings = dict(values), []
    for old in DEPRECATED:
        value = values[old.spec.name]
        if value == old.spec.default:
            continue
        translated = old.translate(value)
        if values[old.replacement] != defaults[old.replacement]:
            warnings.append(f"{old.spec.name} is deprecated and ignored: {old.replacement} is set "
                            f"({values[old.replacement]!r})")  # fmt: skip
        elif translated is not None:
            effective[old.replacement] = translated
            warnings.append(f"{old.spec.name} is deprecated: use {old.replacement}: {translated!r} instead")
    return effective, warnings


PARAMETERS: tuple[ParamSpec, ...] = (
    # --- the map ---
    ParamSpec("map_path", "maps/visual_map.db", "Map store to localize against and follow (map_source file; "
              "reload at once with ~/reload_map)."),
    ParamSpec("map_source", "auto", "Where the map comes from, followed as the mapper grows it: file (map_path, "
              "looked at every map_poll_s), topics (the mapper's visual_map/keyframes + keyframe_info), auto (file "
              "when map_path exists at start-up, else topics).", choices=MAP_SOURCES, read_only=True),
    ParamSpec("map_poll_s", 0.5, "map_source file: seconds between looks at map_path for new keyframes, a "
              "replaced or reset map, or a missing map appearing (a server map is followed by its commit "
              "notifications: only looked at again this often while it cannot be read).", min=0.05, max=3600.0),
    ParamSpec("keyframe_history", 1000, "map_source topics: transient-local depth asked of the keyframe topics "
              "(the mapper keeps keyframe_history of them for late joiners).", min=1, max=100000, read_only=True),
    ParamSpec("store_descriptors", True, "Write descriptors computed when a map file is loaded whole back into "
              "it, so the next load is instant (keyframes followed later are only read)."),
    *(old.spec for old in DEPRECATED),
    ParamSpec("map_frame", "map", "REP 105 map frame: frame_id of localizer/pose and parent of map_to_odom (the "
              "frame the map's keyframe poses were recorded in, whatever it was called while mapping)."),
    ParamSpec("odom_frame", "", "Child frame of map_to_odom; empty: the odometry's header frame_id (else odom). "
              "Odometry in another frame is counted odom_other_frame."),
    ParamSpec("base_frame", "", "The robot frame localizer/pose locates; empty: the odometry's child_frame_id "
              "(else base_link). Odometry of another child frame is counted odom_other_frame."),
    ParamSpec("publish_tf", TF2_AVAILABLE, "Broadcast map->odom on /tf (needs tf2_ros: a full ROS install; "
              "localizer/map_to_odom is published either way).", read_only=True),
    ParamSpec("transform_tolerance_s", 0.5, "map->odom on /tf is stamped this far ahead, as amcl does, so "
              "lookups at the newest odometry succeed between frames.", min=0.0, max=10.0),
    # --- descriptor ---
    ParamSpec("descriptor", "patchnorm", "patchnorm: SeqSLAM thumbnails (no model); cnn: GeM-pooled backbone "
              "features.", choices=("patchnorm", "cnn")),
    *PATCHNORM.specs(),
    ParamSpec("cnn_backbone", DEFAULT_BACKBONE, f"cnn: backbone ({', '.join(BACKBONE_NAMES)}, "
              f"{TORCHVISION_PREFIX}<arch>)."),
    ParamSpec("cnn_checkpoint", "", "cnn: checkpoint file for torchvision:<arch> backbones."),
    ParamSpec("cnn_layers", ["layer4"], "cnn: backbone stages pooled and concatenated (layer3, layer4)."),
    ParamSpec("gem_p", 3.0, "cnn: GeM pooling exponent (1 = average pooling).", min=1.0, max=100.0),
    ParamSpec("preprocessing", "resmem", "cnn: input preprocessing; resmem shares the memorability node's pass.",
              choices=PREPROCESSINGS),
    ParamSpec("metric", "cosine", "cnn: descriptor distance (patchnorm always uses mean absolute difference).",
              choices=("cosine", "euclidean")),
    ParamSpec("pca_dim", 0, "cnn: reduce descriptors by a PCA fitted on the map (0 = off; file maps only).",
              min=0, max=8192),
    ParamSpec("pca_whiten", False, "cnn: whiten the PCA components."),
    ParamSpec("device", "auto", f"cnn: inference device, {DEVICE_HELP}."),
    ParamSpec("inference_backend", "auto", "cnn: what runs the trunk: auto (OpenVINO on a CPU, torch on CUDA), "
              "torch, openvino, onnxruntime; the same as the other nodes' shares their pass.", choices=BACKENDS),
    ParamSpec("precision", "auto", "cnn: auto (BF16 where OpenVINO reports it and the accuracy budget holds, FP32 "
              "otherwise), fp32, bf16, or int8 (OpenVINO, only if export-models found it within budget).",
              choices=PRECISIONS),
    ParamSpec("threads", 0, "cnn: torch threads (0 = torch default).", min=0, max=256, read_only=True),
    # --- search ---
    *SEARCH.specs(),
    ParamSpec("faiss_threshold", 50000, "Map size from which global single-frame search uses faiss (0 = never).",
              min=0, max=10**9),
    ParamSpec("faiss_index", "sq8", "faiss candidates from 8-bit codes (sq8, a quarter of the memory traffic) or "
              "exhaustive floats (flat); both re-ranked exactly.", choices=FAISS_INDEXES),
    # --- inputs ---
    ParamSpec("image_topic", "camera/image_raw", "Camera topic (the compressed transport adds /compressed).",
              read_only=True),
    ParamSpec("image_transport", "auto", "auto: whichever of raw and compressed has publishers; raw: "
              "sensor_msgs/Image; compressed: sensor_msgs/CompressedImage.",
              choices=TRANSPORTS, read_only=True),
    ParamSpec("max_image_pixels", DEFAULT_MAX_IMAGE_PIXELS, "Frames larger than this (width x height, read from "
              "the header before decoding) are refused as bad_image.", min=1, max=2**31 - 1),
    ParamSpec("odom_topic", "odom", "nav_msgs/Odometry: distance travelled predicts the search window.",
              read_only=True),
    *UNCERTAINTY.specs(),
    ParamSpec("odom_wait_s", 0.5, "Wall seconds a frame waits for odometry at or past its stamp before its pose "
              "is carried from the last odometry held (odometry and camera are separate streams; no wait while "
              "odometry is silent).", min=0.0, max=10.0),
    ParamSpec("time_jump_reset_s", 2.0, "Odometry this many seconds older than the newest means time restarted "
              "(a looped bag): trajectory and tracking restart.", min=0.1, max=1.0e6),
)  # fmt: skip


#: start-up parameters: read-only on the plain node, changeable between cleanup and configure on the managed one
START_UP = StartUpParameters(PARAMETERS)
#: the rules between the node's own parameters (the search's and the thumbnail's come with SEARCH and PATCHNORM)
RULES: tuple[Rule, ...] = (
    Rule("map_frame names a frame", ("map_frame",), bool),
    Rule(f"map_frame differs from odom_frame ({DEFAULT_ODOM_FRAME} when empty): map->odom connects two frames",
         ("map_frame", "odom_frame"), lambda map_frame, odom_frame: map_frame != (odom_frame or DEFAULT_ODOM_FRAME)),
    Rule(f"base_frame ({DEFAULT_BASE_FRAME} when empty) differs from map_frame and odom_frame",
         ("base_frame", "map_frame", "odom_frame"), lambda base_frame, map_frame, odom_frame:
         (base_frame or DEFAULT_BASE_FRAME) not in (map_frame, odom_frame or DEFAULT_ODOM_FRAME)),
    Rule("window > 2 * exclusion + 1 keyframes, or 0 (global): a confident match needs a runner-up outside its "
         "exclusion zone", ("window", "window_unit", "exclusion"),
         lambda window, unit, exclusion: window == 0 or unit != "keyframes" or window > 2 * exclusion + 1),
)  # fmt: skip


def map_health(period: Period) -> Health | None:
    """What the map lets the node do: wait for one (WARN, with what it waits for), localize on one
    too small to tell places apart (WARN), or search it all every frame (OK, said)."""
    values = period.values
    size = int(values.get("map_keyframes", 0) or 0)
    if size == 0:
        return waiting_for_map(str(values.get("map_status", "none loaded yet")))
    needed = int(values.get("map_min_keyframes", 0) or 0)
    if size < needed:
        return map_too_small(size, needed, "a confident match")
    window = int(values.get("map_window_keyframes", 0) or 0)
    if 0 < size <= window:
        return Health(OK, f"localizing: the map's {size} keyframes are within the search window ({window}): "
                          "every search is global")  # fmt: skip
    return None


def create_describer_for(values: dict[str, object]) -> Describer:
    """The describer the parameters name; cnn imports torch and loads the backbone (shared engine)."""
    from dmc_mapping.models.descriptors import CnnDescriptorParams, create_describer

    patchnorm = PATCHNORM.build(values)
    cnn = CnnDescriptorParams(
        backbone=str(values["cnn_backbone"]),
        checkpoint_path=str(values["cnn_checkpoint"]),
        layers=tuple(str(layer) for layer in values["cnn_layers"]),  # type: ignore[union-attr]
        gem_p=float(values["gem_p"]),  # type: ignore[arg-type]
        preprocessing=str(values["preprocessing"]),
        metric=Metric(str(values["metric"])),
    )
    return create_describer(
        str(values["descriptor"]), patchnorm=patchnorm, cnn=cnn, device=str(values["device"]),
        threads=int(values["threads"]),  # type: ignore[arg-type]
        backend=str(values["inference_backend"]), precision=str(values["precision"]),
    )


@dataclass
class _MapState:
    """Everything a query needs, swapped as a whole when a map (re)loads."""

    describer: Describer
    localizer: Localizer
    orientations: list[tuple[float, float, float, float] | None]  # per index row
    stamps: list[int]  # per index row: the keyframe's image stamp (visual_map/path names keyframes by it)
    pca: PcaProjection | None
    source: str  # the map file, or "topics"


@dataclass(frozen=True)
class _Query:
    header: Header
    rgb: np.ndarray


class LocalizerNode(Node):
    """Per-frame place recognition against the visual map, with odometry-predicted search windows."""

    #: a managed (lifecycle) node starts unconfigured and localizes only while active
    MANAGED: ClassVar[bool] = False

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self._stats = NodeStatistics(self, rules=(transport_health, map_health))
        self._params = ParameterSet(self, START_UP.specs(self.MANAGED), on_change=self._apply_parameters,
                                    validate=self._refusal, rules=RULES)  # fmt: skip
        self._state_lock = threading.Lock()  # guards _state, _describer
        self._load_lock = threading.Lock()  # one map load at a time
        self._running = False
        self._active = not self.MANAGED
        if not self.MANAGED:
            self._start()

    # --- lifetime ---------------------------------------------------------------------------

    def _start(self) -> None:
        """Load the descriptor, choose the map source and make the node's entities (at construction, or on configure)."""
        values = self._effective_values()
        self._source = self._choose_source(values)
        self._state: _MapState | None = None
        self._describer: Describer | None = None
        self._odom_frames = (DEFAULT_ODOM_FRAME, DEFAULT_BASE_FRAME)  # as the odometry names them
        self._odometry = OdometryTracker(
            self._stats, lambda: float(self._params["time_jump_reset_s"]), on_restart=self._restart_tracking  # type: ignore[arg-type]
        )
        self._outputs = LocalizerOutputs(self, bool(values["publish_tf"]))
        self._worker: LatestFrameWorker[_Query] = LatestFrameWorker(self._process, self._stats, "localizer")
        self._build_describer()
        self._update_search_gauges()
        self._initial_pose_input = self.create_subscription(
            PoseWithCovarianceStamped, "initialpose", self._on_initial_pose, INITIAL_POSE_QOS
        )
        self._reload_service = self.create_service(Trigger, "~/reload_map", self._on_reload_map, qos_profile=SERVICE_QOS)
        self._follower: MapStoreFollower | None = None
        self._follow_latency = FollowLatency()
        self._follow_thread: threading.Thread | None = None
        self._live_keyframes: LiveKeyframes | None = None
        self._path_input = None
        self._stopping = threading.Event()
        self._look_now = threading.Event()
        self._grew_at = -math.inf  # monotonic time the map last grew (keyframes appended while following it)
        if self._source == "topics":
            self._seen_ids: set[int] = set()
            self._stats.set("map_status", "no keyframes on visual_map/keyframes yet")
            self._live_keyframes = LiveKeyframes(self, self._stats, int(values["keyframe_history"]), self._index_keyframe)
            self._path_input = self.create_subscription(PathMsg, "visual_map/path", self._on_map_path, latched_qos(1))
            source = "the mapper's visual_map/keyframes"
            if int(values["pca_dim"]) > 0:
                self.get_logger().warning("pca_dim is ignored for map_source topics (PCA is fitted on a whole map file)")
        else:
            self._follow_thread = threading.Thread(target=self._follow, name=f"{self.get_name()}-map", daemon=True)
            self._follow_file_once()  # the map is there when the constructor returns, if it exists
            self._follow_thread.start()
            source = f"the map {display_url(str(values['map_path']))}"
        self._odom_input = SensorSubscription(self, Odometry, str(values["odom_topic"]), self._on_odometry, IMAGE_DEPTH)
        self._image_input = create_image_subscription(
            self, str(values["image_topic"]), str(values["image_transport"]), self._on_image, self._stats,
            max_image_pixels=lambda: int(self._params["max_image_pixels"]),  # type: ignore[call-overload]
        )  # fmt: skip
        self._running = True
        self.get_logger().info(
            f"localizing {values['image_topic']} ({values['image_transport']}) against {source} "
            f"(map_source {values['map_source']}) with {values['descriptor']} descriptors, prior {values['prior']}, "
            f"window {values['window']:g} {values['window_unit']}, sequence {values['sequence_length']}"
        )

    def _effective_values(self) -> dict[str, object]:
        """The parameters with the deprecated names applied (each one set is warned about once)."""
        defaults = {spec.name: spec.default for spec in PARAMETERS}
        values, warnings = effective_values(self._params.values, defaults)
        for warning in warnings:
            self.get_logger().warning(warning)
        return values

    def _choose_source(self, values: dict[str, object]) -> str:
        """file or topics; auto takes the file when map_path exists (one map shared with a mapper on this machine)."""
        source = str(values["map_source"])
        if source != "auto":
            return source
        path = map_location(str(values["map_path"]))
        chosen = "file" if is_store_url(path) or Path(path).exists() else "topics"
        where = display_url(str(path))
        why = f"{where} exists" if chosen == "file" else f"{where} does not exist: following the mapper's topics"
        self.get_logger().info(f"map_source auto: {chosen} ({why})")
        return chosen

    def _stop(self) -> None:
        """Stop the workers and remove the node's entities (destroy, or cleanup); the map is let go."""
        self._running = False
        self._stopping.set()
        self._look_now.set()
        self._odometry.close()
        self._worker.stop()
        if self._follow_thread is not None:
            self._follow_thread.join(10.0)
        if self._follower is not None:
            self._follower.close()
        if self._live_keyframes is not None:
            self._live_keyframes.destroy()
        with self._state_lock:
            self._state = None
        if not self.context.ok():
            return  # the node goes with its context
        self._image_input.destroy()
        self._odom_input.destroy()
        self.destroy_subscription(self._initial_pose_input)
        if self._path_input is not None:
            self.destroy_subscription(self._path_input)
        self._outputs.destroy()
        self.destroy_service(self._reload_service)
        self._stats.set("map_keyframes", 0)

    # --- parameters -----------------------------------------------------------------------

    def _refusal(self, candidate: dict[str, object]) -> str | None:
        try:
            SEARCH.build(candidate)
            PATCHNORM.build(candidate)
        except ValueError as error:
            return str(error)
        if not candidate["cnn_layers"]:
            return "cnn_layers must name at least one layer"
        if (reason := device_refusal(str(candidate["device"]))) is not None:
            return reason
        running = getattr(self, "_running", False)  # a managed node between cleanup and configure may change them
        if running and (reason := START_UP.refusal(candidate, self._params.values)) is not None:
            return reason
        if running and self._source == "topics" and any(candidate[f] != self._params.values[f] for f in DESCRIPTOR_FIELDS):
            return "a map from the topics cannot be re-described at run time (its images are not kept): restart the node"
        return None

    def _apply_parameters(self, changed: dict[str, object]) -> None:
        """Applied at once while running; an unconfigured managed node takes them at configure."""
        if not self._running:
            return
        values = self._params.values
        if changed.keys() & SEARCH.parameter_names:
            with self._state_lock:
                if self._state is not None:
                    self._state.localizer.params = SEARCH.build(values)
            self._update_search_gauges()
        if changed.keys() & set(DESCRIPTOR_FIELDS):
            self._build_describer()
        if changed.keys() & {*DESCRIPTOR_FIELDS, "map_path", "store_descriptors"} and self._source == "file":
            self._load_map(wait=True)
        if changed.keys() & {"map_poll_s", "map_retry_s"}:
            self._look_now.set()

    def _update_search_gauges(self) -> None:
        """What map_health compares the map with: the keyframes a confident match needs, and the window."""
        search = SEARCH.build(self._params.values)
        self._stats.set("map_min_keyframes", min_confident_keyframes(search.exclusion))
        keyframes = search.window_unit is WindowUnit.KEYFRAMES and search.window > 0
        self._stats.set("map_window_keyframes", round(search.window) if keyframes else 0)

    def _build_describer(self) -> None:
        """A describer that cannot be built (e.g. a missing checkpoint) is logged; the node stays up."""
        try:
            describer = create_describer_for(self._params.values)
        except Exception as error:  # CheckpointError, ValueError, RuntimeError (no cuda), OSError
            self.get_logger().error(f"cannot build the {self._params['descriptor']} descriptor: {error}")
            describer = None
        with self._state_lock:
            self._describer = describer
        self._stats.set("descriptor", describer.name if describer is not None else "none")

    # --- the map from a file ----------------------------------------------------------------

    def _poll_s(self) -> float:
        """map_poll_s, or the deprecated map_retry_s where only that was set."""
        defaults = {spec.name: spec.default for spec in PARAMETERS}
        return float(effective_values(self._params.values, defaults)[0]["map_poll_s"])  # type: ignore[arg-type]

    def _follow(self) -> None:
        """The follower thread: look at the map file every map_poll_s, at a server map when a commit is
        heard (at once when asked to)."""
        while not self._stopping.is_set():
            follower = self._follower
            if follower is None:
                self._look_now.wait(self._poll_s())
                self._look_now.clear()
            else:
                follower.wait(self._poll_s(), self._look_now)
            if not self._stopping.is_set():
                self._follow_file_once()

    def _follow_file_once(self) -> None:
        with self._load_lock:  # after a reload running now: what a server map's follower heard meanwhile waits
            self._follow_locked()

    def _load_map(self, wait: bool = False) -> tuple[bool, str]:
        """(success, message) of loading ``map_path`` whole; the previous map stays in use on failure.
        ``wait``: queue behind a load already running (new parameters must be applied) instead of skipping."""
        if self._source != "file":
            return False, ("map_source topics: the index follows visual_map/keyframes; the mapper's "
                           "~/republish_keyframes sends the whole map again")  # fmt: skip
        if not self._load_lock.acquire(blocking=wait):
            return False, "a map load is already running"
        try:
            if self._follower is not None:
                self._follower.forget()
            return self._follow_locked()
        finally:
            self._load_lock.release()

    def _follow_locked(self) -> tuple[bool, str]:
        """One look at the map file: load it whole, append what is new, or say why not."""
        values = self._params.values
        with self._state_lock:
            describer = self._describer
        if describer is None:
            return self._map_unavailable(f"no {values['descriptor']} descriptor (see the error above)")
        path = map_location(str(values["map_path"]))
        follower = self._follower
        if follower is None or follower.path != path:
            if follower is not None:
                follower.close()
            follower = self._follower = follower_for(path, describer, bool(values["store_descriptors"]))
        elif follower.describer is not describer:
            follower.describer = describer
            follower.forget()
        follower.store_descriptors = bool(values["store_descriptors"])
        update = follower.poll()
        if update.reconnects:
            self._stats.count("store_reconnects", update.reconnects)
        where = follower.location  # a server's URL without its password
        if update.change in (Change.MISSING, Change.FAILED):
            return self._map_unavailable(update.message)
        if update.change is Change.NONE:
            return True, f"map {where}: no new keyframes"
        rows = update.rows
        assert rows is not None
        for reason in rows.skipped:
            self._stats.count("map_keyframes_refused")
            self.get_logger().warning(f"map {where}: left out {reason}")
        if update.change is Change.APPENDED:
            appended = self._append_rows(rows, describer, where)
            if appended[0] and update.committed_at is not None:
                self._record_follow_latency(time.time() - update.committed_at)
            return appended
        ok, message = self._install_rows(rows, describer, where, update.message)
        if ok:
            self.get_logger().info(message)
        else:
            follower.forget()  # refused: look again next time (the settings may change)
            self._map_unavailable(message)
        return ok, message

    def _map_unavailable(self, message: str) -> tuple[bool, str]:
        """A map that cannot be used now: the one indexed stays; /diagnostics says what is awaited."""
        with self._state_lock:
            indexed = self._state is not None and len(self._state.localizer.index) > 0
        if not indexed:
            self._stats.set("map_status", message)
        self._stats.warn_throttled("map", f"{message}; looking again every {self._poll_s():g} s"
                                   + (" (the map loaded before stays in use)" if indexed else ""), 60.0)  # fmt: skip
        return False, message

    def _install_rows(self, rows: MapDescriptors, describer: Describer, path: str | Path, why: str) -> tuple[bool, str]:
        values = self._params.values
        expected = describer.describe([np.zeros(PROBE_IMAGE_SHAPE, dtype=np.uint8)]).shape[1]
        if len(rows) and rows.matrix.shape[1] != expected:
            return False, (f"map {path} refused: its {describer.name} descriptors have {rows.matrix.shape[1]} values, "
                           f"this descriptor gives {expected} (the map was described with other settings)")  # fmt: skip
        pca = None
        if len(rows) and int(values["pca_dim"]) > 0 and describer.metric is not Metric.MAD:
            try:
                pca = PcaProjection.fit(rows.matrix, int(values["pca_dim"]), bool(values["pca_whiten"]))
            except ValueError as error:
                self.get_logger().warning(f"PCA not applied: {error}")
        if len(rows):
            index = build_index(rows, describer.metric, pca, int(values["faiss_threshold"]), str(values["faiss_index"]))
        else:  # an empty map (just created, or reset): indexed as it grows
            index = DescriptorIndex(describer.metric, expected, int(values["faiss_threshold"]), str(values["faiss_index"]))
            self._stats.set("map_status", f"map {path} has no keyframes yet")
        orientations = [tuple(float(v) for v in q) for q in rows.orientations]
        self._install(describer, index, orientations, [], pca, str(path))  # type: ignore[arg-type]
        computed = f", computed {rows.computed} missing descriptors ({rows.stored} stored)" if rows.computed else ""
        return True, f"{why} map {path}: {len(rows)} keyframes, descriptor {describer.name}{computed}"

    def _append_rows(self, rows: MapDescriptors, describer: Describer, path: str | Path) -> tuple[bool, str]:
        """Keyframes the mapper committed since the last look, appended to the index in use."""
        with self._state_lock:
            state = self._state
            if state is None or state.describer is not describer or len(rows) == 0:
                return True, f"map {path}: nothing to append"
            matrix = state.pca.apply(rows.matrix) if state.pca is not None else rows.matrix
            if matrix.shape[1] != state.localizer.index.dim:
                return False, (f"map {path}: new keyframes have {matrix.shape[1]} descriptor values, the index "
                               f"{state.localizer.index.dim}")  # fmt: skip
            state.localizer.index.extend(rows.ids, matrix, rows.path_positions, rows.positions, rows.scene_classes)
            state.orientations.extend(tuple(float(v) for v in q) for q in rows.orientations)  # type: ignore[misc]
            size = len(state.localizer.index)
        self._grew_at = time.monotonic()
        self._stats.set("map_keyframes", size)
        self._stats.count("map_keyframes_followed", len(rows))
        return True, f"map {path}: {len(rows)} new keyframes ({size} in all)"

    def _record_follow_latency(self, seconds: np.ndarray) -> None:
        """A server map's keyframes: commit to in the index, on /diagnostics (map_follow_latency_ms_*)."""
        self._follow_latency.record(seconds.tolist())
        for name, value in self._follow_latency.figures().items():
            self._stats.set(f"map_follow_latency_ms_{name}", round(value, 1))
        self._stats.set("map_follow_latency_keyframes", len(self._follow_latency))

    def _install(self, describer, index: DescriptorIndex, orientations, stamps, pca, source: str) -> None:
        localizer = Localizer(index, SEARCH.build(self._params.values))
        with self._state_lock:
            self._state = _MapState(describer, localizer, orientations, stamps, pca, source)
        self._stats.set("map_keyframes", len(index))
        self._stats.set("map", source)

    def _on_reload_map(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self._load_map()
        return response

    # --- the map from the topics ------------------------------------------------------------

    def _index_keyframe(self, image: Image, info: DiagnosticArray) -> None:
        """One keyframe from the topics; a pose that is non-finite or absurd is refused (KeyframeRefused)."""
        label, values = result_values(info)
        try:
            keyframe_id = int(values["id"])
        except (KeyError, ValueError) as error:
            raise KeyframeRefused(f"keyframe_info without a valid id ({error})") from None
        if keyframe_id in self._seen_ids:
            return
        position, orientation, path_position, step = keyframe_pose_values(values)
        if path_position is None:  # an older mapper: chain the distances between keyframes (judged as one)
            path_position = self._chained_path(step or 0.0)
        if (reason := keyframe_refusal(position, orientation, path_position)) is not None:
            raise KeyframeRefused(f"keyframe {keyframe_id}: {reason}")
        with self._state_lock:
            describer, state = self._describer, self._state
        if describer is None:
            raise ValueError("no descriptor available")
        try:
            rgb = image_to_rgb(image)
        except ImageConversionError as error:
            raise ValueError(f"keyframe {keyframe_id}: {error}") from error
        vector = describer.describe_frame(frame_key(image.header), rgb)
        scene_class = values.get("scene_class", label)
        if state is None:
            index = DescriptorIndex(
                describer.metric, vector.shape[0], int(self._params["faiss_threshold"]), str(self._params["faiss_index"])
            )
            self._install(describer, index, [], [], None, "topics")
            with self._state_lock:
                state = self._state
        assert state is not None
        with self._state_lock:
            state.localizer.index.append(keyframe_id, vector, path_position, position, scene_class)
            state.orientations.append(orientation)  # type: ignore[arg-type]
            state.stamps.append(stamp_to_ns(image.header.stamp))
            size = len(state.localizer.index)
        self._grew_at = time.monotonic()
        self._seen_ids.add(keyframe_id)
        self._stats.set("map_keyframes", size)

    def _chained_path(self, step: float) -> float:
        with self._state_lock:
            state = self._state
            last = state.localizer.index.path_positions[-1] if state is not None and len(state.localizer.index) else 0.0
        return float(last) + step

    def _on_map_path(self, msg: PathMsg) -> None:
        """visual_map/path holds every keyframe of the mapper's map: when it no longer holds the first
        keyframe indexed, the mapper was reset (or restarted on a new map), and the keyframes that
        are not in it are dropped; keyframes on it that never arrived are counted."""
        stamps = {stamp_to_ns(pose.header.stamp) for pose in msg.poses}
        with self._state_lock:
            state = self._state
            if state is None or not state.stamps or state.stamps[0] in stamps:
                missing = len(stamps - set(state.stamps)) if state is not None else len(stamps)
                self._stats.set("map_keyframes_not_received", missing)
                return
            keep = [row for row, stamp in enumerate(state.stamps) if stamp in stamps]
            old = state.localizer.index
            index = DescriptorIndex(old.metric, old.dim, old.faiss_threshold, old.faiss_index)
            index.extend(old.ids[keep], old.matrix[keep], old.path_positions[keep], old.positions[keep],
                         [old.scene_classes[row] for row in keep])  # fmt: skip
            orientations = [state.orientations[row] for row in keep]
            kept_stamps = [state.stamps[row] for row in keep]
            dropped = len(state.stamps) - len(keep)
        self._install(state.describer, index, orientations, kept_stamps, None, "topics")
        self._seen_ids = {int(i) for i in index.ids}
        if not len(index):
            self._stats.set("map_status", "the mapper's map was reset: no keyframes on visual_map/keyframes yet")
        self._stats.count("map_resets")
        self.get_logger().info(f"the mapper's map was reset: {dropped} keyframes dropped, {len(index)} kept")

    # --- queries ----------------------------------------------------------------------------

    def _restart_tracking(self) -> None:
        """Odometry started again (a replayed bag): the predicted position means nothing now."""
        with self._state_lock:
            if self._state is not None:
                self._state.localizer.reset()
        self._outputs.forget_correction()  # it was against the odometry that just restarted

    def _on_odometry(self, msg: Odometry) -> None:
        """Odometry names the frames map->odom connects; odometry of other frames is counted, not mixed in."""
        frames = (msg.header.frame_id or DEFAULT_ODOM_FRAME, msg.child_frame_id or DEFAULT_BASE_FRAME)
        wanted = (str(self._params["odom_frame"]) or frames[0], str(self._params["base_frame"]) or frames[1])
        if frames != wanted:
            self._stats.count("odom_other_frame")
            self._stats.warn_throttled("odom_frame", f"odometry {frames[0]} -> {frames[1]} ignored: odom_frame and "
                                       f"base_frame say {wanted[0]} -> {wanted[1]}")  # fmt: skip
            return
        self._odom_frames = frames
        self._odometry.on_odometry(msg)
        self._outputs.resend_tf(stamp_to_ns(msg.header.stamp), float(self._params["transform_tolerance_s"]))  # type: ignore[arg-type]

    def _on_initial_pose(self, msg: PoseWithCovarianceStamped) -> None:
        """RViz's 2D Pose Estimate (or a GPS fix): tracking restarts around the keyframe nearest it,
        as amcl re-seeds its particles; its position spread is the prior's width. A pose that is not
        on the map (farther from every keyframe than its own σ plus the keyframe spacing there) is refused."""
        if (refusal := self._initial_pose_refusal(msg)) is not None:
            self._stats.count("initialpose_refused")
            self.get_logger().warning(f"initialpose refused: {refusal}")
            return
        p = msg.pose.pose.position
        position = (float(p.x), float(p.y), float(p.z))
        stddev = math.sqrt(max(float(msg.pose.covariance[0]), float(msg.pose.covariance[7])))
        stddev = stddev or float(self._params["pose_stddev_m"])  # type: ignore[arg-type]
        with self._state_lock:
            state = self._state
            if state is None or len(state.localizer.index) == 0:
                refusal = "no map loaded yet"
            else:
                index = state.localizer.index
                distances = np.linalg.norm(index.positions - np.asarray(position), axis=1)
                row = int(np.argmin(distances))
                spacing = state.localizer.spacing_at(row)
                if distances[row] > stddev + spacing:
                    refusal = (f"({position[0]:.1f}, {position[1]:.1f}) lies {distances[row]:.1f} m from the "
                               f"nearest keyframe, more than its σ {stddev:.1f} m plus the keyframe spacing "
                               f"{spacing:.1f} m")  # fmt: skip
                else:
                    state.localizer.reset()
                    state.localizer.narrow(position, max(stddev, 1e-3))
        if refusal is not None:
            self._stats.count("initialpose_refused")
            self.get_logger().warning(f"initialpose refused: {refusal}")
            return
        self._stats.count("initial_poses")
        self.get_logger().info(f"initial pose ({position[0]:.1f}, {position[1]:.1f}) +- {stddev:.1f} m: tracking restarted")

    def _initial_pose_refusal(self, msg: PoseWithCovarianceStamped) -> str | None:
        """Why an initialpose cannot be used before the map is consulted, or None."""
        frame = msg.header.frame_id or str(self._params["map_frame"])
        if frame != self._params["map_frame"]:
            return f"frame {frame!r}, map_frame is {self._params['map_frame']!r}"
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        if not all(math.isfinite(float(v)) for v in (p.x, p.y, p.z, q.x, q.y, q.z, q.w)):
            return "a non-finite pose"
        covariance = [float(v) for v in msg.pose.covariance]
        if not all(math.isfinite(v) for v in covariance) or covariance[0] < 0 or covariance[7] < 0:
            return "a non-finite or negative covariance"
        if self._params["prior"] != Prior.TRACKING.value:
            return "prior none searches the whole map every frame"
        return None

    def _on_image(self, header: Header, rgb: np.ndarray) -> None:
        if not self._active:
            self._stats.count("skipped_inactive")
            return
        self._worker.submit(_Query(header, rgb))

    def _process(self, query: _Query) -> None:
        started = time.perf_counter()
        with self._state_lock:
            state = self._state
        if state is None or len(state.localizer.index) == 0:
            self._stats.count("skipped_no_map")
            self._stats.warn_throttled("no_map", "no map keyframes yet: frames are not localized", 30.0)
            return
        stamp_ns = stamp_to_ns(query.header.stamp)
        try:
            descriptor = state.describer.describe_frame(frame_key(query.header), query.rgb)
        except ValueError as error:
            self._stats.count("skipped_bad_image")
            self._stats.warn_throttled("describe", f"cannot describe a frame: {error}")
            return
        if state.pca is not None:
            descriptor = state.pca.apply(descriptor[None, :])[0]
        motion = self._odometry.motion_at(stamp_ns, float(self._params["odom_wait_s"]))  # type: ignore[arg-type]
        if motion.path_position is None:
            self._stats.count("no_odometry")
        with self._state_lock:
            if self._state is not state:
                self._stats.count("skipped_map_changed")
                return
            try:
                result = state.localizer.localize(descriptor, motion.path_position)
            except ValueError as error:  # e.g. a live map whose keyframes have another descriptor length
                result = None
                self._stats.count("skipped_localize_error")
                self._stats.warn_throttled("localize", f"cannot localize a frame: {error}", 30.0)
            orientation = state.orientations[result.row] if result is not None else None
            tracking = state.localizer.tracking  # read under the lock: a live map may grow meanwhile
            map_size = len(state.localizer.index)
            newest_path = float(state.localizer.index.path_positions[-1]) if map_size else math.nan
        if result is None:
            return
        uncertainty = UNCERTAINTY.build(self._params.values)
        epoch = self._outputs.epoch  # before the motion: a restart after it makes the correction stale
        growing = time.monotonic() - self._grew_at <= MAP_GROWING_S and math.isfinite(result.peak_path)
        frontier = max(newest_path - result.peak_path, 0.0) if growing else 0.0
        if result.confident and (refusal := frontier_refusal(result, frontier)) is not None:
            result = replace(result, confident=False, reason=refusal)
        estimate = estimate_pose(result, orientation, stamp_ns, motion.composable, state.localizer.params.min_margin,
                                 uncertainty, frontier)  # fmt: skip
        self._count_carried(estimate, motion)
        map_frame = str(self._params["map_frame"])
        self._outputs.publish_pose(estimate, map_frame)
        self._publish_correction(estimate, result.confident, map_frame, epoch)
        values = match_values(result, estimate, str(state.localizer.params.prior), state.describer.name, motion,
                              map_size)  # fmt: skip
        self._outputs.publish_match(query.header, result.confident, values)
        self._stats.count("processed")
        self._stats.count("confident" if result.confident else "unconfident")
        if result.global_search:
            self._stats.count("global_searches")
        self._stats.set("tracking", tracking)
        self._stats.record_latency(time.perf_counter() - started)

    def _count_carried(self, estimate: PoseEstimate, motion: Motion) -> None:
        """pose_carried, or pose_not_carried_<reason>: what the goal of carrying every pose is measured by."""
        if estimate.carried:
            self._stats.count("pose_carried")
        else:
            self._stats.count(f"pose_not_carried_{not_carried_reason(motion)}")

    def _publish_correction(self, estimate: PoseEstimate, confident: bool, map_frame: str, epoch: int) -> None:
        if self._odom_frames[0] == map_frame:  # e.g. converted bags whose "odometry" is GPS in the map frame
            self._stats.warn_throttled("same_frame", f"the odometry is in {map_frame} already: no map->odom", 600.0)
            return
        tolerance_s = float(self._params["transform_tolerance_s"])  # type: ignore[arg-type]
        if self._outputs.publish_correction(estimate, confident, map_frame, self._odom_frames[0], tolerance_s, epoch):
            self._stats.count("corrections")

    def destroy_node(self) -> None:
        if self._running:
            self._stop()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(LocalizerNode, NODE_NAME, args)


if __name__ == "__main__":
    raise SystemExit(main())
