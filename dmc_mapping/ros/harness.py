"""One in-process ROS harness: a private context, one single-threaded executor, a spin thread.

The demo, the bag replayer, the benchmarks and the tests all host nodes of their own in this
process. Each does it here, the same way:

* a private ``rclpy`` context, so a harness never shares (or shuts down) rclpy's global one or
  another harness's, and several live side by side in one process as separate participants;
* a ``SingleThreadedExecutor``: the networks run in the nodes' own worker threads, so callbacks
  are short, and rclpy's MultiThreadedExecutor measured about 0.9 s of dispatch latency per frame
  in a lock-step replay against 24 ms for the single-threaded one (same nodes);
* by default a background thread spins it, so the calling thread can replay or wait; with
  ``spin_in_thread=False`` the caller drives it with :meth:`RosHarness.spin_until`;
* entities are destroyed only while the executor is stopped (:meth:`RosHarness.paused`):
  rclpy's executor can fail on a publisher or subscription destroyed while it builds its wait set,
  so phases change between two executors, never under a running one;
* recorders of topics (:class:`ResultRecorder`, :class:`MessageRecorder`,
  :class:`DiagnosticsWatcher`) that callbacks fill and other threads wait on.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from std_srvs.srv import Trigger

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.ros.diagnostics import result_values
from dmc_mapping.ros.qos import DIAGNOSTICS_QOS, RESULT_QOS

#: seconds between two looks at a condition another thread fills
POLL_S = 0.02
#: seconds a spin thread gets to return once its executor is shut down
JOIN_S = 10.0


def _wait(condition: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= deadline:
            return False
        time.sleep(POLL_S)
    return True


# ------------------------------------------------------------------------------------ recorders
@dataclass
class ResultRecorder:
    """Per-frame results seen on a DiagnosticArray topic, by header stamp: (status message, key -> value)."""

    answers: dict[int, tuple[str, dict[str, str]]] = field(default_factory=dict)
    malformed: int = 0  # messages without a status, ignored
    lock: threading.Lock = field(default_factory=threading.Lock)

    def callback(self, msg: DiagnosticArray) -> None:
        try:
            entry = result_values(msg)
        except ValueError:
            with self.lock:
                self.malformed += 1
            return
        with self.lock:
            self.answers[stamp_to_ns(msg.header.stamp)] = entry

    def wait_for(self, count: int, timeout_s: float) -> bool:
        """Until ``count`` stamps have an answer; False after ``timeout_s``."""

        def enough() -> bool:
            with self.lock:
                return len(self.answers) >= count

        return _wait(enough, timeout_s)

    def snapshot(self) -> tuple[dict[int, tuple[str, dict[str, str]]], int]:
        """A copy of the answers and the malformed count, consistent with each other."""
        with self.lock:
            return dict(self.answers), self.malformed


@dataclass
class MessageRecorder:
    """Every message of a topic, in arrival order."""

    messages: list[Any] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def callback(self, msg: Any) -> None:
        with self.lock:
            self.messages.append(msg)

    def __len__(self) -> int:
        with self.lock:
            return len(self.messages)

    def wait_for(self, count: int, timeout_s: float) -> bool:
        """Until ``count`` messages have arrived; False after ``timeout_s``."""
        return _wait(lambda: len(self) >= count, timeout_s)

    def snapshot(self) -> list[Any]:
        with self.lock:
            return list(self.messages)


@dataclass
class DiagnosticsWatcher:
    """The latest ``/diagnostics`` values of each node, by status name (the node's full name)."""

    latest: dict[str, dict[str, str]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def callback(self, msg: DiagnosticArray) -> None:
        with self.lock:
            for status in msg.status:
                self.latest[status.name] = {kv.key: kv.value for kv in status.values}

    def wait_for(self, name: str, timeout_s: float) -> dict[str, str] | None:
        """The values of status ``name`` once it has reported; None after ``timeout_s``."""

        def reported() -> bool:
            with self.lock:
                return name in self.latest

        if not _wait(reported, timeout_s):
            return None
        with self.lock:
            return dict(self.latest[name])


# -------------------------------------------------------------------------------------- harness
class RosHarness:
    """A private context whose nodes one single-threaded executor spins (see the module docstring).

    ``node`` is the harness's own node (publishers, subscriptions and service clients of the
    caller's side); :meth:`add_node` hosts more nodes beside it. ``ros_args`` go to ``rclpy.init``
    (``--params-file``, ``-p``, ``-r`` apply to every node of the context by its name);
    ``node_options`` are keyword arguments of the own node (e.g. ``enable_rosout=False``).
    """

    def __init__(self, name: str = "harness", ros_args: Sequence[str] = (), *, spin_in_thread: bool = True,
                 node_options: Mapping[str, Any] | None = None) -> None:  # fmt: skip
        self.context = Context()
        rclpy.init(args=["--ros-args", *ros_args] if ros_args else [], context=self.context)
        self.node = Node(name, context=self.context, **dict(node_options or {}))
        self.spin_in_thread = spin_in_thread
        self._nodes: list[Node] = []
        self._clients: dict[str, Any] = {}
        self._executor: SingleThreadedExecutor | None = None
        self._thread: threading.Thread | None = None
        self._closed = False
        self._start_executor()

    # --------------------------------------------------------------------------- executor
    def _start_executor(self) -> None:
        self._executor = SingleThreadedExecutor(context=self.context)
        for node in (self.node, *self._nodes):
            self._executor.add_node(node)
        if self.spin_in_thread:
            self._thread = threading.Thread(
                target=self._spin, args=(self._executor,), name=f"{self.node.get_name()}_spin", daemon=True
            )
            self._thread.start()

    def _stop_executor(self) -> None:
        if self._executor is not None:
            self._executor.shutdown()
            self._executor = None
        if self._thread is not None:
            self._thread.join(timeout=JOIN_S)
            self._thread = None

    @staticmethod
    def _spin(executor: SingleThreadedExecutor) -> None:
        with suppress(ExternalShutdownException):
            executor.spin()

    @property
    def executor(self) -> SingleThreadedExecutor:
        """The running executor (a new one after every :meth:`paused`)."""
        if self._executor is None:
            raise RuntimeError("the harness is paused or closed")
        return self._executor

    @property
    def is_spinning(self) -> bool:
        """Whether the spin thread runs (False while paused, once closed, or if a callback killed it)."""
        return self._thread is not None and self._thread.is_alive()

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Stop spinning for the body (destroy entities there), then spin again."""
        self._stop_executor()
        try:
            yield
        finally:
            if not self._closed:
                self._start_executor()

    def spin_until(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Until ``condition()`` holds; False after ``timeout_s``. Spins the executor here unless a
        thread already does."""
        if self.spin_in_thread:
            return _wait(condition, timeout_s)
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() >= deadline:
                return False
            self.executor.spin_once(timeout_sec=POLL_S)
        return True

    # ------------------------------------------------------------------------------ nodes
    def add_node(self, factory: Callable[..., Node], parameters: Mapping[str, object] | None = None,
                 **node_kwargs: Any) -> Node:  # fmt: skip
        """Construct ``factory(context=..., parameter_overrides=..., **node_kwargs)`` in this context
        and spin it; ``parameters`` become the node's parameter overrides."""
        overrides = [Parameter(key, value=value) for key, value in (parameters or {}).items()]
        node = factory(context=self.context, parameter_overrides=overrides, **node_kwargs)
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    @property
    def nodes(self) -> tuple[Node, ...]:
        """The hosted nodes not yet removed, the harness's own node aside."""
        return tuple(self._nodes)

    def remove_nodes(self, nodes: Sequence[Node]) -> None:
        """Destroy hosted nodes (in the order given), the executor stopped meanwhile."""
        with self.paused():
            for node in nodes:
                self._nodes.remove(node)
                node.destroy_node()

    # -------------------------------------------------------------------------- recorders
    def record_results(self, topic: str, qos: QoSProfile = RESULT_QOS) -> ResultRecorder:
        """Record the per-frame results (DiagnosticArray) of ``topic`` by stamp."""
        recorder = ResultRecorder()
        self.node.create_subscription(DiagnosticArray, topic, recorder.callback, qos)
        return recorder

    def record_messages(self, msg_type: Any, topic: str, qos: QoSProfile | int = RESULT_QOS,
                        raw: bool = False) -> MessageRecorder:  # fmt: skip
        """Record every message of ``topic`` (its serialized bytes with ``raw``)."""
        recorder = MessageRecorder()
        self.node.create_subscription(msg_type, topic, recorder.callback, qos, raw=raw)
        return recorder

    def watch_diagnostics(self) -> DiagnosticsWatcher:
        """The latest ``/diagnostics`` values of every node that reports."""
        watcher = DiagnosticsWatcher()
        self.node.create_subscription(DiagnosticArray, "/diagnostics", watcher.callback, DIAGNOSTICS_QOS)
        return watcher

    # --------------------------------------------------------------------------- services
    def call(self, service_type: Any, service: str, request: Any, timeout_s: float = 60.0) -> Any | None:
        """One call of ``service`` (clients are kept per service); None when it is absent or does not
        answer within ``timeout_s`` (waiting for the service included)."""
        client = self._clients.get(service)
        if client is None:
            client = self._clients[service] = self.node.create_client(service_type, service)
        deadline = time.monotonic() + timeout_s
        if not self.spin_until(client.service_is_ready, timeout_s):
            return None
        future = client.call_async(request)
        if not self.spin_until(future.done, max(0.0, deadline - time.monotonic())):
            return None
        return future.result()

    def trigger(self, service: str, timeout_s: float = 60.0) -> tuple[bool, str]:
        """Call a std_srvs/Trigger service; (False, why) when it is absent or does not answer."""
        response = self.call(Trigger, service, Trigger.Request(), timeout_s)
        if response is None:
            return False, f"service {service} is not available or did not answer within {timeout_s:.0f} s"
        return bool(response.success), str(response.message)

    def spin_for(self, seconds: float) -> None:
        """Let messages in flight arrive (e.g. after a peer stopped): spin, or wait while a thread spins."""
        self.spin_until(lambda: False, seconds)

    # ---------------------------------------------------------------------------- closing
    def close(self) -> None:
        """Stop the executor, destroy every node (hosted ones last-in first), shut the context down."""
        if self._closed:
            return
        self._closed = True
        self._stop_executor()
        for node in reversed(self._nodes):
            node.destroy_node()
        self._nodes.clear()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> RosHarness:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
