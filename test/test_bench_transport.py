"""``dmc-mapping bench transport``: the runs it makes and what it reports (its figures are not asserted:
loss depends on the machine's load, so the benchmark measures it and the tests only check the tool)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dmc_mapping.benchmarks.transport import (
    DEFAULT_PROFILE,
    PROFILE_VARIABLES,
    TransportSettings,
    profile_environment,
    run_bench,
)


def test_settings_refuse_what_cannot_run(tmp_path: Path) -> None:
    TransportSettings().validate()
    for bad, words in [
        (TransportSettings(seconds=0.0), "--seconds"),
        (TransportSettings(subscribers=(0,)), "--subscribers"),
        (TransportSettings(receiver="ros2"), "--receiver"),
        (TransportSettings(profiles=(str(tmp_path / "absent.xml"),)), "is not a file"),
    ]:
        with pytest.raises(ValueError, match=words):
            bad.validate()


def test_every_process_of_a_run_gets_exactly_the_chosen_profile(monkeypatch: pytest.MonkeyPatch, repo_root: Path) -> None:
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", "/elsewhere.xml")
    assert not set(PROFILE_VARIABLES) & set(profile_environment(DEFAULT_PROFILE))
    shipped = repo_root / "config" / "fastdds_large_frames.xml"
    env = profile_environment(str(shipped))
    assert {env[name] for name in PROFILE_VARIABLES} == {str(shipped.resolve())}


@pytest.mark.ros
@pytest.mark.slow
def test_a_run_reports_what_was_published_and_received_per_subscriber(repo_root: Path) -> None:
    profile = str(repo_root / "config" / "fastdds_large_frames.xml")
    settings = TransportSettings(sizes=((64, 48),), rates_hz=(10.0,), subscribers=(2,), profiles=(profile,), seconds=0.5)
    (result,) = run_bench(settings)
    assert (result["size"], result["subscribers"], result["published"]) == ("64x48", 2, 5)
    assert len(result["received"]) == 2 and all(0 <= count <= 5 for count in result["received"])
    assert 0.0 <= result["share"] <= 1.0 and result["profile"] == "fastdds_large_frames.xml"
