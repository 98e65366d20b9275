"""localizer_node: matches live camera frames against the visual map.

The map comes from a map store file (``map_path``, reloaded with ``~/reload_map``) or, with
``follow_live_map``, from the mapper's latched ``visual_map/keyframes`` + ``visual_map/keyframe_info``
as they arrive. Each processed frame gives ``localizer/match`` (id, distance, margin, class, window,
stamped with the query image) and what a navigation stack reads (``core.pose_estimate``):
``localizer/pose``, the robot's pose in ``map_frame`` (the matched keyframe's pose carried to the
newest odometry, stamped with it) with a covariance that grows with ambiguity and distance driven;
``localizer/map_to_odom``, the correction of a confident match; and, where ``tf2_ros`` is importable
(a full ROS install), the same map→odom broadcast on /tf (``publish_tf``), re-sent with every frame.
``initialpose`` (RViz's 2D Pose Estimate) restarts tracking around the keyframe nearest it. Every
name is relative (``__ns`` moves them).
With ``prior: tracking`` (default) a route filter over the map's path follows the robot from its
odometry and the belief's spread enters the pose's covariance; ``prior: none`` searches globally.

``localizer_lifecycle_node`` is the managed variant (``LocalizerLifecycleNode``, its own module): configure loads
the descriptor and the map and subscribes, activate starts localizing, deactivate pauses (frames are
dropped, counted ``skipped_inactive``), cleanup lets the map go; ``map_path`` and the other start-up
parameters may change between cleanup and configure.

Frames go through a latest-only queue: the node always works on the newest frame, drops counted.
A missing, empty or unreadable map never stops the node: it says so once, retries, and recovers.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from dmc_mapping.core.descriptor_index import FAISS_INDEXES, DescriptorIndex, build_index, load_map_descriptors
from dmc_mapping.core.localization import Localizer, Prior, SearchParams
from dmc_mapping.core.parameters import Rule
from dmc_mapping.core.place_descriptors import Describer, Metric, PatchNormParams, PcaProjection
from dmc_mapping.core.pose_estimate import PoseEstimate, UncertaintyParams, estimate_pose
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import MapStoreError, VisualMap
from dmc_mapping.models.backbone_spec import BACKBONE_NAMES, DEFAULT_BACKBONE, TORCHVISION_PREFIX
from dmc_mapping.models.inference_backends import BACKENDS, PRECISIONS
from dmc_mapping.models.model_options import DEVICE_HELP, PREPROCESSINGS, device_refusal
from dmc_mapping.ros.diagnostics import (
    WARN,
    Health,
    NodeStatistics,
    Period,
    parse_float,
    result_values,
    transport_health,
)
from dmc_mapping.ros.frame_worker import LatestFrameWorker
from dmc_mapping.ros.image_conversion import DEFAULT_MAX_IMAGE_PIXELS, ImageConversionError, image_to_rgb
from dmc_mapping.ros.image_input import IMAGE_DEPTH, TRANSPORTS, create_image_subscription
from dmc_mapping.ros.live_keyframes import LiveKeyframes
from dmc_mapping.ros.localizer_outputs import TF2_AVAILABLE, LocalizerOutputs, match_values
from dmc_mapping.ros.node_main import run_node
from dmc_mapping.ros.odometry_input import OdometryTracker, frame_key
from dmc_mapping.ros.parameters import DataclassParameters, ParameterSet, ParamSpec, StartUpParameters
from dmc_mapping.ros.qos import INITIAL_POSE_QOS
from dmc_mapping.ros.sensor_subscription import SensorSubscription

NODE_NAME = "localizer_node"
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
#: the patchnorm thumbnail, from PatchNormParams's fields
PATCHNORM = DataclassParameters(PatchNormParams, prefix="patchnorm_")
#: the pose covariance's terms a user sets (the inflation keeps its default)
UNCERTAINTY = DataclassParameters(UncertaintyParams, names={"keyframe_stddev_m": "pose_stddev_m"},
                                  fields=("keyframe_stddev_m", "odom_drift"))  # fmt: skip
#: parameters that change the stored descriptor or its index: a change re-describes the map
DESCRIPTOR_FIELDS = ("descriptor", *sorted(PATCHNORM.parameter_names), "cnn_backbone", "cnn_checkpoint", "cnn_layers",
                     "gem_p", "preprocessing", "metric", "pca_dim", "pca_whiten", "device", "inference_backend",
                     "precision", "faiss_threshold", "faiss_index")  # fmt: skip

PARAMETERS: tuple[ParamSpec, ...] = (
    # --- the map ---
    ParamSpec("map_path", "maps/visual_map.db", "Map store to localize against (reload with ~/reload_map)."),
    ParamSpec("follow_live_map", False, "Build the index from the mapper's /visual_map/keyframes and "
              "visual_map/keyframe_info as they arrive instead of reading map_path.", read_only=True),
    ParamSpec("keyframe_history", 1000, "Live map: transient-local depth asked of the keyframe topics (the "
              "mapper keeps keyframe_history of them for late joiners).", min=1, max=100000, read_only=True),
    ParamSpec("store_descriptors", True, "Write descriptors computed on load back into the map file, so the "
              "next load is instant."),
    ParamSpec("map_retry_s", 5.0, "Seconds between attempts to load a missing, empty or unreadable map.",
              min=0.1, max=3600.0),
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
    ParamSpec("precision", "fp32", "cnn: fp32, or int8 (OpenVINO, only if export-models found it within its "
              "accuracy budget).", choices=PRECISIONS),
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
    """Idle without a map to localize against (missing, empty or unreadable: the node retries)."""
    return None if period.values.get("map_keyframes") else Health(WARN, "idle: no map loaded yet")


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
    pca: PcaProjection | None
    source: str  # the map file, or "live"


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

    def _start(self) -> None:
        """Load the descriptor and the map and make the node's entities (at construction, or on configure)."""
        values = self._params.values
        self._live = bool(values["follow_live_map"])
        self._state: _MapState | None = None
        self._describer: Describer | None = None
        self._odom_frames = (DEFAULT_ODOM_FRAME, DEFAULT_BASE_FRAME)  # as the odometry names them
        self._odometry = OdometryTracker(
            self._stats, lambda: float(self._params["time_jump_reset_s"]), on_restart=self._restart_tracking  # type: ignore[arg-type]
        )
        self._outputs = LocalizerOutputs(self, bool(values["publish_tf"]))
        self._worker: LatestFrameWorker[_Query] = LatestFrameWorker(self._process, self._stats, "localizer")
        self._build_describer()
        self._initial_pose_input = self.create_subscription(
            PoseWithCovarianceStamped, "initialpose", self._on_initial_pose, INITIAL_POSE_QOS
        )
        self._reload_service = self._retry_timer = None
        if self._live:
            self._seen_ids: set[int] = set()
            self._live_keyframes = LiveKeyframes(self, self._stats, int(values["keyframe_history"]), self._index_keyframe)
            source = "the live map on /visual_map/keyframes"
            if int(values["pca_dim"]) > 0:
                self.get_logger().warning("pca_dim is ignored for a live map (PCA is fitted on a whole map file)")
        else:
            self._reload_service = self.create_service(Trigger, "~/reload_map", self._on_reload_map)
            self._retry_timer = self.create_timer(float(values["map_retry_s"]), self._retry_load)
            self._load_map()
            source = str(values["map_path"])

        self._odom_input = SensorSubscription(self, Odometry, str(values["odom_topic"]), self._on_odometry, IMAGE_DEPTH)
        self._image_input = create_image_subscription(
            self, str(values["image_topic"]), str(values["image_transport"]), self._on_image, self._stats,
            max_image_pixels=lambda: int(self._params["max_image_pixels"]),  # type: ignore[call-overload]
        )  # fmt: skip
        self._running = True
        self.get_logger().info(
            f"localizing {values['image_topic']} ({values['image_transport']}) against {source} "
            f"with {values['descriptor']} descriptors, prior {values['prior']}, "
            f"window {values['window']:g} {values['window_unit']}, "
            f"sequence {values['sequence_length']}"
        )

    def _stop(self) -> None:
        """Stop the worker and remove the node's entities (destroy, or cleanup); the map is let go."""
        self._running = False
        self._worker.stop()
        if self._live:
            self._live_keyframes.destroy()
        with self._state_lock:
            self._state = None
        if not self.context.ok():
            return  # the node goes with its context
        self._image_input.destroy()
        self._odom_input.destroy()
        self.destroy_subscription(self._initial_pose_input)
        self._outputs.destroy()
        if self._reload_service is not None:
            self.destroy_service(self._reload_service)
            self.destroy_timer(self._retry_timer)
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
        if running and self._live and any(candidate[f] != self._params.values[f] for f in DESCRIPTOR_FIELDS):
            return "a live map's descriptors cannot be changed at run time (its images are not kept): restart the node"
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
        if "map_retry_s" in changed and not self._live:
            self._retry_timer.cancel()
            self._retry_timer = self.create_timer(float(values["map_retry_s"]), self._retry_load)
        if changed.keys() & set(DESCRIPTOR_FIELDS):
            self._build_describer()
        if changed.keys() & {*DESCRIPTOR_FIELDS, "map_path"} and not self._live:
            self._load_map(wait=True)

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

    def _retry_load(self) -> None:
        with self._state_lock:
            loaded = self._state is not None and len(self._state.localizer.index) > 0
        if not loaded:
            self._load_map()

    def _load_map(self, wait: bool = False) -> tuple[bool, str]:
        """(success, message) of loading ``map_path``; the previous map stays in use on failure.
        ``wait``: queue behind a load already running (new parameters must be applied) instead of skipping."""
        if not self._load_lock.acquire(blocking=wait):
            return False, "a map load is already running"
        try:
            ok, message = self._load_map_locked()
        finally:
            self._load_lock.release()
        if ok:
            self.get_logger().info(message)
        else:
            self._stats.warn_throttled("map", f"{message}; retrying every {self._params['map_retry_s']:g} s", 60.0)
        return ok, message

    def _load_map_locked(self) -> tuple[bool, str]:
        values = self._params.values
        with self._state_lock:
            describer = self._describer
        if describer is None:
            return False, f"no {values['descriptor']} descriptor (see the error above)"
        path = Path(str(values["map_path"])).expanduser()
        if not path.is_file():
            return False, f"map {path} does not exist yet"
        try:
            mode = "append" if values["store_descriptors"] and _writable(path) else "read"
            with VisualMap.open(path, mode) as store:
                rows = load_map_descriptors(store, describer, store=bool(values["store_descriptors"]))
        except (MapStoreError, ValueError, OSError) as error:
            return False, f"cannot load map {path}: {error}"
        for reason in rows.skipped:
            self.get_logger().warning(f"map {path}: left out {reason}")
        if len(rows) == 0:
            return False, f"map {path} has no keyframes yet"
        expected = describer.describe([np.zeros(PROBE_IMAGE_SHAPE, dtype=np.uint8)]).shape[1]
        if rows.matrix.shape[1] != expected:
            return False, (f"map {path} refused: its {describer.name} descriptors have {rows.matrix.shape[1]} values, "
                           f"this descriptor gives {expected} (the map was described with other settings)")  # fmt: skip
        pca = None
        if int(values["pca_dim"]) > 0 and describer.metric is not Metric.MAD:
            try:
                pca = PcaProjection.fit(rows.matrix, int(values["pca_dim"]), bool(values["pca_whiten"]))
            except ValueError as error:
                self.get_logger().warning(f"PCA not applied: {error}")
        index = build_index(rows, describer.metric, pca, int(values["faiss_threshold"]), str(values["faiss_index"]))
        orientations = [tuple(float(v) for v in q) for q in rows.orientations]
        self._install(describer, index, orientations, pca, str(path))  # type: ignore[arg-type]
        computed = f", computed {rows.computed} missing descriptors ({rows.stored} stored)" if rows.computed else ""
        return True, f"loaded map {path}: {len(rows)} keyframes, descriptor {describer.name}{computed}"

    def _install(self, describer, index: DescriptorIndex, orientations, pca, source: str) -> None:
        localizer = Localizer(index, SEARCH.build(self._params.values))
        with self._state_lock:
            self._state = _MapState(describer, localizer, orientations, pca, source)
        self._stats.set("map_keyframes", len(index))
        self._stats.set("map", source)

    def _on_reload_map(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self._load_map()
        return response

    # --- the live map -----------------------------------------------------------------------

    def _index_keyframe(self, image: Image, info: DiagnosticArray) -> None:
        label, values = result_values(info)
        keyframe_id = int(values["id"])
        if keyframe_id in self._seen_ids:
            return
        position = tuple(parse_float(values, key) or 0.0 for key in ("x", "y", "z"))
        quaternion = tuple(parse_float(values, key) for key in ("qx", "qy", "qz", "qw"))
        orientation = None if None in quaternion else quaternion  # an older mapper sends no orientation
        path_position = parse_float(values, "path_position")
        with self._state_lock:
            describer, state = self._describer, self._state
        if describer is None:
            raise ValueError("no descriptor available")
        try:
            rgb = image_to_rgb(image)
        except ImageConversionError as error:
            raise ValueError(f"keyframe {keyframe_id}: {error}") from error
        vector = describer.describe_frame(frame_key(image.header), rgb)
        if path_position is None:  # an older mapper: chain the distances between keyframes
            step = parse_float(values, "distance_since_last") or 0.0
            last = state.localizer.index.path_positions[-1] if state is not None else 0.0
            path_position = float(last) + step
        scene_class = values.get("scene_class", label)
        if state is None:
            index = DescriptorIndex(
                describer.metric, vector.shape[0], int(self._params["faiss_threshold"]), str(self._params["faiss_index"])
            )
            self._install(describer, index, [], None, "live")
            with self._state_lock:
                state = self._state
        assert state is not None
        with self._state_lock:
            state.localizer.index.append(keyframe_id, vector, path_position, position, scene_class)
            state.orientations.append(orientation)  # type: ignore[arg-type]
            size = len(state.localizer.index)
        self._seen_ids.add(keyframe_id)
        self._stats.set("map_keyframes", size)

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
        as amcl re-seeds its particles; its position spread is the prior's width."""
        frame = msg.header.frame_id or str(self._params["map_frame"])
        p = msg.pose.pose.position
        position = (float(p.x), float(p.y), float(p.z))
        covariance = msg.pose.covariance
        stddev = math.sqrt(max(float(covariance[0]), float(covariance[7]), 0.0))
        if frame != self._params["map_frame"] or not all(math.isfinite(v) for v in (*position, stddev)):
            self._stats.count("initialpose_refused")
            self.get_logger().warning(f"initialpose refused: frame {frame!r} (map_frame is "
                                      f"{self._params['map_frame']!r}) or a non-finite pose or covariance")  # fmt: skip
            return
        if self._params["prior"] != Prior.TRACKING.value:
            self._stats.count("initialpose_refused")
            self.get_logger().warning("initialpose ignored: prior none searches the whole map every frame")
            return
        stddev = stddev or float(self._params["pose_stddev_m"])  # type: ignore[arg-type]
        with self._state_lock:
            state = self._state
            if state is None or len(state.localizer.index) == 0:
                self._stats.count("initialpose_refused")
                self.get_logger().warning("initialpose ignored: no map loaded yet")
                return
            state.localizer.reset()
            state.localizer.narrow(position, max(stddev, 1e-3))
        self._stats.count("initial_poses")
        self.get_logger().info(f"initial pose ({position[0]:.1f}, {position[1]:.1f}) +- {stddev:.1f} m: tracking restarted")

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
        path_position = self._odometry.path_position_at(stamp_ns)
        if path_position is None:
            self._stats.count("no_odometry")
        with self._state_lock:
            if self._state is not state:
                self._stats.count("skipped_map_changed")
                return
            try:
                result = state.localizer.localize(descriptor, path_position)
            except ValueError as error:  # e.g. a live map whose keyframes have another descriptor length
                result = None
                self._stats.count("skipped_localize_error")
                self._stats.warn_throttled("localize", f"cannot localize a frame: {error}", 30.0)
            orientation = state.orientations[result.row] if result is not None else None
            tracking = state.localizer.tracking  # read under the lock: a live map may grow meanwhile
        if result is None:
            return
        uncertainty = UNCERTAINTY.build(self._params.values)
        epoch = self._outputs.epoch  # before the motion: a restart after it makes the correction stale
        estimate = estimate_pose(result, orientation, stamp_ns, self._odometry.motion_since(stamp_ns),
                                 state.localizer.params.min_margin, uncertainty)  # fmt: skip
        map_frame = str(self._params["map_frame"])
        self._outputs.publish_pose(estimate, map_frame)
        self._publish_correction(estimate, result.confident, map_frame, epoch)
        values = match_values(result, estimate, str(state.localizer.params.prior), state.describer.name, path_position)
        self._outputs.publish_match(query.header, result.confident, values)
        self._stats.count("processed")
        self._stats.count("confident" if result.confident else "unconfident")
        if result.global_search:
            self._stats.count("global_searches")
        self._stats.set("tracking", tracking)
        self._stats.record_latency(time.perf_counter() - started)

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


def _writable(path: Path) -> bool:
    try:
        with path.open("r+b"):
            return True
    except OSError:
        return False


def main(args: list[str] | None = None) -> int:
    return run_node(LocalizerNode, NODE_NAME, args)


if __name__ == "__main__":
    raise SystemExit(main())
