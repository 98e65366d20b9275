"""The managed mapper and localizer answer every lifecycle request through lifecycle_msgs: a
transition their state does not offer is refused (success false and a log line), never the end of
the process, and each node still configures, activates and answers a frame afterwards."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Log
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from std_srvs.srv import SetBool

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import Keyframe, VisualMap
from dmc_mapping.nodes.dmc_mapper_lifecycle_node import DmcMapperLifecycleNode
from dmc_mapping.nodes.localizer_lifecycle_node import LocalizerLifecycleNode
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import result_values
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_image
from dmc_mapping.ros.qos import RESULT_QOS

pytestmark = pytest.mark.ros

S = 1_000_000_000
#: bounds on a hang, never assertions about speed
WAIT_S = 30.0
RNG = np.random.default_rng(5)
IMAGES = [RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(4)]


def _map(path: Path) -> Path:
    with VisualMap.open(path, "create") as store:
        for i, image in enumerate(IMAGES):
            store.append(Keyframe(
                stamp_ns=(i + 1) * S, frame_id="camera", position=(float(i), 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                scene_class="bright", score=0.1, memorability=0.5, reason="distance", distance_since_last=1.0,
                path_position=float(i), image=image,
            ))  # fmt: skip
    return path


@dataclass
class Managed:
    """One managed node on a harness whose own node sends it frames and lifecycle requests."""

    name: str
    harness: RosHarness
    node: Node
    answers: set[int] = field(default_factory=set)  # stamps the node answered (a decision or a match)
    logs: list[str] = field(default_factory=list)
    next_stamp_ns: int = 100 * S

    def __post_init__(self) -> None:
        self.lock = threading.Lock()
        peer = self.harness.node
        answer_topic = "visual_map/decisions" if self.name == "dmc_mapper_node" else "localizer/match"
        peer.create_subscription(DiagnosticArray, answer_topic, self._on_answer, RESULT_QOS)
        # transient local as rosout offers it: lines logged before the subscription matched arrive too
        rosout = QoSProfile(depth=1000, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        peer.create_subscription(Log, "/rosout", self._on_log, rosout)
        self.camera = peer.create_publisher(Image, "camera/image_raw", RESULT_QOS)
        self.odometry = peer.create_publisher(Odometry, "odom", RESULT_QOS)

    def _on_answer(self, msg: DiagnosticArray) -> None:
        with self.lock:
            self.answers.add(stamp_to_ns(msg.header.stamp))

    def _on_log(self, msg: Log) -> None:
        if msg.name.endswith(self.name):
            with self.lock:
                self.logs.append(msg.msg)

    @staticmethod
    def wait(condition: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def change(self, transition: Transition) -> bool:
        response = self.harness.call(ChangeState, f"/{self.name}/change_state",
                                     ChangeState.Request(transition=transition), WAIT_S)  # fmt: skip
        assert response is not None, f"{self.name} did not answer change_state {transition}"
        return bool(response.success)

    def state(self) -> str:
        response = self.harness.call(GetState, f"/{self.name}/get_state", GetState.Request(), WAIT_S)
        assert response is not None, f"{self.name} did not answer get_state"
        return str(response.current_state.label)

    def logged(self, text: str) -> bool:
        with self.lock:
            return any(text in line for line in self.logs)

    def publish_odometry(self, stamp_ns: int) -> None:
        msg = Odometry()
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.header.frame_id = "odom"
        msg.pose.pose.position.x = 1.0
        msg.pose.pose.orientation.w = 1.0
        self.odometry.publish(msg)

    def answers_a_frame(self) -> bool:
        """A good frame (a map image, odometry on both sides) gets the node's answer."""
        assert self.wait(lambda: self.camera.get_subscription_count() > 0 and self.odometry.get_subscription_count() > 0)
        self.next_stamp_ns += S
        stamp = self.next_stamp_ns
        self.publish_odometry(stamp - S // 20)
        self.camera.publish(rgb_to_image(IMAGES[1], Header(stamp=ns_to_stamp(stamp), frame_id="camera")))
        self.publish_odometry(stamp + S // 20)
        return self.wait(lambda: stamp in self.answers)


@pytest.fixture(params=["dmc_mapper_node", "localizer_node"])
def managed(request, tmp_path) -> Iterator[Managed]:
    """The managed mapper or localizer, unconfigured, in a harness of its own."""
    harness = RosHarness("lifecycle_peer")
    if request.param == "dmc_mapper_node":
        parameters = {"map_path": str(tmp_path / "map.db"), "strategy": "distance", "join_timeout_s": 1.0}
        node = harness.add_node(DmcMapperLifecycleNode, parameters)
    else:
        node = harness.add_node(LocalizerLifecycleNode, {"map_path": str(_map(tmp_path / "map.db"))})
    yield Managed(request.param, harness, node)
    harness.close()


UNAVAILABLE: dict[str, Transition] = {
    "an unknown id (99)": Transition(id=99),
    "an unknown label": Transition(label="explode"),
    "activate before configure": Transition(id=Transition.TRANSITION_ACTIVATE),
    "deactivate before configure": Transition(id=Transition.TRANSITION_DEACTIVATE),
    "cleanup before configure": Transition(id=Transition.TRANSITION_CLEANUP),
    "the label activate before configure": Transition(label="activate"),
}


@pytest.mark.parametrize("case", list(UNAVAILABLE))
def test_a_transition_the_state_does_not_offer_is_refused_and_logged_not_fatal(managed: Managed, case: str) -> None:
    assert not managed.change(UNAVAILABLE[case])
    assert managed.wait(lambda: managed.logged("is not available in state 'unconfigured'"))
    assert managed.harness.is_spinning and managed.state() == "unconfigured"
    assert managed.change(Transition(id=Transition.TRANSITION_CONFIGURE))
    assert managed.change(Transition(id=Transition.TRANSITION_ACTIVATE)) and managed.state() == "active"
    assert managed.answers_a_frame()


def test_wrong_state_transitions_of_a_configured_node_are_refused(managed: Managed) -> None:
    assert managed.change(Transition(id=Transition.TRANSITION_CONFIGURE))
    assert not managed.change(Transition(id=Transition.TRANSITION_CONFIGURE))  # already configured
    assert not managed.change(Transition(id=Transition.TRANSITION_DEACTIVATE))  # inactive already
    assert managed.change(Transition(id=Transition.TRANSITION_ACTIVATE))
    assert not managed.change(Transition(id=Transition.TRANSITION_CLEANUP))  # only from inactive
    assert managed.wait(lambda: managed.logged("is not available in state 'active'"))
    assert managed.state() == "active" and managed.answers_a_frame()


def test_concurrent_transition_requests_are_each_answered_once(managed: Managed) -> None:
    """Eight clients at once (configure four times, activate four times): every request is answered,
    the state machine takes each transition once, and the node works afterwards."""
    peer = managed.harness.node
    clients = [peer.create_client(ChangeState, f"/{managed.name}/change_state") for _ in range(8)]
    assert managed.wait(lambda: all(client.service_is_ready() for client in clients))
    ids = [Transition.TRANSITION_CONFIGURE] * 4 + [Transition.TRANSITION_ACTIVATE] * 4
    futures = [client.call_async(ChangeState.Request(transition=Transition(id=i))) for client, i in zip(clients, ids)]
    assert managed.wait(lambda: all(future.done() for future in futures)), "a transition request was not answered"
    succeeded = [i for i, future in zip(ids, futures) if future.result().success]
    assert succeeded.count(Transition.TRANSITION_CONFIGURE) == 1 and succeeded.count(Transition.TRANSITION_ACTIVATE) <= 1
    if managed.state() == "inactive":
        assert managed.change(Transition(id=Transition.TRANSITION_ACTIVATE))
    assert managed.state() == "active" and managed.answers_a_frame()


def test_pause_is_refused_while_the_managed_mapper_is_inactive(tmp_path: Path) -> None:
    with RosHarness("lifecycle_peer") as harness:
        node = harness.add_node(DmcMapperLifecycleNode, {"map_path": str(tmp_path / "map.db"), "strategy": "distance"})
        mapper = Managed("dmc_mapper_node", harness, node)
        assert mapper.change(Transition(id=Transition.TRANSITION_CONFIGURE))

        def pause(data: bool) -> SetBool.Response:
            response = harness.call(SetBool, "/dmc_mapper_node/pause", SetBool.Request(data=data), WAIT_S)
            assert response is not None, "~/pause did not answer"
            return response

        refused = pause(False)
        assert not refused.success and "inactive" in refused.message
        assert mapper.wait(lambda: mapper.logged("~/pause false refused: the node is inactive"))
        assert mapper.answers_a_frame()  # answered paused, not decided
        statistics = node._stats.snapshot()  # type: ignore[attr-defined]
        assert statistics.get("processed", 0) == 0 and statistics.get("skipped_paused", 0) >= 1
        assert mapper.change(Transition(id=Transition.TRANSITION_ACTIVATE))
        assert pause(True).success and pause(False).success
        assert mapper.answers_a_frame()
        assert mapper.wait(lambda: node._stats.snapshot().get("processed", 0) >= 1)  # type: ignore[attr-defined]
