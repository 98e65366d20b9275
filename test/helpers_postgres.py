"""A throwaway PostgreSQL server for the fleet tests (``benchmarks.postgres_server``), one per test
session, and a map of its own for each test. Tests that need it skip, saying why, where the
machine has no server binaries or no psycopg (``.ci/run`` installs both, so CI always runs them).
``commit_unannounced`` and ``drop_followers`` make what a follower's resync is for."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Iterator

import pytest

from dmc_mapping.benchmarks.postgres_server import PostgresServer, server_binaries
from dmc_mapping.core.postgres_map import _INSERT, FOLLOWER_APPLICATION_NAME, StoreUrl
from dmc_mapping.core.visual_map import Keyframe, _keyframe_row

_maps = itertools.count()


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    pytest.importorskip("psycopg", reason="psycopg 3 is not installed (pip install 'dmc_mapping[fleet]')")
    if server_binaries() is None:
        pytest.skip("no PostgreSQL server binaries (initdb, pg_ctl): apt-get install postgresql")
    with PostgresServer() as server:
        yield server


@pytest.fixture
def map_url(postgres_server: PostgresServer) -> str:
    """A fresh, empty map on the session's server."""
    return postgres_server.url(f"test_{os.getpid()}_{next(_maps)}")


def commit_unannounced(url: str, kf: Keyframe) -> int:
    """A keyframe committed without its notification (as if the NOTIFY were lost): only a follower's
    resync can find it. Returns its id."""
    import psycopg

    parsed = StoreUrl.parse(url)
    with psycopg.connect(parsed.conninfo, autocommit=True) as conn, conn.transaction():
        (keyframe_id,) = conn.execute("SELECT nextval('dmc_keyframe_ids')").fetchone()
        conn.execute(_INSERT, (parsed.map_name, keyframe_id, *_keyframe_row(kf, "png")))
    return int(keyframe_id)


def drop_followers(url: str, timeout_s: float = 30.0) -> int:
    """Every follower's listening connection on the server cut (``pg_terminate_backend``), as a network
    cut would; returns how many."""
    import psycopg

    with psycopg.connect(StoreUrl.parse(url).conninfo, autocommit=True) as conn:
        query = "SELECT pid FROM pg_stat_activity WHERE application_name = %s"
        pids = [row[0] for row in conn.execute(query, (FOLLOWER_APPLICATION_NAME,))]
        for pid in pids:
            conn.execute("SELECT pg_terminate_backend(%s)", (pid,))
        deadline = time.monotonic() + timeout_s
        while conn.execute(query, (FOLLOWER_APPLICATION_NAME,)).fetchone() and time.monotonic() < deadline:
            time.sleep(0.01)
    return len(pids)
