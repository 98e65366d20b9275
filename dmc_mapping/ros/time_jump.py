"""Telling time that restarted (a looped bag) or leapt ahead from one bad stamp (pure Python).

A stamp far older than the newest one seen means either that time restarted, and everything
waiting must be forgotten, or that one message was stale (a late publisher, a bogus stamp): then
forgetting everything would refuse the real frames that follow. So a far-older stamp is *stale*
until ``confirm`` stale stamps came in a row, which is what a bag played again looks like (its
odometry, image and results all go back together). Each stream is compared with its own newest
stamp: odometry that lags the camera by seconds is late, not time going back. Stale items are
held, not lost: a restart releases them for their owner to use in the new time, and the next
current stamp drops them (the owner answers or counts them).

A stamp far *ahead* of its stream's newest is the mirror case (``hold_ahead``): one image stamped
9 s ahead must not become the newest, or every real frame after it looks stale (held, then dropped
as out of order) and, once the join emits it, older than a frame already decided. So it is held
*ahead* until ``confirm`` stamps of the same stream in a row agree with it (time leapt: a paused
recording that resumed, a bag played from a later point), which releases them; a current stamp of
that stream first means it was alone, and it is *refused* (the owner answers or counts it).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Generic, TypeVar

T = TypeVar("T")
#: stale stamps in a row that mean time restarted (and stamps ahead that mean it leapt)
CONFIRM = 3
NS_PER_S = 1_000_000_000


def stamp_problem(stamp: Any) -> str | None:
    """Why a ``builtin_interfaces/Time`` is no valid stamp, None when it is one: ``nanosec`` must be
    below 1e9 (the message takes up to 4.29e9, which read as sec + nanosec moves a stamp 4 s ahead)."""
    nanosec = int(stamp.nanosec)
    if not 0 <= nanosec < NS_PER_S:
        return f"a stamp with nanosec {nanosec} (must be below {NS_PER_S})"
    return None


class Verdict(StrEnum):
    CURRENT = "current"  # not far from the newest stamp
    STALE = "stale"  # far behind, not (yet) confirmed: held
    RESTART = "restart"  # confirmed: time restarted, and this stamp is the newest now
    AHEAD = "ahead"  # far ahead, not (yet) confirmed: held (hold_ahead only)
    LEAP = "leap"  # confirmed: time leapt ahead, the held stamps and this one are current now


@dataclass(frozen=True)
class Outcome(Generic[T]):
    verdict: Verdict
    released: tuple[T, ...] = ()  # RESTART, LEAP: the held items and this one, oldest first, to use now
    dropped: tuple[T, ...] = ()  # items held as stale that turned out to be stale indeed
    refused: tuple[T, ...] = ()  # items held as ahead that turned out to be alone (bogus stamps)


class TimeJumpDetector(Generic[T]):
    def __init__(self, threshold_s: Callable[[], float], confirm: int = CONFIRM, hold_ahead: bool = False) -> None:
        """``threshold_s`` is read at every stamp, so a parameter change applies at once."""
        self._threshold_s = threshold_s
        self._confirm = confirm
        self._hold_ahead = hold_ahead
        self._newest_ns: dict[Hashable, int] = {}  # per stream
        self._stale_in_a_row = 0
        self._held: list[T] = []
        self._ahead: dict[Hashable, list[tuple[int, T | None]]] = {}  # per stream, in arrival order

    @property
    def pending(self) -> bool:
        """Stale stamps came last, or a stream's stamps far ahead are held: whether time restarted
        or leapt is not decided yet."""
        return self._stale_in_a_row > 0 or bool(self._ahead)

    def ahead(self, stamp_ns: int, stream: Hashable = "") -> bool:
        """Whether ``observe`` would hold this stamp of ``stream`` as far ahead (``hold_ahead``)."""
        newest = self._newest_ns.get(stream)
        return self._hold_ahead and newest is not None and stamp_ns - newest > self._threshold_s() * 1e9

    def observe(self, stamp_ns: int, item: T | None = None, stream: Hashable = "") -> Outcome[T]:
        """Judge one stamp of ``stream`` against that stream's newest."""
        newest = self._newest_ns.get(stream)
        threshold_ns = self._threshold_s() * 1e9
        if newest is not None and self.ahead(stamp_ns, stream):
            return self._ahead_of(newest, stamp_ns, item, stream, threshold_ns)
        if newest is None or newest - stamp_ns <= threshold_ns:
            dropped, self._held, self._stale_in_a_row = tuple(self._held), [], 0
            self._newest_ns[stream] = stamp_ns if newest is None else max(newest, stamp_ns)
            return Outcome(Verdict.CURRENT, dropped=dropped, refused=self._refuse_ahead(stream))
        self._stale_in_a_row += 1
        if item is not None:
            self._held.append(item)
        if self._stale_in_a_row < self._confirm:
            return Outcome(Verdict.STALE)
        released, self._held, self._stale_in_a_row = tuple(self._held), [], 0
        refused = tuple(held for s in list(self._ahead) for held in self._refuse_ahead(s))
        self._newest_ns = {stream: stamp_ns}  # every stream starts over in the new time
        return Outcome(Verdict.RESTART, released=released, refused=refused)

    def _ahead_of(self, newest: int, stamp_ns: int, item: T | None, stream: Hashable, threshold_ns: float) -> Outcome[T]:
        held = self._ahead.setdefault(stream, [])
        refused: tuple[T, ...] = ()
        if held and abs(stamp_ns - held[-1][0]) > threshold_ns:  # not the same leap: the earlier ones were alone
            refused = self._refuse_ahead(stream)
            held = self._ahead.setdefault(stream, [])
        held.append((stamp_ns, item))
        if len(held) < self._confirm:
            return Outcome(Verdict.AHEAD, refused=refused)
        del self._ahead[stream]
        self._newest_ns[stream] = max(newest, *(stamp for stamp, _ in held))
        return Outcome(Verdict.LEAP, released=tuple(i for _, i in held if i is not None), refused=refused)

    def _refuse_ahead(self, stream: Hashable) -> tuple[T, ...]:
        return tuple(item for _, item in self._ahead.pop(stream, []) if item is not None)
