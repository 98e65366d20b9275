"""Telling time that restarted (a looped bag) from one stale stamp (pure Python).

A stamp far older than the newest one seen means either that time restarted, and everything
waiting must be forgotten, or that one message was stale (a late publisher, a bogus stamp): then
forgetting everything would refuse the real frames that follow. So a far-older stamp is *stale*
until ``confirm`` stale stamps came in a row, which is what a bag played again looks like (its
odometry, image and results all go back together). Each stream is compared with its own newest
stamp: odometry that lags the camera by seconds is late, not time going back. Stale items are
held, not lost: a restart releases them for their owner to use in the new time, and the next
current stamp drops them (the owner answers or counts them).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass
from enum import StrEnum
from typing import Generic, TypeVar

T = TypeVar("T")
#: stale stamps in a row that mean time restarted
CONFIRM = 3


class Verdict(StrEnum):
    CURRENT = "current"  # not far behind the newest stamp
    STALE = "stale"  # far behind, not (yet) confirmed: held
    RESTART = "restart"  # confirmed: time restarted, and this stamp is the newest now


@dataclass(frozen=True)
class Outcome(Generic[T]):
    verdict: Verdict
    released: tuple[T, ...] = ()  # RESTART: the held items and this one, oldest first, for the new time
    dropped: tuple[T, ...] = ()  # CURRENT: items held as stale that turned out to be stale indeed


class TimeJumpDetector(Generic[T]):
    def __init__(self, threshold_s: Callable[[], float], confirm: int = CONFIRM) -> None:
        """``threshold_s`` is read at every stamp, so a parameter change applies at once."""
        self._threshold_s = threshold_s
        self._confirm = confirm
        self._newest_ns: dict[Hashable, int] = {}  # per stream
        self._stale_in_a_row = 0
        self._held: list[T] = []

    @property
    def pending(self) -> bool:
        """Stale stamps came last: whether time restarted is not decided yet."""
        return self._stale_in_a_row > 0

    def observe(self, stamp_ns: int, item: T | None = None, stream: Hashable = "") -> Outcome[T]:
        """Judge one stamp of ``stream`` against that stream's newest."""
        newest = self._newest_ns.get(stream)
        if newest is None or newest - stamp_ns <= self._threshold_s() * 1e9:
            dropped, self._held, self._stale_in_a_row = tuple(self._held), [], 0
            self._newest_ns[stream] = stamp_ns if newest is None else max(newest, stamp_ns)
            return Outcome(Verdict.CURRENT, dropped=dropped)
        self._stale_in_a_row += 1
        if item is not None:
            self._held.append(item)
        if self._stale_in_a_row < self._confirm:
            return Outcome(Verdict.STALE)
        released, self._held, self._stale_in_a_row = tuple(self._held), [], 0
        self._newest_ns = {stream: stamp_ns}  # every stream starts over in the new time
        return Outcome(Verdict.RESTART, released=released)

    def reset(self) -> tuple[T, ...]:
        """Forget everything; the items held as stale, for the owner to use in the new time."""
        held, self._held = tuple(self._held), []
        self._newest_ns, self._stale_in_a_row = {}, 0
        return held
