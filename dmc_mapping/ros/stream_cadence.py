"""Frames lost before a node saw them, told from gaps in what it does get (pure Python).

A frame lost in DDS (a best-effort fragment that never came, a writer or reader history that
overflowed) never reaches a callback, so nothing downstream can count it. What a node can see:

* the publisher's sequence numbers (``SequenceGaps``): exact, but only while the topic has one
  publisher, since the numbers are per writer and a message does not say which writer sent it;
* the cadence of the stamps (``StreamCadence``), for any number of publishers: a camera at 30 Hz
  stamps frames 33 ms apart, and a 100 ms gap means two frames went missing. The period is a low
  percentile of the recent forward steps, so losses (which only lengthen steps) do not stretch it;
  a gap longer than ``max_gap_s`` or ``MAX_GAP_PERIODS`` periods is a pause of the stream (a
  stopped camera, a paused bag), not loss, and is counted as such. A publisher that stamps at
  publication rather than exposure makes jitter look like loss: prefer the sequence numbers.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

#: steps the period is estimated from, and how many are needed before any loss is counted
HISTORY = 50
MIN_STEPS = 5
#: a step this many periods long is a loss (1.5: jitter of half a period is not)
GAP_FACTOR = 1.5
#: percentile of the recent steps taken as the period
PERIOD_PERCENTILE = 25.0
#: a gap longer than this many periods is a pause, whatever ``max_gap_s`` allows
MAX_GAP_PERIODS = 100
#: stamps closer than this are not a camera's cadence (synthetic or counter stamps): no loss is counted
MIN_PERIOD_NS = 1_000_000


@dataclass(frozen=True)
class CadenceUpdate:
    lost: int  # frames missing before this one (0 when none)
    paused: bool  # the gap before this one was a pause, not loss


class StreamCadence:
    """The cadence of one stream of stamps; ``observe`` each frame's stamp in arrival order."""

    def __init__(self, max_gap_s: float = 5.0) -> None:
        self.max_gap_ns = int(max_gap_s * 1e9)
        self._steps: deque[int] = deque(maxlen=HISTORY)
        self._last_ns: int | None = None

    @property
    def period_ns(self) -> float | None:
        """The nominal step between frames, None until enough frames were seen."""
        if len(self._steps) < MIN_STEPS:
            return None
        return float(np.percentile(np.fromiter(self._steps, np.int64), PERIOD_PERCENTILE))

    def observe(self, stamp_ns: int) -> CadenceUpdate:
        last, self._last_ns = self._last_ns, stamp_ns
        if last is None or stamp_ns <= last:  # first frame, duplicate or time going back: start over from here
            if last is not None and stamp_ns < last:
                self._steps.clear()
            return CadenceUpdate(0, False)
        step = stamp_ns - last
        period = self.period_ns
        if step > self.max_gap_ns or (period is not None and step > MAX_GAP_PERIODS * period):
            return CadenceUpdate(0, True)
        self._steps.append(step)
        if period is None or period < MIN_PERIOD_NS or step <= GAP_FACTOR * period:
            return CadenceUpdate(0, False)
        return CadenceUpdate(max(round(step / period) - 1, 0), False)


class SequenceGaps:
    """Messages missing between one writer's publication sequence numbers (1, 2, 3, ... per message)."""

    def __init__(self) -> None:
        self._last: int | None = None

    def observe(self, sequence: int) -> int:
        """Messages lost just before this one; a number that does not go forward (a new writer) starts over."""
        last, self._last = self._last, sequence
        if last is None or sequence <= last:
            return 0
        return sequence - last - 1

    def reset(self) -> None:
        self._last = None
