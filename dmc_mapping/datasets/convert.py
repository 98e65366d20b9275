"""``dmc-mapping convert stlucia|nordland|frames``: datasets to rosbag2 bags the package replays.

Every converter writes the same bag shape (``bag_io``): images (raw rgb8 or JPEG with
``--compressed``), ``nav_msgs/Odometry`` in a local ENU ``map`` frame with the heading of the
motion, and ``/ground_truth/scene`` labels when ``--labels`` is given. Frames without a position
(outside the GPS log, in a drop-out longer than the bridging limit, undecodable) are skipped and
counted; a video shorter or longer than its GPS log is reported, never silently cut.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dmc_mapping.core.geodesy import Datum, Track, yaw_to_quaternion
from dmc_mapping.core.image_decoding import DEFAULT_MAX_IMAGE_PIXELS
from dmc_mapping.datasets.bag_io import STORAGES, BagError, BagWriter
from dmc_mapping.datasets.frames import FrameSourceError, VideoSource, iter_folder, numbered_frames
from dmc_mapping.datasets.labels import LabelError, Labels, read_labels
from dmc_mapping.datasets.nordland import GpsFormatError, read_nordland_gps
from dmc_mapping.datasets.stlucia import FPS as STLUCIA_FPS
from dmc_mapping.datasets.stlucia import StLuciaFormatError, read_fgps

#: stamp of a converted dataset's first frame when none is given (no wall clock: reproducible bags)
DEFAULT_START_NS = 1_600_000_000 * 1_000_000_000


#: unreadable source frames named one by one in the report; the rest are counted
MAX_UNREADABLE_LINES = 10


class ConvertError(ValueError):
    """Bad converter input or options, reported as one line with exit code 2."""


@dataclass(frozen=True)
class ConvertOptions:
    out: Path
    storage: str = "mcap"
    compressed: bool = False
    jpeg_quality: int = 90
    resize: tuple[int, int] | None = None
    every: int = 1
    overwrite: bool = False
    labels: Labels | None = None
    frame_id: str = "map"
    progress: bool = True
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS  # source frames above this are refused undecoded

    def validate(self) -> None:
        if self.storage not in STORAGES:
            raise ConvertError(f"--storage {self.storage!r} is not one of {', '.join(STORAGES)}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConvertError(f"--jpeg-quality {self.jpeg_quality} is not in 1..100")
        if self.every < 1:
            raise ConvertError(f"--every {self.every} must be at least 1")
        if self.resize is not None and min(self.resize) < 1:
            raise ConvertError(f"--resize {self.resize} must be positive")
        if self.max_image_pixels < 1:
            raise ConvertError(f"--max-image-pixels {self.max_image_pixels} must be at least 1")


@dataclass
class ConvertReport:
    """What a conversion wrote and skipped, and the notices a user must see."""

    out: Path
    frames_read: int = 0
    frames_written: int = 0
    labelled: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    notices: list[str] = field(default_factory=list)
    datum: Datum | None = None
    unreadable: list[str] = field(default_factory=list)  # "file: why" of the source frames left out

    def lines(self) -> list[str]:
        out = [f"wrote {self.frames_written} of {self.frames_read} frames to {self.out}"
               + (f" ({self.labelled} labelled)" if self.labelled else "")]
        if self.datum is not None:
            out.append(f"ENU origin (datum): {self.datum.lat:.7f},{self.datum.lon:.7f}")
        if self.skipped:
            out.append("skipped: " + ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())))
        out += [f"note: {n}" for n in self.notices]
        out += [f"unreadable: {line}" for line in self.unreadable[:MAX_UNREADABLE_LINES]]
        if len(self.unreadable) > MAX_UNREADABLE_LINES:
            out.append(f"unreadable: ... and {len(self.unreadable) - MAX_UNREADABLE_LINES} more")
        return out


def write_bag(frames: Iterable[tuple[int, np.ndarray | None]], stamp_of: Callable[[int], int], track: Track,
              options: ConvertOptions, total: int | None, report: ConvertReport) -> ConvertReport:
    """The shared loop: pose at each frame's stamp, odometry, label, then the image."""
    import cv2
    from tqdm import tqdm

    speed_window: list[tuple[int, tuple[float, float, float]]] = []
    with (BagWriter(options.out, storage=options.storage, overwrite=options.overwrite, compressed=options.compressed,
                    jpeg_quality=options.jpeg_quality) as bag,
          tqdm(total=total, desc=f"convert {options.out.name}", unit="frame", disable=not options.progress) as bar):
        for number, rgb in frames:
            bar.update(1)
            report.frames_read += 1
            if rgb is None:
                report.skipped["unreadable_frame"] += 1
                continue
            stamp = stamp_of(number)
            pose = track.pose(stamp)
            if isinstance(pose, str):
                report.skipped[pose] += 1
                continue
            position, yaw = pose
            speed = 0.0
            if speed_window:
                last_stamp, last = speed_window[-1]
                speed = float(np.linalg.norm(np.subtract(position, last))) / max((stamp - last_stamp) / 1e9, 1e-9)
            speed_window[:] = [(stamp, position)]
            if options.resize is not None:
                rgb = cv2.resize(rgb, options.resize, interpolation=cv2.INTER_AREA)
            bag.write_odometry(stamp, position, yaw_to_quaternion(yaw), options.frame_id, speed)
            if options.labels is not None:
                label = options.labels.label_for(number, stamp)
                if label is None:
                    report.skipped["unlabelled (frame kept)"] += 1
                else:
                    bag.write_label(stamp, label)
                    report.labelled += 1
            bag.write_image(stamp, rgb)
            report.frames_written += 1
        if report.frames_written == 0:
            raise ConvertError(f"no frame could be written ({dict(report.skipped)}); check the GPS and frame timing")
    return report


def _length_notice(kind: str, frames: int, gps: int, gps_unit: str) -> str | None:
    if frames == gps:
        return None
    relation = "shorter" if frames < gps else "longer"
    return f"the {kind} ({frames} frames) is {relation} than its GPS log ({gps} {gps_unit}); " + (
        "frames beyond the log are skipped (outside_gps)" if frames > gps else "the rest of the log has no frames")


# ----------------------------------------------------------------------------------- St. Lucia
def convert_stlucia(video: Path, gps_path: Path, options: ConvertOptions, lat_sign: str = "south",
                    datum: Datum | None = None, start_ns: int = DEFAULT_START_NS, fps: float = STLUCIA_FPS) -> ConvertReport:
    options.validate()
    gps = read_fgps(gps_path, lat_sign)
    source = VideoSource.open(video)
    track, used = gps.track(start_ns, fps, datum)
    report = ConvertReport(options.out, datum=used)
    report.skipped.update({f"gps_{k}": v for k, v in gps.skipped.items()})
    frames = source.count_frames()
    notice = _length_notice("video", frames, len(gps), "lines")
    if notice:
        report.notices.append(notice)
    if source.fps and abs(source.fps - fps) > 0.01:
        report.notices.append(f"the video says {source.fps:g} fps; frames are stamped at {fps:g} fps (--fps)")
    total = (frames + options.every - 1) // options.every
    return write_bag(source.frames(options.every), lambda i: start_ns + round(i * 1e9 / fps), track, options, total, report)


# ------------------------------------------------------------------------------------ Nordland
def convert_nordland(gps_path: Path, options: ConvertOptions, video: Path | None = None, frames_dir: Path | None = None,
                     fps: float | None = None, offset_s: float = 0.0, max_gap_s: float = 10.0, datum: Datum | None = None,
                     start_ns: int = DEFAULT_START_NS) -> ConvertReport:
    """Frames at ``first fix + offset_s + frame / fps``; fixes interpolated, gaps up to ``max_gap_s`` bridged."""
    options.validate()
    if (video is None) == (frames_dir is None):
        raise ConvertError("give exactly one of --video or --frames")
    if not max_gap_s > 0:
        raise ConvertError(f"--max-gap {max_gap_s} must be > 0 s")
    gps = read_nordland_gps(gps_path)
    track, used = gps.track(start_ns, max_gap_s, datum)
    report = ConvertReport(options.out, datum=used)
    report.skipped.update({f"gps_{k}": v for k, v in gps.skipped.items()})
    long_gaps = gps.gaps(max_gap_s)
    if long_gaps:
        worst = max(long_gaps, key=lambda g: g[1])
        report.notices.append(f"{len(long_gaps)} GPS drop-outs longer than {max_gap_s:g} s are not bridged (longest "
                              f"{worst[1]:.0f} s at {_clock(worst[0])}); their frames are skipped (gps_gap)")
    gps_duration = float(gps.seconds[-1] - gps.seconds[0])
    if video is not None:
        source = VideoSource.open(video)
        rate = fps or source.fps
        if not rate or rate <= 0:
            raise ConvertError(f"video {video} does not state its frame rate; give --fps")
        count = source.count_frames()
        iterator: Iterator[tuple[int, np.ndarray | None]] = source.frames(options.every)
        duration = (count - 1) / rate
        total = (count + options.every - 1) // options.every
    else:
        assert frames_dir is not None   # exactly one source, checked above
        rate = fps or 1.0
        listing = numbered_frames(frames_dir)
        iterator = iter_folder(listing, options.every, options.max_image_pixels, report.unreadable)
        duration = (listing[-1][0] - listing[0][0]) / rate
        total = (len(listing) + options.every - 1) // options.every
    if abs(duration + offset_s - gps_duration) > max(2.0, 2.0 / rate):
        relation = "shorter" if duration + offset_s < gps_duration else "longer"
        report.notices.append(f"the frames span {duration:.1f} s (+ offset {offset_s:g} s), {relation} than the GPS log "
                              f"({gps_duration:.1f} s); frames outside the log are skipped (outside_gps)")
    return write_bag(iterator, lambda n: start_ns + round((offset_s + n / rate) * 1e9), track, options, total, report)


def _clock(seconds: float) -> str:
    s = int(seconds) % 86_400
    return f"{s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}"


# -------------------------------------------------------------------------------------- frames
def read_poses(path: Path, datum: Datum | None) -> tuple[str, np.ndarray, np.ndarray, Datum | None, Counter[str]]:
    """A poses csv: ``frame|stamp_ns`` then ``x,y[,z]`` (ENU metres) or ``lat,lon[,alt]`` (degrees)."""
    import csv

    from dmc_mapping.core.geodesy import geodetic_to_enu, valid_fix_mask

    if not path.is_file():
        raise ConvertError(f"poses file {path} does not exist")
    with open(path, newline="", encoding="utf-8") as handle:
        rows = [r for r in csv.reader(handle) if r and any(c.strip() for c in r)]
    if not rows:
        raise ConvertError(f"poses file {path} is empty")
    header = [c.strip().lower() for c in rows[0]]
    columns_ok = header[1:3] in (["x", "y"], ["lat", "lon"])
    if len(header) not in (3, 4) or header[0] not in ("frame", "stamp_ns") or not columns_ok:
        raise ConvertError(f"poses file {path}: header {','.join(rows[0])!r} is not "
                           "frame|stamp_ns,x,y[,z] or frame|stamp_ns,lat,lon[,alt]")
    geodetic = header[1] == "lat"
    keys, values, skipped = [], [], Counter()
    for row in rows[1:]:
        try:
            if len(row) != len(header):
                raise ValueError
            key = int(row[0])
            vals = [float(v) for v in row[1:]] + [0.0] * (4 - len(header))
        except ValueError:
            skipped["bad_pose_row"] += 1
            continue
        if not np.all(np.isfinite(vals)) or (geodetic and not valid_fix_mask(np.array([vals[0]]), np.array([vals[1]]))[0]):
            skipped["bad_pose_row"] += 1
            continue
        keys.append(key)
        values.append(vals[:3])
    if len(keys) < 2:
        raise ConvertError(f"poses file {path} has fewer than two usable rows ({dict(skipped)})")
    order = np.argsort(keys, kind="stable")
    keys_arr, points = np.array(keys)[order], np.array(values)[order]
    unique = np.concatenate([[True], np.diff(keys_arr) > 0])
    skipped["duplicate_pose_key"] += int((~unique).sum())
    keys_arr, points = keys_arr[unique], points[unique]
    used = None
    if geodetic:
        points, used = geodetic_to_enu(points[:, 0], points[:, 1], points[:, 2], datum)
    return header[0], keys_arr, points, used, Counter({k: v for k, v in skipped.items() if v})


def convert_frames(images: Path, options: ConvertOptions, poses: Path | None = None, fps: float | None = None,
                   speed: float = 1.0, datum: Datum | None = None, start_ns: int = DEFAULT_START_NS,
                   max_gap_s: float = 10.0) -> ConvertReport:
    options.validate()
    listing = numbered_frames(images)
    if poses is None and fps is None:
        raise ConvertError("give --poses CSV or --fps F")
    if fps is not None and not fps > 0:
        raise ConvertError(f"--fps {fps} must be > 0")
    report = ConvertReport(options.out)
    if poses is None:
        assert fps is not None
        rate = fps
        numbers = np.array([n for n, _ in listing], dtype=float)
        stamps = start_ns + np.round(numbers / rate * 1e9).astype(np.int64)
        points = np.stack([(numbers - numbers[0]) / rate * speed, np.zeros_like(numbers), np.zeros_like(numbers)], axis=1)
        track = Track(stamps, points)
        report.notices.append(f"no poses: odometry is a straight line along x at {speed:g} m/s")

        def stamp_of(n: int) -> int:
            return start_ns + round(n / rate * 1e9)
    else:
        key, keys, points, used, skipped = read_poses(poses, datum)
        report.datum = used
        report.skipped.update(skipped)
        if key == "frame":
            rate = fps or 1.0
            track = Track(start_ns + np.round(keys / rate * 1e9).astype(np.int64), points, int(max_gap_s * 1e9))

            def stamp_of(n: int) -> int:
                return start_ns + round(n / rate * 1e9)
        else:
            track = Track(keys, points, int(max_gap_s * 1e9))
            if len(listing) != len(keys):
                report.notices.append(f"{len(listing)} images but {len(keys)} poses keyed by stamp_ns: image i gets stamp i")
            by_number = {n: int(keys[min(i, len(keys) - 1)]) for i, (n, _) in enumerate(listing)}

            def stamp_of(n: int) -> int:
                return by_number[n]
    total = (len(listing) + options.every - 1) // options.every
    frames = iter_folder(listing, options.every, options.max_image_pixels, report.unreadable)
    return write_bag(frames, stamp_of, track, options, total, report)


# ------------------------------------------------------------------------------------------ CLI
def size_argument(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` as an argparse type."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WIDTHxHEIGHT") from None
    return w, h


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output bag folder")
    parser.add_argument("--storage", choices=STORAGES, default="mcap", help="rosbag2 storage (default mcap)")
    parser.add_argument("--labels", type=Path, help="scene labels csv (frame,class or stamp_ns,class)")
    parser.add_argument("--compressed", action="store_true", help="JPEG CompressedImage instead of raw rgb8")
    parser.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality with --compressed (default 90)")
    parser.add_argument("--resize", type=size_argument, help="resize frames to WIDTHxHEIGHT")
    parser.add_argument("--every", type=int, default=1, help="keep every N-th frame (default 1)")
    parser.add_argument("--datum", help="ENU origin lat,lon[,alt] (default: the first fix)")
    parser.add_argument("--start-ns", type=int, default=DEFAULT_START_NS, help="stamp of the first frame, ns")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")
    parser.add_argument("--max-image-pixels", type=int, default=DEFAULT_MAX_IMAGE_PIXELS,
                        help="source frames of more pixels (width x height, read before decoding) are left out as "
                             f"unreadable (default {DEFAULT_MAX_IMAGE_PIXELS}, 4096x2160, the nodes' max_image_pixels)")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="exit 0 when source frames could not be read (they are left out either way)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dataset", required=True, metavar="stlucia|nordland|frames")
    st = sub.add_parser("stlucia", help="St. Lucia webcam_video.avi + fGPS.txt")
    st.add_argument("--video", type=Path, required=True, help="webcam_video.avi")
    st.add_argument("--gps", type=Path, required=True, help="fGPS.txt (one lat,lon line per frame)")
    st.add_argument("--lat-sign", choices=("south", "north"), default="south",
                    help="hemisphere of the unsigned latitudes (default south)")
    st.add_argument("--fps", type=float, default=STLUCIA_FPS, help="frame rate (default 15)")
    _common(st)
    no = sub.add_parser("nordland", help="Nordland season: GPS csv + video or extracted frames")
    no.add_argument("--gps", type=Path, required=True, help="SEASON.csv (tid,lat,lon,speed,course,alt)")
    source = no.add_mutually_exclusive_group(required=True)
    source.add_argument("--video", type=Path, help="the season's video")
    source.add_argument("--frames", type=Path, help="folder of extracted frames, numbered")
    no.add_argument("--fps", type=float, help="frame rate (default: the video's; 1 for --frames)")
    no.add_argument("--offset", type=float, default=0.0, help="seconds from the first GPS fix to frame 0")
    no.add_argument("--max-gap", type=float, default=10.0, help="longest GPS drop-out bridged by interpolation, s")
    _common(no)
    fr = sub.add_parser("frames", help="any folder of numbered frames")
    fr.add_argument("--images", type=Path, required=True, help="folder of numbered images")
    fr.add_argument("--poses", type=Path, help="csv frame|stamp_ns,x,y[,z] or frame|stamp_ns,lat,lon[,alt]")
    fr.add_argument("--fps", type=float, help="frame rate (required without --poses stamp_ns)")
    fr.add_argument("--speed", type=float, default=1.0, help="m/s of the straight-line odometry without --poses")
    _common(fr)


def run(args: argparse.Namespace) -> int:
    try:
        labels = read_labels(args.labels) if args.labels else None
        datum = Datum.parse(args.datum) if args.datum else None
        options = ConvertOptions(out=args.out, storage=args.storage, compressed=args.compressed,
                                 jpeg_quality=args.jpeg_quality, resize=args.resize, every=args.every,
                                 overwrite=args.overwrite, labels=labels, progress=not args.quiet,
                                 max_image_pixels=args.max_image_pixels)
        options.validate()
        if args.out.exists() and not args.overwrite:
            raise ConvertError(f"{args.out} already exists (use --overwrite to replace it)")
        if labels is not None and labels.skipped:
            print(f"labels: skipped {dict(labels.skipped)}", file=sys.stderr)
        if args.dataset == "stlucia":
            report = convert_stlucia(args.video, args.gps, options, args.lat_sign, datum, args.start_ns, args.fps)
        elif args.dataset == "nordland":
            report = convert_nordland(args.gps, options, args.video, args.frames, args.fps, args.offset, args.max_gap,
                                      datum, args.start_ns)
        else:
            report = convert_frames(args.images, options, args.poses, args.fps, args.speed, datum, args.start_ns)
    except (ConvertError, BagError, LabelError, GpsFormatError, StLuciaFormatError, FrameSourceError, ValueError,
            OSError) as exc:
        print(f"dmc-mapping convert {args.dataset}: {exc}", file=sys.stderr)
        return 2
    print("\n".join(report.lines()))
    unreadable = report.skipped["unreadable_frame"]
    if unreadable and not args.skip_corrupt:
        print(f"dmc-mapping convert {args.dataset}: {unreadable} of {report.frames_read} source frames could not be "
              f"read; the bag at {args.out} was written without them (--skip-corrupt accepts that)", file=sys.stderr)
        return 1
    return 0
