"""SIGINT and SIGTERM as one stop request: the one place a process of ours takes them.

Standard library only, and outside the layers, so that the ``dmc-mapping`` command table and the
console scripts can take the signals before they import anything heavy: a Ctrl-C during the half
second of imports (rclpy, numpy, OpenCV, torch) before a node's ``main()`` runs is then a clean stop
too, where Python's ``KeyboardInterrupt`` would print a traceback, or abort the process inside
torch's import. ``ros.node_main`` explains why rclpy's and Python's own handlers are not used.
"""

from __future__ import annotations

import signal
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

#: the signals that stop a node: Ctrl-C, and what ``ros2 launch``, systemd and docker send
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """SIGINT and SIGTERM as one stop request, from construction until :meth:`restore`.

    The Python handlers do nothing but keep the signals from interrupting (or ending) the process;
    the work is done by a thread that reads Python's signal wakeup fd, which gets each signal's
    number the moment it comes, whatever the main thread does (its executor waits in C, where no
    Python handler runs until something wakes it). That thread calls the ``wake`` given to
    :meth:`spinning` once, which ends the executor's spin.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._requested = False
        self._wake: Callable[[], None] | None = None
        self._previous: dict[int, object] = {}
        self._reader, self._writer = socket.socketpair()
        self._writer.setblocking(False)
        self._previous_wakeup_fd = -1
        self._installed = threading.current_thread() is threading.main_thread()
        if self._installed:  # signal handlers can only be set from the main thread
            for signum in STOP_SIGNALS:
                self._previous[signum] = signal.signal(signum, _record_only)
            self._previous_wakeup_fd = signal.set_wakeup_fd(self._writer.fileno(), warn_on_full_buffer=False)
        self._watcher = threading.Thread(target=self._watch, name="stop_signals", daemon=True)
        self._watcher.start()

    @property
    def requested(self) -> bool:
        """A stop signal came."""
        with self._lock:
            return self._requested

    def spinning(self, wake: Callable[[], None]) -> bool:
        """A signal from now on calls ``wake``; True if one came already (then do not spin)."""
        with self._lock:
            self._wake = wake
            return self._requested

    def _watch(self) -> None:
        while data := self._reader.recv(64):
            if not any(signum in STOP_SIGNALS for signum in data):
                continue
            with self._lock:
                wake = None if self._requested else self._wake
                self._requested = True
            if wake is not None:
                wake()

    def restore(self) -> None:
        """Put back the handlers found at construction and end the watcher."""
        if self._installed:
            signal.set_wakeup_fd(self._previous_wakeup_fd)
            for signum, handler in self._previous.items():
                signal.signal(signum, handler)  # type: ignore[arg-type]
        self._writer.close()  # the watcher reads the end of the stream and returns
        self._watcher.join()
        self._reader.close()


def _record_only(_signum: int, _frame: FrameType | None) -> None:
    """A stop signal's Python handler: the wakeup fd has its number already (see StopSignals)."""


_taken: StopSignals | None = None


def take_stop_signals() -> None:
    """Take the stop signals now, before a node's heavy imports; the next :func:`stop_signals` hands
    over this instance (a signal that came meanwhile is then a stop requested)."""
    global _taken
    if _taken is None:
        _taken = StopSignals()


@contextmanager
def stop_signals_taken() -> Iterator[None]:
    """:func:`take_stop_signals` for a block that may end before a node runs (a refused argument):
    the signals are given back then, unless :func:`stop_signals` has handed them over."""
    take_stop_signals()
    try:
        yield
    finally:
        global _taken
        taken, _taken = _taken, None
        if taken is not None:
            taken.restore()


def stop_signals() -> StopSignals:
    """The instance :func:`take_stop_signals` took, else a new one; the caller restores it."""
    global _taken
    taken, _taken = _taken, None
    return taken or StopSignals()
