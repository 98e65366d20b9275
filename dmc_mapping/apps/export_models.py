"""``dmc-mapping export-models``: build the exported graphs ahead of time and say where they are.

A robot with a read-only or size-limited home runs this once (at image build time, with the same
``XDG_CACHE_HOME``) so its nodes load verified graphs instead of exporting at start-up; with the
default ``--precision auto`` it also leaves the BF16 verdict ``precision: auto`` reads on a CPU with
BF16 (measured on ``--calibration BAG``'s frames and the scene classes when given, else on the probe
photographs). ``--precision bf16`` measures that verdict on the bag and exits 1 when BF16 cannot
keep the budget. With ``--precision int8`` it quantizes the OpenVINO trunk from calibration frames (the scene-class
references plus frames of ``--calibration BAG``), measures it on other frames of that bag, and
keeps it only within the accuracy budget (docs/inference.md); otherwise it prints the measured
figures and exits 1, and ``precision: int8`` keeps refusing.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from dmc_mapping.core.scene_retrieval import read_class_folders
from dmc_mapping.datasets.bag_io import iter_images
from dmc_mapping.models.backbone_spec import CheckpointError
from dmc_mapping.models.export_cache import exports_dir
from dmc_mapping.models.export_models import export_bf16, export_fp32, export_int8, exports_resmem, probe_bf16
from dmc_mapping.models.inference_backends import BACKENDS, EXPORTED_BACKENDS
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments

DEFAULT_SCENE_CLASSES = pathlib.Path("bags/scene_classes")
#: the options of export-models: it runs on the CPU and names its backends itself (a list)
EXPORT_OPTIONS = ModelOption.BACKBONE | ModelOption.CHECKPOINT | ModelOption.PREPROCESSING | ModelOption.THREADS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, EXPORT_OPTIONS | ModelOption.PRECISION)
    parser.add_argument(
        "--inference-backend", dest="export_backends", action="append", choices=[b for b in BACKENDS if b != "torch"],
        help="backend to export for, repeatable (default: openvino and onnxruntime; auto = openvino)",
    )  # fmt: skip
    parser.add_argument("--no-resmem", action="store_true", help="skip the ResMem head (default: exported with the trunk)")
    parser.add_argument("--calibration", type=pathlib.Path,
                        help="int8: a bag whose frames calibrate and test INT8; bf16 and auto: whose frames test BF16")
    parser.add_argument("--scene-classes", type=pathlib.Path, default=DEFAULT_SCENE_CLASSES,
                        help="int8: reference class folders, calibration frames too (default: %(default)s)")  # fmt: skip
    parser.add_argument("--calibration-frames", type=int, default=60, help="int8: bag frames used to calibrate")
    parser.add_argument("--heldout-frames", type=int, default=40,
                        help="int8, bf16: other bag frames the budget is measured on (default: %(default)s)")


def bag_frames(bag: pathlib.Path, calibration: int, heldout: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Alternate frames of the bag: even ones calibrate, odd ones are held back, evenly spread."""
    if calibration < 1 or heldout < 1:
        raise ValueError("--calibration-frames and --heldout-frames must be >= 1")
    frames = [rgb for _, rgb in iter_images(bag)]
    even, odd = frames[0::2], frames[1::2]
    if not even or not odd:
        raise ValueError(f"bag {bag} has {len(frames)} images: INT8 needs at least 2")

    def spread(items: list[np.ndarray], count: int) -> list[np.ndarray]:
        if count >= len(items):
            return items
        return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]

    return spread(even, calibration), spread(odd, heldout)


def run(args: argparse.Namespace) -> int:
    model = ModelSettings.from_args(args)
    resmem = exports_resmem(model, not args.no_resmem)
    try:
        if model.precision in ("int8", "bf16") and args.calibration is None:
            raise ValueError(f"--precision {model.precision} needs --calibration BAG (frames to check the budget on)")
        references = read_class_folders(args.scene_classes).images if args.scene_classes.is_dir() else {}
        if model.precision == "int8":
            frames, heldout = bag_frames(args.calibration, args.calibration_frames, args.heldout_frames)
            return export_int8(model, references, frames, heldout, str(args.calibration), resmem)
        export_fp32(model, args.export_backends or EXPORTED_BACKENDS, resmem)
        if model.precision in ("auto", "bf16") and args.calibration is not None:
            _calibration, heldout = bag_frames(args.calibration, args.calibration_frames, args.heldout_frames)
            code = export_bf16(model, references, heldout, str(args.calibration))
            if code != 0 and model.precision == "bf16":
                return code
        elif model.precision == "auto":
            probe_bf16(model)
    except (ValueError, RuntimeError, CheckpointError, OSError) as exc:
        print(f"dmc-mapping export-models: {exc}", file=sys.stderr)
        return 2
    print(f"export cache: {exports_dir()}")
    return 0
