"""Test session set-up: DDS stays on this host and each pytest run gets its own ROS domain,
so parallel runs (or a developer's live robot) never see each other's topics; exported models
go to a cache folder of the session."""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path

import pytest
from helpers_postgres import map_url, postgres_server  # noqa: F401 (the fleet tests' server and maps)

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
if "ROS_DOMAIN_ID" not in os.environ:
    # Domains 1..100 are valid for every RMW; a random one keeps concurrent runs apart.
    os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 100))

# Exported inference graphs go to a cache of this session, never the user's ~/.cache.
os.environ.setdefault("XDG_CACHE_HOME", tempfile.mkdtemp(prefix="dmc_test_cache_"))

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real recordings of ../shared/data; tests that need them skip when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (a fresh clone does not have it)")
    return SHARED_DATA
