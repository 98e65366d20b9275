"""``dmc-mapping export-models``: build the exported graphs ahead of time and say where they are.

A robot with a read-only or size-limited home runs this once (at image build time, with the same
``XDG_CACHE_HOME``) so its nodes load verified graphs instead of exporting at start-up. With
``--precision int8`` it quantizes the OpenVINO trunk from calibration frames (the scene-class
references plus frames of ``--calibration BAG``), measures it on other frames of that bag, and
keeps it only within the accuracy budget (docs/inference.md); otherwise it prints the measured
figures and exits 1, and ``precision: int8`` keeps refusing.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dmc_mapping.core.scene_retrieval import read_class_folders
from dmc_mapping.datasets.bag_io import iter_images
from dmc_mapping.model_options import ModelOption, ModelSettings, add_model_arguments
from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE, CheckpointError
from dmc_mapping.models.backbones import resmem_checkpoint_path
from dmc_mapping.models.engine import PREPROCESSINGS, get_engine
from dmc_mapping.models.export_cache import checkpoint_sha256, exports_dir
from dmc_mapping.models.exported_graphs import load_resmem_head_graph, load_trunk
from dmc_mapping.models.inference_backends import BACKENDS, EXPORTED_BACKENDS
from dmc_mapping.models.quantization import BUDGET, quantize_trunk
from dmc_mapping.models.resmem import RESMEM_INPUT_SIZE, get_resmem_scorer, load_resmem_head

DEFAULT_SCENE_CLASSES = pathlib.Path("bags/scene_classes")
#: the options of export-models: it runs on the CPU and names its backends itself (a list)
EXPORT_OPTIONS = ModelOption.BACKBONE | ModelOption.CHECKPOINT | ModelOption.PREPROCESSING | ModelOption.THREADS


@dataclass(frozen=True)
class Int8Calibration:
    """The frames INT8 is calibrated on (the scene-class references and even frames of the bag) and
    measured on (odd frames of the bag)."""

    bag: pathlib.Path
    scene_classes: pathlib.Path = DEFAULT_SCENE_CLASSES
    calibration_frames: int = 60
    heldout_frames: int = 40


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, EXPORT_OPTIONS | ModelOption.PRECISION)
    parser.add_argument(
        "--inference-backend", dest="export_backends", action="append", choices=[b for b in BACKENDS if b != "torch"],
        help="backend to export for, repeatable (default: openvino and onnxruntime; auto = openvino)",
    )  # fmt: skip
    parser.add_argument("--no-resmem", action="store_true", help="skip the ResMem head (default: exported with the trunk)")
    parser.add_argument("--calibration", type=pathlib.Path, help="int8: a bag whose frames calibrate and test INT8")
    parser.add_argument("--scene-classes", type=pathlib.Path, default=DEFAULT_SCENE_CLASSES,
                        help="int8: reference class folders, calibration frames too (default: %(default)s)")  # fmt: skip
    parser.add_argument("--calibration-frames", type=int, default=60, help="int8: bag frames used to calibrate")
    parser.add_argument("--heldout-frames", type=int, default=40, help="int8: other bag frames the budget is measured on")


def _bag_frames(bag: pathlib.Path, calibration: int, heldout: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Alternate frames of the bag: even ones calibrate, odd ones are held back, evenly spread."""
    frames = [rgb for _, rgb in iter_images(bag)]
    even, odd = frames[0::2], frames[1::2]
    if not even or not odd:
        raise ValueError(f"bag {bag} has {len(frames)} images: INT8 needs at least 2")

    def spread(items: list[np.ndarray], count: int) -> list[np.ndarray]:
        if count >= len(items):
            return items
        return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]

    return spread(even, calibration), spread(odd, heldout)


def exports_resmem(model: ModelSettings, resmem: bool = True) -> bool:
    """The ResMem head is exported with the default backbone and its preprocessing only."""
    return resmem and model.backbone == DEFAULT_BACKBONE and model.preprocessing == "resmem"


def export_int8(model: ModelSettings, calibration: Int8Calibration, resmem: bool = True) -> int:
    """Quantize the OpenVINO trunk within the accuracy budget: 0 when kept, 1 (with the measured
    figures on stderr) when refused."""
    if calibration.calibration_frames < 1 or calibration.heldout_frames < 1:
        raise ValueError("--calibration-frames and --heldout-frames must be >= 1")
    folder = calibration.scene_classes
    references = read_class_folders(folder).images if folder.is_dir() else {}
    frames, heldout = _bag_frames(calibration.bag, calibration.calibration_frames, calibration.heldout_frames)
    engine = get_engine(model.backbone_spec, model.preprocessing, "cpu", model.threads, "openvino")
    head = get_resmem_scorer("cpu", model.threads, model.checkpoint_path, "openvino").head if resmem else None
    images = [image for class_images in references.values() for image in class_images] + frames
    inputs = np.concatenate([engine.preprocess(images[i : i + 16]).numpy() for i in range(0, len(images), 16)])
    print(f"INT8 budget: {BUDGET}; {len(images)} calibration frames ({len(images) - len(frames)} references), "
          f"{len(heldout)} held-back frames of {calibration.bag}")  # fmt: skip
    result = quantize_trunk(engine, inputs, heldout, head, references or None, threads=model.threads)
    if result.entry is None:
        print(result.refusal(), file=sys.stderr)
        return 1
    print(f"int8 openvino trunk ({result.chosen}): {result.entry.path}")
    return 0


def export_fp32(model: ModelSettings, backends: Sequence[str] = EXPORTED_BACKENDS, resmem: bool = True) -> None:
    """The FP32 trunk (and the ResMem head when ``resmem``) for each backend, printed with its path."""
    spec = model.backbone_spec
    source = None
    if resmem:
        source = pathlib.Path(model.checkpoint_path) if model.checkpoint_path else resmem_checkpoint_path()
    for backend in sorted({"openvino" if b == "auto" else b for b in backends}):
        _runner, _interface, entry = load_trunk(spec, PREPROCESSINGS[model.preprocessing], backend, model.threads)
        print(f"{backend} fp32 trunk of {spec.describe()} ({model.preprocessing}): {entry.path}")
        if source is not None:
            _runner, entry = load_resmem_head_graph(
                lambda: load_resmem_head(source), checkpoint_sha256(source), RESMEM_INPUT_SIZE, backend, model.threads
            )
            print(f"{backend} fp32 ResMem head: {entry.path}")


def run(args: argparse.Namespace) -> int:
    model = ModelSettings.from_args(args)
    resmem = exports_resmem(model, not args.no_resmem)
    try:
        if model.precision == "int8":
            if args.calibration is None:
                raise ValueError("--precision int8 needs --calibration BAG (frames to calibrate and to check the budget)")
            calibration = Int8Calibration(args.calibration, args.scene_classes, args.calibration_frames,
                                          args.heldout_frames)  # fmt: skip
            return export_int8(model, calibration, resmem)
        export_fp32(model, args.export_backends or EXPORTED_BACKENDS, resmem)
    except (ValueError, RuntimeError, CheckpointError, OSError) as exc:
        print(f"dmc-mapping export-models: {exc}", file=sys.stderr)
        return 2
    print(f"export cache: {exports_dir()}")
    return 0
