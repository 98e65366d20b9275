"""Test side of the mapper's topic contract: a route with known inputs, the player that plays it to
the mapper over real DDS from a RosHarness, and the decisions Algorithm 1 must take for it."""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from dmc_mapping.core.sampling import Decision, KeyframeSampler, Observation, SamplerParams
from dmc_mapping.core.trajectory import PoseSample, Trajectory, stamp_to_ns
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import result_array, result_values
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_compressed, rgb_to_image
from dmc_mapping.ros.qos import RESULT_QOS, latched_qos

START_NS = 1_700_000_000 * 1_000_000_000
FRAME_NS = 100_000_000  # 10 Hz camera
ODOM_STEP_NS = FRAME_NS // 2  # odometry twice per frame
PING_NS = START_NS - 1_000_000_000  # connection pings, a second before any route
CLASSES = ("corridor", "tunnel", "undefined")
#: waits are bounds on a hang, never assertions about speed
WAIT_S = 30.0
#: seconds between two pings while the mapper has not answered one
PING_S = 0.2


@dataclass(frozen=True)
class RouteFrame:
    index: int
    stamp_ns: int
    x: float  # metres along a straight route
    scene_class: str
    scene_score: float
    memorability: float
    results_first: bool  # publish the results before the image (they may arrive first)

    def image(self, height: int = 24, width: int = 32) -> np.ndarray:
        """Pixels unique to the frame, so a stored keyframe can be traced back to it."""
        rng = np.random.default_rng(self.index)
        return rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def make_route(n: int, seed: int = 7, start_index: int = 0, start_x: float = 0.0) -> list[RouteFrame]:
    """A route mixing confident and unconfident scenes, memorable and plain frames, short and long steps."""
    rng = random.Random(seed)
    frames, x = [], start_x
    for i in range(start_index, start_index + n):
        frames.append(
            RouteFrame(
                index=i,
                stamp_ns=START_NS + i * FRAME_NS,
                x=x,
                scene_class=rng.choice(CLASSES),
                scene_score=rng.uniform(0.3, 1.5),
                memorability=rng.uniform(0.0, 1.0),
                results_first=rng.random() < 0.5,
            )
        )
        x += rng.choice((0.4, 1.0, 2.5))
    return frames


def odometry_samples(route: list[RouteFrame]) -> list[PoseSample]:
    """Odometry at each frame and half-way to the next: the mapper interpolates between them."""
    samples = []
    for frame, following in zip(route, [*route[1:], None], strict=True):
        samples.append(PoseSample(frame.stamp_ns, (frame.x, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
        next_x = following.x if following is not None else frame.x
        samples.append(PoseSample(frame.stamp_ns + ODOM_STEP_NS, ((frame.x + next_x) / 2, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
    return samples


def expected_decisions(
    route: list[RouteFrame],
    params: SamplerParams,
    odometry: list[PoseSample] | None = None,
    changes: Mapping[int, SamplerParams] | None = None,
) -> list[Decision]:
    """What KeyframeSampler decides for the route, fed exactly as the mapper feeds it; ``changes``
    maps a frame index to the parameters that apply from that frame on."""
    trajectory = Trajectory()
    for sample in odometry if odometry is not None else odometry_samples(route):
        trajectory.add(sample)
    sampler = KeyframeSampler(params)
    decisions = []
    for frame in route:
        if changes and frame.index in changes:
            sampler.params = changes[frame.index]
        path_position = trajectory.path_position_at(frame.stamp_ns)
        assert path_position is not None, f"the route's odometry does not cover frame {frame.index}"
        decisions.append(sampler.decide(observation(frame, path_position)))
    return decisions


def observation(frame: RouteFrame, path_position: float) -> Observation:
    return Observation(
        path_position=path_position,
        memorability=frame.memorability,
        scene_class=frame.scene_class,
        scene_score=frame.scene_score,
    )


def odometry_for(route: list[RouteFrame], samples: list[PoseSample]) -> list[PoseSample]:
    """The samples of a stretch of the route: from its first frame to just before the frame after it."""
    start, end = route[0].stamp_ns, route[-1].stamp_ns + FRAME_NS
    return [s for s in samples if start <= s.stamp_ns < end]


def per_frame(route: list[RouteFrame], samples: list[PoseSample]) -> list[list[PoseSample]]:
    """Split odometry (in the given order, glitches included) into what is published with each frame:
    everything before the next frame's stamp; what is left goes with the last frame."""
    groups: list[list[PoseSample]] = [[] for _ in route]
    frame = 0
    for sample in samples:
        while frame < len(route) - 1 and sample.stamp_ns >= route[frame + 1].stamp_ns:
            frame += 1
        groups[frame].append(sample)
    return groups


def odometry_msg(sample: PoseSample, frame_id: str = "odom") -> Odometry:
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(sample.stamp_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = "base_link"
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z = sample.position
    q.x, q.y, q.z, q.w = sample.orientation
    return msg


def frame_header(stamp_ns: int) -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id="camera")


def malformed_image(stamp_ns: int) -> Image:
    """An rgb8 image whose data is far shorter than step x height."""
    return Image(header=frame_header(stamp_ns), height=24, width=32, encoding="rgb8", step=96, data=bytes(100))


def scene_msg(frame: RouteFrame) -> DiagnosticArray:
    distances = {f"distance/{c}": (frame.scene_score if c == frame.scene_class else 2.0) for c in CLASSES}
    values = {"class": frame.scene_class, "score": frame.scene_score, **distances}
    return result_array(frame_header(frame.stamp_ns), "scene_classifier_node", frame.scene_class, values)


def memorability_msg(frame: RouteFrame) -> DiagnosticArray:
    values = {"memorability": frame.memorability, "entropy": 0.5, "staticity": 1.0, "score": frame.memorability}
    return result_array(frame_header(frame.stamp_ns), "memorability_node", "", values)


@dataclass
class Received:
    decisions: list[tuple[int, dict[str, str]]] = field(default_factory=list)  # (stamp, values + "message")
    keyframes: list[Image] = field(default_factory=list)
    keyframe_info: list[dict[str, str]] = field(default_factory=list)
    diagnostics: list[dict[str, str]] = field(default_factory=list)
    paths: list[PathMsg] = field(default_factory=list)
    markers: list[MarkerArray] = field(default_factory=list)


class RoutePlayer:
    """Publishes, from a RosHarness's own node, what the camera, odometry, scene classifier and
    memorability node would; records everything the mapper publishes; and plays routes frame by
    frame in lock-step. The harness must not spin in a thread of its own (``spin_in_thread=False``):
    the player spins it while it waits, so nothing is delivered between two looks at a record."""

    def __init__(self, ros: RosHarness, mapper: str = "dmc_mapper_node", transport: str = "raw") -> None:
        self.ros = ros
        self.node = ros.node
        self.mapper = mapper
        self.compressed = transport == "compressed"
        self.received = Received()
        self.pings: list[int] = []
        if self.compressed:
            self.image_pub = self.node.create_publisher(CompressedImage, "/camera/image_raw/compressed", 50)
        else:
            self.image_pub = self.node.create_publisher(Image, "/camera/image_raw", 50)
        self.odom_pub = self.node.create_publisher(Odometry, "/odom", 100)
        self.scene_pub = self.node.create_publisher(DiagnosticArray, "/scene_classifier/scene", RESULT_QOS)
        self.mem_pub = self.node.create_publisher(DiagnosticArray, "/memorability/score", RESULT_QOS)
        self.decision_sub = self.node.create_subscription(
            DiagnosticArray, "/visual_map/decisions", self._on_decision, RESULT_QOS
        )
        self.subscribe_map_topics(self.received)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)

    def subscribe_map_topics(self, into: Received, history: int = 100) -> None:
        """The latched map topics; a second call from a later subscriber tests transient local."""
        self.node.create_subscription(Image, "/visual_map/keyframes", into.keyframes.append, latched_qos(history))
        self.node.create_subscription(
            DiagnosticArray,
            "/visual_map/keyframe_info",
            lambda msg: into.keyframe_info.append(result_values(msg)[1]),
            latched_qos(history),
        )
        self.node.create_subscription(PathMsg, "/visual_map/path", into.paths.append, latched_qos(1))
        self.node.create_subscription(MarkerArray, "/visual_map/markers", into.markers.append, latched_qos(1))

    def _on_decision(self, msg: DiagnosticArray) -> None:
        message, values = result_values(msg)
        self.received.decisions.append((stamp_to_ns(msg.header.stamp), {**values, "message": message}))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith(self.mapper):
                self.received.diagnostics.append({kv.key: kv.value for kv in status.values})

    # --- spinning ----------------------------------------------------------------------------

    def spin_until(self, condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
        if not self.ros.spin_until(condition, timeout_s):
            raise AssertionError(f"gave up after {timeout_s:.0f} s waiting for {what}")

    def spin_for(self, seconds: float) -> None:
        """Deliver whatever arrives within ``seconds`` (after the peer is gone, say)."""
        self.ros.spin_for(seconds)

    def call(self, service_type: Any, service: str, request: Any) -> Any:
        """One call of ``service``; a service that is absent or does not answer fails the test."""
        response = self.ros.call(service_type, service, request, WAIT_S)
        if response is None:
            raise AssertionError(f"gave up after {WAIT_S:.0f} s waiting for {service}")
        return response

    # --- playing -----------------------------------------------------------------------------

    def connected(self) -> bool:
        """Both ways: the mapper hears every input and the player hears its decisions (all volatile)."""
        pubs = (self.image_pub, self.odom_pub, self.scene_pub, self.mem_pub)
        return all(p.get_subscription_count() > 0 for p in pubs) and self.decision_sub.get_publisher_count() > 0

    def camera_msg(self, frame: RouteFrame) -> Image | CompressedImage:
        header = frame_header(frame.stamp_ns)
        if self.compressed:  # png: lossless, so stored pixels can still be compared exactly
            return rgb_to_compressed(frame.image(), header, fmt="png")
        return rgb_to_image(frame.image(), header)

    def malformed_msg(self, stamp_ns: int) -> Image | CompressedImage:
        if self.compressed:
            return CompressedImage(header=frame_header(stamp_ns), format="png", data=b"not a png")
        return malformed_image(stamp_ns)

    def publish_frame_inputs(
        self, frame: RouteFrame, odometry: list[PoseSample], image: Image | CompressedImage | None = None
    ) -> None:
        for sample in odometry:
            self.odom_pub.publish(odometry_msg(sample))
        image = image if image is not None else self.camera_msg(frame)
        if frame.results_first:
            self.scene_pub.publish(scene_msg(frame))
            self.mem_pub.publish(memorability_msg(frame))
            self.image_pub.publish(image)
        else:
            self.image_pub.publish(image)
            self.scene_pub.publish(scene_msg(frame))
            self.mem_pub.publish(memorability_msg(frame))

    def wait_connected(self) -> None:
        """Matched on both sides, not only in the graph: a best-effort reader in another process drops
        samples from a writer it has not matched yet. So ping until a ping image has been decided (a
        malformed image: skipped at once, leaving no state) and the mapper counts odometry (a sample
        at the route's origin before its start, which adds no path length)."""
        self.spin_until(self.connected, "the mapper to subscribe to the player's topics")

        def answered() -> bool:
            return bool(self.pings_decided()) and any(int(d.get("odom_in", 0)) for d in self.received.diagnostics)

        deadline = time.monotonic() + WAIT_S
        while not answered():
            if time.monotonic() > deadline:
                raise AssertionError("the mapper never answered a ping frame")
            stamp = PING_NS + len(self.pings)
            self.pings.append(stamp)
            self.image_pub.publish(self.malformed_msg(stamp))
            self.odom_pub.publish(odometry_msg(PoseSample(stamp, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))))
            self.ros.spin_until(answered, PING_S)

    def pings_decided(self) -> int:
        """Ping images the mapper decided (each counts once as skipped_bad_image)."""
        pings = set(self.pings)
        return sum(stamp in pings for stamp, _ in self.received.decisions)

    def play(self, route: list[RouteFrame], odometry: list[PoseSample]) -> list[dict[str, str]]:
        """Publish each frame's inputs and wait for its decision before the next (lock-step replay)."""
        decisions = []
        for frame, samples in zip(route, per_frame(route, odometry), strict=True):
            seen = len(self.received.decisions)
            self.publish_frame_inputs(frame, samples)
            decisions.append(self.wait_decision(frame.stamp_ns, seen))
        return decisions

    def wait_decision(self, stamp_ns: int, seen: int = 0) -> dict[str, str]:
        """The first decision for ``stamp_ns`` among those after the first ``seen`` ones."""
        log = self.received.decisions

        def found() -> dict[str, str] | None:
            return next((values for stamp, values in log[seen:] if stamp == stamp_ns), None)

        self.spin_until(lambda: found() is not None, f"the decision for the frame at {stamp_ns}")
        return found()


def accepted(decisions: list[Decision]) -> list[int]:
    return [i for i, d in enumerate(decisions) if d.accepted]


def assert_matches(route: list[RouteFrame], got: list[dict[str, str]], want: list[Decision]) -> None:
    """Every frame's decision from the mapper is the one KeyframeSampler takes for the same inputs."""
    for frame, values, decision in zip(route, got, want, strict=True):
        where = f"frame {frame.index} ({frame.scene_class}, s={frame.scene_score:.2f}, mem={frame.memorability:.2f})"
        assert values["accepted"] == ("true" if decision.accepted else "false"), f"{where}: {values} vs {decision}"
        assert values["reason"] == str(decision.reason), f"{where}: {values} vs {decision}"
        assert float(values["distance_since_last"]) == decision.distance_since_last or (
            math.isnan(decision.distance_since_last) and values["distance_since_last"] == "nan"
        ), f"{where}: {values} vs {decision}"
