"""The localizer as a robot stack meets it: ``localizer_node`` in its own process, a camera of raw
640x480 frames at 5 Hz and odometry at 20 Hz from another, only the topic contract in between.
The robot drives 10 m/s, so a frame's match is 0.1-0.3 s old when it is published: the pose must
be carried to the newest odometry, and map→odom must be the constant offset between the map's
poses and this run's odometry."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from helpers_process import interrupt, start_node_process
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.core.visual_map import Keyframe, VisualMap
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.image_conversion import rgb_to_image

pytestmark = [pytest.mark.ros, pytest.mark.slow]

PLACES = 40
SPACING_M = 2.0  # keyframes and frames: one place every 2 m
FRAME_PERIOD_S = 0.2  # 5 Hz camera: 10 m/s
ODOM_PER_FRAME = 4  # 20 Hz odometry
MAP_OFFSET_Y = 1.0  # the map's poses sit 1 m to the left of this run's odometry


def place_image(index: int, seed: int = 0) -> np.ndarray:
    """A distinct 640x480 frame per place (coarse texture, so patchnorm's thumbnail keeps it), with noise."""
    coarse = np.random.default_rng(1000 + index).integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    frame = np.kron(coarse, np.ones((10, 10, 1), dtype=np.uint8))
    noise = np.random.default_rng(seed).integers(-10, 11, size=frame.shape)
    return np.clip(frame.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def make_map(path: Path) -> None:
    with VisualMap.open(path, "create") as store:
        for i in range(PLACES):
            store.append(Keyframe(
                stamp_ns=1_000_000_000 * (i + 1), frame_id="camera", position=(SPACING_M * i, MAP_OFFSET_Y, 0.0),
                orientation=(0.0, 0.0, 0.0, 1.0), scene_class="route", score=0.1, memorability=0.5,
                reason="distance", distance_since_last=SPACING_M, path_position=SPACING_M * i, image=place_image(i),
            ))  # fmt: skip


def odometry(stamp_ns: int, x: float) -> Odometry:
    msg = Odometry(header=Header(stamp=ns_to_stamp(stamp_ns), frame_id="odom"), child_frame_id="base_link")
    msg.pose.pose.position.x = x
    msg.pose.pose.orientation.w = 1.0
    return msg


def test_a_live_stream_gets_poses_carried_to_the_newest_odometry_and_map_to_odom(tmp_path: Path, monkeypatch) -> None:
    # A domain of its own, as a robot has: a best-effort camera publisher left by another test of
    # this run would turn the localizer's subscription best effort (ros.sensor_subscription).
    monkeypatch.setenv("ROS_DOMAIN_ID", str(int(os.environ.get("ROS_DOMAIN_ID", "0")) % 100 + 101))
    make_map(tmp_path / "map.db")
    executable = Path(sys.executable).parent / "localizer_node"
    command = [str(executable), "--ros-args", "-p", f"map_path:={tmp_path / 'map.db'}", "-p", "window:=10.0"]
    process = start_node_process(command, tmp_path)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    try:
        with RosHarness("robot") as robot:
            camera = robot.node.create_publisher(Image, "camera/image_raw", reliable)
            odom = robot.node.create_publisher(Odometry, "odom", reliable)
            poses = robot.record_messages(PoseWithCovarianceStamped, "localizer/pose")
            corrections = robot.record_messages(TransformStamped, "localizer/map_to_odom")
            ready = lambda: camera.get_subscription_count() > 0 and robot.node.count_publishers("localizer/pose") > 0  # noqa: E731
            assert robot.spin_until(ready, 60.0), "the localizer did not come up"
            time.sleep(1.0)  # its map load and reliability choice settle
            x_at: dict[int, float] = {}  # odometry stamp -> x: where the robot really was
            start_ns = time.time_ns()
            for frame in range(PLACES - 2):
                stamp = start_ns + int(frame * FRAME_PERIOD_S * 1e9)
                for step in range(ODOM_PER_FRAME):
                    odom_stamp = stamp + int(step * FRAME_PERIOD_S / ODOM_PER_FRAME * 1e9)
                    x_at[odom_stamp] = SPACING_M * (frame + step / ODOM_PER_FRAME)
                    odom.publish(odometry(odom_stamp, x_at[odom_stamp]))
                    time.sleep(FRAME_PERIOD_S / ODOM_PER_FRAME)
                # a camera's latency: the frame exposed 10 ms after `stamp` arrives after the odometry since
                exposed = stamp + 10_000_000
                camera.publish(rgb_to_image(place_image(frame, seed=frame), Header(stamp=ns_to_stamp(exposed))))
            robot.spin_until(lambda: len(poses) >= PLACES // 2, 20.0)
            received, transforms = poses.snapshot(), corrections.snapshot()
    finally:
        output = interrupt(process)
    assert process.returncode == 0, output[-3000:]
    assert len(received) >= PLACES // 2, f"{len(received)} poses for {PLACES - 2} frames\n{output[-3000:]}"
    # stamped with the newer odometry they were carried to, not with their frame (no odometry stamp)
    carried = [p for p in received if stamp_to_ns(p.header.stamp) in x_at]
    assert len(carried) >= len(received) // 2, f"{len(carried)} of {len(received)} poses carried"
    tracked = [p for p in carried if p.pose.covariance[0] < 100.0][-10:]  # confident, once tracking holds
    assert tracked, "no confident pose"
    for pose in tracked:
        assert pose.header.frame_id == "map"
        truth = x_at[stamp_to_ns(pose.header.stamp)]  # ~2 m past the matched keyframe by then
        assert abs(pose.pose.pose.position.x - truth) < 0.25, (pose.pose.pose.position.x, truth)
        assert pose.pose.pose.position.y == pytest.approx(MAP_OFFSET_Y, abs=1e-6)
    assert transforms, "no map->odom correction"
    last = transforms[-1]
    assert (last.header.frame_id, last.child_frame_id) == ("map", "odom")
    assert last.transform.translation.x == pytest.approx(0.0, abs=0.25)  # the map's x is this run's x
    assert last.transform.translation.y == pytest.approx(MAP_OFFSET_Y)
