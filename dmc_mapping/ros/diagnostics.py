"""DiagnosticArray as the package's result carrier, and the per-node statistics on /diagnostics.

Per-frame results (scene class, memorability, decisions, matches) travel as one
``DiagnosticStatus`` of key/value strings, so any ROS tool can read them without custom messages.

A node's status says what is going on in one vocabulary (docs/design.md, "/diagnostics"): OK
"working"; OK with a note when the node works as configured but not in full (``CONTEXT_OFF``, a
component switched off); a state it was asked for (``PAUSED``, and the lifecycle's ``INACTIVE`` and
``UNCONFIGURED``, which stand alone: the node does not work by request); WARN degraded or losing
frames; ERROR failing; STALE no input. ``waiting_for_map`` and ``map_too_small`` are the
localizer's.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from std_msgs.msg import Header

from dmc_mapping.ros.qos import DIAGNOSTICS_QOS

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE
#: severity order of the levels (STALE's byte value, 3, is not a severity)
_SEVERITY = {OK: 0, STALE: 1, WARN: 2, ERROR: 3}


@dataclass(frozen=True)
class Health:
    """One finding about a node's state for /diagnostics: its level and a short human line. An OK
    finding is a note (the message says it instead of "working"); an ``alone`` one is a state the node
    is in by request, and while it holds it is the whole status (no rule's finding is added)."""

    level: bytes
    message: str
    alone: bool = False


#: the states every node names alike (levels: a requested state is OK, being unable to work is not)
PAUSED = Health(OK, "paused (~/pause): frames are counted, not decided")
INACTIVE = Health(OK, "inactive (lifecycle): waiting for activate; frames are not processed", alone=True)
UNCONFIGURED = Health(OK, "unconfigured (lifecycle): waiting for configure", alone=True)
CONTEXT_OFF = Health(OK, "context off: no scene classes configured")
#: the scene classifier's state on ``scene_classifier/classes`` when it has no classes by design
CONTEXT_OFF_STATE = "context off"


def waiting_for_map(source: str, why: str = "", level: bytes = WARN) -> Health:
    """A node that needs a map and has none yet (missing, empty, unreadable): it retries."""
    return Health(level, f"waiting for a map: {source}" + (f" ({why})" if why else ""))


def map_too_small(keyframes: int, needed: int, what: str, level: bytes = WARN) -> Health:
    """A map with fewer keyframes than the search needs (``what``: "a window of 100 keyframes")."""
    return Health(level, f"map too small for {what}: {keyframes} keyframes, {needed} needed")


@dataclass(frozen=True)
class Period:
    """What a health rule sees: the cumulative counters and gauges, and what each counter grew by
    in the period just ended."""

    values: Mapping[str, object]
    deltas: Mapping[str, int]
    seconds: float
    since_input_s: float | None  # seconds since the last camera frame, None before the first


#: a node's own rule: None when it has nothing to say
HealthRule = Callable[[Period], Health | None]


def transport_health(period: Period) -> Health | None:
    """The rules every per-frame node shares: inputs stopped, frames lost, bad images, errors (WARN and
    worse), and the latest-only queue's drops: a note, since a network slower than the camera is
    expected to work on the newest frame only."""
    deltas = period.deltas
    if deltas.get("errors", 0):
        return Health(ERROR, f"{deltas['errors']} frames failed with an error")
    if period.since_input_s is None:
        return Health(STALE, "no camera frame received yet")
    if period.since_input_s > max(2.0 * period.seconds, 3.0):
        return Health(STALE, f"no camera frame for {period.since_input_s:.0f} s")
    findings = []
    if deltas.get("lost_in_transport", 0):
        findings.append(Health(WARN, f"{deltas['lost_in_transport']} camera frames lost before this node"))
    if deltas.get("skipped_bad_image", 0):
        findings.append(Health(WARN, f"{deltas['skipped_bad_image']} bad images skipped"))
    frames, dropped = deltas.get("frames_in", 0), deltas.get("dropped_by_queue", 0)
    if frames and dropped:
        findings.append(Health(OK, f"processing {max(frames - dropped, 0)} of {frames} frames (latest-only queue: "
                                   "the newest frame while the network is busy)"))  # fmt: skip
    return combined(findings) if findings else None


def combined(findings: list[Health]) -> Health:
    """One status from a period's findings: a state that stands alone if there is one, else the most
    severe level with every message, the most severe first; OK "working" when there are none."""
    alone = [finding for finding in findings if finding.alone]
    if alone:
        return alone[0]
    if not findings:
        return Health(OK, "working")
    worst = max(_SEVERITY[f.level] for f in findings)
    return Health(
        next(f.level for f in findings if _SEVERITY[f.level] == worst),
        "; ".join(dict.fromkeys(f.message for f in sorted(findings, key=lambda f: -_SEVERITY[f.level]))),
    )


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

    def __init__(self, node: Node, period_s: float = 1.0, rules: tuple[HealthRule, ...] = (transport_health,)) -> None:
        """``rules`` judge each period; the most severe finding is the status's level and its message
        leads (OK "working" when none has anything to say); ``set_state`` adds the node's own states."""
        self._node = node
        self._rules = list(rules)
        self._states: dict[str, Health] = {}
        self._lock = threading.Lock()
        self._counters: Counter[str] = Counter()
        self._counters_at_period_start: Counter[str] = Counter()
        self._last_input_s: float | None = None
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
            if key == "frames_in":
                self._last_input_s = time.monotonic()

    def set(self, key: str, value: object) -> None:
        with self._lock:
            self._gauges[key] = value

    def record_latency(self, seconds: float) -> None:
        with self._lock:
            self._latencies.append(float(seconds))

    def get(self, key: str) -> int:
        with self._lock:
            return self._counters[key]

    def set_state(self, key: str, state: Health | None) -> None:
        """A state of the node under ``key`` ("lifecycle", "context", ...) until replaced or cleared (None)."""
        with self._lock:
            if state is None:
                self._states.pop(key, None)
            else:
                self._states[key] = state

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

    def health(self) -> Health:
        """The state of the period so far, by the node's rules (the most severe finding wins)."""
        now = time.monotonic()
        values = self.snapshot()
        with self._lock:
            deltas = {key: count - self._counters_at_period_start[key] for key, count in self._counters.items()}
            seconds = max(now - self._period_start, 1e-9)
            since_input = None if self._last_input_s is None else now - self._last_input_s
            states = list(self._states.values())
        period = Period(values, deltas, seconds, since_input)
        findings = [finding for rule in self._rules if (finding := rule(period)) is not None] + states
        return combined(findings)

    def publish(self) -> None:
        health = self.health()
        values = self.snapshot()
        with self._lock:
            self._latencies.clear()
            self._period_start = time.monotonic()
            self._processed_at_period_start = self._counters["processed"]
            self._counters_at_period_start = Counter(self._counters)
        header = Header(stamp=self._node.get_clock().now().to_msg())
        name = self._node.get_fully_qualified_name()
        self._publisher.publish(result_array(header, name, health.message, values, health.level))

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
