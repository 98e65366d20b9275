"""A localizer node on a PostgreSQL map follows it by the server's notifications: the keyframes robot
1's mapper commits reach robot 2's localizer index (its ``map_poll_s`` is an hour: no poll finds
them); after its connections are cut, a keyframe committed without a notification is found by the
resync, and the reconnects are counted on /diagnostics; a refusing server is one line there; a
localizer moved to another map (``map_path``) follows that one. Real
nodes, real DDS, a real server; no timed assertion (the latency figures are ``bench fleet``'s)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from helpers_postgres import commit_unannounced, drop_followers
from rclpy.parameter import Parameter
from test_fleet_two_robots import Robot, traversal, wait_for

from dmc_mapping.core.visual_map import Keyframe, open_map
from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode
from dmc_mapping.nodes.localizer_node import LocalizerNode
from dmc_mapping.ros.diagnostics import WARN
from dmc_mapping.ros.harness import RosHarness

pytestmark = pytest.mark.ros

WAIT_S = 60.0
MAPPING = {"strategy": "distance", "distance_interval": 1.0, "dist_max": 0.0, "max_jump_m": 50.0}
#: polling would look at the map once an hour: what reaches the index came by a notification (or a resync)
FOLLOWING = {"map_poll_s": 3600.0, "publish_tf": False}
LOCALIZER = "/robot2/localizer_node"


def keyframe_of(frame, path_position: float = 20.0) -> Keyframe:
    """A keyframe of a sample frame, as another robot's store write."""
    stamp, rgb, pose = frame
    return Keyframe(stamp_ns=stamp, frame_id="camera", position=pose.position, orientation=pose.orientation,
                    scene_class="route", score=np.nan, memorability=np.nan, reason="distance",
                    distance_since_last=1.5, path_position=path_position, image=rgb, robot="/robot3")  # fmt: skip


def accepted(robot: Robot) -> set[int]:
    with robot.lock:
        return {int(d["keyframe_id"]) for d in robot.decisions if d.get("accepted") == "true"}


def reported(diagnostics, key: str) -> float:
    with diagnostics.lock:
        return float(diagnostics.latest.get(LOCALIZER, {}).get(key, 0) or 0)


def test_a_keyframe_one_robot_commits_reaches_another_robots_localizer(repo_root: Path, map_url: str) -> None:
    frames = traversal(repo_root / "bags" / "traversal_0")[:13]
    with RosHarness("fleet_follow") as ros:
        diagnostics = ros.watch_diagnostics()
        robot1 = Robot(ros, "/robot1")
        ros.add_node(DmcMapperNode, {"map_path": map_url, **MAPPING}, namespace="/robot1")
        localizer = ros.add_node(LocalizerNode, {"map_path": map_url, **FOLLOWING}, namespace="/robot2")
        wait_for(lambda: robot1.images.get_subscription_count() > 0, "robot 1's mapper")
        robot1.drive(frames[:12])
        committed = accepted(robot1)
        assert len(committed) == 12
        wait_for(lambda: committed <= set(localizer._state.localizer.index.ids.tolist()), "robot 2's index")
        wait_for(lambda: reported(diagnostics, "map_follow_latency_keyframes") > 0, "the follow latency")
        assert reported(diagnostics, "map_follow_latency_ms_max") >= reported(diagnostics, "map_follow_latency_ms_p50")
        # robot 2's connections cut while a keyframe commits unannounced: found by the resync
        unheard = commit_unannounced(map_url, keyframe_of(frames[12]))
        assert drop_followers(map_url) >= 1
        wait_for(lambda: unheard in localizer._state.localizer.index.ids.tolist(), "the resync")
        wait_for(lambda: reported(diagnostics, "store_reconnects") >= 1, "the reconnect on /diagnostics")
        assert len(localizer._state.localizer.index) == 13  # nothing indexed twice


def test_a_localizer_on_a_refusing_server_says_why_in_one_line(postgres_server) -> None:
    url = postgres_server.url("hall", database="no_such_database")
    with RosHarness("fleet_follow") as ros:
        statuses: list[DiagnosticStatus] = []
        ros.node.create_subscription(DiagnosticArray, "/diagnostics",
                                     lambda msg: statuses.extend(s for s in msg.status if s.name == LOCALIZER), 10)
        ros.add_node(LocalizerNode, {"map_path": url, **FOLLOWING}, namespace="/robot2")
        wait_for(lambda: len(statuses) >= 2, "the localizer's /diagnostics")  # it stays up, saying why
        status = statuses[-1]
        assert status.level == WARN and "\n" not in status.message
        assert "waiting for a map" in status.message and 'database "no_such_database" does not exist' in status.message


def test_a_localizer_moved_to_another_server_map_follows_that_one(repo_root: Path, map_url: str,
                                                                  postgres_server) -> None:  # fmt: skip
    other = postgres_server.url(f"{map_url.rsplit('=', 1)[1]}_other")
    frames = traversal(repo_root / "bags" / "traversal_0")[:1]
    for url in (map_url, other):
        open_map(url, "append").close()
    with RosHarness("fleet_follow") as ros:
        localizer = ros.add_node(LocalizerNode, {"map_path": map_url, **FOLLOWING}, namespace="/robot2")
        assert localizer.set_parameters([Parameter("map_path", value=other)])[0].successful
        with open_map(other, "append") as store:
            committed = store.append(keyframe_of(frames[0]))
        wait_for(lambda: committed in localizer._state.localizer.index.ids.tolist(), "the other map's keyframe")
