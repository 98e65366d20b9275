"""Time that restarted is told from one stale stamp, and nothing held as stale is lost."""

from __future__ import annotations

from dmc_mapping.ros.time_jump import TimeJumpDetector, Verdict

S = 1_000_000_000


def detector() -> TimeJumpDetector[str]:
    return TimeJumpDetector(lambda: 2.0)


def test_one_stale_stamp_is_held_then_dropped_by_the_next_current_one() -> None:
    time = detector()
    assert time.observe(100 * S, "a").verdict is Verdict.CURRENT
    stale = time.observe(10 * S, "stale")
    assert stale.verdict is Verdict.STALE and stale.released == stale.dropped == ()
    current = time.observe(100 * S + 1, "b")
    assert current.verdict is Verdict.CURRENT and current.dropped == ("stale",)


def test_three_stale_stamps_in_a_row_are_a_restart_that_releases_them() -> None:
    time = detector()
    time.observe(100 * S, "a")
    assert [time.observe(t * S, str(t)).verdict for t in (10, 11)] == [Verdict.STALE] * 2
    restart = time.observe(12 * S, "12")
    assert restart.verdict is Verdict.RESTART and restart.released == ("10", "11", "12")
    assert time.observe(13 * S, "13").verdict is Verdict.CURRENT  # 12 s is the newest now


def test_a_stamp_within_the_threshold_is_current_whatever_its_order() -> None:
    time = detector()
    time.observe(100 * S)
    assert time.observe(99 * S).verdict is Verdict.CURRENT  # 1 s back: the join judges its order


def test_pending_says_a_stale_run_has_begun() -> None:
    time = detector()
    time.observe(100 * S)
    assert not time.pending
    time.observe(10 * S)
    assert time.pending
    time.observe(100 * S)
    assert not time.pending


def test_each_stream_is_judged_against_its_own_newest_stamp() -> None:
    """Odometry that lags the camera by seconds is late, not time going back."""
    time = detector()
    time.observe(100 * S, stream="image")
    assert time.observe(95 * S, "odometry lagging", stream="odometry").verdict is Verdict.CURRENT
    assert time.observe(90 * S, "odometry gone back", stream="odometry").verdict is Verdict.STALE
    assert time.observe(10 * S, "image gone back", stream="image").verdict is Verdict.STALE
    restart = time.observe(11 * S, "image", stream="image")
    assert restart.verdict is Verdict.RESTART and restart.released == ("odometry gone back", "image gone back", "image")
    assert time.observe(10 * S, stream="odometry").verdict is Verdict.CURRENT  # the new time for every stream
