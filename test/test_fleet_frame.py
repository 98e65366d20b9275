"""One map frame for a fleet (core.map_frame): the rigid map <- odom fitted to confident matches,
robust to wrong ones; held keyframes until it is good enough; refined only consistently; bounded and
counted while a robot never localizes."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from dmc_mapping.core.map_frame import (
    CorrectionJoin,
    FramePair,
    FrameState,
    MapFrameAlignment,
    confident_match,
    fit_rigid_2d,
    robust_fit,
    yaw_rotation,
)
from dmc_mapping.core.rigid_transform import RigidTransform

YAW = 0.5
#: the map <- odom of the second robot: the fit has to find it
OFFSET = RigidTransform((40.0, -25.0, 0.0), yaw_rotation(YAW))


def route(n: int, step_m: float = 1.5) -> list[tuple[float, float, float]]:
    """An L-shaped drive in odometry: 60 m along x, then a quarter turn to the right."""
    points, x, y = [], 0.0, 0.0
    for i in range(n):
        points.append((x, y, 0.0))
        if i * step_m < 60.0:
            x += step_m
        else:
            y -= step_m
    return points


def pairs(points, noise_m: float = 0.0, seed: int = 0, transform: RigidTransform = OFFSET) -> list[FramePair]:
    """Matches along ``points``: the true map position, with Gaussian noise of ``noise_m`` per axis."""
    rng = random.Random(seed)
    out, travelled = [], 0.0
    for k, odom in enumerate(points):
        if k:
            travelled += math.dist(points[k - 1], odom)
        x, y, z = transform.compose(RigidTransform(odom)).translation
        out.append(FramePair(odom, (x + rng.gauss(0, noise_m), y + rng.gauss(0, noise_m), z), travelled))
    return out


def arrays(frame_pairs: list[FramePair]) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([p.odom[:2] for p in frame_pairs]), np.array([p.map[:2] for p in frame_pairs]))


def test_kabsch_recovers_an_exact_transform() -> None:
    odom, in_map = arrays(pairs(route(30)))
    yaw, translation = fit_rigid_2d(odom, in_map)
    assert yaw == pytest.approx(YAW, abs=1e-12) and translation == pytest.approx((40.0, -25.0), abs=1e-9)


def test_the_robust_fit_ignores_a_third_of_wrong_matches_and_averages_the_noise() -> None:
    """60 matches with 0.5 m of noise along the L, 30 more far off (another place of the map): the
    heading within 0.01 rad, the origin within 0.3 m, every wrong match an outlier."""
    good = pairs(route(60), noise_m=0.5, seed=3)
    rng = random.Random(4)
    wrong = [FramePair(p.odom, (rng.uniform(-100, 100), rng.uniform(-100, 100), 0.0), p.travelled_m)
             for p in pairs(route(30), seed=5)]  # fmt: skip
    odom, in_map = arrays(good + wrong)
    yaw, translation, inliers = robust_fit(odom, in_map, inlier_m=1.5)
    assert abs(yaw - YAW) < 0.01 and math.dist(translation, (40.0, -25.0)) < 0.3
    assert not inliers[60:].any() and inliers[:60].sum() >= 55
    assert robust_fit(odom, in_map, inlier_m=1.5)[0] == yaw  # the same pairs give the same fit (seeded)


def test_a_joining_robot_aligns_once_the_fit_is_good_enough_and_writes_in_the_map_frame() -> None:
    join = MapFrameAlignment(join_existing=True, confirmations=3, travel_m=10.0, heading_stddev_rad=0.03)
    assert join.state is FrameState.WAITING
    for i in range(5):
        assert join.hold(i) is None
    matches = pairs(route(40), noise_m=0.3, seed=1)
    aligned_at = next(k for k, pair in enumerate(matches) if join.observe(pair))
    fit = join.fit
    assert fit is not None and join.state is FrameState.ALIGNED and join.counts["aligned"] == 1
    # good enough: 10 m driven and the heading known within 0.03 rad (0.5 m over the baseline's spread)
    assert fit.travel_m >= 10.0 and fit.heading_stddev_rad <= 0.03
    earlier = MapFrameAlignment(join_existing=True, confirmations=3, travel_m=10.0, heading_stddev_rad=0.03)
    for pair in matches[:aligned_at]:
        earlier.observe(pair)
    assert earlier.fit_pairs().heading_stddev_rad > 0.03  # one match fewer was not enough
    assert join.release() == [0, 1, 2, 3, 4] and join.held == 0
    assert abs(fit.yaw - YAW) < 3 * fit.heading_stddev_rad
    position, orientation = join.to_map((10.0, 0.0, 0.0), yaw_rotation(0.2))
    assert math.dist(position, OFFSET.compose(RigidTransform((10.0, 0.0, 0.0))).translation) < 0.5
    assert 2 * math.atan2(orientation[2], orientation[3]) == pytest.approx(fit.yaw + 0.2)


def test_a_short_baseline_is_not_enough_however_well_the_matches_agree() -> None:
    """Exact matches over 4 m of driving: the heading is not known to 0.03 rad (0.5 m over 4 m)."""
    join = MapFrameAlignment(join_existing=True, travel_m=0.0, heading_stddev_rad=0.03)
    assert not any(join.observe(pair) for pair in pairs(route(5, step_m=1.0)))
    assert join.state is FrameState.WAITING and join.fit_pairs().heading_stddev_rad > 0.03


def test_a_localizer_stuck_on_one_keyframe_never_aligns_a_driving_robot() -> None:
    """Matching the map's last keyframe while driving on: one map position for 50 m of odometry, no
    rigid transform carries more than a few metres of it there."""
    join = MapFrameAlignment(join_existing=True, confirmations=3, travel_m=10.0)
    for step in range(100):
        assert not join.observe(FramePair((0.5 * step, 0.0, 0.0), (80.0, 10.0, 0.0), 0.5 * step))
    assert join.state is FrameState.WAITING


def test_more_wrong_matches_than_a_third_keep_the_robot_waiting() -> None:
    join = MapFrameAlignment(join_existing=True, travel_m=10.0)
    rng = random.Random(9)
    for k, pair in enumerate(pairs(route(40))):
        if k % 2:  # every other match is somewhere else in the map
            pair = FramePair(pair.odom, (rng.uniform(-200, 200), rng.uniform(-200, 200), 0.0), pair.travelled_m)
        join.observe(pair)
    assert join.state is FrameState.WAITING


def test_consistent_matches_refine_the_fit_and_a_wrong_stretch_does_not_move_it() -> None:
    join = MapFrameAlignment(join_existing=True, travel_m=10.0, heading_stddev_rad=0.05)
    matches = pairs(route(60), noise_m=0.3, seed=2)
    for pair in matches[:20]:
        join.observe(pair)
    first = join.fit
    assert first is not None
    for pair in matches[20:]:
        join.observe(pair)
    refined = join.fit
    assert join.counts["refined"] > 0 and refined.inliers > first.inliers
    assert refined.heading_stddev_rad < first.heading_stddev_rad and abs(refined.yaw - YAW) < 0.01
    # 30 matches of a localizer 5 m off (a stretch of another robot's keyframes placed wrong): outliers
    shifted = RigidTransform((45.0, -25.0, 0.0), yaw_rotation(YAW))
    for pair in pairs(route(90), transform=shifted)[60:]:
        join.observe(pair)
    assert join.fit is refined and join.counts["pairs_outlying"] == 30


def test_a_refit_that_disagrees_with_the_frame_is_refused_not_followed() -> None:
    """The frame never jumps: once the pairs' best fit is another transform (more than agreement_m
    away over the inliers), it is counted and refused."""
    join = MapFrameAlignment(join_existing=True, travel_m=5.0, heading_stddev_rad=0.1)
    for pair in pairs(route(12)):
        join.observe(pair)
    frame = join.fit
    assert frame is not None
    other = RigidTransform((43.0, -25.0, 0.0), yaw_rotation(YAW))
    for pair in pairs(route(60), transform=other)[12:]:
        join.observe(pair)
    assert join.fit is frame and join.counts["refinements_refused"] > 0


def test_matches_against_this_robots_own_keyframes_are_not_pairs() -> None:
    join = MapFrameAlignment(join_existing=True, travel_m=5.0, heading_stddev_rad=0.1)
    join.wrote(7)
    assert not join.observe(FramePair((0.0, 0.0, 0.0), (1.0, 1.0, 0.0), 0.0), keyframe_id=7)
    assert join.counts["own_matches"] == 1 and join.counts["pairs"] == 0
    own = MapFrameAlignment(join_existing=False)
    own.wrote(7)  # the first robot's frame is its odometry: nothing to fit
    assert not own.observe(FramePair((0.0, 0.0, 0.0), (1.0, 1.0, 0.0), 0.0), keyframe_id=1)


def test_a_restarted_odometry_drops_the_fit_and_waits_again() -> None:
    join = MapFrameAlignment(join_existing=True, travel_m=5.0, heading_stddev_rad=0.1)
    for pair in pairs(route(12)):
        join.observe(pair)
    assert join.state is FrameState.ALIGNED
    join.observe(FramePair((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0))  # the path length went back
    assert join.state is FrameState.WAITING and join.counts["odometry_restarts"] == 1
    assert join.to_map((1.0, 2.0, 0.0), yaw_rotation(0.0)) == ((1.0, 2.0, 0.0), yaw_rotation(0.0))


def test_the_first_robot_defines_the_frame_and_writes_at_once() -> None:
    own = MapFrameAlignment(join_existing=False)
    assert own.state is FrameState.OWN
    assert not own.observe(FramePair((0.0, 0.0, 0.0), (5.0, 0.0, 0.0), 0.0))
    assert own.to_map((1.0, 2.0, 0.0), yaw_rotation(0.3)) == ((1.0, 2.0, 0.0), yaw_rotation(0.3))
    assert own.diagnostics() == {"map_frame": "own"}


def test_diagnostics_report_the_fit_and_its_counts() -> None:
    join = MapFrameAlignment(join_existing=True, travel_m=5.0, heading_stddev_rad=0.1)
    join.hold("keyframe")
    for pair in pairs(route(12)):
        join.observe(pair)
    values = join.diagnostics()
    assert values["map_frame"] == "aligned" and values["map_frame_pairs"] == 12 and values["map_frame_aligned"] == 1
    assert values["map_frame_yaw_rad"] == pytest.approx(YAW, abs=1e-4) and values["map_frame_residual_m"] == 0.0
    assert values["map_frame_baseline_m"] == 16.5 and values["map_frame_inliers"] == 12  # 12 matches 1.5 m apart
    assert values["map_frame_heading_stddev_rad"] > 0


def test_a_robot_that_never_localizes_keeps_only_the_newest_keyframes_counted() -> None:
    join = MapFrameAlignment(join_existing=True, max_held=3)
    dropped = [join.hold(i) for i in range(5)]
    assert dropped == [None, None, None, 0, 1]
    assert join.held == 3 and join.counts["held"] == 5 and join.counts["held_dropped"] == 2
    assert join.release() == [2, 3, 4]


def test_a_correction_and_its_match_are_joined_whichever_comes_first() -> None:
    join = CorrectionJoin(keep=2)
    assert join.add_correction(100, OFFSET) is None
    matched = join.add_match(100, 90, 7)
    assert matched is not None and (matched.map_to_odom, matched.query_stamp_ns, matched.keyframe_id) == (OFFSET, 90, 7)
    assert join.add_match(200, 190, 8) is None
    assert join.add_correction(200, OFFSET).keyframe_id == 8
    for stamp in (300, 400, 500):  # the oldest correction waiting is let go
        join.add_correction(stamp, OFFSET)
    assert join.add_match(300, 290, 9) is None and join.add_match(500, 490, 9) is not None


def test_only_a_confident_match_with_its_stamps_is_used() -> None:
    values = {"confident": "true", "pose_stamp_ns": "123", "keyframe_id": "7"}
    assert confident_match(values) == (123, 7)
    assert confident_match({**values, "confident": "false"}) is None
    with pytest.raises(ValueError, match="pose_stamp_ns"):
        confident_match({"confident": "true", "keyframe_id": "7"})
    with pytest.raises(ValueError):
        confident_match({**values, "keyframe_id": "seven"})


def test_invalid_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        MapFrameAlignment(join_existing=True, confirmations=1)
    with pytest.raises(ValueError):
        MapFrameAlignment(join_existing=True, agreement_m=0.0)
    with pytest.raises(ValueError):
        MapFrameAlignment(join_existing=True, heading_stddev_rad=0.0)
