"""The mapper and its map store (issue 21's file operations, issue 25's fleet store): reset backups
that never overwrite one another, save_path refusals, a map file deleted underneath, one mapper per
file, a mapper on a PostgreSQL map (robot and session recorded), and a joining robot that holds its
keyframes until the localizer's confident matches place it in the map's frame. Real nodes over real DDS."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import TransformStamped
from helpers_mapper import make_route
from std_msgs.msg import Header
from test_mapper_node import DMC_PARAMS, InProcess, stored

from dmc_mapping.core.visual_map import MapLockedError, open_map
from dmc_mapping.nodes import dmc_mapper_node
from dmc_mapping.nodes.dmc_mapper_node import DmcMapperNode, reset_backup_path
from dmc_mapping.ros.conversions import ns_to_stamp
from dmc_mapping.ros.diagnostics import result_array
from dmc_mapping.ros.harness import RosHarness
from dmc_mapping.ros.qos import RESULT_QOS

pytestmark = pytest.mark.ros


class Levels:
    """The mapper's /diagnostics levels and messages, as a monitor reads them."""

    def __init__(self, process) -> None:
        self.seen: list[tuple[int, str]] = []
        self.lock = threading.Lock()
        process.ros.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, 50)

    def _on(self, msg: DiagnosticArray) -> None:
        with self.lock:
            self.seen += [(s.level[0] if isinstance(s.level, bytes) else s.level, s.message)
                          for s in msg.status if s.name.endswith("dmc_mapper_node")]  # fmt: skip

    def errors(self) -> list[str]:
        with self.lock:
            return [m for level, m in self.seen if level == DiagnosticStatus.ERROR[0]]


@pytest.fixture
def harnesses():
    """Each call: a RosHarness of its own (one per robot), closed after the test."""
    made: list[RosHarness] = []

    def start() -> RosHarness:
        made.append(RosHarness("route_player", spin_in_thread=False))
        return made[-1]

    yield start
    for harness in made:
        harness.close()


def accepted_ids(decisions: list[dict[str, str]]) -> list[int]:
    return [int(d["keyframe_id"]) for d in decisions if d["accepted"] == "true"]


def test_reset_backup_names_never_repeat(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(dmc_mapper_node.time, "strftime", lambda _fmt: "20261218-120000")
    map_path = tmp_path / "visual_map.db"
    first = reset_backup_path(map_path)
    first.write_bytes(b"x")
    second = reset_backup_path(map_path)
    assert (first.name, second.name) == ("visual_map.20261218-120000.db", "visual_map.20261218-120000-2.db")


def test_two_resets_in_one_second_keep_both_maps(harnesses, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(dmc_mapper_node.time, "strftime", lambda _fmt: "20261218-120000")
    process = InProcess(harnesses(), tmp_path / "map.db")
    route = make_route(40)
    first = accepted_ids(process.play(route[:20]))
    assert first and process.trigger("reset")[0]
    second = accepted_ids(process.play(route[20:]))
    ok, message = process.trigger("reset")
    assert ok and "map.20261218-120000-2.db" in message
    backups = sorted(process.map_path.parent.glob("map.20261218-120000*.db"))
    assert [len(stored(path)) for path in backups] == [len(first), len(second)]


def test_save_path_refuses_devices_the_live_maps_own_files_and_files_that_are_not_maps(harnesses, tmp_path: Path) -> None:
    process = InProcess(harnesses(), tmp_path / "map.db")
    kept = accepted_ids(process.play(make_route(20)))
    map_path = process.map_path
    not_a_map = map_path.with_name("notes.txt")
    not_a_map.write_text("precious")
    for target, why in (("/dev/full", "not a regular file"), (f"{map_path}-wal", "live map's own files"),
                        (str(map_path), "live map's own files"), (f"{map_path}-shm", "live map's own files"),
                        (str(not_a_map), "is not a map")):  # fmt: skip
        assert process.set_parameters(save_path=target)[0].successful
        ok, message = process.trigger("save_map")
        assert not ok and why in message, target
    assert not_a_map.read_text() == "precious"
    assert process.set_parameters(save_overwrite=True)[0].successful
    assert process.trigger("save_map")[0]
    assert len(stored(not_a_map)) == len(kept)
    process.close()
    assert [kf.id for kf in stored(map_path)] == kept  # nothing the refused saves did touched the map


def test_a_map_file_deleted_underneath_fails_loudly_and_reset_recreates_it(harnesses, tmp_path: Path) -> None:
    process = InProcess(harnesses(), tmp_path / "map.db")
    levels = Levels(process)
    route = make_route(60)
    before = accepted_ids(process.play(route[:20]))
    process.map_path.unlink()
    during = process.play(route[20:40])
    assert accepted_ids(during) == []  # nothing acknowledged that is in no file
    assert "map_write_failed" in {d["reason"] for d in during}
    process.player.spin_until(lambda: any("deleted or replaced" in m for m in levels.errors()), "an ERROR status")
    ok, message = process.trigger("reset")
    assert ok, message
    rescued = sorted(process.map_path.parent.glob("map.*.db"))
    assert [kf.id for kf in stored(rescued[0])] == before  # the backup kept what had been committed
    after = accepted_ids(process.play(route[40:]))
    assert after and [kf.id for kf in stored(process.map_path)] == after


def test_a_second_mapper_on_the_same_map_file_is_refused(harnesses, tmp_path: Path) -> None:
    process = InProcess(harnesses(), tmp_path / "map.db")
    with pytest.raises(MapLockedError, match="another mapper writes this map"):
        process.ros.add_node(DmcMapperNode, {"map_path": str(process.map_path)}, node_name="second_mapper")


# --- the fleet store ----------------------------------------------------------------------------


def test_a_mapper_on_a_postgresql_map_records_robot_and_session(harnesses, map_url: str, tmp_path: Path) -> None:
    process = InProcess(harnesses(), map_url, DMC_PARAMS)  # type: ignore[arg-type]
    ids = accepted_ids(process.play(make_route(30)))
    with open_map(map_url) as store:
        keyframes = list(store.iter_keyframes(with_images=False))
    assert ids and [kf.id for kf in keyframes] == ids  # acknowledged == stored
    assert {kf.robot for kf in keyframes} == {"/"} and len({kf.session for kf in keyframes}) == 1
    ok, message = process.trigger("reset")
    assert not ok and "shared map" in message
    assert process.set_parameters(save_path=str(tmp_path / "offline.db"))[0].successful
    assert process.trigger("save_map")[0]
    assert [kf.id for kf in stored(tmp_path / "offline.db")] == ids


def yaw(angle: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2))


def test_a_robot_joining_a_map_holds_its_keyframes_until_localized_then_writes_them_in_the_map_frame(
    harnesses, map_url: str
) -> None:
    first = InProcess(harnesses(), map_url, DMC_PARAMS)  # type: ignore[arg-type]
    first_ids = accepted_ids(first.play(make_route(20)))
    first.close()
    second = InProcess(harnesses(), map_url, DMC_PARAMS)  # type: ignore[arg-type]
    route = make_route(40, seed=11, start_index=100)
    waiting = second.play(route[:20])
    held = [d for d in waiting if d["reason"] == "held_for_map_frame"]
    assert held and accepted_ids(waiting) == []
    with open_map(map_url) as store:
        assert store.keyframe_ids().tolist() == first_ids  # nothing in this robot's own frame entered the map
    corrections = second.ros.node.create_publisher(TransformStamped, "/localizer/map_to_odom", RESULT_QOS)
    matches = second.ros.node.create_publisher(DiagnosticArray, "/localizer/match", RESULT_QOS)
    second.player.spin_until(lambda: corrections.get_subscription_count() > 0 and matches.get_subscription_count() > 0,
                             "the mapper to hear map->odom and the matches")  # fmt: skip
    for frame in route[:20]:  # the localizer's confident matches along the 20 frames driven: a baseline to fit
        header = Header(stamp=ns_to_stamp(frame.stamp_ns), frame_id="map")
        correction = TransformStamped(header=header, child_frame_id="odom")
        t, q = correction.transform.translation, correction.transform.rotation
        t.x, t.y = 100.0, 50.0
        q.x, q.y, q.z, q.w = yaw(math.pi / 2)
        corrections.publish(correction)
        values = {"confident": True, "pose_stamp_ns": frame.stamp_ns, "keyframe_id": first_ids[0]}
        matches.publish(result_array(header, "localizer", "confident", values))

    def written() -> int:
        with open_map(map_url) as store:
            return len(store)

    second.player.spin_until(lambda: written() == len(first_ids) + len(held), "the held keyframes to be written")
    later = accepted_ids(second.play(route[20:]))
    assert later
    with open_map(map_url) as store:
        joined = [kf for kf in store.iter_keyframes(with_images=False) if kf.id not in first_ids]
    assert len(joined) == len(held) + len(later) and len({kf.session for kf in joined}) == 1
    odometry_x = {frame.stamp_ns: frame.x for frame in route}
    for kf in joined:  # odometry (x, 0) is (100, 50 + x) in the map frame: rotated a quarter turn, moved
        assert kf.position == pytest.approx((100.0, 50.0 + odometry_x[kf.stamp_ns], 0.0), abs=1e-6)
        assert kf.orientation == pytest.approx(yaw(math.pi / 2), abs=1e-9)
    announced = {int(info["id"]) for info in second.player.received.keyframe_info}
    assert {kf.id for kf in joined} <= announced
