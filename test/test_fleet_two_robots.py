"""Two robots, one map frame: robot 1 maps the first two thirds of the sample route into a PostgreSQL
map; robot 2 maps the last two thirds of another traversal of it with odometry from another origin
(a known rigid transform), its localizer on the server map itself (following it: robot 2's own
keyframes join its index as they commit), with the localizer's defaults. Its mapper holds its
keyframes until the map <- odom fitted to the localizer's confident matches is good enough, then
writes them in the map's frame: keyframes of the same place from both robots end up within 2 m of
each other, and the fitted heading within three of its standard deviations of the true one. Real
nodes, real DDS, a real server; the figures are printed (pytest -s)."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image

from dmc_mapping.core.rigid_transform import RigidTransform
from dmc_mapping.core.trajectory import PoseSample, odometry_to_pose
from dmc_mapping.core.visual_map import open_map
from dmc_mapping.datasets.bag_io import iter_images, iter_messages
from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode
from dmc_mapping.nodes.localizer_node import LocalizerNode
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_image
from dmc_mapping.ros.qos import DECISIONS_QOS

pytestmark = [pytest.mark.ros, pytest.mark.slow]

WAIT_S = 60.0
#: where robot 2's odometry starts, in the map frame: the map->odom its localizer has to find
ODOM_ORIGIN = RigidTransform((40.0, -25.0, 0.0), (0.0, 0.0, math.sin(0.25), math.cos(0.25)))
FIRST, SECOND = range(0, 100), range(50, 150)  # frame indices of each robot's part: 50 frames overlap
#: seconds between robot 2's frames: time for its localizer to match each one
PERIOD_S = 0.3


def traversal(bag: Path) -> list[tuple[int, np.ndarray, PoseSample]]:
    """(stamp, RGB, world pose) of every frame of a sample traversal (odometry has the images' stamps)."""
    poses = {p.stamp_ns: p for p in (odometry_to_pose(m) for _, _, m in iter_messages(bag, ("/odom",)))}
    return [(stamp, rgb, poses[stamp]) for stamp, rgb in iter_images(bag)]


class MapperDiagnostics:
    """The last /diagnostics values of one mapper."""

    def __init__(self, ros: RosHarness, name: str) -> None:
        self.name, self.values, self.lock = name, {}, threading.Lock()
        ros.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, 50)

    def _on(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == self.name:
                with self.lock:
                    self.values = {kv.key: kv.value for kv in status.values}

    def get(self) -> dict[str, str]:
        with self.lock:
            return dict(self.values)


class Robot:
    """Camera and odometry of one robot (its namespace) from the test's node; counts its mapper's decisions."""

    def __init__(self, ros: RosHarness, namespace: str) -> None:
        self.node = ros.node
        self.images = ros.node.create_publisher(Image, f"{namespace}/camera/image_raw", 10)
        self.odometry = ros.node.create_publisher(Odometry, f"{namespace}/odom", 50)
        self.decisions: list[dict[str, str]] = []
        self.lock = threading.Lock()
        ros.node.create_subscription(DiagnosticArray, f"{namespace}/visual_map/decisions", self._on_decision,
                                     DECISIONS_QOS)  # fmt: skip

    def _on_decision(self, msg: DiagnosticArray) -> None:
        with self.lock:
            self.decisions += [{kv.key: kv.value for kv in s.values} for s in msg.status]

    def decided(self) -> int:
        with self.lock:
            return len(self.decisions)

    def drive(self, frames, odom_origin: RigidTransform | None = None, period_s: float = 0.0) -> None:
        """Each frame's odometry then image, one frame after its decision (and ``period_s``)."""
        into_odom = odom_origin.inverse() if odom_origin else RigidTransform()
        for n, (stamp, rgb, pose) in enumerate(frames):
            moved = into_odom.compose(RigidTransform(pose.position, pose.orientation))
            odom = Odometry()
            odom.header.stamp, odom.header.frame_id, odom.child_frame_id = ns_to_stamp(stamp), "odom", "base_link"
            p, q = odom.pose.pose.position, odom.pose.pose.orientation
            (p.x, p.y, p.z), (q.x, q.y, q.z, q.w) = moved.translation, moved.rotation
            self.odometry.publish(odom)
            image = rgb_to_image(rgb)
            image.header.stamp, image.header.frame_id = ns_to_stamp(stamp), "camera"
            self.images.publish(image)
            deadline = time.monotonic() + WAIT_S
            while self.decided() <= n:
                assert time.monotonic() < deadline, f"no decision for frame {n}"
                time.sleep(0.01)
            time.sleep(period_s)


def wait_for(condition, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.05)


def test_two_robots_from_two_origins_end_in_one_map_frame(repo_root: Path, map_url: str) -> None:
    first = traversal(repo_root / "bags" / "traversal_0")
    second = traversal(repo_root / "bags" / "traversal_1")
    mapping = {"map_path": map_url, "strategy": "distance", "distance_interval": 1.0, "dist_max": 0.0,
               "max_jump_m": 50.0}
    with RosHarness("fleet_two_robots") as ros:
        robot1 = Robot(ros, "/robot1")
        ros.add_node(DmcMapperNode, mapping, namespace="/robot1")
        wait_for(lambda: robot1.images.get_subscription_count() > 0, "robot 1's mapper")
        robot1.drive([first[i] for i in FIRST])
    with open_map(map_url) as store:
        robot1_ids = set(store.keyframe_ids().tolist())
    with RosHarness("fleet_two_robots") as ros:
        robot2 = Robot(ros, "/robot2")
        diagnostics = MapperDiagnostics(ros, "/robot2/dmc_mapper_node")
        ros.add_node(LocalizerNode, {"map_path": map_url, "publish_tf": False}, namespace="/robot2")  # its defaults
        mapper = ros.add_node(DmcMapperNode, mapping, namespace="/robot2")
        wait_for(lambda: robot2.images.get_subscription_count() >= 2, "robot 2's mapper and localizer")
        robot2.drive([second[i] for i in SECOND], ODOM_ORIGIN, PERIOD_S)
        wait_for(lambda: mapper._alignment.held == 0, "robot 2's held keyframes to be written")
        held = sum(d.get("reason") == "held_for_map_frame" for d in robot2.decisions)
        wait_for(lambda: diagnostics.get().get("map_frame_pairs") == str(mapper._alignment.counts["pairs"]),
                 "robot 2's mapper's /diagnostics of its last match")  # fmt: skip
        fit = diagnostics.get()
    with open_map(map_url) as store:
        keyframes = list(store.iter_keyframes(with_images=False))
    by_stamp = {kf.stamp_ns: kf for kf in keyframes}
    one = {i: by_stamp[first[i][0]] for i in FIRST if first[i][0] in by_stamp}
    two = {i: by_stamp[second[i][0]] for i in SECOND if second[i][0] in by_stamp}
    assert {kf.robot for kf in one.values()} == {"/robot1"} and {kf.robot for kf in two.values()} == {"/robot2"}
    assert set(kf.id for kf in one.values()) == robot1_ids
    # robot 2's keyframes in the map frame against where it really was, and against robot 1's of the same place
    errors = [math.dist(kf.position, second[i][2].position) for i, kf in two.items()]
    same_place = []  # robot 2's keyframes in robot 1's stretch, each with robot 1's nearest in truth
    for i, kf in two.items():
        j = min(one, key=lambda j: math.dist(first[j][2].position, second[i][2].position))
        if math.dist(first[j][2].position, second[i][2].position) < 1.0:
            same_place.append(math.dist(kf.position, one[j].position))
    print(f"\nrobot 1: {len(one)} keyframes; robot 2: {len(two)} keyframes ({held} held until localized); "
          f"robot 2 against its true poses: median {np.median(errors):.2f} m, max {max(errors):.2f} m; "
          f"same place, both robots ({len(same_place)} pairs): median {np.median(same_place):.2f} m, "
          f"max {max(same_place):.2f} m")  # fmt: skip
    heading_error = float(fit["map_frame_yaw_rad"]) - 2.0 * math.atan2(ODOM_ORIGIN.rotation[2], ODOM_ORIGIN.rotation[3])
    print(f"robot 2's fit: {fit['map_frame_inliers']} of {fit['map_frame_pairs']} matches (refinements "
          f"{fit.get('map_frame_refined', 0)}, {fit.get('map_frame_own_matches', 0)} matches of its own "
          f"keyframes left out), residual {fit['map_frame_residual_m']} m, baseline {fit['map_frame_baseline_m']} m, "
          f"heading {heading_error:+.4f} rad off (standard deviation {fit['map_frame_heading_stddev_rad']} rad)")
    assert fit["map_frame"] == "aligned"
    assert abs(heading_error) < 3.0 * float(fit["map_frame_heading_stddev_rad"])
    assert held > 0 and len(two) > 0.8 * len(SECOND)
    assert len(same_place) >= 40  # of the 50 frames both robots drove
    assert max(same_place) < 2.0
