"""dmc_mapping.stop_signals: SIGINT and SIGTERM as one stop request, taken early and given back."""

from __future__ import annotations

import os
import signal
import time

from dmc_mapping.stop_signals import stop_signals, stop_signals_taken


def _wait(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_a_block_that_never_hands_the_signals_over_gives_them_back() -> None:
    before = signal.getsignal(signal.SIGINT)
    with stop_signals_taken():
        assert signal.getsignal(signal.SIGINT) is not before  # ours while the block runs
    assert signal.getsignal(signal.SIGINT) is before


def test_a_signal_before_the_hand_over_is_a_stop_requested_after_it() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with stop_signals_taken():
        os.kill(os.getpid(), signal.SIGTERM)  # during "the imports": neither ends the process nor raises
        stop = stop_signals()  # what run_nodes does
    try:
        assert _wait(lambda: stop.requested)
        woken = []
        assert stop.spinning(lambda: woken.append(True))  # told not to spin at all
        assert signal.getsignal(signal.SIGTERM) is not before  # handed over: the block left them
    finally:
        stop.restore()
    assert signal.getsignal(signal.SIGTERM) is before
