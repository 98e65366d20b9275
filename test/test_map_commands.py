"""``dmc-mapping map info|export|push|pull``: the summary, a bag that rosbags reads back identically,
and maps moved between a file and a real (throwaway) PostgreSQL server bit for bit."""

from __future__ import annotations

import json
import math
import sqlite3
import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from dmc_mapping.cli import main
from dmc_mapping.client.records import read_map
from dmc_mapping.core.map_views import GREY, class_colour, marker_view
from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import (
    KEYFRAME_INFO_KEYS,
    ROW_COLUMNS,
    Keyframe,
    StoredKeyframe,
    VisualMap,
    encode_image,
    open_map,
)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def keyframes() -> list[Keyframe]:
    rng = np.random.default_rng(7)
    images = [
        rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
        rng.integers(0, 256, (24, 32), dtype=np.uint8),
        rng.integers(0, 65536, (12, 10), dtype=np.uint16),
        rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
    ]
    classes = ["tunnel", "station", "undefined", "tunnel"]
    reasons = ["distance", "context", "memorability", "context"]
    return [
        Keyframe(
            stamp_ns=1_600_000_000_123_456_789 + i * 250_000_001,
            frame_id=f"camera_{i % 2}",
            position=(3.0 * i + 0.1, -2.0 * i, 0.5 * i),
            orientation=(0.0, 0.0, math.sin(0.2 * i), math.cos(0.2 * i)),
            scene_class=classes[i],
            score=math.nan if i == 2 else 0.1 + i / 7.0,
            memorability=0.3 + i / 11.0,
            reason=reasons[i],
            distance_since_last=0.0 if i == 0 else 3.7 + i / 3.0,
            path_position=10.0 * i,
            image=image,
        )
        for i, image in enumerate(images)
    ]


@pytest.fixture
def map_file(tmp_path: Path) -> Path:
    path = tmp_path / "route.db"
    with VisualMap.open(path, "create") as store:
        store.set_metadata("pose_frame_id", "map")
        store.set_metadata("parameters", {"strategy": "dmc", "b_mem": -0.5})
        for kf in keyframes():
            store.append(kf)
        store.put_descriptor(1, "cnn", np.ones(16))
    return path


def read_bag(bag: Path) -> dict[str, list[tuple[int, object]]]:
    messages: dict[str, list[tuple[int, object]]] = {}
    with Reader(bag) as reader:
        for connection, timestamp, raw in reader.messages():
            message = TYPESTORE.deserialize_cdr(raw, connection.msgtype)
            messages.setdefault(connection.topic, []).append((timestamp, message))
    return messages


def stamp_ns(header) -> int:
    return stamp_to_ns(header.stamp)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_export_reads_back_identically(map_file: Path, tmp_path: Path, storage: str) -> None:
    bag = tmp_path / f"bag_{storage}"
    assert main(["map", "export", str(map_file), str(bag), "--storage", storage]) == 0
    messages = read_bag(bag)
    originals = keyframes()
    with VisualMap.open(map_file) as store:
        ids = [kf.id for kf in store.iter_keyframes(with_images=False)]

    images = messages["/visual_map/keyframes"]
    assert len(images) == len(originals)
    for (timestamp, msg), kf in zip(images, originals, strict=True):
        assert timestamp == kf.stamp_ns == stamp_ns(msg.header)
        assert msg.header.frame_id == kf.frame_id
        assert (msg.height, msg.width) == kf.image.shape[:2]
        if kf.image.ndim == 3:
            assert msg.encoding == "rgb8"
            pixels = msg.data.reshape(msg.height, msg.step)[:, : 3 * msg.width].reshape(kf.image.shape)
        elif kf.image.dtype == np.uint16:
            assert msg.encoding == "mono16" and msg.is_bigendian == 0
            pixels = msg.data.view("<u2").reshape(msg.height, msg.step // 2)[:, : msg.width]
        else:
            assert msg.encoding == "mono8"
            pixels = msg.data.reshape(msg.height, msg.step)[:, : msg.width]
        np.testing.assert_array_equal(pixels, kf.image)

    infos = messages["/visual_map/keyframe_info"]
    assert len(infos) == len(originals)
    for (timestamp, msg), kf, kid in zip(infos, originals, ids, strict=True):
        assert timestamp == kf.stamp_ns == stamp_ns(msg.header)
        (status,) = msg.status
        assert status.message == kf.scene_class
        values = {kv.key: kv.value for kv in status.values}
        assert tuple(values) == KEYFRAME_INFO_KEYS
        assert int(values["id"]) == kid
        assert values["scene_class"] == kf.scene_class and values["reason"] == kf.reason
        for key, expected in (
            ("score", kf.score),
            ("memorability", kf.memorability),
            ("distance_since_last", kf.distance_since_last),
            ("x", kf.position[0]),
            ("y", kf.position[1]),
            ("z", kf.position[2]),
            ("qx", kf.orientation[0]),
            ("qy", kf.orientation[1]),
            ("qz", kf.orientation[2]),
            ("qw", kf.orientation[3]),
            ("path_position", kf.path_position),
        ):
            got = float(values[key])
            assert (math.isnan(got) and math.isnan(expected)) or got == expected, key

    poses = messages["/visual_map/keyframe_poses"]
    assert len(poses) == len(originals)
    for (timestamp, msg), kf in zip(poses, originals, strict=True):
        assert timestamp == kf.stamp_ns == stamp_ns(msg.header)  # pairs with the image by exact stamp
        assert msg.header.frame_id == "map"
        p, q = msg.pose.position, msg.pose.orientation
        assert (p.x, p.y, p.z) == kf.position and (q.x, q.y, q.z, q.w) == kf.orientation

    ((timestamp, path),) = messages["/visual_map/path"]
    assert timestamp == originals[0].stamp_ns
    assert path.header.frame_id == "map"
    assert len(path.poses) == len(originals)
    for pose, kf in zip(path.poses, originals, strict=True):
        assert stamp_ns(pose.header) == kf.stamp_ns and pose.header.frame_id == "map"
        p, q = pose.pose.position, pose.pose.orientation
        assert (p.x, p.y, p.z) == kf.position
        assert (q.x, q.y, q.z, q.w) == kf.orientation


def test_pose_frame_override_and_empty_map(tmp_path: Path, map_file: Path) -> None:
    bag = tmp_path / "override"
    assert main(["map", "export", str(map_file), str(bag), "--pose-frame", "odom"]) == 0
    ((_, path),) = read_bag(bag)["/visual_map/path"]
    assert path.header.frame_id == "odom"

    empty = tmp_path / "empty.db"
    VisualMap.open(empty, "create").close()
    assert main(["map", "export", str(empty), str(tmp_path / "empty_bag")]) == 0
    assert read_bag(tmp_path / "empty_bag") == {}


def test_export_refuses_an_existing_output_and_a_missing_map(tmp_path: Path, map_file: Path, capsys) -> None:
    out = tmp_path / "exists"
    out.mkdir()
    assert main(["map", "export", str(map_file), str(out)]) == 1
    assert "already exists (use --overwrite" in capsys.readouterr().err
    assert main(["map", "export", str(map_file), str(out), "--overwrite"]) == 0
    assert len(read_bag(out)["/visual_map/keyframes"]) == 4
    assert main(["map", "export", str(tmp_path / "nope.db"), str(tmp_path / "b")]) == 1
    assert "no such map" in capsys.readouterr().err


def test_export_skips_an_unreadable_keyframe_and_says_so(tmp_path: Path, map_file: Path, capsys) -> None:
    with sqlite3.connect(map_file) as conn:
        conn.execute("UPDATE keyframes SET image = x'00' WHERE id = 2")
    bag = tmp_path / "partial"
    assert main(["map", "export", str(map_file), str(bag)]) == 1
    err = capsys.readouterr().err
    assert "keyframe 2" in err and "skipped 1" in err
    messages = read_bag(bag)
    assert len(messages["/visual_map/keyframes"]) == 3


def test_info_prints_counts_by_class_and_reason(map_file: Path, capsys) -> None:
    assert main(["map", "info", str(map_file)]) == 0
    out = capsys.readouterr().out
    assert "keyframes: 4" in out
    assert "tunnel                   2" in out and "undefined                1" in out
    assert "context                  2" in out and "memorability             1" in out
    assert "cnn                      1 x 16" in out
    assert '"strategy": "dmc"' in out


def test_info_json_has_extent_and_path_length(map_file: Path, capsys) -> None:
    assert main(["map", "info", str(map_file), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    originals = keyframes()
    assert summary["keyframes"] == 4
    assert summary["by_reason"] == {"context": 2, "distance": 1, "memorability": 1}
    assert summary["extent"]["min"] == [0.1, -6.0, 0.0] and summary["extent"]["max"] == [9.1, 0.0, 1.5]
    assert summary["path_length_m"] == pytest.approx(sum(kf.distance_since_last for kf in originals[1:]))
    assert summary["keyframe_polyline_m"] == pytest.approx(3 * math.sqrt(9 + 4 + 0.25))
    assert summary["duration_s"] == pytest.approx(3 * 0.250000001)
    assert summary["metadata"]["pose_frame_id"] == "map"


def test_info_reports_a_corrupt_map_without_a_traceback(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"\x00" * 4096)
    assert main(["map", "info", str(bad)]) == 1
    assert "bad.db" in capsys.readouterr().err


def test_export_markers_colour_keyframes_by_class_and_label_class_changes(map_file: Path, tmp_path: Path) -> None:
    bag = tmp_path / "markers"
    assert main(["map", "export", str(map_file), str(bag), "--marker-scale", "0.5"]) == 0
    ((timestamp, array),) = read_bag(bag)["/visual_map/markers"]
    originals = keyframes()
    assert timestamp == originals[0].stamp_ns
    clear, spheres, *labels = array.markers
    assert clear.action == clear.DELETEALL
    assert spheres.type == spheres.SPHERE_LIST and spheres.header.frame_id == "map"
    assert spheres.scale.x == spheres.scale.y == spheres.scale.z == 0.5
    assert [(p.x, p.y, p.z) for p in spheres.points] == [kf.position for kf in originals]
    colours = [(c.r, c.g, c.b, c.a) for c in spheres.colors]  # ColorRGBA is float32
    for colour, kf in zip(colours, originals, strict=True):
        assert colour == pytest.approx(class_colour(kf.scene_class), abs=1e-6)
    assert colours[0] == colours[3] != colours[1]  # same class, same colour
    assert colours[2] == pytest.approx(GREY)  # undefined is grey
    # tunnel, station, undefined, tunnel: every keyframe starts a new stretch, so each has a label
    assert [(m.type, m.text, m.id) for m in labels] == [
        (spheres.TEXT_VIEW_FACING, kf.scene_class, i) for i, kf in enumerate(originals)
    ]
    assert labels[1].pose.position.z == pytest.approx(originals[1].position[2] + 2.0 * 0.5)
    assert labels[1].scale.z == pytest.approx(1.5 * 0.5)


def test_export_records_latched_qos_for_a_player(map_file: Path, tmp_path: Path) -> None:
    """ros2 bag play re-offers a topic with the recorded QoS: the map's topics must read as latched."""
    bag = tmp_path / "qos"
    assert main(["map", "export", str(map_file), str(bag)]) == 0
    with Reader(bag) as reader:
        profiles = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert set(profiles) == {"/visual_map/keyframes", "/visual_map/keyframe_poses", "/visual_map/keyframe_info",
                             "/visual_map/path", "/visual_map/markers"}
    for topic, (profile,) in profiles.items():
        assert profile.durability.name == "TRANSIENT_LOCAL" and profile.reliability.name == "RELIABLE", topic
        assert profile.depth == (1 if topic in ("/visual_map/path", "/visual_map/markers") else 100), topic


def test_export_compressed_writes_jpeg_and_lossless_16_bit(map_file: Path, tmp_path: Path) -> None:
    import cv2

    bag = tmp_path / "compressed"
    assert main(["map", "export", str(map_file), str(bag), "--compressed", "--jpeg-quality", "95"]) == 0
    messages = read_bag(bag)
    assert "/visual_map/keyframes" not in messages
    images = messages["/visual_map/keyframes/compressed"]
    originals = keyframes()
    assert [t for t, _ in images] == [kf.stamp_ns for kf in originals]
    formats = [msg.format for _, msg in images]
    assert formats == ["rgb8; jpeg compressed bgr8", "mono8; jpeg compressed mono8", "mono16; png compressed mono16",
                       "rgb8; jpeg compressed bgr8"]
    decoded = [cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_UNCHANGED) for _, msg in images]
    np.testing.assert_array_equal(decoded[2], originals[2].image)  # 16-bit mono: PNG, exact
    assert decoded[0].shape == originals[0].image.shape and decoded[1].shape == originals[1].image.shape
    assert len(messages["/visual_map/keyframe_poses"]) == len(originals)
    assert main(["map", "export", str(map_file), str(tmp_path / "q"), "--compressed", "--jpeg-quality", "0"]) == 1


def test_marker_view_colours_classes_and_labels_where_the_class_changes() -> None:
    """One rule for the live markers (the mapper builds them from marker_view) and the export."""
    assert class_colour("undefined") == class_colour("unclassified") == GREY
    assert class_colour("tunnel") == class_colour("tunnel") != class_colour("station")
    view = marker_view([(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 1)], ["a", "a", "b", "a"], scale=2.0)
    assert [(label.keyframe_index, label.text, label.position) for label in view.labels] == [
        (0, "a", (0.0, 0.0, 4.0)), (2, "b", (2.0, 0.0, 4.0)), (3, "a", (3.0, 0.0, 5.0))
    ]
    assert view.sphere_diameter == 2.0 and view.text_height == 3.0
    with pytest.raises(ValueError, match="2 positions but 1 classes"):
        marker_view([(0, 0, 0), (1, 0, 0)], ["a"])
    with pytest.raises(ValueError, match="positive"):
        marker_view([], [], scale=0.0)


# --- push, pull, and every command on a server map ------------------------------------------------

EXTREMES = (5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, -1e-300, 1 / 3, math.pi * 1e17)


def stored_map(path: Path, count: int) -> list[StoredKeyframe]:
    """A map of ``count`` keyframes written as stored records (fast), with awkward floats, missing
    scores, several robots, three image formats and descriptors; returns what the file holds."""
    rng = np.random.default_rng(3)
    formats = ("png", "zstd", "jpeg")
    records = []
    for i in range(count):
        image_format = formats[i % 3]
        image = rng.integers(0, 256, (6, 8, 3) if i % 2 else (6, 8), dtype=np.uint8)
        data, height, width, channels, dtype = encode_image(image, image_format)
        floats = [float(v) for v in rng.normal(0, 1e3, 7)]
        floats[i % 7] = EXTREMES[i % len(EXTREMES)]
        values = dict(zip(ROW_COLUMNS, (
            i + 1, 1_700_000_000_000_000_000 + 66_666_667 * i + (i % 3), f"camera_{i % 2}", *floats,
            f"/robot{i % 4}", f"session{i % 5}", ("tunnel", "station", "undefined")[i % 3],
            None if i % 11 == 0 else float(rng.random()), None if i % 13 == 0 else float(rng.random()),
            ("context", "distance", "memorability")[i % 3], float(rng.random() * 5), 2.5 * i + 1e-9,
            image_format, height, width, channels, dtype,
        ), strict=True))  # fmt: skip
        vector = rng.random(32, dtype=np.float32).astype("<f4").tobytes()
        records.append(StoredKeyframe(tuple(values.values()), data, {"patchnorm": vector}))
    with VisualMap.open(path, "create") as store:
        for start in range(0, count, 1000):
            store.insert_stored(records[start:start + 1000])
        store.set_metadata("pose_frame_id", "map")
        store.set_metadata("parameters", {"strategy": "dmc", "nested": [1, 2.5, None]})
    with VisualMap.open(path) as store:
        return list(store.iter_stored())


def exact(record: StoredKeyframe) -> tuple:
    """A record with every float as its 8 bytes: equal only if bit for bit equal."""
    values = tuple(struct.pack("<d", v) if isinstance(v, float) else v for v in record.values)
    return values, record.image, record.descriptors


@pytest.mark.slow
def test_push_then_pull_of_a_10k_keyframe_map_round_trips_every_field_bit_for_bit(
    tmp_path: Path, map_url: str, capsys
) -> None:
    originals = stored_map(tmp_path / "robot.db", 10_000)
    assert main(["map", "push", str(tmp_path / "robot.db"), map_url]) == 0
    assert "pushed 10000 keyframes" in capsys.readouterr().out
    pulled = tmp_path / "pulled.db"
    assert main(["map", "pull", map_url, str(pulled)]) == 0
    with VisualMap.open(pulled) as copy:
        copied = list(copy.iter_stored())
        metadata = copy.metadata()
    assert len(copied) == 10_000
    assert [exact(r) for r in copied] == [exact(r) for r in originals]
    assert metadata == {"pose_frame_id": "map", "parameters": {"strategy": "dmc", "nested": [1, 2.5, None]}}


def test_push_refuses_a_map_with_keyframes_and_pull_an_existing_file(tmp_path: Path, map_url: str, capsys) -> None:
    stored_map(tmp_path / "a.db", 3)
    assert main(["map", "push", str(tmp_path / "a.db"), map_url]) == 0
    assert main(["map", "push", str(tmp_path / "a.db"), map_url]) == 1
    assert "already holds 3 keyframes" in capsys.readouterr().err
    assert main(["map", "pull", map_url, str(tmp_path / "a.db")]) == 1
    assert "exists already" in capsys.readouterr().err
    assert main(["map", "pull", map_url, str(tmp_path / "a.db"), "--overwrite"]) == 0
    assert main(["map", "push", str(tmp_path / "a.db"), str(tmp_path / "b.db")]) == 1
    assert "postgresql://" in capsys.readouterr().err
    missing = map_url.replace("?map=", "?map=nothing_")
    assert main(["map", "pull", missing, str(tmp_path / "c.db")]) == 1
    assert "no such map" in capsys.readouterr().err and not (tmp_path / "c.db").exists()


def test_info_export_and_read_map_take_a_store_url(map_file: Path, tmp_path: Path, map_url: str, capsys) -> None:
    assert main(["map", "push", str(map_file), map_url]) == 0
    capsys.readouterr()
    assert main(["map", "info", map_url, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["keyframes"] == 4 and summary["metadata"]["pose_frame_id"] == "map"
    assert summary["map"] == map_url
    from_file, from_server = tmp_path / "file_bag", tmp_path / "server_bag"
    assert main(["map", "export", str(map_file), str(from_file)]) == 0
    assert main(["map", "export", map_url, str(from_server)]) == 0
    file_messages, server_messages = read_bag(from_file), read_bag(from_server)
    assert file_messages.keys() == server_messages.keys()
    for topic in file_messages:
        assert [(t, TYPESTORE.serialize_cdr(m, type(m).__msgtype__)) for t, m in server_messages[topic]] == [
            (t, TYPESTORE.serialize_cdr(m, type(m).__msgtype__)) for t, m in file_messages[topic]], topic
    records = list(read_map(map_url))
    assert [r.id for r in records] == [r.id for r in read_map(map_file)]
    assert all(r.pose_frame_id == "map" for r in records)
    with open_map(map_url) as store:
        assert len(store) == 4
