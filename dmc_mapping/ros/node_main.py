"""The ros2/demos ``main()`` idiom, once for every console script and ``dmc-mapping run``.

init → construct → spin; Ctrl-C (SIGINT) and SIGTERM end it cleanly with status 0 at any moment;
a start-up the node refuses (invalid parameter, unusable map) is one line on stderr and exit
status 1, not a traceback; the nodes are always destroyed and rclpy shut down.

Why the signals are handled here and not by rclpy or Python's defaults:

* rclpy's handlers shut the context down from their own thread the moment a signal comes, wherever
  the main thread is. Spinning, the executor then fails to build its next wait set (``RCLError:
  failed to initialize wait set: the given context is not valid``, exit 1); starting, the node under
  construction fails to create its next publisher. So rclpy installs none (``SignalHandlerOptions.NO``).
* Python's ``KeyboardInterrupt`` is raised wherever the main thread is too: inside torch's import it
  unwinds through pybind11 and aborts the process ("terminate called after throwing an instance of
  'pybind11::error_already_set'"); inside the ``exec`` of a dataclass being defined it marks the
  interrupt unhandled, and Python ends itself with SIGINT at exit although the interrupt was caught.

So a signal only records a stop request (:class:`StopSignals`): a start-up in progress finishes the
node it is constructing and constructs no more; a spinning executor returns from its wait. The nodes
are then destroyed while the context is still valid, so the frames they hold are decided and
announced, and rclpy is shut down. Later signals change nothing.
"""

from __future__ import annotations

import signal
import socket
import sys
import threading
from collections.abc import Callable, Sequence
from types import FrameType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rclpy.node import Node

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


def run_node(
    factory: Callable[[], Node],
    name: str,
    args: Sequence[str] | None = None,
    refused: tuple[type[BaseException], ...] = (),
) -> int:
    """One node's ``main()``: its exit status."""
    return run_nodes([factory], name, args, refused)


def run_nodes(
    factories: Sequence[Callable[[], Node]],
    name: str,
    args: Sequence[str] | None = None,
    refused: tuple[type[BaseException], ...] = (),
) -> int:
    """Construct the nodes in order, spin them on one single-threaded executor until a stop signal
    or an external shutdown, destroy them (last first) and shut rclpy down: the exit status."""
    stop = StopSignals()
    try:
        return _run(factories, name, args, refused, stop)
    finally:
        stop.restore()


def _run(
    factories: Sequence[Callable[[], Node]],
    name: str,
    args: Sequence[str] | None,
    refused: tuple[type[BaseException], ...],
    stop: StopSignals,
) -> int:
    # rclpy is imported once the signals are ours: a signal during its import is a clean stop too
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except rclpy_implementation.RCLError as error:  # a params file or -p rule rcl cannot parse
        print(f"{name}: cannot start: {error}", file=sys.stderr, flush=True)
        return 1
    nodes: list[Node] = []
    executor: SingleThreadedExecutor | None = None
    try:
        executor = SingleThreadedExecutor()
        for factory in factories:
            if stop.requested:  # a signal during start-up: no further node starts
                break
            nodes.append(factory())
            executor.add_node(nodes[-1])
        stopped = Future()
        if not stop.spinning(lambda: stopped.set_result(True)):
            executor.spin_until_future_complete(stopped)
    except ExternalShutdownException:
        pass
    except (ValueError, ParameterException, *refused) as error:
        print(f"{name}: cannot start: {error}", file=sys.stderr, flush=True)
        return 1
    finally:
        if executor is not None:
            executor.shutdown()
        for node in reversed(nodes):
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
