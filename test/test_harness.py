"""ros.harness over real DDS: two harnesses in one process talk, phases change while paused,
services answer with or without a spin thread, closing leaves rclpy's global context alone."""

from __future__ import annotations

import uuid

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger

from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.qos import DIAGNOSTICS_QOS, RESULT_QOS

pytestmark = pytest.mark.ros

WAIT_S = 20.0


@pytest.fixture
def topic() -> str:
    """A topic no other test process on this host publishes."""
    return f"/harness_test_{uuid.uuid4().hex[:8]}"


def _result(stamp_ns: int, message: str, **values: str) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    if message:
        msg.status = [DiagnosticStatus(message=message, values=[KeyValue(key=k, value=v) for k, v in values.items()])]
    return msg


class _Answering(Node):
    """A hosted node with a Trigger service, constructed as the harness constructs nodes."""

    def __init__(self, **kwargs) -> None:
        super().__init__("harness_answering", **kwargs)
        self.declare_parameter("reply", "")
        self.create_service(Trigger, "~/ask", self._ask)

    def _ask(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = True, str(self.get_parameter("reply").value)
        return response


def test_results_recorded_by_stamp_across_two_harnesses(topic: str) -> None:
    with RosHarness("harness_sender") as sender, RosHarness("harness_receiver") as receiver:
        assert sender.context is not receiver.context
        recorder = receiver.record_results(topic)
        publisher = sender.node.create_publisher(DiagnosticArray, topic, RESULT_QOS)
        assert sender.spin_until(lambda: publisher.get_subscription_count() > 0, WAIT_S)
        publisher.publish(_result(7, ""))  # no status: malformed, counted
        for stamp in (1_000_000_001, 2_000_000_002):
            publisher.publish(_result(stamp, "accepted", reason="distance"))
        assert recorder.wait_for(2, WAIT_S)
        answers, malformed = recorder.snapshot()
    assert answers == {1_000_000_001: ("accepted", {"reason": "distance"}),
                       2_000_000_002: ("accepted", {"reason": "distance"})}  # fmt: skip
    assert malformed == 1


def test_nodes_added_and_removed_between_phases_while_messages_keep_flowing(topic: str) -> None:
    with RosHarness("harness_phases") as harness:
        messages = harness.record_messages(String, topic, 10)
        publisher = harness.node.create_publisher(String, topic, 10)
        first = harness.add_node(_Answering, {"reply": "one"})
        assert harness.nodes == (first,)
        harness.remove_nodes([first])
        assert harness.nodes == () and harness.is_spinning
        second = harness.add_node(_Answering, {"reply": "two"})
        assert harness.trigger("/harness_answering/ask", WAIT_S) == (True, "two")
        with harness.paused():  # nothing spins: entities may go
            assert not harness.is_spinning
            harness.node.destroy_publisher(publisher)
            publisher = harness.node.create_publisher(String, topic, 10)
        assert harness.spin_until(lambda: publisher.get_subscription_count() > 0, WAIT_S)
        publisher.publish(String(data="after the pause"))
        assert messages.wait_for(1, WAIT_S)
        assert [m.data for m in messages.snapshot()] == ["after the pause"]
        assert harness.nodes == (second,)


def test_trigger_without_a_spin_thread_and_for_an_absent_service() -> None:
    with RosHarness("harness_driven", spin_in_thread=False) as harness:
        harness.add_node(_Answering, {"reply": "driven"})
        assert harness.trigger("/harness_answering/ask", WAIT_S) == (True, "driven")
        ok, why = harness.trigger("/no_such_node/ask", 0.5)
    assert not ok and "not available" in why


def test_call_any_service_type_and_none_when_it_is_absent() -> None:
    with RosHarness("harness_caller") as harness:
        harness.add_node(_Answering, {"reply": "typed"})
        response = harness.call(Trigger, "/harness_answering/ask", Trigger.Request(), WAIT_S)
        assert response is not None and (response.success, response.message) == (True, "typed")
        assert harness.call(Trigger, "/no_such_node/ask", Trigger.Request(), 0.5) is None


def test_diagnostics_watcher_keeps_the_latest_values_per_status_name() -> None:
    name = f"/harness_watched_{uuid.uuid4().hex[:8]}"
    with RosHarness("harness_watcher") as harness:
        watcher = harness.watch_diagnostics()
        publisher = harness.node.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        assert watcher.wait_for(name, 0.1) is None
        assert harness.spin_until(lambda: publisher.get_subscription_count() > 0, WAIT_S)
        for state in ("starting", "classifying"):
            status = DiagnosticStatus(name=name, values=[KeyValue(key="state", value=state)])
            publisher.publish(DiagnosticArray(status=[status]))
        assert harness.spin_until(lambda: (watcher.wait_for(name, 0.0) or {}).get("state") == "classifying", WAIT_S)


def test_close_shuts_only_its_own_context_down_and_twice_is_harmless() -> None:
    global_context_ok = rclpy.ok()
    harness = RosHarness("harness_closing", ros_args=["-p", "use_sim_time:=false"])
    harness.add_node(_Answering)
    harness.close()
    harness.close()
    assert not harness.context.ok()
    assert rclpy.ok() == global_context_ok  # rclpy's global context is not the harness's
    with pytest.raises(RuntimeError, match="paused or closed"):
        _ = harness.executor
