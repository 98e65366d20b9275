"""The PostgreSQL map store against a real throwaway server: the MapStore guarantees, several
writers, reconnects across a server crash, LISTEN/NOTIFY following, schema versions, push/pull."""

from __future__ import annotations

import math
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from test_visual_map import assert_same, make_keyframe

from dmc_mapping.benchmarks.postgres_server import PostgresServer
from dmc_mapping.core.postgres_map import POSTGRES_SCHEMA_VERSION, PostgresMap, StoreUrl
from dmc_mapping.core.visual_map import MapStoreError, MapUnavailableError, VisualMap, copy_map, open_map

psycopg = pytest.importorskip("psycopg", reason="psycopg 3 is not installed (pip install 'dmc_mapping[fleet]')")

#: waits are bounds on a hang, never assertions about speed
WAIT_S = 30.0


def test_url_parsing_names_the_map_and_hides_the_password() -> None:
    url = StoreUrl.parse("postgresql://robot:secret@db.example:5433/site?map=hall_2&sslmode=require")
    assert url.map_name == "hall_2"
    assert "secret" not in url.display and ":***@" in url.display
    assert "map=" not in url.conninfo and "sslmode=require" in url.conninfo and "connect_timeout=" in url.conninfo
    for bad in ("postgresql://h/db", "postgresql://h/db?map=", "postgresql://h/db?map=a;drop", "postgresql://h/db?map=a&map=b"):
        with pytest.raises(MapStoreError, match=r"\?map=NAME"):
            StoreUrl.parse(bad)


def test_round_trip_of_every_field(map_url: str) -> None:
    with open_map(map_url, "create", image_format="zstd") as store:
        originals = [make_keyframe(i, robot="/robot1", session="s", score=math.nan if i == 2 else 0.25 * i)
                     for i in range(5)]  # fmt: skip
        originals[1].descriptors = {"patchnorm": np.arange(6, dtype=np.float32) / 7}
        ids = [store.append(kf) for kf in originals]
        assert ids == sorted(ids) and len(set(ids)) == 5
        store.set_metadata("parameters", {"strategy": "dmc"})
    with open_map(map_url) as store:
        assert isinstance(store, PostgresMap) and len(store) == 5
        stored = list(store)
        for got, original in zip(stored, originals, strict=True):
            assert_same(got, original)
            np.testing.assert_array_equal(got.image, original.image)
            assert (got.robot, got.session, got.id) == ("/robot1", "s", original.id)
        ids_d, matrix = store.descriptors("patchnorm")
        assert ids_d.tolist() == [ids[1]] and matrix.tobytes() == originals[1].descriptors["patchnorm"].tobytes()
        assert store.metadata() == {"parameters": {"strategy": "dmc"}}
        assert [kf.id for kf in store.iter_keyframes(with_images=False, after_id=ids[2])] == ids[3:]
        assert store.last_keyframe().id == ids[-1]
        assert store.descriptors("patchnorm", after_id=ids[1])[0].size == 0
        _, created, first = store.identity()
        assert first == ids[0] and created > 0
        with pytest.raises(MapStoreError, match="read-only"):
            store.append(make_keyframe(9))
        with pytest.raises(KeyError):
            store.get(10**9)


def test_open_modes_and_refusals(map_url: str, postgres_server: PostgresServer) -> None:
    with pytest.raises(MapStoreError, match="no such map"):
        open_map(map_url)
    with open_map(map_url, "create") as store:
        store.append(make_keyframe(0))
    with pytest.raises(MapStoreError, match="already holds 1 keyframes"):
        open_map(map_url, "create")
    with pytest.raises(MapStoreError, match=r'cannot connect .*database "nowhere" does not exist'):
        open_map(postgres_server.url("m", database="nowhere"), "append")
    refused = f"postgresql://postgres@127.0.0.1:{postgres_server.port + 1 if postgres_server.port < 65535 else 1}/x?map=m"
    with pytest.raises(MapStoreError) as error:
        open_map(refused, "append")
    assert "\n" not in str(error.value) and "cannot connect" in str(error.value)


def test_a_newer_schema_is_refused_in_one_line(postgres_server: PostgresServer) -> None:
    database = "newer_schema"
    admin = postgres_server.url("x").split("?")[0]
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {database}")
    url = postgres_server.url("m", database=database)
    open_map(url, "append").close()
    with psycopg.connect(url.split("?")[0], autocommit=True) as conn:
        assert conn.execute("SELECT version FROM dmc_schema").fetchone()[0] == POSTGRES_SCHEMA_VERSION
        conn.execute("UPDATE dmc_schema SET version = version + 1")
    for mode in ("read", "append"):
        with pytest.raises(MapStoreError, match=f"schema version {POSTGRES_SCHEMA_VERSION + 1}, this dmc_mapping"):
            open_map(url, mode)


def test_concurrent_writers_get_unique_ids_and_never_wait_on_each_other(map_url: str) -> None:
    """Four writers on four connections; one holds a transaction open meanwhile: nobody waits for it."""
    open_map(map_url, "create").close()
    results: dict[int, list[int]] = {}
    blocker = psycopg.connect(StoreUrl.parse(map_url).conninfo)
    blocker.execute("INSERT INTO dmc_keyframes SELECT * FROM dmc_keyframes WHERE false")  # a transaction left open
    blocker.execute("SELECT nextval('dmc_keyframe_ids')")

    def writer(n: int) -> None:
        with open_map(map_url, "append", busy_timeout_s=WAIT_S) as store:
            results[n] = [store.append(make_keyframe(100 * n + i, robot=f"/robot{n}")) for i in range(15)]

    threads = [threading.Thread(target=writer, args=(n,)) for n in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(WAIT_S)
    blocker.close()
    assert all(len(ids) == 15 for ids in results.values()) and len(results) == 4
    every = [i for ids in results.values() for i in ids]
    assert len(set(every)) == 60
    with open_map(map_url) as store:
        assert sorted(store.keyframe_ids().tolist()) == sorted(every)
        robots = {kf.id: kf.robot for kf in store.iter_keyframes(with_images=False)}
    assert all(robots[i] == f"/robot{n}" for n, ids in results.items() for i in ids)


def test_a_server_crash_loses_nothing_acknowledged_and_writes_reconnect(map_url: str,
                                                                       postgres_server: PostgresServer) -> None:  # fmt: skip
    store = open_map(map_url, "create", busy_timeout_s=WAIT_S)
    acknowledged = [store.append(make_keyframe(i)) for i in range(5)]
    postgres_server.restart("immediate")  # a crash: the server dies without a checkpoint
    acknowledged += [store.append(make_keyframe(i)) for i in range(5, 10)]
    assert store.counters()["reconnects"] >= 1 and store.counters()["connections_lost"] >= 1
    store.close()
    with open_map(map_url) as reader:
        assert reader.keyframe_ids().tolist() == acknowledged


def test_a_server_that_stays_down_fails_the_write_within_its_deadline(map_url: str,
                                                                      postgres_server: PostgresServer) -> None:  # fmt: skip
    store = open_map(map_url, "create", busy_timeout_s=0.5)
    store.append(make_keyframe(0))
    postgres_server.stop("immediate")
    try:
        with pytest.raises(MapUnavailableError, match="unreachable"):
            store.append(make_keyframe(1))
    finally:
        postgres_server.start()
    store.append(make_keyframe(2))  # the next write reconnects
    assert len(store) == 2
    store.close()


def test_a_commit_whose_answer_is_lost_is_acknowledged_once(map_url: str) -> None:
    """The connection dies right after the server committed: the store reconnects, finds the
    keyframe's id committed and acknowledges it once (no duplicate, nothing lost)."""
    store = open_map(map_url, "create", busy_timeout_s=WAIT_S)
    assert isinstance(store, PostgresMap)
    conn, killer = store._conn, psycopg.connect(store.url.conninfo, autocommit=True)
    committing = conn.transaction

    @contextmanager
    def commit_then_drop():
        with committing():
            yield
        pid = conn.info.backend_pid
        killer.execute("SELECT pg_terminate_backend(%s)", (pid,))
        while killer.execute("SELECT 1 FROM pg_stat_activity WHERE pid = %s", (pid,)).fetchone():
            time.sleep(0.01)
        conn.execute("SELECT 1")  # the client learns the connection is gone before it returns

    conn.transaction = commit_then_drop  # type: ignore[method-assign]
    kid = store.append(make_keyframe(0))
    assert store.counters()["reconnects"] == 1
    with open_map(map_url) as reader:
        assert reader.keyframe_ids().tolist() == [kid]
    store.close()
    killer.close()


def test_a_follower_hears_every_commit_of_other_writers(map_url: str, postgres_server: PostgresServer) -> None:
    writer = open_map(map_url, "create", busy_timeout_s=WAIT_S)
    follower = writer.follow()
    other_map = open_map(postgres_server.url(StoreUrl.parse(map_url).map_name + "_other"), "create")
    other_map.append(make_keyframe(99))  # another map's commits are not this map's changes
    sent = [writer.append(make_keyframe(i)) for i in range(3)]
    heard: list[int] = []
    deadline = time.monotonic() + WAIT_S
    while len(heard) < 3 and time.monotonic() < deadline:
        heard += follower.wait(1.0).ids
    assert heard == sent
    writer.clear()
    assert follower.wait(WAIT_S).cleared
    postgres_server.restart("immediate")
    while not (changes := follower.wait(1.0)).resync and time.monotonic() < deadline:
        pass
    assert changes.resync and follower.reconnects == 1
    late = writer.append(make_keyframe(5))
    while not (changes := follower.wait(1.0)).ids and time.monotonic() < deadline:
        pass
    assert changes.ids == [late]
    for closable in (follower, writer, other_map):
        closable.close()


def test_push_and_pull_round_trip_every_field_bit_for_bit(map_url: str, tmp_path: Path) -> None:
    source = tmp_path / "robot.db"
    with VisualMap.open(source, "create", image_format="png") as store:
        for i in range(130):  # more than one copy batch and one page
            kf = make_keyframe(i, robot="/r", session="a", memorability=math.nan if i % 7 == 0 else 0.5)
            kf.descriptors = {"patchnorm": np.random.default_rng(i).random(16, dtype=np.float32)}
            store.append(kf)
        store.set_metadata("pose_frame_id", "odom")
        originals = list(store.iter_stored())
    with VisualMap.open(source) as local, open_map(map_url, "create") as server:
        assert copy_map(local, server) == 130
        assert server.append(make_keyframe(500)) > originals[-1].id  # the sequence moved past the copied ids
    pulled = tmp_path / "pulled.db"
    with open_map(map_url) as server:
        server.backup_to(pulled)
    with VisualMap.open(pulled) as copy:
        assert list(copy.iter_stored())[:130] == originals
        assert copy.metadata() == {"pose_frame_id": "odom"}


def test_the_first_writer_claims_the_map_frame(map_url: str) -> None:
    """Two mappers starting on one empty map at once: one claim holds, the other joins its frame."""
    claims: list[object] = []

    def claim(session: str) -> None:
        with open_map(map_url, "append") as store:
            claims.append(store.set_metadata_once("map_frame_session", session))

    threads = [threading.Thread(target=claim, args=(f"s{n}",)) for n in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(WAIT_S)
    assert len(claims) == 4 and len(set(claims)) == 1
