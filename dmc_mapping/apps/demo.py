"""``dmc-mapping demo``: the whole system on the sample bags, in one process.

Phase 1 replays one traversal in lock-step through the scene classifier, the memorability node and
the mapper, hosted by one ``ros.harness.RosHarness`` (one rclpy context, one single-threaded
executor spun in a background thread; the scene classifier and the memorability node share one
inference engine, so a frame's ResNet-152 pass runs once), and builds ``maps/demo.db``. Phase 2
removes those three, starts the localizer on the finished map and replays a second traversal in
lock-step on ``/localizer/match``; phase 3 does the same against a distance-interval map of the
same size built from the first traversal. The figures (``evaluation.demo_figures``) compare the two
maps by the share of scene-class frames they include (the paper's inclusion measure) and by
localization R@1 against ground truth: a match is correct when the matched keyframe lies within
``--tolerance-m`` of the query frame's odometry position (synthetic traversals share one frame).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dmc_mapping.core.sampling import SamplerParams
from dmc_mapping.datasets.ground_truth import read_truth, remove_map, write_truth_map
from dmc_mapping.datasets.sample_bags import SampleError, SampleSet, find_sample
from dmc_mapping.evaluation.demo_figures import (
    TOLERANCE_SWEEP_M,
    PhaseResult,
    baseline_figures,
    distance_interval_selection,
    dmc_versus_distance,
    format_summary,
    map_keyframes,
    paper_window_m,
    summarize_demo,
    write_details,
)
from dmc_mapping.models.backbone_spec import BACKBONE_NAMES
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments, device_refusal

if TYPE_CHECKING:
    from rclpy.node import Node

    from dmc_mapping.models.engine import InferenceEngine
    from dmc_mapping.ros.harness import DiagnosticsWatcher, RosHarness

DESCRIPTORS = ("patchnorm", "cnn")
DECISIONS_TOPIC = "/visual_map/decisions"
MATCH_TOPIC = "/localizer/match"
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
#: the nodes' networks: the defaults of every command (model_options) but the precision, FP32, the
#: reference every host computes alike: with ``auto`` a host with BF16 takes two more keyframes of the
#: sample (frames 93 and 101 lie within 0.0004 of threshold_S), so the documented figures would
#: depend on the CPU (docs/demo.md). The demo shows --backbone, --device, --inference-backend and
#: --precision of them
DEMO_MODEL = ModelSettings(precision="fp32")


class DemoError(RuntimeError):
    """A demo run that cannot go on (bad options, a node that cannot start, a foreign publisher); exit code 2."""


@dataclass(frozen=True)
class DemoConfig:
    """The demo's options, as the command line gives them."""

    bags: Path = Path("bags")
    map_path: Path = Path("maps/demo.db")
    json_path: Path | None = None
    model: ModelSettings = DEMO_MODEL
    descriptor: str = "patchnorm"
    tolerance_m: float = 10.0
    map_traversal: str = "traversal_0"
    query_traversal: str = "traversal_1"
    params_file: Path | None = None
    details_dir: Path | None = None
    threshold_s: float = DEMO_THRESHOLD_S
    quiet: bool = False

    def validate(self) -> None:
        if self.model.backbone not in BACKBONE_NAMES:  # tiny, or the ResNet-152 that ResMem shares
            raise DemoError(f"backbone {self.model.backbone!r} is not one of {', '.join(BACKBONE_NAMES)}")
        if self.descriptor not in DESCRIPTORS:
            raise DemoError(f"descriptor {self.descriptor!r} is not one of {', '.join(DESCRIPTORS)}")
        if (reason := device_refusal(self.model.device)) is not None:
            raise DemoError(reason)
        try:  # the mapper's own rule for Algorithm 1's settings, so the demo refuses what the node would
            SamplerParams(**sampler_settings(self)).validate()
        except ValueError as exc:
            raise DemoError(str(exc)) from None
        if not (math.isfinite(self.tolerance_m) and self.tolerance_m > 0):
            raise DemoError(f"--tolerance-m {self.tolerance_m} must be a positive number of metres")
        if self.params_file is not None and not self.params_file.is_file():
            raise DemoError(f"parameters file {self.params_file} does not exist")
        if self.map_path.is_dir():
            raise DemoError(f"--map {self.map_path} is a directory, not a map file")


def sampler_settings(config: DemoConfig) -> dict[str, object]:
    """Algorithm 1 settings of the mapper (also reported with the figures)."""
    return {"strategy": "dmc", "threshold_s": config.threshold_s, **DEMO_SAMPLER}


def node_overrides(config: DemoConfig, sample: SampleSet) -> dict[str, dict[str, object]]:
    """Parameters the demo sets on each node (everything else: the params file or the node default).

    ``tiny`` is a random test network: it replaces ResNet-152 for scene retrieval and the cnn
    descriptor, and ResMem (which needs ResNet-152) is switched off, leaving entropy and staticity.
    Where the installed OpenCV has no HOG people detector (OpenCV 5), staticity is switched off.
    """
    from dmc_mapping.core.dynamic_objects import hog_available

    inputs = {"image_topic": sample.image_topic, "image_transport": sample.image_transport}
    networks = {"device": config.model.device, "inference_backend": config.model.inference_backend,
                "precision": config.model.precision}
    memorability: dict[str, object] = {**inputs, **networks}
    if config.model.backbone == "tiny":
        memorability["w_memorability"] = 0.0
    if config.params_file is None and not hog_available():
        memorability["detector"] = "none"  # staticity off, said once in the summary rather than as an error
    return {
        "scene_classifier_node": {**inputs, "scene_classes_dir": str(sample.scene_classes),
                                  "backbone": config.model.backbone, **networks},
        "memorability_node": memorability,
        "dmc_mapper_node": {**inputs, "map_path": str(config.map_path), "map_mode": "create",
                            "join_timeout_s": JOIN_TIMEOUT_S, "join_max_frames": 1000, **sampler_settings(config)},
        "localizer_node": {**inputs, "map_path": str(config.map_path), "descriptor": config.descriptor,
                           "cnn_backbone": config.model.backbone, **networks, "map_poll_s": 3600.0},
    }


def distance_map_path(map_path: Path) -> Path:
    """Where the distance-interval map of the same size is written: ``maps/demo_distance.db``."""
    return map_path.with_name(f"{map_path.stem}_distance{map_path.suffix or '.db'}")


def _startup_errors() -> tuple[type[Exception], ...]:
    from rclpy.exceptions import ParameterException

    # MapStoreError and CheckpointError are RuntimeErrors; a programming error keeps its traceback
    return (ValueError, RuntimeError, OSError, ParameterException)


def shared_engine(config: DemoConfig) -> InferenceEngine | None:
    """The inference engine the scene classifier and the memorability node share, as they asked for it
    (same backbone, resmem preprocessing, device, inference backend), already built; None when a params file may have
    chosen other settings (asking would build another engine)."""
    if config.params_file is not None:
        return None
    from dmc_mapping.models.engine import get_engine

    model = config.model
    return get_engine(model.backbone_spec, "resmem", model.device, backend=model.inference_backend,
                      precision=model.precision)


def check_classifier(diagnostics: DiagnosticsWatcher) -> None:
    """Fail fast when the scene classifier came up without classes (unreadable reference images): it
    would stay idle, and every frame would wait out the mapper's join timeout."""
    values = diagnostics.wait_for("/scene_classifier_node", DIAGNOSTICS_WAIT_S)
    state = (values or {}).get("state", "")
    if state.startswith("idle"):
        raise DemoError(f"the scene classifier has no usable classes: {state.removeprefix('idle: ')}")


def check_alone(harness: RosHarness, bag: Path, answers_topic: str) -> None:
    """DemoError when another process on this ROS domain publishes what the demo replays or waits
    for: its messages would mix with the bag's (odometry going backwards, foreign decisions)."""
    from dmc_mapping.datasets.bag_io import summarize

    summary = summarize(bag)
    node = harness.node
    foreign = [t for t in (summary.image_topic, summary.odom_topic, summary.label_topic)
               if t and node.count_publishers(t) > 0]  # fmt: skip
    if node.count_publishers(answers_topic) > 1:
        foreign.append(answers_topic)
    if foreign:
        raise DemoError(
            f"another process on ROS domain {harness.context.get_domain_id()} publishes {', '.join(foreign)}: "
            "its messages would mix with the demo's; stop it or set ROS_DOMAIN_ID to a free domain")


def start_node(harness: RosHarness, name: str, overrides: Mapping[str, object]) -> Node:
    """The node ``name`` of ``nodes.one_process.NODE_CLASSES``, with parameter overrides, hosted and spun."""
    from dmc_mapping.nodes.one_process import node_class

    return harness.add_node(node_class(name), overrides)


def start_localizer(harness: RosHarness, overrides: Mapping[str, object], map_path: Path) -> Node:
    """A localizer on ``map_path``, its ``~/reload_map`` answer confirming the map is in use."""
    try:
        node = start_node(harness, "localizer_node", {**overrides, "map_path": str(map_path)})
    except _startup_errors() as exc:
        raise DemoError(f"cannot start the localizer: {exc}") from exc
    loaded, message = harness.trigger("/localizer_node/reload_map")
    if not loaded:
        raise DemoError(f"the localizer cannot use {map_path}: {message}")
    return node


def replay_phase(harness: RosHarness, bag: Path, answers_topic: str, label: str, quiet: bool) -> PhaseResult:
    """Replay ``bag`` in lock-step on ``answers_topic`` with a progress bar; the answers by stamp."""
    from tqdm import tqdm

    from dmc_mapping.datasets.bag_io import BagError
    from dmc_mapping.datasets.replay import BagReplayer, ReplayOptions

    check_alone(harness, bag, answers_topic)
    recorder = harness.record_results(answers_topic)
    options = ReplayOptions(rate=0.0, lockstep=True, lockstep_timeout_s=ANSWER_TIMEOUT_S,
                            decisions_topic=answers_topic, publish_clock=False)  # fmt: skip
    with tqdm(desc=label, unit="frame", disable=quiet, leave=True) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        replayer = BagReplayer(bag, options, node=harness.node, on_progress=progress)
        try:
            counts = replayer.run()
        except BagError as exc:
            raise DemoError(str(exc)) from None
        finally:
            with harness.paused():
                replayer.close()
    recorder.wait_for(counts.answered, RECORDER_SETTLE_S)
    answers, malformed = recorder.snapshot()
    return PhaseResult(counts.images, counts.answered, counts.timeouts, counts.elapsed_s, answers, malformed)


def run_demo(config: DemoConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The three phases and the figures; DemoError (or SampleError) for unusable inputs or a node that
    cannot start."""
    from dmc_mapping.ros.harness import RosHarness

    config.validate()
    sample = find_sample(config.bags, config.map_traversal, config.query_traversal)
    truth_map, truth_query = read_truth(sample.map_bag), read_truth(sample.query_bag)
    overrides = node_overrides(config, sample)
    overrides["localizer_node"].update(window=paper_window_m(truth_query), window_unit="metres")
    remove_map(config.map_path)
    config.map_path.parent.mkdir(parents=True, exist_ok=True)
    ros_args = ["--params-file", str(config.params_file)] if config.params_file else []
    timings: dict[str, float] = {}
    with RosHarness("dmc_demo", ros_args) as harness:
        diagnostics = harness.watch_diagnostics()
        started = time.monotonic()
        log(f"starting the scene classifier ({config.model.backbone}), memorability and mapper nodes ...")
        workers = []
        try:
            for name in ("scene_classifier_node", "memorability_node", "dmc_mapper_node"):
                workers.append(start_node(harness, name, overrides[name]))
        except _startup_errors() as exc:  # a node refusing its parameters, a model or map that cannot load
            raise DemoError(f"cannot start the pipeline: {exc}") from exc
        check_classifier(diagnostics)
        timings["startup_s"] = time.monotonic() - started
        engine = shared_engine(config)
        passes_before = engine.pass_count if engine is not None else 0
        mapping = replay_phase(harness, sample.map_bag, DECISIONS_TOPIC, f"map {sample.map_bag.name}", config.quiet)
        trunk_passes = engine.pass_count - passes_before if engine is not None else None
        harness.remove_nodes(list(reversed(workers)))  # the mapper closes the map store when destroyed
        timings["mapping_s"] = mapping.seconds

        started = time.monotonic()
        start_localizer(harness, overrides["localizer_node"], config.map_path)
        timings["localizer_startup_s"] = time.monotonic() - started
        localizing = replay_phase(harness, sample.query_bag, MATCH_TOPIC, f"localize {sample.query_bag.name}",
                                  config.quiet)  # fmt: skip
        timings["localization_s"] = localizing.seconds

        # the same queries against a distance-interval map of the same size, built from the same traversal
        baseline_path = distance_map_path(config.map_path)
        chosen = distance_interval_selection(truth_map.path, len(map_keyframes(config.map_path)))
        write_truth_map(baseline_path, sample.map_bag, truth_map, chosen)
        harness.remove_nodes(list(harness.nodes))
        start_localizer(harness, overrides["localizer_node"], baseline_path)
        baseline = replay_phase(harness, sample.query_bag, MATCH_TOPIC, "localize against the distance map",
                                config.quiet)  # fmt: skip
        timings["baseline_localization_s"] = baseline.seconds
    run_description = {"backbone": config.model.backbone, "descriptor": config.descriptor,
                       "map_traversal": str(sample.map_bag), "query_traversal": str(sample.query_bag),
                       "sampler": sampler_settings(config)}  # fmt: skip
    figures = summarize_demo(config.map_path, config.tolerance_m, truth_map, truth_query, mapping, localizing,
                             timings, run_description)  # fmt: skip
    figures.update(baseline_figures(baseline_path, truth_query, baseline, config.tolerance_m))
    figures["localizer_window_m"] = overrides["localizer_node"]["window"]
    figures["dmc_versus_distance"] = dmc_versus_distance(
        truth_query, localizing, map_keyframes(config.map_path), baseline, map_keyframes(baseline_path),
        sorted({*TOLERANCE_SWEEP_M, config.tolerance_m}),
    )
    # scene retrieval and ResMem share one engine: one trunk pass per mapped frame, not two
    figures["trunk_passes_per_frame"] = (round(trunk_passes / mapping.images, 3)
                                         if trunk_passes is not None and mapping.images else None)  # fmt: skip
    if config.details_dir is not None:
        write_details(config.details_dir, config.map_path, config.tolerance_m, truth_map, mapping, truth_query,
                      localizing)  # fmt: skip
    return figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    parser.add_argument("--bags", type=Path, default=d.bags, help="sample folder from dmc-mapping synth "
                        "(traversal_<k>/ bags, scene_classes/) (default %(default)s)")
    parser.add_argument("--map", dest="map_path", type=Path, default=d.map_path,
                        help="map store to build; replaced on every run (default %(default)s)")
    parser.add_argument("--json", dest="json_path", type=Path, default=None, help="write the figures as JSON here")
    # the demo runs resnet152_imagenet or tiny (a random test network, ResMem off): DemoConfig.validate
    add_model_arguments(parser, ModelOption.BACKBONE | ModelOption.DEVICE | ModelOption.INFERENCE, DEMO_MODEL)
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
    config = DemoConfig(bags=args.bags, map_path=args.map_path, json_path=args.json_path,
                        model=ModelSettings.from_args(args, DEMO_MODEL), descriptor=args.descriptor,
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
    except (DemoError, SampleError, OSError) as exc:  # OSError: an output (map, --json, --details) cannot be written
        print(f"dmc-mapping demo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0
