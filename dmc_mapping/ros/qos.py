"""The fixed QoS profiles of the topic contract (docs/design.md): results, the mapper's decisions and
latched map topics, ``initialpose``, ``/diagnostics``; defined once so publishers and subscribers of
the same topic agree.

One profile is not fixed, so it is not here: a node's camera and odometry subscription takes the
reliability its publishers offer, chosen at run time by ``ros.sensor_subscription``. The replay's
and the benchmarks' publishers pick theirs per run (best effort, or reliable for ``--lockstep``).
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

#: a best-effort camera or odometry publisher (a replay with --no-reliable, a test's driver); the nodes'
#: own camera and odometry subscriptions follow their publishers (``ros.sensor_subscription``)
SENSOR_QOS: QoSProfile = qos_profile_sensor_data

#: per-frame results and decisions: reliable, deep enough that a slow consumer does not lose a burst
RESULT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=50,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: the mapper's decisions: one per frame, and a join timeout releases a burst of them at once (2 s
#: of a 30 Hz camera), so the writer keeps far more than a burst for a reader to catch up on
DECISIONS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=500,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: ``initialpose``, as RViz's 2D Pose Estimate tool publishes it (reliable, volatile, latest only)
INITIAL_POSE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: /diagnostics, as diagnostic_aggregator expects
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable + transient local: a subscriber that joins late still gets the last ``depth`` messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(1, int(depth)),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )

#: the nodes' services: a burst of requests (200 clients at once) waits in the service's queue to be
#: answered in turn; rclpy's default keeps 10 and drops the rest unanswered. 1000, as rclpy's own
#: parameter services keep
SERVICE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
