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

So a signal only records a stop request (:class:`dmc_mapping.stop_signals.StopSignals`, taken by
the console scripts and ``dmc-mapping run`` before their imports): a start-up in progress finishes the
node it is constructing and constructs no more; a spinning executor returns from its wait. The nodes
are then destroyed while the context is still valid, so the frames they hold are decided and
announced, and rclpy is shut down. Later signals change nothing.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from dmc_mapping.stop_signals import StopSignals, stop_signals

if TYPE_CHECKING:
    from rclpy.node import Node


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
    stop = stop_signals()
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
