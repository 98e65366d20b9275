"""``dmc-mapping evaluate cache``: run the networks once over traversals and keep every per-frame score.

Every sweep of the experiments (thresholds, strategies, map shares, descriptors) reads this cache,
so trying a setting never re-runs a network. This module is the command and the cache's public
face (the names below are re-exported); the parts live beside it:
:mod:`~dmc_mapping.evaluation.cache_format` (the file format, numpy only),
:mod:`~dmc_mapping.evaluation.cache_producers` (the settings and the networks, torch),
:mod:`~dmc_mapping.evaluation.bag_frames` (reading the bags),
:mod:`~dmc_mapping.evaluation.cache_build` (the local engine) and
:mod:`~dmc_mapping.evaluation.ray_engine` (``--engine ray``: the frames sharded over a Ray cluster,
the same cache written).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from dataclasses import asdict, fields
from pathlib import Path

from dmc_mapping.evaluation.cache_build import build_cache
from dmc_mapping.evaluation.cache_format import CacheError, ScoreCache, TraversalInfo
from dmc_mapping.evaluation.cache_producers import CacheSettings, NetworkProducers
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments

#: what the experiments import from here (the command's module): the cache, its settings and engine
__all__ = ["CacheError", "CacheSettings", "NetworkProducers", "ScoreCache", "TraversalInfo", "build_cache"]


#: the model options' defaults are the cache's own (two torch threads, where other commands leave the library's)
MODEL_DEFAULTS = ModelSettings(**{f.name: getattr(CacheSettings(), f.name) for f in fields(ModelSettings)})
#: the options that only ``--engine ray`` reads
RAY_OPTIONS = ("address", "workers", "num_gpus_per_worker", "chunk_frames", "chunks")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dmc_mapping.evaluation.ray_engine import RayOptions

    d = CacheSettings()
    parser.add_argument("bags", nargs="+", type=Path, help="traversal bags (rosbag2 folders)")
    parser.add_argument("--out", type=Path, required=True, help="the cache file to write (.npz)")
    parser.add_argument("--scene-classes", type=Path, help="reference class folders scene_classes/<class>/*.png")
    parser.add_argument("--labels", type=Path, nargs="*", help="one labels csv per bag (default: the bag's "
                        "/ground_truth/scene topic, else labels.csv inside the bag folder)")
    add_model_arguments(parser, ModelOption.ALL, MODEL_DEFAULTS)
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--no-resmem", action="store_true", help="leave ResMem out of the memorability score")
    parser.add_argument("--staticity", default=d.staticity, choices=("hog", "none"))
    parser.add_argument("--descriptors", default=",".join(d.descriptors), help="comma list of patchnorm, cnn")
    parser.add_argument("--max-jump-m", type=float, default=d.max_jump_m,
                        help="odometry steps longer than this are skipped as glitches (default %(default)s m)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true", help="add the traversals to an existing cache (same settings)")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing cache")
    ray = parser.add_argument_group("Ray (--engine ray; docs/ray.md)")
    ray.add_argument("--engine", default="local", choices=("local", "ray"),
                     help="local: this process (default); ray: chunks of frames scored by the workers of a Ray cluster")
    ray.add_argument("--address", help="the Ray cluster to join (ray://host:10001, host:6379 or auto; "
                     "default: a Ray instance on this machine, for this run)")
    ray.add_argument("--workers", type=int, help="Ray workers, each with its own networks (default: as many as fit)")
    ray.add_argument("--num-gpus-per-worker", type=float, help="GPUs per Ray worker (fractions share one; default 0)")
    ray.add_argument("--chunk-frames", type=int, help=f"images per chunk (default {RayOptions().chunk_frames}, "
                     "rounded up to whole batches)")
    ray.add_argument("--chunks", type=Path, help="folder of the finished chunks, kept until the cache is written "
                     "so a killed run resumes (default: <out>.chunks)")


def run(args: argparse.Namespace) -> int:
    from dmc_mapping.core.scene_retrieval import SceneClassesError
    from dmc_mapping.datasets.bag_io import BagError
    from dmc_mapping.datasets.labels import LabelError
    from dmc_mapping.models.backbones import CheckpointError

    if args.out.exists() and not (args.append or args.overwrite):
        print(f"evaluate cache: {args.out} exists (use --append to add traversals or --overwrite)", file=sys.stderr)
        return 2
    if args.labels and len(args.labels) != len(args.bags):
        print(f"evaluate cache: {len(args.labels)} labels files for {len(args.bags)} bags", file=sys.stderr)
        return 2
    settings = CacheSettings(
        **asdict(ModelSettings.from_args(args, MODEL_DEFAULTS)), batch_size=args.batch_size, resmem=not args.no_resmem,
        staticity=args.staticity, descriptors=tuple(d.strip() for d in args.descriptors.split(",") if d.strip()),
        max_jump_m=args.max_jump_m,
    )
    if args.engine == "local":
        given = [f"--{name.replace('_', '-')}" for name in RAY_OPTIONS if getattr(args, name) is not None]
        if given:
            print(f"evaluate cache: {', '.join(given)} only apply with --engine ray", file=sys.stderr)
            return 2
    try:
        existing = ScoreCache.load(args.out) if args.append and args.out.exists() else None
        if args.engine == "ray":
            cache = _build_on_ray(args, settings, existing)
        else:
            producers = NetworkProducers(settings)
            if existing is not None:  # refuse before spending minutes on the networks
                existing.check_fingerprint(producers.fingerprint(args.scene_classes))
            cache = build_cache(args.bags, producers, args.scene_classes, args.labels)
        notes = cache.settings["notes"]
        if existing is not None:
            cache = existing.merge(cache)
        cache.save(args.out)
    except (CacheError, BagError, LabelError, SceneClassesError, CheckpointError, ValueError, RuntimeError) as exc:
        print(f"evaluate cache: {exc}", file=sys.stderr)
        return 2
    if args.engine == "ray":
        from dmc_mapping.evaluation.ray_engine import RayOptions, chunks_folder

        shutil.rmtree(chunks_folder(args.out, RayOptions(chunks_dir=args.chunks)), ignore_errors=True)
    for note in notes:
        print(f"note: {note}")
    for name in cache.traversal_names:
        info = cache.traversal_info(name)
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(info["skipped"].items())) or "none"
        print(f"{name}: {info['frames']} frames (skipped: {skipped}; labels: {info['labels_source'] or 'none'})")
    print(f"wrote {args.out} ({len(cache)} frames, classes: {', '.join(cache.classes) or 'none'})")
    return 0


def _build_on_ray(args: argparse.Namespace, settings: CacheSettings, existing: ScoreCache | None) -> ScoreCache:
    from dmc_mapping.evaluation.ray_engine import RayOptions, build_cache_on_ray, chunks_folder

    defaults = RayOptions()
    options = RayOptions(
        address=args.address or "", workers=args.workers if args.workers is not None else defaults.workers,
        num_gpus_per_worker=args.num_gpus_per_worker if args.num_gpus_per_worker is not None
        else defaults.num_gpus_per_worker,
        chunk_frames=args.chunk_frames or defaults.chunk_frames, chunks_dir=args.chunks,
    )
    cache, stats = build_cache_on_ray(args.bags, settings, args.out, args.scene_classes, args.labels,
                                      options=options, existing=existing)
    print(f"ray: {stats.chunks} chunks, {stats.computed} scored by {stats.workers} workers, {stats.resumed} resumed "
          f"from {chunks_folder(args.out, options)}")
    return cache
