"""Converters on real file formats: Nordland GPS logs, St. Lucia video + fGPS, frame folders."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dmc_mapping.datasets.bag_io import (
    COMPRESSED_IMAGE_TOPIC,
    IMAGE_TOPIC,
    LABEL_TOPIC,
    ODOM_TOPIC,
    iter_messages,
    summarize,
)
from dmc_mapping.datasets.convert import ConvertError, ConvertOptions, convert_frames, convert_nordland, convert_stlucia
from dmc_mapping.datasets.labels import write_labels
from dmc_mapping.datasets.nordland import GpsFormatError, parse_nordland_gps, read_nordland_gps, tid_to_seconds
from dmc_mapping.datasets.stlucia import parse_fgps

SEASONS = ("spring", "summer", "fall", "winter")


def _odometry(bag: Path) -> list[tuple[int, float, float, float, str]]:
    """(stamp, x, y, yaw, frame id) per odometry message."""
    out = []
    for _, stamp, msg in iter_messages(bag, (ODOM_TOPIC,)):
        q = msg.pose.pose.orientation
        p = msg.pose.pose.position
        out.append((stamp, p.x, p.y, 2 * math.atan2(q.z, q.w), msg.header.frame_id))
    return out


# ------------------------------------------------------------------------------------ Nordland
@pytest.mark.parametrize("season", SEASONS)
def test_every_real_nordland_log_parses_with_defects_counted(shared_data: Path, season: str) -> None:
    gps = read_nordland_gps(shared_data / "nordland_gps" / f"{season}.csv")
    assert gps.rows > 30_000
    assert len(gps) + sum(gps.skipped.values()) == gps.rows     # every row is either a fix or a counted skip
    assert len(gps) > 0.95 * gps.rows
    assert np.all(np.diff(gps.seconds) > 0)
    assert 600_000 < gps.path_length_m() < 800_000              # the line is 729 km long
    assert gps.gaps(10.0), "the real logs have drop-outs"
    if season == "summer":
        assert gps.skipped["corrupt_row"] >= 1                  # the row of floats near line 7192
    if season == "fall":
        assert gps.skipped["position_spike"] >= 1               # the fix near 0,0


def test_line_endings_and_defects_on_a_small_log() -> None:
    rows = ["tid,lat,lon,speed,course,alt", "5380000,6343678,1040109,0,0,1270", "5380100,6343688,1040109,0,0,1270",
            "5380100,6343688,1040109,0,0,1270",                 # repeated second
            "322.28,-0.36,1.41,0,,",                           # corrupt
            "5380200,9999999,1040109,0,0,1270",                # latitude 99.99: out of range
            "5380300,6343708,1040109,0,0,1270", "5380400,6343718,1040109,0,0,1270",
            "5380500,134,0,0,0,0",                             # glitch near 0,0
            "5380600,6343738,1040109,0,0,1270", "5380700,6343748,1040109,0,0,1270"]
    parsed = [parse_nordland_gps(sep.join(rows) + sep) for sep in ("\r", "\n", "\r\n")]
    for gps in parsed:
        assert gps.seconds.tolist() == parsed[0].seconds.tolist()
        assert gps.lat.tolist() == parsed[0].lat.tolist()
    gps = parsed[0]
    assert len(gps) == 6
    assert gps.skipped == {"duplicate_or_backwards_time": 1, "corrupt_row": 1, "out_of_range": 1, "position_spike": 1}
    assert gps.seconds[0] == pytest.approx(5 * 3600 + 38 * 60)
    assert gps.gaps(1.5) == [(gps.seconds[1], 2.0), (gps.seconds[3], 2.0)]
    with pytest.raises(GpsFormatError, match="header"):
        parse_nordland_gps("time,lat,lon\n1,2,3\n")
    with pytest.raises(GpsFormatError, match="fewer than two"):
        parse_nordland_gps("tid,lat,lon,speed,course,alt\n5380000,6343678,1040109,0,0,1270\n")
    assert tid_to_seconds(23595999) == pytest.approx(86399.99)
    with pytest.raises(ValueError):
        tid_to_seconds(25000000)


def _frames_folder(folder: Path, numbers: list[int], size: tuple[int, int] = (32, 24)) -> None:
    import cv2

    folder.mkdir(parents=True)
    for n in numbers:
        img = np.full((size[1], size[0], 3), n % 256, np.uint8)
        cv2.imwrite(str(folder / f"images-{n:05d}.png"), img)


def test_nordland_frames_are_interpolated_and_long_dropouts_reported(tmp_path: Path) -> None:
    # fixes every second moving north 10 m/s, with a 3 s drop-out (bridged) and a 30 s one (not)
    seconds = [*range(0, 20), *range(23, 40), *range(70, 90)]
    lines = ["tid,lat,lon,speed,course,alt"]
    for s in seconds:
        t = 6 * 3600 + s
        tid = (t // 3600) * 1_000_000 + (t // 60 % 60) * 10_000 + (t % 60) * 100
        lines.append(f"{tid},{6_400_000 + round(s * 10 / 1.11320)},1100000,0,0,100")
    gps_file = tmp_path / "season.csv"
    gps_file.write_text("\r".join(lines) + "\r")
    _frames_folder(tmp_path / "frames", list(range(0, 90, 1)))
    report = convert_nordland(gps_file, ConvertOptions(out=tmp_path / "bag", progress=False), frames_dir=tmp_path / "frames",
                              fps=1.0, max_gap_s=10.0)
    assert report.frames_read == 90
    assert report.skipped["gps_gap"] == 30                   # frames 40..69 fall between the fixes at 39 and 70 s
    assert report.frames_written == 90 - 30
    assert any("drop-outs longer than 10 s" in n for n in report.notices)
    odom = _odometry(tmp_path / "bag")
    by_second = {round((s - odom[0][0]) / 1e9): y for s, _, y, _, _ in odom}
    assert by_second[21] == pytest.approx(210.0, abs=1.0)      # interpolated inside the 3 s drop-out
    assert all(abs(yaw - math.pi / 2) < 0.05 for _, _, _, yaw, _ in odom[:-1])   # heading north


def test_real_nordland_log_with_real_thumbnails(shared_data: Path, tmp_path: Path) -> None:
    frames = tmp_path / "summer"
    frames.mkdir()
    for path in sorted((shared_data / "nordland_thumbs" / "summer").glob("images-*.png"))[:40]:
        shutil.copy(path, frames / path.name)
    options = ConvertOptions(out=tmp_path / "bag", compressed=True, every=2, progress=False)
    report = convert_nordland(shared_data / "nordland_gps" / "summer.csv", options, frames_dir=frames)
    assert report.frames_read == 20 and report.frames_written == 20
    assert any("shorter than the GPS log" in n for n in report.notices)
    assert summarize(tmp_path / "bag").topics[COMPRESSED_IMAGE_TOPIC][1] == 20


# ----------------------------------------------------------------------------------- St. Lucia
def _stlucia(tmp_path: Path, frames: int, gps_lines: int) -> tuple[Path, Path]:
    import cv2

    video = tmp_path / "webcam_video.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (640, 480))
    for i in range(frames):
        img = np.zeros((480, 640, 3), np.uint8)
        img[:, : 16 * (i + 1)] = (0, 0, 255)                   # a red bar growing with the frame index (BGR)
        writer.write(img)
    writer.release()
    gps = tmp_path / "fGPS.txt"
    # latitude written without its minus sign, growing: the car drives south (away from the equator)
    gps.write_text("".join(f"{27.4975 + 1e-5 * i:.7f},{153.0140 + 1e-5 * i:.7f}\n" for i in range(gps_lines)))
    return video, gps


def test_stlucia_converts_with_the_southern_sign_convention(tmp_path: Path) -> None:
    video, gps = _stlucia(tmp_path, frames=20, gps_lines=20)
    labels = tmp_path / "labels.csv"
    write_labels(labels, [(i, "roundabout" if 5 <= i < 10 else "undefined") for i in range(20)], key="frame")
    from dmc_mapping.datasets.labels import read_labels

    report = convert_stlucia(video, gps, ConvertOptions(out=tmp_path / "bag", labels=read_labels(labels), progress=False))
    assert report.frames_written == 20 and report.labelled == 20 and not report.notices
    assert report.datum is not None and report.datum.lat == pytest.approx(-27.4975)
    odom = _odometry(tmp_path / "bag")
    assert [o[0] - odom[0][0] for o in odom[:3]] == [0, 66_666_667, 133_333_333]    # 15 fps
    xs, ys = np.array([o[1] for o in odom]), np.array([o[2] for o in odom])
    assert np.all(np.diff(ys) < 0) and np.all(np.diff(xs) > 0)   # south-east
    assert all(o[4] == "map" for o in odom)
    assert odom[0][3] == pytest.approx(math.atan2(ys[1] - ys[0], xs[1] - xs[0]), abs=1e-6)
    images = [m for _, _, m in iter_messages(tmp_path / "bag", (IMAGE_TOPIC,))]
    assert (images[0].width, images[0].height, images[0].encoding) == (640, 480, "rgb8")
    red = np.asarray(images[3].data).reshape(480, 640, 3)
    assert red[240, 10, 0] > 200 and red[240, 10, 2] < 60     # rgb8: red really is in channel 0
    labels_out = [m.status[0].message for _, _, m in iter_messages(tmp_path / "bag", (LABEL_TOPIC,))]
    assert labels_out.count("roundabout") == 5

    north = parse_fgps(gps.read_text(), lat_sign="north")
    assert north.lat[0] == pytest.approx(27.4975)
    report = convert_stlucia(video, gps, ConvertOptions(out=tmp_path / "north", progress=False), lat_sign="north")
    ys = np.array([o[2] for o in _odometry(tmp_path / "north")])
    assert np.all(np.diff(ys) > 0)                              # written signs kept: north


def test_stlucia_length_mismatch_is_reported_both_ways(tmp_path: Path) -> None:
    video, gps = _stlucia(tmp_path, frames=12, gps_lines=10)
    report = convert_stlucia(video, gps, ConvertOptions(out=tmp_path / "a", progress=False))
    assert report.frames_written == 10 and report.skipped["outside_gps"] == 2
    assert "longer than its GPS log" in report.notices[0]
    gps.write_text(gps.read_text() + "".join("27.6,153.1\n" for _ in range(5)))
    report = convert_stlucia(video, gps, ConvertOptions(out=tmp_path / "b", progress=False))
    assert "shorter than its GPS log" in report.notices[0]


def test_compressed_resize_every_and_a_corrupt_gps_line(tmp_path: Path) -> None:
    video, gps = _stlucia(tmp_path, frames=20, gps_lines=20)
    text = gps.read_text().splitlines()
    text[7] = "27.4,abc"
    gps.write_text("\n".join(text) + "\n")
    options = ConvertOptions(out=tmp_path / "bag", compressed=True, jpeg_quality=70, resize=(160, 120), every=3,
                             progress=False)
    report = convert_stlucia(video, gps, options)
    assert report.skipped["gps_corrupt_row"] == 1
    assert report.frames_read == 7 and report.frames_written == 7     # frames 0,3,...,18; line 7 is bridged
    from dmc_mapping.datasets.bag_io import iter_images

    stamps, images = zip(*iter_images(tmp_path / "bag"), strict=True)
    assert images[0].shape == (120, 160, 3)
    assert [(s - stamps[0]) // 1000 for s in stamps[:2]] == [0, 200_000]


# -------------------------------------------------------------------------------------- frames
def test_frames_with_fps_and_speed_or_a_poses_csv(tmp_path: Path) -> None:
    _frames_folder(tmp_path / "imgs", [1, 2, 3, 5])
    report = convert_frames(tmp_path / "imgs", ConvertOptions(out=tmp_path / "a", progress=False), fps=1.0, speed=2.0)
    odom = _odometry(tmp_path / "a")
    assert report.frames_written == 4
    assert [round(o[1], 6) for o in odom] == [0.0, 2.0, 4.0, 8.0]      # (frame number - first) / fps * speed
    poses = tmp_path / "poses.csv"
    poses.write_text("frame,x,y\n1,0,0\n2,0,5\n3,bad,1\n5,0,20\n")
    report = convert_frames(tmp_path / "imgs", ConvertOptions(out=tmp_path / "b", progress=False), poses=poses, fps=1.0)
    assert report.skipped["bad_pose_row"] == 1
    ys = [round(o[2], 6) for o in _odometry(tmp_path / "b")]
    assert ys == [0.0, 5.0, 10.0, 20.0]                             # frame 3 interpolated


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dmc_mapping.cli", "convert", *args], capture_output=True, text=True,
                          timeout=120)


def test_cli_errors_are_clear_with_exit_code_2(tmp_path: Path) -> None:
    video, gps = _stlucia(tmp_path, frames=5, gps_lines=5)
    ok = _cli("stlucia", "--video", str(video), "--gps", str(gps), "--out", str(tmp_path / "bag"), "--quiet")
    assert ok.returncode == 0, ok.stderr
    assert "wrote 5 of 5 frames" in ok.stdout
    x = str(tmp_path / "x")
    cases = [
        (["stlucia", "--video", str(video), "--gps", str(gps), "--out", str(tmp_path / "bag")], "already exists"),
        (["stlucia", "--video", str(tmp_path / "none.avi"), "--gps", str(gps), "--out", x], "does not exist"),
        (["stlucia", "--video", str(gps), "--gps", str(gps), "--out", x], "cannot be opened"),
        (["nordland", "--gps", str(gps), "--frames", str(tmp_path), "--out", x], "header"),
        (["frames", "--images", str(tmp_path / "nothing"), "--fps", "1", "--out", x], "does not exist"),
        (["frames", "--images", str(tmp_path), "--out", x], "no images"),
        (["stlucia", "--video", str(video), "--gps", str(gps), "--out", x, "--labels", str(gps)], "header"),
        (["stlucia", "--video", str(video), "--gps", str(gps), "--out", x, "--every", "0"], "--every"),
    ]
    for args, words in cases:
        result = _cli(*args)
        assert result.returncode == 2, (args, result.stdout, result.stderr)
        assert words in result.stderr, (args, result.stderr)
        assert "Traceback" not in result.stderr
    assert not (tmp_path / "x").exists()


def test_convert_refuses_to_write_nothing(tmp_path: Path) -> None:
    video, gps = _stlucia(tmp_path, frames=5, gps_lines=10)
    lines = gps.read_text().splitlines()
    gps.write_text("\n".join(["?"] * 8 + lines[8:]) + "\n")       # only lines 8 and 9 are usable: past the video
    with pytest.raises(ConvertError, match="no frame"):
        convert_stlucia(video, gps, ConvertOptions(out=tmp_path / "bag", progress=False))
    assert not (tmp_path / "bag").exists()


def test_nordland_video_frames_take_the_video_rate(tmp_path: Path) -> None:
    import cv2

    video = tmp_path / "season.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 2.0, (64, 48))
    for i in range(10):
        writer.write(np.full((48, 64, 3), 20 * i, np.uint8))
    writer.release()
    lines = ["tid,lat,lon,speed,course,alt"] + [f"{6000000 + 100 * s},6400000,{1100000 + 10 * s},0,0,0" for s in range(6)]
    (tmp_path / "season.csv").write_text("\n".join(lines) + "\n")
    report = convert_nordland(tmp_path / "season.csv", ConvertOptions(out=tmp_path / "bag", progress=False), video=video)
    assert report.frames_written == 10 and not report.notices       # 4.5 s of video inside 5 s of GPS
    odom = _odometry(tmp_path / "bag")
    assert [round((o[0] - odom[0][0]) / 1e6) for o in odom[:3]] == [0, 500, 1000]
    assert odom[1][1] == pytest.approx(odom[2][1] / 2, rel=1e-3)     # east, interpolated half-way
    assert abs(odom[0][3]) < 1e-3                                     # heading east


def test_unreadable_source_frames_exit_non_zero_with_the_count_unless_skip_corrupt(tmp_path: Path) -> None:
    _frames_folder(tmp_path / "imgs", [1, 2, 3, 4])
    (tmp_path / "imgs" / "images-00003.png").write_bytes(b"\x89PNG\r\n\x1a\n half a file")
    args = ["frames", "--images", str(tmp_path / "imgs"), "--fps", "1", "--quiet"]
    failed = _cli(*args, "--out", str(tmp_path / "a"))
    assert failed.returncode == 1, failed.stderr
    assert "1 of 4 source frames could not be read" in failed.stderr and "--skip-corrupt" in failed.stderr
    assert "wrote 3 of 4 frames" in failed.stdout
    accepted = _cli(*args, "--out", str(tmp_path / "b"), "--skip-corrupt")
    assert accepted.returncode == 0 and "unreadable_frame 1" in accepted.stdout, accepted.stderr
