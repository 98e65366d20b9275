"""Unit tests of dmc_mapping.core.map_follow (a map store followed while another writer grows it: a
file polled, a map on the session's PostgreSQL server followed by its notifications) and of the
keyframe values every map source refuses (core.descriptor_index.keyframe_refusal)."""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers_postgres import commit_unannounced, drop_followers

from dmc_mapping.core.descriptor_index import MAX_COORDINATE_M, keyframe_refusal, load_map_descriptors
from dmc_mapping.core.map_follow import Change, FollowLatency, MapStoreFollower, ServerMapFollower, follower_for
from dmc_mapping.core.place_descriptors import PatchNormDescriber
from dmc_mapping.core.postgres_map import _INSERT, CHANNEL
from dmc_mapping.core.visual_map import Keyframe, VisualMap, _keyframe_row, open_map

#: bounds on a hang, never assertions about speed
WAIT_S = 30.0


def keyframe(i: int, path_position: float | None = None) -> Keyframe:
    image = np.random.default_rng(i).integers(0, 256, size=(32, 64, 3), dtype=np.uint8)
    path = 3.0 * i if path_position is None else path_position
    return Keyframe(stamp_ns=(i + 1) * 1_000_000_000, frame_id="camera", position=(3.0 * i, 0.0, 0.0),
                    orientation=(0.0, 0.0, 0.0, 1.0), scene_class="route", score=0.1, memorability=0.5,
                    reason="distance", distance_since_last=3.0, path_position=path, image=image)  # fmt: skip


def write(path: Path, indices: range, mode: str = "append") -> None:
    with VisualMap.open(path, mode) as store:
        for i in indices:
            store.append(keyframe(i))


def test_a_followed_map_is_loaded_whole_then_grows_by_what_was_appended(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    follower = MapStoreFollower(path, PatchNormDescriber())
    assert follower.poll().change is Change.MISSING
    write(path, range(5), "create")
    first = follower.poll()
    assert first.change is Change.LOADED and len(first.rows) == 5 and first.message == "loaded"
    assert follower.poll().change is Change.NONE
    write(path, range(5, 8))  # the mapper commits three more
    grown = follower.poll()
    assert grown.change is Change.APPENDED and grown.rows.ids.tolist() == [6, 7, 8]
    assert grown.rows.path_positions.tolist() == [15.0, 18.0, 21.0]
    assert follower.poll().change is Change.NONE


def test_a_reset_map_and_a_replaced_file_are_reloaded_whole(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    write(path, range(6), "create")
    follower = MapStoreFollower(path, PatchNormDescriber())
    assert follower.poll().change is Change.LOADED
    with VisualMap.open(path, "append") as store:  # the mapper's ~/reset: keyframes removed, ids not reused
        store.clear()
    reset = follower.poll()
    assert reset.change is Change.LOADED and len(reset.rows) == 0 and "reset" in reset.message
    write(path, range(2))
    assert follower.poll().rows.ids.tolist() == [7, 8]  # appended after the reset
    other = tmp_path / "other.db"
    write(other, range(3), "create")
    os.replace(other, path)  # a new file at the same path
    replaced = follower.poll()
    assert replaced.change is Change.LOADED and "replaced" in replaced.message and len(replaced.rows) == 3


def test_a_keyframe_with_an_absurd_pose_is_left_out_once_and_the_next_ones_follow(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    write(path, range(3), "create")
    follower = MapStoreFollower(path, PatchNormDescriber())
    assert len(follower.poll().rows) == 3
    with VisualMap.open(path, "append") as store:
        store.append(keyframe(3, path_position=1.0e308))  # finite, so the store holds it
        store.append(keyframe(4))
    update = follower.poll()
    assert update.rows.ids.tolist() == [5] and len(update.rows.skipped) == 1 and "1e+308" in update.rows.skipped[0]
    assert follower.poll().change is Change.NONE  # the refused one is not looked at again


def test_an_unreadable_file_fails_the_poll_and_the_follower_looks_again(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    path.write_bytes(b"not a map at all" * 100)
    follower = MapStoreFollower(path, PatchNormDescriber())
    update = follower.poll()
    assert update.change is Change.FAILED and "map.db" in update.message
    path.unlink()
    write(path, range(2), "create")
    assert follower.poll().change is Change.LOADED


def test_descriptors_computed_on_a_whole_load_are_stored_and_followed_ones_are_only_read(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    write(path, range(3), "create")
    describer = PatchNormDescriber()
    MapStoreFollower(path, describer).poll()
    write(path, range(3, 5))
    follower = MapStoreFollower(path, describer)
    follower.poll()
    write(path, range(5, 6))
    follower.poll()
    with VisualMap.open(path) as store:
        ids, _ = store.descriptors(describer.name)
    assert ids.tolist() == [1, 2, 3, 4, 5]  # the whole loads wrote theirs; keyframe 6 was only read


@pytest.mark.parametrize(
    ("position", "orientation", "path_position", "needle"),
    [((math.nan, 0.0, 0.0), None, 1.0, "non-finite position"),
     ((0.0, 0.0, 0.0), None, math.inf, "non-finite path_position"),
     ((2.0 * MAX_COORDINATE_M, 0.0, 0.0), None, 1.0, "beyond"),
     ((0.0, 0.0, 0.0), None, 1.0e308, "beyond"),
     ((0.0, 0.0, 0.0), (0.0, math.nan, 0.0, 1.0), 1.0, "non-finite orientation")],
)  # fmt: skip
def test_keyframe_values_that_no_map_has_are_refused(position, orientation, path_position, needle) -> None:
    assert needle in keyframe_refusal(position, orientation, path_position)


def test_plausible_keyframe_values_pass() -> None:
    assert keyframe_refusal((1.0, 2.0, 0.0), (0.0, 0.0, 0.0, 1.0), 12.5) is None
    assert keyframe_refusal((1.0, 2.0, 0.0), None, None) is None  # an older mapper's: chained later


def test_a_map_without_path_positions_chains_followed_keyframes_on_from_the_last_indexed(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    with VisualMap.open(path, "create") as store:
        for i in range(4):
            store.append(keyframe(i, path_position=math.nan))
    describer = PatchNormDescriber()
    with VisualMap.open(path) as store:
        rows = load_map_descriptors(store, describer, progress=False, store=False, after_id=2,
                                    chain_from=(np.array([3.0, 0.0, 0.0]), 100.0))  # fmt: skip
    assert rows.ids.tolist() == [3, 4] and rows.path_positions.tolist() == [103.0, 106.0]


class Heard:
    """A follower's wait, bounded: the wake event is set after WAIT_S, so a commit never heard fails the
    test instead of hanging it (no assertion on how soon)."""

    def __init__(self, follower) -> None:
        self.follower = follower

    def poll(self):
        wake = threading.Event()
        timer = threading.Timer(WAIT_S, wake.set)
        timer.start()
        try:
            self.follower.wait(WAIT_S, wake)
        finally:
            timer.cancel()
        return self.follower.poll()


def test_a_server_map_is_followed_by_its_notifications(map_url: str) -> None:
    with open_map(map_url, "append") as store:
        for i in range(4):
            store.append(keyframe(i))
    follower = follower_for(map_url, PatchNormDescriber())
    assert isinstance(follower, ServerMapFollower)
    heard = Heard(follower)
    try:
        assert follower.poll().change is Change.LOADED
        with open_map(map_url, "append") as store:
            before = time.time()
            new = store.append(keyframe(4))  # ids come from the server's one sequence: another test's are taken
        grown = heard.poll()
        assert grown.change is Change.APPENDED and grown.rows.ids.tolist() == [new]
        assert grown.rows.path_positions.tolist() == [12.0]
        assert before <= grown.committed_at[0] <= time.time()  # the writer's clock at its commit
        with open_map(map_url, "append") as store:
            store.clear()
        reset = heard.poll()
        assert reset.change is Change.LOADED and len(reset.rows) == 0 and "reset" in reset.message
    finally:
        follower.close()


def test_a_lower_id_committed_after_a_higher_one_is_followed(map_url: str) -> None:
    """Concurrent writers commit their ids out of order: "after the last id seen" would miss this one."""
    import psycopg

    from dmc_mapping.core.postgres_map import StoreUrl

    open_map(map_url, "append").close()
    follower = follower_for(map_url, PatchNormDescriber())
    heard = Heard(follower)
    slow = psycopg.connect(StoreUrl.parse(map_url).conninfo, autocommit=True)
    try:
        assert follower.poll().change is Change.LOADED
        with slow.transaction():  # a writer that took its id first and commits last
            (low,) = slow.execute("SELECT nextval('dmc_keyframe_ids')").fetchone()
            with open_map(map_url, "append") as fast:
                high = fast.append(keyframe(1))
            assert heard.poll().rows.ids.tolist() == [high]
            row = _keyframe_row(keyframe(0), "png")
            slow.execute(_INSERT, (StoreUrl.parse(map_url).map_name, low, *row))
            slow.execute("SELECT pg_notify(%s, %s)", (CHANNEL, json.dumps({"map": StoreUrl.parse(map_url).map_name,
                                                                          "id": low, "t": time.time()})))
        assert low < high and heard.poll().rows.ids.tolist() == [low]
    finally:
        slow.close()
        follower.close()


def test_after_a_dropped_connection_the_follower_finds_what_it_did_not_hear(map_url: str) -> None:
    with open_map(map_url, "append") as store:
        store.append(keyframe(0))
    follower = follower_for(map_url, PatchNormDescriber())
    heard = Heard(follower)
    try:
        assert follower.poll().change is Change.LOADED
        unheard = commit_unannounced(map_url, keyframe(1))
        assert drop_followers(map_url) >= 1
        update = heard.poll()  # the reconnect's resync compares the map's ids with those looked at
        assert update.change is Change.APPENDED and update.rows.ids.tolist() == [unheard]
        assert math.isnan(update.committed_at[0]) and update.reconnects == 1  # found, not heard: no latency
        with open_map(map_url, "append") as store:  # a reset the follower does not hear
            import psycopg

            with psycopg.connect(store.url.conninfo, autocommit=True) as conn:
                conn.execute("DELETE FROM dmc_keyframes WHERE map = %s", (store.map_name,))
        drop_followers(map_url)
        reset = heard.poll()
        assert reset.change is Change.LOADED and "reset" in reset.message and len(reset.rows) == 0
    finally:
        follower.close()


def test_a_refusing_server_fails_the_look_in_one_line(postgres_server) -> None:
    url = postgres_server.url("hall", database="no_such_database").replace("postgres@", "postgres:secret@")
    follower = follower_for(url, PatchNormDescriber())
    update = follower.poll()
    assert update.change is Change.FAILED and "\n" not in update.message
    assert "no_such_database" in update.message and "secret" not in update.message
    missing = follower_for(postgres_server.url("no_such_map"), PatchNormDescriber())
    try:
        update = missing.poll()
        assert update.change is Change.FAILED and "no_such_map" in update.message
    finally:
        missing.close()


def test_follow_latency_figures_are_percentiles_of_the_last_keyframes() -> None:
    latency = FollowLatency(window=100)
    samples = np.random.default_rng(0).exponential(0.02, 150)
    latency.record([math.nan, *samples[:50]])  # a commit time not heard is no sample
    latency.record(samples[50:])
    kept = samples[-100:]
    figures = latency.figures()
    assert len(latency) == 100
    assert figures["p50"] == pytest.approx(1000 * np.percentile(kept, 50))
    assert figures["p95"] == pytest.approx(1000 * np.percentile(kept, 95))
    assert figures["max"] == pytest.approx(1000 * kept.max())
    assert FollowLatency().figures() == {}
