"""DiagnosticArray as the package's result carrier, and the per-node statistics on /diagnostics.

Per-frame results (scene class, memorability, decisions, matches) travel as one
``DiagnosticStatus`` of key/value strings, so any ROS tool can read them without custom messages.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from std_msgs.msg import Header

from dmc_mapping.ros.qos import DIAGNOSTICS_QOS

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR


def format_value(value: object) -> str:
    """Floats keep full precision (repr) so a consumer reads back exactly what was computed."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float | np.floating):
        return repr(float(value))
    return str(value)


def result_array(
    header: Header, name: str, message: str, values: Mapping[str, object], level: bytes = OK
) -> DiagnosticArray:
    status = DiagnosticStatus(
        level=level,
        name=name,
        message=message,
        hardware_id="",
        values=[KeyValue(key=str(k), value=format_value(v)) for k, v in values.items()],
    )
    return DiagnosticArray(header=header, status=[status])


def result_values(array: DiagnosticArray) -> tuple[str, dict[str, str]]:
    """(message, key -> value) of the array's first status."""
    if not array.status:
        raise ValueError("DiagnosticArray has no status")
    status = array.status[0]
    return status.message, {kv.key: kv.value for kv in status.values}


def parse_float(values: Mapping[str, str], key: str) -> float | None:
    """A finite float from a result's values, or None when absent or malformed."""
    try:
        number = float(values[key])
    except (KeyError, ValueError):
        return None
    return number if math.isfinite(number) else None


class NodeStatistics:
    """Counters, gauges and latency of one node, published on /diagnostics once a period.

    Thread-safe: worker threads count while the executor publishes.
    """

    def __init__(self, node: Node, period_s: float = 1.0) -> None:
        self._node = node
        self._lock = threading.Lock()
        self._counters: Counter[str] = Counter()
        self._gauges: dict[str, object] = {}
        self._latencies: list[float] = []
        self._last_warned: dict[str, float] = {}
        self._period_start = time.monotonic()
        self._processed_at_period_start = 0
        self._publisher = node.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish)

    def count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._counters[key] += n

    def set(self, key: str, value: object) -> None:
        with self._lock:
            self._gauges[key] = value

    def record_latency(self, seconds: float) -> None:
        with self._lock:
            self._latencies.append(float(seconds))

    def get(self, key: str) -> int:
        with self._lock:
            return self._counters[key]

    def snapshot(self) -> dict[str, object]:
        """Counters, gauges and the latency/rate of the current period, without resetting anything."""
        with self._lock:
            values: dict[str, object] = dict(self._counters)
            values.update(self._gauges)
            elapsed = max(time.monotonic() - self._period_start, 1e-9)
            values["rate_hz"] = (self._counters["processed"] - self._processed_at_period_start) / elapsed
            if self._latencies:
                values["latency_ms_p50"] = 1000.0 * float(np.median(self._latencies))
                values["latency_ms_max"] = 1000.0 * max(self._latencies)
            return values

    def publish(self) -> None:
        values = self.snapshot()
        with self._lock:
            self._latencies.clear()
            self._period_start = time.monotonic()
            self._processed_at_period_start = self._counters["processed"]
        level = WARN if values.get("errors") else OK
        header = Header(stamp=self._node.get_clock().now().to_msg())
        name = self._node.get_fully_qualified_name()
        self._publisher.publish(result_array(header, name, "running", values, level))

    def warn_throttled(self, key: str, text: str, period_s: float = 5.0) -> None:
        """Log a warning at most once per period per key: bad input must not flood the log."""
        now = time.monotonic()
        with self._lock:
            if now - self._last_warned.get(key, -math.inf) < period_s:
                return
            self._last_warned[key] = now
        self._node.get_logger().warning(text)

    @property
    def logger(self):
        return self._node.get_logger()
