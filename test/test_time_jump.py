"""Time that restarted is told from one stale stamp, and nothing held as stale is lost."""

from __future__ import annotations

from dmc_mapping.ros.time_jump import TimeJumpDetector, Verdict, stamp_problem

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


def ahead_detector() -> TimeJumpDetector[str]:
    return TimeJumpDetector(lambda: 2.0, hold_ahead=True)


def test_one_stamp_far_ahead_is_held_then_refused_by_the_next_current_one() -> None:
    """An image stamped 9 s ahead neither becomes the newest nor makes the real frames stale."""
    time = ahead_detector()
    time.observe(100 * S, "a", stream="image")
    assert time.observe(109 * S, "bogus", stream="image").verdict is Verdict.AHEAD and time.pending
    after = time.observe(100 * S + S // 10, "b", stream="image")
    assert after.verdict is Verdict.CURRENT and after.refused == ("bogus",) and not time.pending
    assert time.observe(100 * S + S // 5, "c", stream="image").verdict is Verdict.CURRENT  # 100.1 s is the newest


def test_three_stamps_ahead_that_agree_are_a_leap_that_releases_them() -> None:
    time = ahead_detector()
    time.observe(100 * S, stream="image")
    assert [time.observe(t * S, str(t), stream="image").verdict for t in (130, 131)] == [Verdict.AHEAD] * 2
    leap = time.observe(132 * S, "132", stream="image")
    assert leap.verdict is Verdict.LEAP and leap.released == ("130", "131", "132")
    assert time.observe(131 * S, stream="image").verdict is Verdict.CURRENT


def test_stamps_ahead_that_disagree_refuse_the_earlier_ones() -> None:
    time = ahead_detector()
    time.observe(100 * S, stream="image")
    time.observe(110 * S, "10 s ahead", stream="image")
    other = time.observe(150 * S, "50 s ahead", stream="image")
    assert other.verdict is Verdict.AHEAD and other.refused == ("10 s ahead",)


def test_a_stamp_ahead_is_judged_against_its_own_stream_only() -> None:
    """Odometry far behind the camera neither confirms nor refutes the camera's stamps."""
    time = ahead_detector()
    time.observe(100 * S, stream="image")
    time.observe(100 * S, stream="odometry")
    assert time.observe(109 * S, "bogus", stream="image").verdict is Verdict.AHEAD
    assert time.observe(100 * S + 1, stream="odometry").refused == ()
    assert time.ahead(109 * S, "image") and not time.ahead(109 * S, "nothing seen yet")


def test_without_hold_ahead_a_stamp_ahead_is_current() -> None:
    assert detector().observe(100 * S).verdict is Verdict.CURRENT
    time = detector()
    time.observe(100 * S)
    assert time.observe(200 * S).verdict is Verdict.CURRENT and not time.ahead(300 * S)


def test_a_restart_refuses_what_was_held_ahead() -> None:
    time = ahead_detector()
    time.observe(100 * S, stream="image")
    time.observe(109 * S, "bogus", stream="image")
    verdicts = [time.observe(t * S, str(t), stream="odometry") for t in (100, 10, 11, 12)]
    assert verdicts[-1].verdict is Verdict.RESTART and verdicts[-1].refused == ("bogus",)


def test_stamp_problem_names_a_nanosec_field_out_of_range() -> None:
    from builtin_interfaces.msg import Time

    assert stamp_problem(Time(sec=5, nanosec=999_999_999)) is None
    assert "nanosec 4000000000" in stamp_problem(Time(sec=5, nanosec=4_000_000_000))
