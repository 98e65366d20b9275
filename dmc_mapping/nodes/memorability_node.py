"""memorability_node: per-frame memorability (ResMem), entropy and staticity, and their combination.

Each processed camera frame gets one ``DiagnosticArray`` on ``/memorability/score`` whose header is
the image's, with the values ``memorability``, ``entropy``, ``staticity`` and ``score`` (combined,
0..1); a switched-off component is ``nan``. ResMem's ResNet-152 pass comes from the shared
inference engine keyed by (stamp, frame id), so in one process with the scene classifier the trunk
runs once per frame. Frames wait in a latest-only queue (drops counted); with
``min_process_distance`` > 0 frames taken closer than that to the last processed one are skipped.
Models are (re)built by the worker thread, so a parameter change never blocks the executor.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import Header

from dmc_mapping.core.dynamic_objects import DetectorUnavailable, HogParams, HogPeopleDetector
from dmc_mapping.core.memorability import Detector, FrameScorer, MemorabilityParams
from dmc_mapping.core.parameters import Rule
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.models.inference_backends import BACKENDS, PRECISIONS
from dmc_mapping.models.model_options import DEVICE_HELP, device_refusal, is_cuda
from dmc_mapping.ros.diagnostics import (
    OK,
    WARN,
    Health,
    NodeStatistics,
    Period,
    combined,
    result_array,
    transport_health,
)
from dmc_mapping.ros.frame_worker import LatestFrameWorker
from dmc_mapping.ros.image_conversion import DEFAULT_MAX_IMAGE_PIXELS
from dmc_mapping.ros.image_input import IMAGE_DEPTH, TRANSPORTS, create_image_subscription
from dmc_mapping.ros.node_main import run_node
from dmc_mapping.ros.odometry_input import CameraFrame, OdometryTracker, frame_key
from dmc_mapping.ros.parameters import DataclassParameters, ParameterSet, ParamSpec
from dmc_mapping.ros.qos import RESULT_QOS
from dmc_mapping.ros.sensor_subscription import SensorSubscription

NODE_NAME = "memorability_node"
SCORE_TOPIC = "memorability/score"
DETECTORS = ("hog", "torchvision", "none")
#: ResMem for one frame: (engine frame key, HxWx3 uint8 RGB) -> memorability in [0, 1]
MemorabilityModel = Callable[[Hashable, np.ndarray], float]

#: the scoring parameters and the HOG detector's: named, described and ranged by their core dataclasses
MEMORABILITY = DataclassParameters(MemorabilityParams)
HOG = DataclassParameters(HogParams, prefix="hog_", names={"win_stride": "hog_stride"})

PARAMETERS: tuple[ParamSpec, ...] = (
    # --- inputs (subscribed once) ---
    ParamSpec("image_topic", "camera/image_raw", "Camera topic (the compressed transport adds /compressed).",
              read_only=True),
    ParamSpec("image_transport", "auto", "auto: whichever of raw and compressed has publishers; raw: "
              "sensor_msgs/Image; compressed: sensor_msgs/CompressedImage.", choices=TRANSPORTS, read_only=True),
    ParamSpec("max_image_pixels", DEFAULT_MAX_IMAGE_PIXELS, "Frames larger than this (width x height, read from "
              "the header before decoding) are refused as bad_image.", min=1, max=2**31 - 1),
    ParamSpec("odom_topic", "odom", "nav_msgs/Odometry, used only for min_process_distance.", read_only=True),
    ParamSpec("min_process_distance", 0.0, "Skip frames taken less than this path length (m) after the last "
              "processed frame; 0 processes every frame. Frames without odometry are processed.",
              min=0.0, max=10000.0),
    # --- the combination and the entropy ---
    *MEMORABILITY.specs(),
    # --- staticity ---
    ParamSpec("detector", "hog", "Dynamic-object detector: hog (OpenCV's people detector, where the installed "
              "OpenCV has it), torchvision (needs detector_weights), none (staticity off).", choices=DETECTORS),
    ParamSpec("detector_weights", "", "Weights file of the torchvision detector (nothing is downloaded)."),
    ParamSpec("detector_arch", "fasterrcnn_mobilenet_v3_large_320_fpn", "torchvision detection architecture."),
    ParamSpec("detector_score_threshold", 0.5, "torchvision detections below this score are ignored.",
              min=0.0, max=1.0),
    *HOG.specs(),
    # --- compute ---
    ParamSpec("device", "auto", f"Where ResMem and the torchvision detector run: {DEVICE_HELP}."),
    ParamSpec("threads", 0, "torch intra-op threads (process-wide); 0 leaves torch's default.", min=0, max=256),
    ParamSpec("inference_backend", "auto", "What runs ResMem's trunk and head: auto (OpenVINO on a CPU, torch on "
              "CUDA), torch, openvino, onnxruntime (docs/inference.md); process-wide, shared with the scene "
              "classifier.", choices=BACKENDS),
    ParamSpec("precision", "auto", "auto: BF16 where OpenVINO reports it on this CPU and the accuracy budget holds "
              "(trunk and head), FP32 otherwise; fp32; bf16 (OpenVINO; refused without it); int8 (OpenVINO trunk; "
              "refused unless export-models found it within the budget). docs/inference.md.", choices=PRECISIONS),
    ParamSpec("resmem_checkpoint", "", "ResMem model.pt (trunk and head); empty: the resmem package's own, "
              "which is what lets the scene classifier share the trunk."),
    ParamSpec("time_jump_reset_s", 2.0, "Odometry this many seconds older than the newest means time restarted "
              "(a looped bag): the odometry buffer restarts.", min=0.1, max=1.0e6),
)  # fmt: skip

#: the rules between the node's own parameters (the scoring's and HOG's come with MEMORABILITY and HOG)
RULES: tuple[Rule, ...] = (
    Rule("detector torchvision needs detector_weights (a weights file; nothing is downloaded)",
         ("detector", "detector_weights"), lambda detector, weights: detector != "torchvision" or bool(weights)),
)

#: parameters whose change means the ResMem model or the detector must be rebuilt
_RESMEM_KEYS = ("device", "threads", "resmem_checkpoint", "inference_backend", "precision")
_DETECTOR_KEYS = ("detector", "detector_weights", "detector_arch", "detector_score_threshold", "device",
                  *sorted(HOG.parameter_names))  # fmt: skip


def parameter_refusal(values: Mapping[str, object]) -> str | None:
    """What ``RULES`` cannot say: a reason to refuse the candidate values, or None."""
    try:
        MEMORABILITY.build(values)
        HOG.build(values)
    except ValueError as error:
        return str(error)
    if (reason := device_refusal(str(values["device"]))) is not None:
        return reason
    if is_cuda(str(values["device"])):
        import torch

        if not torch.cuda.is_available():
            return f"device {values['device']} requested but no CUDA GPU is available"
    return None


def _staging_key(component: str, values: Mapping[str, object]) -> tuple:
    """A staged model is used only for the very values it was built from."""
    keys = _RESMEM_KEYS if component == "resmem" else _DETECTOR_KEYS
    return (component, *(str(values[key]) for key in keys))


def component_health(period: Period) -> Health | None:
    """A component off by its weight (or ``detector: none``) is a choice, said at OK; off because its
    model could not be built is degraded (WARN)."""
    findings = []
    for key, name in (("memorability_component", "ResMem"), ("staticity_component", "staticity")):
        value = str(period.values.get(key, "on"))
        if value != "on":
            chosen = value.endswith((" is 0", "detector is none"))
            findings.append(Health(OK if chosen else WARN, f"{name} {value}"))
    return combined(findings) if findings else None


class ComponentError(RuntimeError):
    """A switched-on component's model cannot be built (the message says why)."""


@dataclass(frozen=True)
class Components:
    """What one frame is scored with; a None model is off (its reason logged and on /diagnostics)."""

    params: MemorabilityParams | None  # the weights in effect; None when no switched-on component could be built
    resmem: MemorabilityModel | None
    detector: Detector | None


def effective_params(params: MemorabilityParams, has_resmem: bool, has_detector: bool) -> MemorabilityParams | None:
    """``params`` without the components whose model is missing; None if nothing is left to score."""
    w_memorability = params.w_memorability if has_resmem else 0.0
    w_staticity = params.w_staticity if has_detector else 0.0
    if w_memorability + params.w_entropy + w_staticity <= 0.0:
        return None
    return params.replace(w_memorability=w_memorability, w_staticity=w_staticity)


class MemorabilityNode(Node):
    """Scores frames for memorability; see the module docstring for the topic contract."""

    def __init__(
        self,
        node_name: str = NODE_NAME,
        *,
        memorability_model: MemorabilityModel | None = None,
        detector: Detector | None = None,
        **node_kwargs,
    ) -> None:
        """``memorability_model`` / ``detector`` replace the ones the parameters would build (for
        tests and for applications that bring their own); the parameters then do not rebuild them."""
        super().__init__(node_name, **node_kwargs)
        self._stats = NodeStatistics(self, rules=(transport_health, component_health))
        self._injected_resmem = memorability_model
        self._injected_detector = detector
        self._lock = threading.Lock()
        self._changed: set[str] = {"*"}  # parameters changed since the worker last built its components
        self._staged: dict[tuple, object] = {}  # models built while a parameter change was checked, by their values
        self._params = ParameterSet(self, PARAMETERS, on_change=self._on_parameters, validate=self._check_parameters,
                                    rules=RULES)  # fmt: skip
        values = self._params.values
        self._odometry = OdometryTracker(self._stats, lambda: float(self._params["time_jump_reset_s"]))  # type: ignore[arg-type]
        self._components = Components(None, None, None)
        self._resmem_off_reason = ""
        self._detector_off_reason = ""
        self._inference = "injected"  # ResMem's backend and precision, and why, once a scorer is built
        self._scorer = FrameScorer(f"{node_name}_pixels")  # entropy and staticity beside ResMem

        # Build the models before any frame can arrive, so start-up errors show at once.
        self._refresh_components()
        self._publisher = self.create_publisher(DiagnosticArray, SCORE_TOPIC, RESULT_QOS)
        self._worker: LatestFrameWorker[CameraFrame] = LatestFrameWorker(self._process, self._stats, f"{node_name}_worker")
        create_image_subscription(
            self, str(values["image_topic"]), str(values["image_transport"]), self._on_image, self._stats,
            max_image_pixels=lambda: int(self._params["max_image_pixels"]),  # type: ignore[call-overload]
        )  # fmt: skip
        SensorSubscription(self, Odometry, str(values["odom_topic"]), self._odometry.on_odometry, IMAGE_DEPTH)
        self.get_logger().info(
            f"scoring {values['image_topic']} ({values['image_transport']}) onto {SCORE_TOPIC}: "
            f"memorability {f'on ({self._inference})' if self._components.resmem else 'off'}, entropy "
            f"{'on' if float(values['w_entropy']) > 0 else 'off'}, staticity "  # type: ignore[arg-type]
            f"{'on (' + str(values['detector']) + ')' if self._components.detector else 'off'}"
        )

    # --- parameters and components -----------------------------------------------------------

    def _on_parameters(self, changed: dict[str, object]) -> None:
        with self._lock:
            self._changed.update(changed)

    def _refresh_components(self) -> Components:
        """Rebuild what the changed parameters invalidate; called from the worker before each frame."""
        with self._lock:
            changed, self._changed = self._changed, set()
            values = dict(self._params.values)
        if not changed:
            return self._components
        rebuild_all = "*" in changed
        params = MEMORABILITY.build(values)
        resmem, detector = self._components.resmem, self._components.detector
        if rebuild_all or changed & {*_RESMEM_KEYS, "w_memorability"}:
            resmem = self._build_resmem(values, params)
        if rebuild_all or changed & {*_DETECTOR_KEYS, "w_staticity"}:
            detector = self._build_detector(values, params)
        self._components = Components(effective_params(params, resmem is not None, detector is not None), resmem, detector)
        self._stats.set("memorability_component", "on" if resmem else f"off: {self._resmem_off_reason}")
        self._stats.set("staticity_component", "on" if detector else f"off: {self._detector_off_reason}")
        return self._components

    def _check_parameters(self, candidate: Mapping[str, object]) -> str | None:
        """Refuse a change that would leave a switched-on component without a working model: the new
        ResMem or detector is built here, before anything is applied, and kept for the worker to use."""
        reason = parameter_refusal(candidate)
        if reason is not None or not hasattr(self, "_params"):  # at start-up a failing model is switched off
            return reason
        changed = {name for name, value in candidate.items() if self._params.values.get(name) != value}
        params = MEMORABILITY.build(candidate)
        try:
            if changed & {*_RESMEM_KEYS, "w_memorability"} and params.uses_memorability:
                self._staged[_staging_key("resmem", candidate)] = self._make_resmem(candidate)
            if changed & {*_DETECTOR_KEYS, "w_staticity"} and params.uses_staticity:
                self._staged[_staging_key("detector", candidate)] = self._make_detector(candidate)
        except ComponentError as error:
            return str(error)
        return None

    def _build_resmem(self, values: Mapping[str, object], params: MemorabilityParams) -> MemorabilityModel | None:
        if not params.uses_memorability:
            self._resmem_off_reason = "w_memorability is 0"
            return None
        try:
            return self._staged.pop(_staging_key("resmem", values), None) or self._make_resmem(values)  # type: ignore[return-value]
        except ComponentError as error:
            self._resmem_off_reason = str(error)
            self.get_logger().error(f"ResMem switched off: {error}")
            return None

    def _make_resmem(self, values: Mapping[str, object]) -> MemorabilityModel:
        if self._injected_resmem is not None:
            return self._injected_resmem
        from dmc_mapping.models.backbones import CheckpointError
        from dmc_mapping.models.resmem import get_resmem_scorer

        try:
            scorer = get_resmem_scorer(
                str(values["device"]), int(values["threads"]), str(values["resmem_checkpoint"]),  # type: ignore[call-overload]
                str(values["inference_backend"]), str(values["precision"]),
            )
        except (CheckpointError, RuntimeError, ValueError, OSError) as error:
            raise ComponentError(f"ResMem cannot be built: {error}") from error
        self._inference = scorer.engine.describe()
        self._stats.set("inference", self._inference)
        return scorer.score_frame

    def _build_detector(self, values: Mapping[str, object], params: MemorabilityParams) -> Detector | None:
        if not params.uses_staticity:
            self._detector_off_reason = "w_staticity is 0"
            return None
        if str(values["detector"]) == "none" and self._injected_detector is None:
            self._detector_off_reason = "detector is none"
            return None
        try:
            return self._staged.pop(_staging_key("detector", values), None) or self._make_detector(values)  # type: ignore[return-value]
        except ComponentError as error:
            self._detector_off_reason = str(error)
            self.get_logger().error(f"staticity switched off: {error}")
            return None

    def _make_detector(self, values: Mapping[str, object]) -> Detector | None:
        """The detector the values name (None for ``none``); ComponentError when it cannot be built."""
        if self._injected_detector is not None:
            return self._injected_detector
        choice = str(values["detector"])
        if choice == "none":
            return None
        try:
            if choice == "hog":
                return HogPeopleDetector(HOG.build(values))
            from dmc_mapping.models.detection import TorchvisionDetector
            from dmc_mapping.models.engine import resolve_device

            return TorchvisionDetector.from_file(
                str(values["detector_weights"]), str(values["detector_arch"]),
                float(values["detector_score_threshold"]), resolve_device(str(values["device"])),  # type: ignore[arg-type]
            )  # fmt: skip
        except (DetectorUnavailable, RuntimeError, ValueError, OSError) as error:
            raise ComponentError(f"detector {choice} cannot be built: {error}") from error

    # --- input ----------------------------------------------------------------------------------

    @property
    def statistics(self) -> NodeStatistics:
        """The counters this node publishes on /diagnostics (frames_in, processed, dropped, skips)."""
        return self._stats

    def _on_image(self, header: Header, rgb: np.ndarray) -> None:
        min_distance = float(self._params["min_process_distance"])  # type: ignore[arg-type]
        admitted, position = self._odometry.admit(stamp_to_ns(header.stamp), min_distance)
        if admitted:
            self._worker.submit(CameraFrame(header, rgb, position))

    # --- work -----------------------------------------------------------------------------------

    def _process(self, frame: CameraFrame) -> None:
        started = time.monotonic()
        components = self._refresh_components()
        if components.params is None:
            self._stats.count("skipped_no_component")
            self._stats.warn_throttled("no_component", "no switched-on component could be built: nothing to score")
            return
        header = frame.header
        key = frame_key(header)
        try:
            resmem = components.resmem
            memorability = (lambda: resmem(key, frame.rgb)) if resmem is not None else None
            result = self._scorer.score(frame.rgb, components.params, memorability, components.detector)
        except ValueError as error:
            self._stats.count("skipped_bad_image")
            self._stats.warn_throttled("bad_frame", f"skipping a frame that cannot be scored: {error}")
            return
        values = result.as_dict()
        message = f"score {result.score:.3f}" if math.isfinite(result.score) else "score nan"
        self._publisher.publish(result_array(header, self.get_fully_qualified_name(), message, values))
        self._odometry.mark_processed(frame.path_position)
        self._stats.count("processed")
        self._stats.record_latency(time.monotonic() - started)

    def destroy_node(self) -> None:
        self._worker.stop()
        self._scorer.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(MemorabilityNode, NODE_NAME, args)


if __name__ == "__main__":
    raise SystemExit(main())
