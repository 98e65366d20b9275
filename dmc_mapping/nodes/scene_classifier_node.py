"""scene_classifier_node: classifies every camera frame against scene classes given by example images.

Each processed frame gets one ``DiagnosticArray`` on ``/scene_classifier/scene`` whose header is the
image's: the status message is the class label, the values are ``class``, ``score`` (the label's
distance, lower = more confident), ``rejected`` and ``distance/<class>`` for every class. Reference
classes are read from ``scene_classes_dir/<class>/*`` at start-up and by ``~/reload_classes``
(std_srvs/Trigger). The trunk pass comes from the shared inference engine keyed by (stamp, frame
id), so in one process with the memorability node a frame's ResNet-152 runs once. Frames wait in a
latest-only queue (drops counted on /diagnostics); with ``min_process_distance`` > 0, frames taken
closer than that to the last processed one are skipped.

``scene_classifier/classes`` (latched) says what the node classifies into, so the mapper knows
whether to wait for scene results: ``context off`` when ``scene_classes_dir`` is empty (the
default: the package ships no real example images, so there is no class to classify into; said
once at start-up and on /diagnostics as OK), the classes when they are loaded, ``idle`` with the
reason when configured classes cannot be used (ERROR). Without usable classes the node stays up and
publishes no scene result until a reload succeeds.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from dmc_mapping.core.parameters import Rule
from dmc_mapping.core.scene_retrieval import (
    ReferenceClasses,
    RetrievalParams,
    SceneClassesError,
    SceneClassifier,
)
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.models.backbone_spec import BACKBONE_NAMES, DEFAULT_BACKBONE, TORCHVISION_PREFIX
from dmc_mapping.models.inference_backends import BACKENDS, PRECISIONS
from dmc_mapping.models.model_options import DEVICE_HELP, PREPROCESSINGS, device_refusal, is_cuda
from dmc_mapping.ros.diagnostics import (
    CONTEXT_OFF,
    CONTEXT_OFF_STATE,
    ERROR,
    OK,
    Health,
    NodeStatistics,
    result_array,
    transport_health,
)
from dmc_mapping.ros.frame_worker import LatestFrameWorker
from dmc_mapping.ros.image_conversion import DEFAULT_MAX_IMAGE_PIXELS
from dmc_mapping.ros.image_input import IMAGE_DEPTH, TRANSPORTS, create_image_subscription
from dmc_mapping.ros.node_main import run_node
from dmc_mapping.ros.odometry_input import CameraFrame, OdometryTracker, frame_key
from dmc_mapping.ros.parameters import DataclassParameters, ParameterSet, ParamSpec
from dmc_mapping.ros.qos import RESULT_QOS, SERVICE_QOS, latched_qos
from dmc_mapping.ros.sensor_subscription import SensorSubscription

NODE_NAME = "scene_classifier_node"
SCENE_TOPIC = "scene_classifier/scene"
#: the classes the node classifies into, latched: one message per change (``class_state_array``)
CLASSES_TOPIC = "scene_classifier/classes"
#: the ``state`` value of a classifier with classes (without them by design: ``CONTEXT_OFF_STATE``)
CLASSIFYING_STATE = "classifying"
#: reference images embedded per trunk call
REFERENCE_BATCH = 8

#: the classification rule's parameters: named, described and ranged by RetrievalParams's fields
RETRIEVAL = DataclassParameters(RetrievalParams)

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
    ParamSpec("time_jump_reset_s", 2.0, "Odometry this many seconds older than the newest means time restarted "
              "(a looped bag): the odometry buffer restarts.", min=0.1, max=1.0e6),
    # --- reference classes ---
    ParamSpec("scene_classes_dir", "", "Folder of class sub-folders of example images "
              "(scene_classes/<class>/*.png|jpg); 'undefined' is an ordinary class meaning none of these. "
              "Re-read by ~/reload_classes."),
    # --- embedding ---
    ParamSpec("backbone", DEFAULT_BACKBONE, f"{DEFAULT_BACKBONE} (weights from the resmem package), "
              "torchvision:<arch> (needs checkpoint_path) or tiny (tests only)."),
    ParamSpec("checkpoint_path", "", "Weights of a torchvision:<arch> backbone (nothing is downloaded); empty "
              "for resnet152_imagenet keeps the resmem weights the memorability node shares."),
    ParamSpec("head_path", "", "Projection head from dmc-mapping train-scene; empty: L2-normalised pooled "
              "backbone features."),
    ParamSpec("preprocessing", "resmem", "resmem: ResMem's own transform (lets the trunk pass be shared); "
              "imagenet: 224 crop with ImageNet normalisation.", choices=PREPROCESSINGS),
    ParamSpec("device", "auto", f"Where the backbone runs: {DEVICE_HELP}."),
    ParamSpec("inference_backend", "auto", "What runs the trunk: auto (OpenVINO on a CPU, torch on CUDA), torch, "
              "openvino, onnxruntime (docs/inference.md); process-wide, so one pass per frame stays one.",
              choices=BACKENDS),
    ParamSpec("precision", "auto", "auto: BF16 where OpenVINO reports it on this CPU and the accuracy budget holds, "
              "FP32 otherwise; fp32; bf16 (OpenVINO; refused without it); int8 (OpenVINO; refused unless "
              "export-models found it within the budget). docs/inference.md.", choices=PRECISIONS),
    ParamSpec("threads", 0, "torch intra-op threads (process-wide); 0 leaves torch's default.", min=0, max=256),
    # --- classification ---
    *RETRIEVAL.specs(),
)  # fmt: skip

#: the rules between the node's own parameters (the classification rule's come with RETRIEVAL)
RULES: tuple[Rule, ...] = (
    Rule(f"a {TORCHVISION_PREFIX}<arch> backbone needs checkpoint_path (nothing is downloaded)",
         ("backbone", "checkpoint_path"), lambda backbone, checkpoint: not backbone.startswith(TORCHVISION_PREFIX)
         or bool(checkpoint)),
)  # fmt: skip

#: parameters whose change means the backbone/head must be rebuilt and the references re-embedded
_MODEL_KEYS = frozenset({"backbone", "checkpoint_path", "head_path", "preprocessing", "device", "threads",
                         "inference_backend", "precision"})
#: ... the references re-read and re-embedded (the model is kept)
_CLASS_KEYS = frozenset({"scene_classes_dir"})
#: ... only the classifier rebuilt from the embedded references
_RULE_KEYS = RETRIEVAL.parameter_names


def parameter_refusal(values: Mapping[str, object]) -> str | None:
    """What ``RULES`` cannot say: a reason to refuse the candidate values, or None."""
    try:
        RETRIEVAL.build(values)
    except ValueError as error:
        return str(error)
    backbone = str(values["backbone"])
    if backbone not in BACKBONE_NAMES and not backbone.startswith(TORCHVISION_PREFIX):
        return f"backbone must be one of {', '.join(BACKBONE_NAMES)} or {TORCHVISION_PREFIX}<arch>, not {backbone!r}"
    if (reason := device_refusal(str(values["device"]))) is not None:
        return reason
    if is_cuda(str(values["device"])):
        import torch

        if not torch.cuda.is_available():
            return f"device {values['device']} requested but no CUDA GPU is available"
    return None


#: what a parameter change or a reload builds before it is swapped in: model, references, classifier
_Staged = tuple["Model", "ReferenceClasses | None", "SceneClassifier | None"]


@dataclass(frozen=True)
class Model:
    """The embedding pipeline: shared engine (trunk) and this node's head."""

    engine: object  # models.engine.InferenceEngine (imported lazily: torch)
    embedder: object  # models.heads.SceneEmbedder

    def embed(self, images: list[np.ndarray]) -> np.ndarray:
        return self.embedder(self.engine.trunk(images, batch_size=REFERENCE_BATCH).pooled)  # type: ignore[attr-defined,operator]

    def inference(self) -> str:
        """Backend and precision of the trunk, and why (the start-up log and /diagnostics say it)."""
        return self.engine.describe()  # type: ignore[attr-defined]

    def embed_frame(self, header: Header, rgb: np.ndarray) -> np.ndarray:
        trunk = self.engine.trunk_for_frame(frame_key(header), rgb)  # type: ignore[attr-defined]
        return self.embedder(trunk.pooled)[0]  # type: ignore[operator]


class SceneClassifierNode(Node):
    """Classifies frames into scene classes; see the module docstring for the topic contract."""

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self._stats = NodeStatistics(self, rules=(transport_health,))
        self._classes_pub = self.create_publisher(DiagnosticArray, CLASSES_TOPIC, latched_qos())
        self._lock = threading.Lock()  # guards the state below, shared by executor and worker threads
        self._staged: tuple[dict[str, object], _Staged] | None = None  # built by a checked parameter change
        self._params = ParameterSet(self, PARAMETERS, on_change=self._on_parameters, validate=self._check_parameters,
                                    rules=RULES)  # fmt: skip
        values = self._params.values
        self._odometry = OdometryTracker(self._stats, lambda: float(self._params["time_jump_reset_s"]))  # type: ignore[arg-type]
        self._model: Model | None = None
        self._references: ReferenceClasses | None = None
        self._classifier: SceneClassifier | None = None

        # Build before any frame can arrive, so start-up errors show at once.
        self._start()
        self._publisher = self.create_publisher(DiagnosticArray, SCENE_TOPIC, RESULT_QOS)
        self._worker: LatestFrameWorker[CameraFrame] = LatestFrameWorker(self._process, self._stats, f"{node_name}_worker")
        create_image_subscription(
            self, str(values["image_topic"]), str(values["image_transport"]), self._on_image, self._stats,
            max_image_pixels=lambda: int(self._params["max_image_pixels"]),  # type: ignore[call-overload]
        )  # fmt: skip
        SensorSubscription(self, Odometry, str(values["odom_topic"]), self._odometry.on_odometry, IMAGE_DEPTH)
        # Its own group: with a multi-threaded executor a reload does not hold up image callbacks.
        self.create_service(Trigger, "~/reload_classes", self._on_reload, qos_profile=SERVICE_QOS,
                            callback_group=MutuallyExclusiveCallbackGroup())
        if self._classifier is not None:
            self.get_logger().info(
                f"classifying {values['image_topic']} ({values['image_transport']}) onto {SCENE_TOPIC} with "
                f"{values['backbone']} ({self._model.inference() if self._model else 'no model'}): "
                f"{len(self._classifier.classes)} classes {list(self._classifier.classes)}"
            )
        elif not str(values["scene_classes_dir"]):
            self.get_logger().info(
                f"{CONTEXT_OFF.message}: frames are not classified and the mapper decides without context. To "
                "classify, make a class folder (from a labelled bag: dmc-mapping scene-classes BAG --out DIR), "
                "then set scene_classes_dir and call ~/reload_classes"
            )

    # --- parameters, model, references ------------------------------------------------------

    def _check_parameters(self, candidate: Mapping[str, object]) -> str | None:
        """Refuse a change that would leave the node without a working model: a new model or class
        folder is built here, before anything is applied, and swapped in only once it works. An
        empty ``scene_classes_dir`` is accepted: it switches classification off on purpose."""
        reason = parameter_refusal(candidate)
        if reason is not None or not hasattr(self, "_params"):  # at start-up a failing model leaves the node idle
            return reason
        changed = {name for name, value in candidate.items() if self._params.values.get(name) != value}
        if not changed & (_MODEL_KEYS | _CLASS_KEYS | _RULE_KEYS):
            return None
        try:
            staged = self._prepare(candidate, changed)
        except ValueError as error:
            return str(error)
        with self._lock:
            self._staged = (dict(candidate), staged)
        return None

    def _on_parameters(self, changed: dict[str, object]) -> None:
        """Swap in what ``_check_parameters`` built for exactly these values."""
        with self._lock:
            staged, self._staged = self._staged, None
        if staged is not None and staged[0] == self._params.values:
            self._install(*staged[1])

    def _prepare(self, values: Mapping[str, object], changed: set[str]) -> _Staged:
        """Model, references and classifier for ``values``; ValueError with the reason when they
        cannot be built. Nothing the node uses is touched."""
        with self._lock:
            model, references = self._model, self._references
        if changed & _MODEL_KEYS or model is None:
            model = self._build_model(values)
            references = None
        if not str(values["scene_classes_dir"]):
            return model, None, None
        if changed & (_MODEL_KEYS | _CLASS_KEYS) or references is None:
            references = self._read_references(values, model)
        classifier = SceneClassifier(references, RETRIEVAL.build(values))
        if classifier.uncalibrated:
            self.get_logger().warning(
                f"per-class rejection: classes {list(classifier.uncalibrated)} have a single reference "
                "and cannot be calibrated; they are never rejected"
            )
        return model, references, classifier

    def _install(self, model: Model | None, references: ReferenceClasses | None, classifier: SceneClassifier | None,
                 error: str = "") -> None:  # fmt: skip
        with self._lock:
            self._model, self._references, self._classifier = model, references, classifier
        self._stats.set("inference", model.inference() if model else "none")
        self._stats.set("classes", len(classifier.classes) if classifier else 0)
        if classifier is not None:
            state, health = CLASSIFYING_STATE, None
        elif not error and not str(self._params["scene_classes_dir"]):
            state, health = CONTEXT_OFF_STATE, CONTEXT_OFF
        else:
            state, health = f"idle: {error}", Health(ERROR, f"no scene classes: {error}")
        self._stats.set("state", state)
        self._stats.set_state("classes", health)
        header = Header(stamp=self.get_clock().now().to_msg())
        self._classes_pub.publish(class_state_array(header, self.get_fully_qualified_name(), state, references,
                                                    str(self._params["scene_classes_dir"])))  # fmt: skip

    def _start(self) -> None:
        """Build what the start-up parameters name; a failure leaves the node idle, with the reason."""
        try:
            self._install(*self._prepare(self._params.values, _MODEL_KEYS | _CLASS_KEYS))
        except ValueError as error:
            self.get_logger().error(str(error))
            self._install(None, None, None, str(error))

    def _build_model(self, values: Mapping[str, object]) -> Model:
        from dmc_mapping.models.backbones import BackboneSpec, CheckpointError
        from dmc_mapping.models.engine import get_engine
        from dmc_mapping.models.heads import SceneEmbedder, load_head

        spec = BackboneSpec(str(values["backbone"]), str(values["checkpoint_path"]))
        try:
            engine = get_engine(spec, str(values["preprocessing"]), str(values["device"]), int(values["threads"]),  # type: ignore[call-overload]
                                str(values["inference_backend"]), str(values["precision"]))
            head = None
            head_path = str(values["head_path"])
            if head_path:
                head, info = load_head(head_path, backbone=spec.name, feature_dim=engine.feature_dim)
                if info.preprocessing != values["preprocessing"]:
                    self.get_logger().warning(
                        f"head {head_path} was trained with {info.preprocessing} preprocessing, "
                        f"the node uses {values['preprocessing']}"
                    )
        except (CheckpointError, RuntimeError, ValueError, OSError) as error:
            raise ValueError(f"cannot build the embedding ({spec.describe()}): {error}") from error
        return Model(engine, SceneEmbedder(head, engine.device))

    def _read_references(self, values: Mapping[str, object], model: Model) -> ReferenceClasses:
        folder = str(values["scene_classes_dir"])
        started = time.monotonic()
        try:
            references = ReferenceClasses.from_folder(folder, model.embed)
        except (SceneClassesError, ValueError, RuntimeError) as error:
            raise ValueError(f"no usable scene classes: {error}") from error
        for skipped in references.skipped:
            self.get_logger().warning(f"scene classes: skipped {skipped.path} ({skipped.reason})")
        self._stats.set("reference_files_skipped", len(references.skipped))
        counts = ", ".join(f"{name} ({n})" for name, n in references.counts().items())
        self.get_logger().info(f"scene classes from {folder}: {counts} in {time.monotonic() - started:.1f} s")
        return references

    def _on_reload(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Re-read the class folders; a failed reload keeps the classes in use."""
        if not str(self._params["scene_classes_dir"]):
            response.success, response.message = False, "scene_classes_dir is not set"
            return response
        try:
            model, references, classifier = self._prepare(self._params.values, set(_CLASS_KEYS))
        except ValueError as error:
            self.get_logger().error(f"~/reload_classes: {error}")
            response.success, response.message = False, str(error)
            return response
        self._install(model, references, classifier)
        counts = ", ".join(f"{name} ({n})" for name, n in references.counts().items())  # type: ignore[union-attr]
        response.success = True
        response.message = f"{len(references.classes)} classes: {counts}; {len(references.skipped)} files skipped"  # type: ignore[union-attr]
        return response

    # --- input ----------------------------------------------------------------------------------

    def _on_image(self, header: Header, rgb: np.ndarray) -> None:
        min_distance = float(self._params["min_process_distance"])  # type: ignore[arg-type]
        admitted, position = self._odometry.admit(stamp_to_ns(header.stamp), min_distance)
        if admitted:
            self._worker.submit(CameraFrame(header, rgb, position))

    # --- work -----------------------------------------------------------------------------------

    def _process(self, frame: CameraFrame) -> None:
        started = time.monotonic()
        with self._lock:
            model, classifier = self._model, self._classifier
        if model is None or classifier is None:
            self._stats.count("skipped_no_classes")
            if str(self._params["scene_classes_dir"]):  # configured classes that failed; off by design is said once
                self._stats.warn_throttled("no_classes", "no scene classes loaded: frames are not classified")
            return
        try:
            result = classifier.classify(model.embed_frame(frame.header, frame.rgb))
        except ValueError as error:
            self._stats.count("skipped_bad_image")
            self._stats.warn_throttled("bad_frame", f"skipping a frame that cannot be classified: {error}")
            return
        values: dict[str, object] = {"class": result.label, "score": result.score, "rejected": result.rejected}
        values.update({f"distance/{name}": distance for name, distance in result.distances.items()})
        self._publisher.publish(result_array(frame.header, self.get_fully_qualified_name(), result.label, values))
        self._odometry.mark_processed(frame.path_position)
        self._stats.count("processed")
        self._stats.record_latency(time.monotonic() - started)

    def destroy_node(self) -> None:
        self._worker.stop()
        super().destroy_node()


def class_state_array(header: Header, name: str, state: str, references: ReferenceClasses | None,
                      scene_classes_dir: str) -> DiagnosticArray:  # fmt: skip
    """``scene_classifier/classes``: the state (``classifying``, ``context off``, ``idle: <why>``, ERROR)
    as the message, ``class/<name>`` = its reference count for every class, and the folder they came from."""
    values: dict[str, object] = {"state": state, "scene_classes_dir": scene_classes_dir}
    if state == CLASSIFYING_STATE and references is not None:
        values.update({f"class/{label}": count for label, count in references.counts().items()})
    return result_array(header, name, state, values, ERROR if state.startswith("idle") else OK)


def main(args: list[str] | None = None) -> int:
    return run_node(SceneClassifierNode, NODE_NAME, args)


if __name__ == "__main__":
    raise SystemExit(main())
