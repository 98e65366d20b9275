"""``dmc-mapping map info|export|push|pull``: inspect a map store, write it as a rosbag2 bag, or move
it between a map file and a map store server (``postgresql://user@host:port/db?map=NAME``).
Every command takes a file path or a store URL where it reads a map.

This module is only the command line, at the application level: the map store is ``core.visual_map``,
and the bag writing lives in ``datasets/map_export.py``, beside the other bag code and its message
factory (rosbags messages, no rclpy, so a map opens in Foxglove or plays with ``ros2 bag play`` on a
machine without the package's nodes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

from dmc_mapping.core.visual_map import (
    METADATA_POSE_FRAME,
    MapStore,
    MapStoreError,
    VisualMap,
    copy_map,
    is_store_url,
    open_map,
)

#: what a map argument takes
MAP_HELP = "map store file (.db) or postgresql://user@host:port/db?map=NAME"

_NS_PER_S = 1_000_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="{info,export,push,pull}")
    info = sub.add_parser("info", help="counts by scene class and reason, extent, path length, metadata")
    info.add_argument("map", help=MAP_HELP)
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    export = sub.add_parser(
        "export", help="write the map as a rosbag2 bag (keyframes, keyframe poses and info, path, markers)"
    )
    export.add_argument("map", help=MAP_HELP)
    export.add_argument("out", type=Path, help="bag folder to create")
    export.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag2 storage plugin")
    export.add_argument(
        "--pose-frame",
        default=None,
        help=f"frame of the keyframe poses (default: metadata {METADATA_POSE_FRAME!r}, else 'odom')",
    )
    export.add_argument("--compressed", action="store_true",
                        help="images as sensor_msgs/CompressedImage on /visual_map/keyframes/compressed (JPEG)")
    export.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of --compressed (1..100)")
    export.add_argument("--marker-scale", type=float, default=1.0, help="keyframe sphere diameter (m) of the markers")
    export.add_argument("--overwrite", action="store_true", help="replace an existing bag folder")
    push = sub.add_parser("push", help="copy a map file into an empty map on a server, every field as stored")
    push.add_argument("file", type=Path, help="map store file (.db)")
    push.add_argument("url", help="postgresql://user@host:port/db?map=NAME (an empty or new map)")
    pull = sub.add_parser("pull", help="copy a map from a server into a new map file (a robot's offline copy)")
    pull.add_argument("url", help="postgresql://user@host:port/db?map=NAME")
    pull.add_argument("file", type=Path, help="map store file (.db) to write")
    pull.add_argument("--overwrite", action="store_true", help="replace an existing map file")


def run(args: argparse.Namespace) -> int:
    from dmc_mapping.datasets.map_export import ExportError

    try:
        if args.action == "info":
            summary = summarise(args.map)
            print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
            return 0
        if args.action == "push":
            return _push(args.file, args.url)
        if args.action == "pull":
            return _pull(args.url, args.file, args.overwrite)
        return _export(args)
    except (MapStoreError, ExportError) as exc:
        print(f"dmc-mapping map {args.action}: error: {exc}", file=sys.stderr)
        return 1


# --- info --------------------------------------------------------------------------------------


def summarise(map_path: str | Path) -> dict[str, object]:
    """Counts, extent and path lengths of a map, read without decoding images."""
    by_class: Counter[str] = Counter()
    by_reason: Counter[str] = Counter()
    lows, highs = [math.inf] * 3, [-math.inf] * 3
    first_stamp = last_stamp = None
    odometry_path = polyline = 0.0
    previous = None
    robots: Counter[str] = Counter()
    with open_map(map_path) as store:
        for kf in store.iter_keyframes(with_images=False):
            robots[kf.robot or "(single robot)"] += 1
            by_class[kf.scene_class] += 1
            by_reason[kf.reason] += 1
            lows = [min(a, b) for a, b in zip(lows, kf.position, strict=True)]
            highs = [max(a, b) for a, b in zip(highs, kf.position, strict=True)]
            first_stamp = kf.stamp_ns if first_stamp is None else min(first_stamp, kf.stamp_ns)
            last_stamp = kf.stamp_ns if last_stamp is None else max(last_stamp, kf.stamp_ns)
            if previous is not None:
                polyline += math.dist(previous.position, kf.position)
                if math.isfinite(kf.distance_since_last):
                    odometry_path += kf.distance_since_last
            previous = kf
        count = len(store)
        descriptors = {}
        for name in store.descriptor_names():
            ids, matrix = store.descriptors(name)
            descriptors[name] = {"count": len(ids), "dim": int(matrix.shape[1])}
        metadata = store.metadata()
    return {
        "map": str(map_path),
        "schema_version": store.schema_version,
        "keyframes": count,
        "by_scene_class": dict(by_class.most_common()),
        "by_reason": dict(by_reason.most_common()),
        "by_robot": dict(robots.most_common()),
        "extent": {"min": lows, "max": highs} if count else None,
        "first_stamp_ns": first_stamp,
        "last_stamp_ns": last_stamp,
        "duration_s": (last_stamp - first_stamp) / _NS_PER_S if count else 0.0,
        "path_length_m": odometry_path,
        "keyframe_polyline_m": polyline,
        "descriptors": descriptors,
        "metadata": metadata,
    }


def format_summary(summary: dict[str, object]) -> str:
    lines = [
        f"map: {summary['map']} (schema {summary['schema_version']})",
        f"keyframes: {summary['keyframes']}",
    ]
    if summary["keyframes"]:
        extent = summary["extent"]
        axes = ", ".join(
            f"{axis} [{low:.2f}, {high:.2f}]" for axis, low, high in zip("xyz", extent["min"], extent["max"], strict=True)
        )
        lines += [
            f"duration: {summary['duration_s']:.1f} s (stamps {summary['first_stamp_ns']} .. {summary['last_stamp_ns']})",
            f"path length between keyframes (odometry): {summary['path_length_m']:.1f} m",
            f"keyframe polyline length: {summary['keyframe_polyline_m']:.1f} m",
            f"extent (m): {axes}",
        ]
    for title, key in (("by scene class", "by_scene_class"), ("by reason", "by_reason"), ("by robot", "by_robot")):
        lines.append(f"{title}:")
        lines += [f"  {name:<24} {n}" for name, n in summary[key].items()]
    if summary["descriptors"]:
        lines.append("descriptors:")
        lines += [f"  {name:<24} {d['count']} x {d['dim']}" for name, d in summary["descriptors"].items()]
    lines.append("metadata:")
    lines += [f"  {key}: {json.dumps(value)}" for key, value in summary["metadata"].items()]
    return "\n".join(lines)


# --- push / pull -------------------------------------------------------------------------------


def _push(file: Path, url: str) -> int:
    """A robot's map file into a server map (empty or new): ids, images and descriptors as stored."""
    if not is_store_url(url):
        raise MapStoreError(f"{url}: map push copies into a postgresql:// map store URL")
    with VisualMap.open(file) as source, open_map(url, "append") as target:
        copied = _copy_with_progress(source, target)
        print(f"pushed {copied} keyframes from {file} to {target.location}")
    return 0


def _pull(url: str, file: Path, overwrite: bool) -> int:
    """A server map into a new map file, written beside it and moved into place when complete."""
    if not is_store_url(url):
        raise MapStoreError(f"{url}: map pull copies from a postgresql:// map store URL")
    with open_map(url) as source:
        source.backup_to(file, replace=overwrite)
        print(f"pulled {len(source)} keyframes from {source.location} to {file}")
    return 0


def _copy_with_progress(source: MapStore, target: MapStore) -> int:
    from tqdm import tqdm

    with tqdm(total=len(source), desc="copy", unit="kf") as bar:
        return copy_map(source, target, progress=lambda done: bar.update(done - bar.n))


# --- export ------------------------------------------------------------------------------------


def _export(args: argparse.Namespace) -> int:
    from dmc_mapping.datasets.map_export import export_map

    result = export_map(
        args.map, args.out, storage=args.storage, pose_frame=args.pose_frame, compressed=args.compressed,
        jpeg_quality=args.jpeg_quality, marker_scale=args.marker_scale, overwrite=args.overwrite,
    )
    topics = ", ".join(f"{topic} {count}" for topic, count in sorted(result.messages.items()))
    print(f"wrote {result.keyframes} keyframes to {args.out} ({args.storage}): {topics or 'no messages'}")
    if result.skipped:
        print(f"dmc-mapping map export: skipped {len(result.skipped)} unreadable keyframes (see warnings above)",
              file=sys.stderr)
        return 1
    return 0
