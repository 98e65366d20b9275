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

import numpy as np

from dmc_mapping.models.inference_backends import BACKENDS, EXPORTED_BACKENDS, PRECISIONS

DEFAULT_SCENE_CLASSES = pathlib.Path("bags/scene_classes")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backbone", default="resnet152_imagenet", help="resnet152_imagenet | torchvision:<arch> | tiny")
    parser.add_argument("--checkpoint-path", default="", help="checkpoint of torchvision:<arch>, or a ResMem model.pt")
    parser.add_argument("--preprocessing", default="resmem", choices=("resmem", "imagenet"))
    parser.add_argument(
        "--inference-backend", action="append", choices=[b for b in BACKENDS if b != "torch"],
        help="backend to export for, repeatable (default: openvino and onnxruntime; auto = openvino)",
    )  # fmt: skip
    parser.add_argument("--precision", default="fp32", choices=PRECISIONS, help="int8: quantize the OpenVINO trunk")
    parser.add_argument("--no-resmem", action="store_true", help="skip the ResMem head (default: exported with the trunk)")
    parser.add_argument("--calibration", type=pathlib.Path, help="int8: a bag whose frames calibrate and test INT8")
    parser.add_argument("--scene-classes", type=pathlib.Path, default=DEFAULT_SCENE_CLASSES,
                        help="int8: reference class folders, calibration frames too (default: %(default)s)")  # fmt: skip
    parser.add_argument("--calibration-frames", type=int, default=60, help="int8: bag frames used to calibrate")
    parser.add_argument("--heldout-frames", type=int, default=40, help="int8: other bag frames the budget is measured on")
    parser.add_argument("--threads", type=int, default=0, help="inference threads (0: the library's default)")


def _bag_frames(bag: pathlib.Path, calibration: int, heldout: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Alternate frames of the bag: even ones calibrate, odd ones are held back, evenly spread."""
    from dmc_mapping.datasets.bag_io import iter_images

    frames = [rgb for _, rgb in iter_images(bag)]
    even, odd = frames[0::2], frames[1::2]
    if not even or not odd:
        raise ValueError(f"bag {bag} has {len(frames)} images: INT8 needs at least 2")

    def spread(items: list[np.ndarray], count: int) -> list[np.ndarray]:
        if count >= len(items):
            return items
        return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]

    return spread(even, calibration), spread(odd, heldout)


def _int8(args: argparse.Namespace, spec, resmem: bool) -> int:
    from dmc_mapping.core.scene_retrieval import read_class_folders
    from dmc_mapping.models.engine import get_engine
    from dmc_mapping.models.quantization import BUDGET, quantize_trunk
    from dmc_mapping.models.resmem import get_resmem_scorer

    if args.calibration is None:
        raise ValueError("--precision int8 needs --calibration BAG (frames to calibrate and to check the budget)")
    if args.calibration_frames < 1 or args.heldout_frames < 1:
        raise ValueError("--calibration-frames and --heldout-frames must be >= 1")
    references = read_class_folders(args.scene_classes).images if args.scene_classes.is_dir() else {}
    calibration, heldout = _bag_frames(args.calibration, args.calibration_frames, args.heldout_frames)
    engine = get_engine(spec, args.preprocessing, "cpu", args.threads, "openvino")
    head = get_resmem_scorer("cpu", args.threads, args.checkpoint_path, "openvino").head if resmem else None
    images = [image for class_images in references.values() for image in class_images] + calibration
    inputs = np.concatenate([engine.preprocess(images[i : i + 16]).numpy() for i in range(0, len(images), 16)])
    print(f"INT8 budget: {BUDGET}; {len(images)} calibration frames ({len(images) - len(calibration)} references), "
          f"{len(heldout)} held-back frames of {args.calibration}")  # fmt: skip
    result = quantize_trunk(engine, inputs, heldout, head, references or None, threads=args.threads)
    if result.entry is None:
        print(result.refusal(), file=sys.stderr)
        return 1
    print(f"int8 openvino trunk ({result.chosen}): {result.entry.path}")
    return 0


def run(args: argparse.Namespace) -> int:
    from dmc_mapping.models.backbones import DEFAULT_BACKBONE, BackboneSpec, CheckpointError, resmem_checkpoint_path
    from dmc_mapping.models.engine import PREPROCESSINGS
    from dmc_mapping.models.export_cache import checkpoint_sha256, exports_dir
    from dmc_mapping.models.exported_graphs import load_resmem_head_graph, load_trunk
    from dmc_mapping.models.resmem import RESMEM_INPUT_SIZE, load_resmem_head

    spec = BackboneSpec(args.backbone, args.checkpoint_path)
    resmem = not args.no_resmem and args.backbone == DEFAULT_BACKBONE and args.preprocessing == "resmem"
    try:
        if args.precision == "int8":
            return _int8(args, spec, resmem)
        backends = sorted({"openvino" if b == "auto" else b for b in (args.inference_backend or EXPORTED_BACKENDS)})
        source = None
        if resmem:
            source = pathlib.Path(args.checkpoint_path) if args.checkpoint_path else resmem_checkpoint_path()
        for backend in backends:
            _runner, _interface, entry = load_trunk(spec, PREPROCESSINGS[args.preprocessing], backend, args.threads)
            print(f"{backend} fp32 trunk of {spec.describe()} ({args.preprocessing}): {entry.path}")
            if source is not None:
                _runner, entry = load_resmem_head_graph(
                    lambda: load_resmem_head(source), checkpoint_sha256(source), RESMEM_INPUT_SIZE, backend, args.threads
                )
                print(f"{backend} fp32 ResMem head: {entry.path}")
    except (ValueError, RuntimeError, CheckpointError, OSError) as exc:
        print(f"dmc-mapping export-models: {exc}", file=sys.stderr)
        return 2
    print(f"export cache: {exports_dir()}")
    return 0
