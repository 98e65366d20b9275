"""A throwaway PostgreSQL server for the fleet tests (``benchmarks.postgres_server``), one per test
session, and a map of its own for each test. Tests that need it skip, saying why, where the
machine has no server binaries or no psycopg (``.ci/run`` installs both, so CI always runs them)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator

import pytest

from dmc_mapping.benchmarks.postgres_server import PostgresServer, server_binaries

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
