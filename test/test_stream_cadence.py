"""Frames lost before a node are told from gaps in the stamp cadence, pauses and odd stamps are not loss."""

from __future__ import annotations

from dmc_mapping.ros.stream_cadence import StreamCadence

MS = 1_000_000


def observe_all(cadence: StreamCadence, stamps: list[int]) -> tuple[int, int]:
    updates = [cadence.observe(stamp) for stamp in stamps]
    return sum(u.lost for u in updates), sum(u.paused for u in updates)


def test_a_regular_stream_loses_nothing_and_gaps_count_the_frames_missing() -> None:
    cadence = StreamCadence()
    period = 33 * MS
    stamps = [i * period for i in range(20)]
    assert observe_all(cadence, stamps) == (0, 0)
    # frames 20 and 21 never came, then 25, 26, 27
    later = [22 * period, 23 * period, 24 * period, 28 * period]
    assert observe_all(cadence, later) == (2 + 3, 0)


def test_a_few_milliseconds_of_jitter_is_not_loss() -> None:
    cadence = StreamCadence()
    stamps = [i * 33 * MS + (3 * MS if i % 2 else -3 * MS) for i in range(40)]
    assert observe_all(cadence, stamps) == (0, 0)


def test_heavy_loss_does_not_stretch_the_period() -> None:
    """Half the frames of a 30 Hz stream lost at random: the loss is still counted, not absorbed."""
    cadence = StreamCadence()
    kept = [i for i in range(300) if i % 3 != 1 or i < 20]
    lost, _ = observe_all(cadence, [i * 33 * MS for i in kept])
    assert lost == 300 - len(kept) - (299 - kept[-1])


def test_a_long_gap_is_a_pause_and_time_going_back_starts_over() -> None:
    cadence = StreamCadence(max_gap_s=5.0)
    stamps = [i * 100 * MS for i in range(10)] + [60_000 * MS + i * 100 * MS for i in range(5)]
    assert observe_all(cadence, stamps) == (0, 1)
    assert observe_all(cadence, [0, 100 * MS, 200 * MS]) == (0, 0)  # a restarted bag


def test_stamps_closer_than_a_camera_could_be_are_not_counted_as_loss() -> None:
    """Counter-like stamps 1 ns apart then a jump: neither a billion lost frames nor any."""
    cadence = StreamCadence()
    assert observe_all(cadence, [*range(1, 11), 11 + 4 * 10**9]) == (0, 1)
    cadence = StreamCadence()
    assert observe_all(cadence, [*range(1, 11), 14, 15])[0] == 0


def test_sequence_gaps_count_the_messages_a_writer_sent_that_never_came() -> None:
    from dmc_mapping.ros.stream_cadence import SequenceGaps

    gaps = SequenceGaps()
    assert [gaps.observe(n) for n in (1, 2, 3, 6, 7, 9)] == [0, 0, 0, 2, 0, 1]
    assert gaps.observe(1) == 0 and gaps.observe(3) == 1  # a new writer starts over
