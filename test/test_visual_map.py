"""Map store: round trips, open modes, bad files and bad keyframes, concurrency, and SIGKILL durability."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from dmc_mapping.core import visual_map
from dmc_mapping.core.visual_map import (
    KEYFRAME_INFO_KEYS,
    SCHEMA_VERSION,
    Keyframe,
    MapFileChangedError,
    MapLockedError,
    MapStoreError,
    VisualMap,
    copy_map,
    keyframe_info,
    open_map,
)


def make_image(seed: int, shape: tuple[int, ...] = (48, 64, 3), dtype=np.uint8) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype, endpoint=True)


def make_keyframe(i: int, image: np.ndarray | None = None, **changes) -> Keyframe:
    values = dict(
        stamp_ns=1_700_000_000_000_000_000 + i * 66_666_667,
        frame_id="camera",
        position=(1.5 * i, -0.25 * i, 0.125),
        orientation=(0.0, 0.0, math.sin(i / 10), math.cos(i / 10)),
        scene_class="tunnel" if i % 2 else "station",
        score=0.1 * i + 1e-13,
        memorability=0.5 + 0.01 * i,
        reason="context",
        distance_since_last=1.0 / 3.0,
        path_position=10.0 * i,
        image=make_image(i) if image is None else image,
    )
    values.update(changes)
    return Keyframe(**values)


def assert_same(stored: Keyframe, original: Keyframe) -> None:
    for name in ("stamp_ns", "frame_id", "position", "orientation", "scene_class", "reason"):
        assert getattr(stored, name) == getattr(original, name), name
    for name in ("score", "memorability", "distance_since_last", "path_position"):
        a, b = getattr(stored, name), getattr(original, name)
        assert (math.isnan(a) and math.isnan(b)) or a == b, name


@pytest.fixture
def map_path(tmp_path: Path) -> Path:
    return tmp_path / "maps" / "visual_map.db"


@pytest.mark.parametrize("image_format", ["png", "zstd"])
@pytest.mark.parametrize(
    "image",
    [make_image(1), make_image(2, (48, 64)), make_image(3, (48, 64, 1)), make_image(4, (30, 20), np.uint16)],
    ids=["rgb", "mono", "mono_hwc", "mono16"],
)
def test_lossless_round_trip(map_path: Path, image_format: str, image: np.ndarray) -> None:
    original = make_keyframe(3, image=image, descriptors={"patchnorm": np.arange(8, dtype=np.float32)})
    with VisualMap.open(map_path, "create", image_format=image_format) as store:
        kid = store.append(original)
        assert original.id == kid
    with VisualMap.open(map_path) as store:
        stored = store.get(kid)
    assert_same(stored, original)
    assert stored.image.dtype == image.dtype
    expected = image[:, :, 0] if image.ndim == 3 and image.shape[2] == 1 else image  # HxWx1 is kept as HxW
    np.testing.assert_array_equal(stored.image, expected)
    np.testing.assert_array_equal(stored.descriptors["patchnorm"], np.arange(8, dtype=np.float32))


def test_jpeg_is_close_but_lossy(map_path: Path) -> None:
    smooth = np.dstack([np.tile(np.linspace(0, 255, 64, dtype=np.uint8), (48, 1))] * 3)
    with VisualMap.open(map_path, "create", image_format="jpeg") as store:
        stored = store.get(store.append(make_keyframe(0, image=smooth)))
    assert stored.image.shape == smooth.shape
    assert np.abs(stored.image.astype(int) - smooth).mean() < 3.0


def test_missing_scores_round_trip_as_nan(map_path: Path) -> None:
    original = make_keyframe(0, score=math.nan, memorability=math.nan, distance_since_last=math.nan)
    with VisualMap.open(map_path, "create") as store:
        stored = store.get(store.append(original))
    assert math.isnan(stored.score) and math.isnan(stored.memorability) and math.isnan(stored.distance_since_last)


def test_iteration_in_id_order_with_and_without_images(map_path: Path) -> None:
    originals = [make_keyframe(i) for i in range(70)]  # more than one page
    with VisualMap.open(map_path, "create") as store:
        ids = [store.append(kf) for kf in originals]
        assert ids == sorted(ids) and len(store) == 70
        stored = list(store)
        light = list(store.iter_keyframes(with_images=False))
        assert store.last_keyframe().id == ids[-1]
    assert [kf.id for kf in stored] == ids == [kf.id for kf in light]
    for kf, original in zip(stored, originals, strict=True):
        assert_same(kf, original)
        np.testing.assert_array_equal(kf.image, original.image)
    assert all(kf.image.shape == (0, 0) for kf in light)


def test_iteration_sees_the_keyframes_present_when_it_started(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        for i in range(3):
            store.append(make_keyframe(i))
        seen = []
        for kf in store.iter_keyframes(with_images=False):
            seen.append(kf.id)
            store.append(make_keyframe(10 + kf.id))
        assert len(seen) == 3 and len(store) == 6


def test_descriptors_matrix_and_replacement(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        ids = [store.append(make_keyframe(i)) for i in range(4)]
        for kid in ids[1:]:
            store.put_descriptor(kid, "cnn", np.full(5, kid, np.float64))
        store.put_descriptor(ids[2], "cnn", np.full(5, -1.0))
        got_ids, matrix = store.descriptors("cnn")
        assert got_ids.dtype == np.int64 and matrix.dtype == np.float32
        assert got_ids.tolist() == ids[1:]
        np.testing.assert_array_equal(matrix[:, 0], [ids[1], -1.0, ids[3]])
        assert store.descriptor_names() == ["cnn"]
        empty_ids, empty = store.descriptors("none")
        assert empty_ids.shape == (0,) and empty.shape == (0, 0)


@pytest.mark.parametrize(
    ("vector", "match"),
    [(np.zeros(4), "length"), (np.zeros((2, 5)), "1-D"), (np.array([1.0, np.nan, 0, 0, 0]), "non-finite")],
)
def test_bad_descriptors_are_refused(map_path: Path, vector: np.ndarray, match: str) -> None:
    with VisualMap.open(map_path, "create") as store:
        kid = store.append(make_keyframe(0, descriptors={"cnn": np.zeros(5)}))
        store.append(make_keyframe(1, descriptors={"cnn": np.zeros(5)}))
        with pytest.raises(ValueError, match=match):
            store.put_descriptor(kid, "cnn", vector)
        with pytest.raises(ValueError, match="length"):
            store.append(make_keyframe(2, descriptors={"cnn": np.zeros(4)}))
        with pytest.raises(KeyError):
            store.put_descriptor(kid + 100, "cnn", np.zeros(5))
        np.testing.assert_array_equal(store.descriptors("cnn")[1], np.zeros((2, 5)))
        assert len(store) == 2


def test_metadata_round_trip_and_refusal(map_path: Path) -> None:
    params = {"strategy": "dmc", "b_mem": -0.5, "classes": ["tunnel", "station"]}
    with VisualMap.open(map_path, "create") as store:
        store.set_metadata("parameters", params)
        store.set_metadata("pose_frame_id", "odom")
        with pytest.raises(ValueError, match="JSON"):
            store.set_metadata("bad", object())
    with VisualMap.open(map_path) as store:
        assert store.metadata() == {"parameters": params, "pose_frame_id": "odom"}


def test_clear_keeps_metadata_and_never_reuses_ids(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        store.set_metadata("k", 1)
        first = store.append(make_keyframe(0, descriptors={"cnn": np.ones(3)}))
        store.clear()
        assert len(store) == 0 and store.descriptor_names() == []
        assert store.append(make_keyframe(1)) > first
        assert store.metadata() == {"k": 1}


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"stamp_ns": -1}, "stamp_ns"),
        ({"stamp_ns": 1.5}, "stamp_ns"),
        ({"position": (0.0, math.nan, 0.0)}, "position"),
        ({"orientation": (0.0, 0.0, 1.0)}, "orientation"),
        ({"score": math.inf}, "score"),
        ({"memorability": "high"}, "memorability"),
        ({"scene_class": None}, "scene_class"),
        ({"image": np.zeros((4, 4, 2), np.uint8)}, "HxW"),
        ({"image": np.zeros((0, 4, 3), np.uint8)}, "empty"),
        ({"image": np.zeros((4, 4, 3), np.float32)}, "uint8"),
        ({"image": [[1, 2]]}, "numpy"),
        ({"descriptors": {"": np.ones(2)}}, "name"),
    ],
)
def test_bad_keyframes_are_refused_and_leave_the_map_unchanged(map_path: Path, changes: dict, match: str) -> None:
    with VisualMap.open(map_path, "create") as store:
        store.append(make_keyframe(0))
        with pytest.raises(ValueError, match=match):
            store.append(make_keyframe(1, **changes))
        assert len(store) == 1


def test_jpeg_refuses_sixteen_bit_images(map_path: Path) -> None:
    with VisualMap.open(map_path, "create", image_format="jpeg") as store, pytest.raises(ValueError, match="uint8"):
        store.append(make_keyframe(0, image=make_image(0, (8, 8), np.uint16)))


# --- opening -----------------------------------------------------------------------------------


def test_create_refuses_a_map_with_keyframes_append_continues_it(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        store.append(make_keyframe(0))
    with pytest.raises(MapStoreError, match=r"already holds 1 keyframes.*visual_map\.db|visual_map\.db.*already holds"):
        VisualMap.open(map_path, "create")
    with VisualMap.open(map_path, "append") as store:
        store.append(make_keyframe(1))
    with VisualMap.open(map_path) as store:
        assert len(store) == 2


def test_create_accepts_an_existing_empty_map(map_path: Path) -> None:
    VisualMap.open(map_path, "create").close()
    with VisualMap.open(map_path, "create") as store:
        assert len(store) == 0


def test_append_creates_parent_folders_and_the_file(map_path: Path) -> None:
    with VisualMap.open(map_path, "append") as store:
        assert len(store) == 0
    assert map_path.is_file()


def test_read_requires_an_existing_map(tmp_path: Path) -> None:
    with pytest.raises(MapStoreError, match="no such map"):
        VisualMap.open(tmp_path / "missing.db")
    (tmp_path / "empty.db").touch()
    with pytest.raises(MapStoreError, match="empty"):
        VisualMap.open(tmp_path / "empty.db")
    with pytest.raises(MapStoreError, match="directory"):
        VisualMap.open(tmp_path, "append")


def test_corrupt_file_is_refused_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "corrupt.db"
    path.write_bytes(b"this is not a database" * 100)
    for mode in ("read", "append", "create"):
        with pytest.raises(MapStoreError, match=r"corrupt\.db"):
            VisualMap.open(path, mode)


def test_a_foreign_sqlite_file_and_a_newer_schema_are_refused(tmp_path: Path, map_path: Path) -> None:
    foreign = tmp_path / "other.db"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE t (x)")
    with pytest.raises(MapStoreError, match="not a dmc_mapping map"):
        VisualMap.open(foreign, "append")
    VisualMap.open(map_path, "create").close()
    with sqlite3.connect(map_path) as conn:
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(MapStoreError, match="schema version"):
        VisualMap.open(map_path)


def test_invalid_open_arguments(map_path: Path) -> None:
    with pytest.raises(ValueError, match="mode"):
        VisualMap.open(map_path, "write")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="image_format"):
        VisualMap.open(map_path, "append", image_format="bmp")


def test_read_mode_refuses_writes_and_closed_map_refuses_everything(map_path: Path) -> None:
    VisualMap.open(map_path, "create").close()
    store = VisualMap.open(map_path)
    with pytest.raises(MapStoreError, match="read-only"):
        store.append(make_keyframe(0))
    store.close()
    store.close()  # idempotent
    with pytest.raises(MapStoreError, match="closed"):
        len(store)


def test_a_corrupt_image_blob_is_a_map_store_error(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        kid = store.append(make_keyframe(0))
    with sqlite3.connect(map_path) as conn:
        conn.execute("UPDATE keyframes SET image = ? WHERE id = ?", (b"garbage", kid))
    with VisualMap.open(map_path) as store, pytest.raises(MapStoreError, match=f"keyframe {kid}"):
        store.get(kid)
    with VisualMap.open(map_path) as store:
        assert len(list(store.iter_keyframes(with_images=False))) == 1


def test_keyframe_info_has_the_topic_keys_in_order() -> None:
    kf = make_keyframe(2, id=7)
    info = keyframe_info(kf)
    assert tuple(info) == KEYFRAME_INFO_KEYS
    assert info["id"] == 7 and info["x"] == kf.position[0] and info["reason"] == "context"


# --- concurrency and durability ----------------------------------------------------------------


def test_one_writer_thread_and_reader_threads_share_a_map(map_path: Path) -> None:
    errors: list[BaseException] = []
    store = VisualMap.open(map_path, "create")

    def write() -> None:
        try:
            for i in range(40):
                store.append(make_keyframe(i, image=make_image(i, (8, 8, 3))))
        except BaseException as exc:  # surfaced by the assertion below
            errors.append(exc)

    def read() -> None:
        try:
            for _ in range(20):
                ids = [kf.id for kf in store.iter_keyframes()]
                assert ids == sorted(ids)
                len(store)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=write)] + [threading.Thread(target=read) for _ in range(2)]
    for thread in threads:
        thread.start()
    with VisualMap.open(map_path) as other_process_like_reader:
        assert len(other_process_like_reader) <= 40
    for thread in threads:
        thread.join()
    store.close()
    assert not errors
    with VisualMap.open(map_path) as store:
        assert len(store) == 40


WRITER = """
import sys, numpy as np
sys.path.insert(0, sys.argv[2])
from test_visual_map import make_keyframe
from dmc_mapping.core.visual_map import VisualMap
store = VisualMap.open(sys.argv[1], "create")
i = 0
while True:
    kid = store.append(make_keyframe(i))
    print(kid, flush=True)  # acknowledged: append returned
    i += 1
"""


def test_keyframes_acknowledged_before_sigkill_survive(map_path: Path, repo_root: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(repo_root))
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(map_path), str(repo_root / "test")],
        stdout=subprocess.PIPE, text=True, env=env,
    )
    acknowledged = []
    try:
        while len(acknowledged) < 25:
            line = writer.stdout.readline()
            assert line, "writer exited early"
            acknowledged.append(int(line))
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        writer.stdout.close()
    assert writer.returncode == -signal.SIGKILL
    assert Path(f"{map_path}-wal").exists(), "the kill left the WAL behind, as a crash would"
    with VisualMap.open(map_path) as store:
        stored = {kf.id: kf for kf in store}
    assert set(acknowledged) <= set(stored)
    for kid in acknowledged:
        assert_same(stored[kid], make_keyframe(kid - 1))
        np.testing.assert_array_equal(stored[kid].image, make_keyframe(kid - 1).image)


# --- file identity, one writer, copies that cannot destroy anything (issue 21) ---------------------


@pytest.mark.parametrize("change", ["delete", "replace", "move"])
def test_a_map_file_changed_underneath_fails_every_later_write(map_path: Path, change: str) -> None:
    store = VisualMap.open(map_path, "create")
    store.append(make_keyframe(0))
    if change == "delete":
        map_path.unlink()
    elif change == "replace":
        other = map_path.with_name("other.db")
        VisualMap.open(other, "create").close()
        other.replace(map_path)
    else:
        map_path.rename(map_path.with_name("moved.db"))
    assert store.identity_changed()
    with pytest.raises(MapFileChangedError, match="deleted, replaced or moved"):
        store.append(make_keyframe(1))
    with pytest.raises(MapFileChangedError):
        store.set_metadata("k", 1)
    # what was committed before stays readable through the open handle, and a backup rescues it
    rescued = map_path.with_name("rescued.db")
    store.backup_to(rescued)
    store.close()
    with VisualMap.open(rescued) as copy:
        assert [kf.stamp_ns for kf in copy] == [make_keyframe(0).stamp_ns]


def test_a_deleted_write_ahead_log_fails_the_next_write(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        store.append(make_keyframe(0))
        Path(f"{map_path}-wal").unlink()
        with pytest.raises(MapFileChangedError):
            store.append(make_keyframe(1))


def test_a_commit_that_lands_in_a_vanished_file_is_not_acknowledged(map_path: Path) -> None:
    """The file disappears between the check before the commit and the commit itself."""
    store = VisualMap.open(map_path, "create")
    real_check = store._check_identity
    calls = []

    def delete_after_first_check(action: str) -> None:
        real_check(action)
        if not calls:
            map_path.unlink()
        calls.append(action)

    store._check_identity = delete_after_first_check  # type: ignore[method-assign]
    with pytest.raises(MapFileChangedError):
        store.append(make_keyframe(0))
    store.close()


def test_reading_maps_are_not_watched_and_new_files_start_a_new_identity(map_path: Path) -> None:
    VisualMap.open(map_path, "create").close()
    with VisualMap.open(map_path) as reader:
        assert not reader.identity_changed()
    map_path.unlink()
    with VisualMap.open(map_path, "append") as store:  # re-created: continues in the new file
        store.append(make_keyframe(0))
        assert not store.identity_changed()


def test_one_mapper_per_map_file(map_path: Path, repo_root: Path) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\n"
         "from dmc_mapping.core.visual_map import VisualMap\n"
         "VisualMap.open(sys.argv[1], 'append', writer_lock=True); print('locked', flush=True); time.sleep(600)",
         str(map_path)],
        stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(repo_root)),
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(MapLockedError, match=f"another mapper writes this map \\(process {holder.pid} holds"):
            VisualMap.open(map_path, "append", writer_lock=True)
        with VisualMap.open(map_path) as reader:  # readers and writers without the lock still open it
            assert len(reader) == 0
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    with VisualMap.open(map_path, "append", writer_lock=True) as store:  # a killed holder's lock is gone
        store.append(make_keyframe(0))
    with VisualMap.open(map_path, "append", writer_lock=True) as store:  # and a closed one's
        assert len(store) == 1


def test_the_writer_lock_applies_within_one_process_too(map_path: Path) -> None:
    with VisualMap.open(map_path, "append", writer_lock=True), pytest.raises(MapLockedError):
        open_map(map_path, "append", writer_lock=True)


@pytest.mark.parametrize("own", ["", "-wal", "-shm", ".lock"])
def test_a_backup_refuses_the_live_maps_own_files(map_path: Path, own: str) -> None:
    with VisualMap.open(map_path, "create", writer_lock=True) as store:
        store.append(make_keyframe(0))
        with pytest.raises(MapStoreError, match="live map's own files"):
            store.backup_to(Path(f"{map_path}{own}"))
        assert len(store) == 1
    with VisualMap.open(map_path) as store:
        assert len(store) == 1


def test_a_backup_refuses_devices_directories_and_files_that_are_not_maps(map_path: Path, tmp_path: Path) -> None:
    not_a_map = tmp_path / "notes.txt"
    not_a_map.write_text("precious")
    with VisualMap.open(map_path, "create") as store:
        store.append(make_keyframe(0))
        with pytest.raises(MapStoreError, match="not a regular file"):
            store.backup_to(Path("/dev/full"))
        with pytest.raises(MapStoreError, match="is a directory"):
            store.backup_to(tmp_path)
        with pytest.raises(MapStoreError, match="not a map; refusing"):
            store.backup_to(not_a_map)
        assert not_a_map.read_text() == "precious"
        store.backup_to(not_a_map, overwrite=True)  # the explicit flag
        copy = tmp_path / "copy.db"
        store.backup_to(copy)
        store.backup_to(copy)  # a map is replaced by a newer copy
        with pytest.raises(MapStoreError, match="exists already"):
            store.backup_to(copy, replace=False)
    for target in (not_a_map, copy):
        with VisualMap.open(target) as saved:
            assert len(saved) == 1


# --- schema versions, robots and sessions, copies -----------------------------------------------


def test_a_version_1_map_is_read_as_it_is_and_migrated_when_written(map_path: Path) -> None:
    version_1 = (  # what dmc_mapping wrote before keyframes had robots
        visual_map._SCHEMA.replace("    robot TEXT NOT NULL DEFAULT '',\n    session TEXT NOT NULL DEFAULT '',\n", "")
        .replace(f"user_version = {SCHEMA_VERSION}", "user_version = 1")
    )
    assert "robot" not in version_1
    kf = make_keyframe(3)
    data, h, w, c, dtype = visual_map.encode_image(kf.image, "png")
    map_path.parent.mkdir()
    with sqlite3.connect(map_path) as conn:
        conn.executescript(version_1)
        conn.execute(
            "INSERT INTO keyframes VALUES (7, ?, 'camera', 1, 2, 3, 0, 0, 0, 1, 'tunnel', 0.5, 0.25, 'context', 1.0, "
            "2.0, 'png', ?, ?, ?, ?, ?)", (kf.stamp_ns, h, w, c, dtype, data))
    with VisualMap.open(map_path) as store:
        (old,) = list(store)
        assert (old.id, old.robot, old.session, old.scene_class) == (7, "", "", "tunnel")
    with VisualMap.open(map_path, "append") as store:
        store.append(make_keyframe(4, robot="/robot1", session="s1"))
    with sqlite3.connect(map_path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 2
    with VisualMap.open(map_path) as store:
        assert [(kf.id, kf.robot, kf.session) for kf in store] == [(7, "", ""), (8, "/robot1", "s1")]


def test_robot_and_session_round_trip_and_must_be_strings(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        store.append(make_keyframe(0, robot="/robot2", session="20261218-abc"))
        with pytest.raises(ValueError, match="robot must be a string"):
            store.append(make_keyframe(1, robot=3))
        (kf,) = list(store)
        assert (kf.robot, kf.session) == ("/robot2", "20261218-abc")
        assert store.get(kf.id).robot == "/robot2"


def test_keyframes_after_an_id_and_the_id_list(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        ids = [store.append(make_keyframe(i)) for i in range(5)]
        assert [kf.id for kf in store.iter_keyframes(with_images=False, after_id=ids[2])] == ids[3:]
        assert store.keyframe_ids().tolist() == ids
        assert store.identity()[2] == ids[0]
        store.put_descriptor(ids[4], "d", np.ones(3))
        assert store.descriptors("d", after_id=ids[4])[0].size == 0 and store.descriptors("d", ids[3])[0].size == 1


def test_a_copy_keeps_every_field_bit_for_bit(map_path: Path, tmp_path: Path) -> None:
    with VisualMap.open(map_path, "create", image_format="zstd") as store:
        for i in range(3):
            kf = make_keyframe(i, robot=f"/robot{i}", score=math.nan if i == 1 else 0.1 * i)
            kf.descriptors = {"patchnorm": np.random.default_rng(i).random(8, dtype=np.float32)}
            store.append(kf)
        store.clear()  # ids are not reused: the copy starts at 4
        for i in range(3, 6):
            store.append(make_keyframe(i))
        store.set_metadata("parameters", {"a": 1})
        with VisualMap.open(tmp_path / "copy.db", "create") as target:
            assert copy_map(store, target) == 3
            with pytest.raises(MapStoreError, match="already holds 3 keyframes"):
                copy_map(store, target)
            with pytest.raises(MapStoreError, match="taken"):
                target.insert_stored(list(store.iter_stored())[:1])
        originals = list(store.iter_stored())
    with VisualMap.open(tmp_path / "copy.db") as copy:
        assert list(copy.iter_stored()) == originals
        assert copy.metadata() == {"parameters": {"a": 1}}
        assert copy.keyframe_ids().tolist() == [4, 5, 6]


def test_metadata_set_once_keeps_the_first_writers_value(map_path: Path) -> None:
    with VisualMap.open(map_path, "create") as store:
        assert store.set_metadata_once("map_frame_session", "a") == "a"
        assert store.set_metadata_once("map_frame_session", "b") == "a"
        assert store.metadata()["map_frame_session"] == "a"
