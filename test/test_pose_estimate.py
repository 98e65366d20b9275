"""Rigid transforms and the localizer's pose estimate: composition with odometry, the map→odom
correction, an uncertainty that grows with ambiguity and distance driven, and the covariance's
ellipse along the route for a confident match."""

from __future__ import annotations

import math
from dataclasses import replace
from itertools import pairwise

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dmc_mapping.core.localization import MatchResult
from dmc_mapping.core.pose_estimate import (
    PositionUncertainty,
    UncertaintyParams,
    ambiguity,
    estimate_pose,
    position_stddev,
    position_uncertainty,
)
from dmc_mapping.core.rigid_transform import RigidTransform, heading, rotate
from dmc_mapping.core.trajectory import PoseSample


def yaw(angle: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(angle / 2.0), math.cos(angle / 2.0))


def match(position=(10.0, 5.0, 0.0), margin: float = 2.0, spread_m: float = math.nan) -> MatchResult:
    return MatchResult(
        keyframe_id=7, row=6, distance=0.1, score=0.1, margin=margin, confident=margin >= 0.5, global_search=True,
        window_start_id=1, window_end_id=30, n_candidates=30, velocity=1.0, scene_class="station",
        position=position, spread_m=spread_m,
    )  # fmt: skip


finite = st.floats(-100.0, 100.0)
angles = st.floats(-math.pi, math.pi)


@given(finite, finite, angles, finite, finite, angles)
def test_a_transform_composed_with_its_inverse_is_the_identity(x, y, a, u, v, b):
    first = RigidTransform((x, y, 0.5), yaw(a))
    second = RigidTransform((u, v, -1.0), yaw(b))
    identity = first.compose(first.inverse())
    assert identity.translation == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert abs(identity.rotation[3]) == pytest.approx(1.0)
    back = first.inverse().compose(first.compose(second))
    assert back.translation == pytest.approx(second.translation, abs=1e-9)


def test_compose_rotates_the_child_translation_into_the_parent():
    parent = RigidTransform((1.0, 0.0, 0.0), yaw(math.pi / 2))
    moved = parent.compose(RigidTransform((2.0, 0.0, 0.0)))
    assert moved.translation == pytest.approx((1.0, 2.0, 0.0))
    assert rotate(yaw(math.pi), (1.0, 0.0, 0.0)) == pytest.approx((-1.0, 0.0, 0.0))


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0)])
def test_a_quaternion_that_is_no_rotation_is_refused(bad):
    with pytest.raises(ValueError, match="not a rotation"):
        RigidTransform((0.0, 0.0, 0.0), bad)


def test_the_match_is_carried_to_the_newest_odometry_and_gives_map_to_odom():
    # mapped heading +y at (10, 5); this run's odometry: heading +x at (100, 0) at the query, 3 m further now
    then = PoseSample(1_000, (100.0, 0.0, 0.0), yaw(0.0))
    now = PoseSample(2_000, (103.0, 0.0, 0.0), yaw(0.0))
    estimate = estimate_pose(match(), yaw(math.pi / 2), 1_000, (then, now, 3.0), 0.5, UncertaintyParams())
    assert estimate.stamp_ns == 2_000
    assert estimate.pose.translation == pytest.approx((10.0, 8.0, 0.0))  # 3 m along the keyframe's heading
    assert estimate.map_to_odom is not None
    # the correction maps every odometry pose: map→odom ∘ odom→base == map→base, at both times
    assert estimate.map_to_odom.compose(RigidTransform(then.position, then.orientation)).translation == pytest.approx(
        (10.0, 5.0, 0.0)
    )
    assert estimate.map_to_odom.compose(RigidTransform(now.position, now.orientation)).translation == pytest.approx(
        estimate.pose.translation
    )


def test_without_odometry_or_orientation_the_pose_is_the_keyframe_at_the_query_stamp():
    then = PoseSample(1_000, (0.0, 0.0, 0.0), yaw(0.0))
    for orientation, motion in ((yaw(0.3), None), (None, (then, then, 0.0)), ((0.0, 0.0, 0.0, 0.0), None)):
        estimate = estimate_pose(match(), orientation, 1_000, motion, 0.5, UncertaintyParams())
        assert estimate.stamp_ns == 1_000 and estimate.map_to_odom is None
        assert estimate.pose.translation == (10.0, 5.0, 0.0)
    assert not estimate.orientation_known


def test_odometry_that_ends_before_the_query_keeps_the_query_stamp():
    held = PoseSample(900, (0.0, 0.0, 0.0), yaw(0.0))
    estimate = estimate_pose(match(), yaw(0.0), 1_000, (held, held, 0.0), 0.5, UncertaintyParams())
    assert estimate.stamp_ns == 1_000


def test_ambiguity_rises_as_the_margin_shrinks():
    assert ambiguity(1.0, 0.5) == 0.0
    assert ambiguity(0.25, 0.5) == pytest.approx(0.5)
    assert ambiguity(0.0, 0.5) == 1.0
    assert ambiguity(math.nan, 0.5) == 1.0
    assert ambiguity(0.1, 0.0) == 0.0


def test_the_stddev_grows_with_ambiguity_and_with_distance_driven():
    params = UncertaintyParams(keyframe_stddev_m=2.0, odom_drift=0.1, unconfident_inflation=10.0)
    margins = [2.0, 0.5, 0.4, 0.2, 0.0, math.nan]
    stddevs = [position_stddev(match(margin=m), 0.5, 0.0, params) for m in margins]
    assert stddevs[0] == stddevs[1] == pytest.approx(2.0)
    assert all(a < b for a, b in pairwise(stddevs[1:-1]))
    assert stddevs[-1] == stddevs[-2] == pytest.approx(20.0)
    assert position_stddev(match(), 0.5, 30.0, params) == pytest.approx(math.hypot(2.0, 3.0))


def test_with_tracking_the_stddev_is_the_route_filter_spread_in_quadrature():
    params = UncertaintyParams(keyframe_stddev_m=1.0, odom_drift=0.0)
    assert position_stddev(match(margin=0.0, spread_m=4.0), 0.5, 0.0, params) == pytest.approx(math.hypot(1.0, 4.0))


def test_without_tracking_the_keyframe_spacing_enters_as_a_uniform_error():
    params = UncertaintyParams(keyframe_stddev_m=1.0, odom_drift=0.0)
    sparse = MatchResult(**{**match().__dict__, "keyframe_spacing_m": 12.0})
    assert position_stddev(sparse, 0.5, 0.0, params) == pytest.approx(math.hypot(1.0, 12.0 / math.sqrt(12.0)))


def test_past_the_map_and_behind_a_growing_map_s_frontier_the_stddev_grows_by_that_distance():
    params = UncertaintyParams(keyframe_stddev_m=1.0, odom_drift=0.0)
    tracked = MatchResult(**{**match(margin=0.0, spread_m=2.0).__dict__, "off_map_m": 6.0})
    assert position_stddev(tracked, 0.5, 0.0, params) == pytest.approx(math.sqrt(1.0 + 4.0 + 36.0))
    assert position_stddev(tracked, 0.5, 0.0, params, frontier_m=30.0) == pytest.approx(math.sqrt(41.0 + 900.0))
    estimate = estimate_pose(tracked, yaw(0.0), 1_000, None, 0.5, params, frontier_m=30.0)
    assert set(estimate.terms) == {"drift", "frontier", "keyframe", "spread", "off_map", "spacing"}


def test_with_tracking_the_keyframe_spacing_enters_too_the_peak_is_one_grid_cell():
    params = UncertaintyParams(keyframe_stddev_m=1.0, odom_drift=0.0)
    tracked = MatchResult(**{**match(spread_m=2.0).__dict__, "keyframe_spacing_m": 6.0})
    assert position_stddev(tracked, 0.5, 0.0, params) == pytest.approx(math.sqrt(1.0 + 4.0 + 3.0))


def test_a_tracked_pose_is_the_route_at_the_peak_and_is_carried_only_by_newer_odometry():
    tracked = MatchResult(**{**match(spread_m=1.0).__dict__, "route_position": (11.5, 5.0, 0.0)})
    then = PoseSample(1_000, (0.0, 0.0, 0.0), yaw(0.0))
    now = PoseSample(1_500, (2.0, 0.0, 0.0), yaw(0.0))
    carried = estimate_pose(tracked, yaw(0.0), 1_000, (then, now, 2.0), 0.5, UncertaintyParams())
    assert carried.carried and carried.pose.translation == pytest.approx((13.5, 5.0, 0.0))
    held = estimate_pose(tracked, yaw(0.0), 2_000, (now, now, 0.0), 0.5, UncertaintyParams())  # odometry older
    assert not held.carried and held.stamp_ns == 2_000


# ----------------------------------------------------------------------------- the covariance's ellipse


@pytest.mark.parametrize(("angle", "expected"), [(0.3, 0.3), (-2.0, -2.0), (math.pi, math.pi)])
def test_the_heading_of_a_rotation_is_its_yaw(angle, expected):
    assert heading(yaw(angle)) == pytest.approx(expected)


def test_the_heading_ignores_roll_and_pitch_and_is_unknown_pointing_straight_up():
    rolled = RigidTransform((0.0, 0.0, 0.0), yaw(1.0)).compose(RigidTransform((0.0, 0.0, 0.0), (0.3, 0.0, 0.0, 0.954)))
    assert heading(rolled.rotation) == pytest.approx(1.0)
    pitched_up = (0.0, -math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4))  # x axis turned onto +z
    assert heading(pitched_up) is None


@given(st.floats(0.1, 50.0), st.floats(0.1, 50.0), angles)
def test_the_ellipse_has_its_axes_along_and_across_the_route(along, cross, angle):
    xx, xy, yy = PositionUncertainty(along, cross, angle).covariance()
    direction = (math.cos(angle), math.sin(angle))
    normal = (-direction[1], direction[0])

    def variance(u):  # the covariance's variance in direction u: u^T C u
        return xx * u[0] ** 2 + 2.0 * xy * u[0] * u[1] + yy * u[1] ** 2

    assert variance(direction) == pytest.approx(along**2, rel=1e-9)
    assert variance(normal) == pytest.approx(cross**2, rel=1e-9)
    assert xx * direction[0] * normal[0] + xy * (direction[0] * normal[1] + direction[1] * normal[0]) + (
        yy * direction[1] * normal[1]
    ) == pytest.approx(0.0, abs=1e-9 * along**2)  # the two axes are uncorrelated
    assert xx * yy - xy * xy > 0.0  # positive definite


def test_a_route_along_a_diagonal_correlates_x_and_y():
    xx, xy, yy = PositionUncertainty(5.0, 1.0, math.pi / 4).covariance()
    assert xx == pytest.approx(13.0) and yy == pytest.approx(13.0) and xy == pytest.approx(12.0)
    assert PositionUncertainty(5.0, 1.0, 0.0).covariance() == pytest.approx((25.0, 0.0, 1.0))
    assert PositionUncertainty(5.0, 1.0, None).covariance() == (25.0, 0.0, 25.0)  # no heading: a circle


def test_across_the_route_only_the_terms_that_are_not_along_it_count():
    terms = {"keyframe": 1.0, "drift": 0.5, "spread": 4.0, "spacing": 1.5, "off_map": 2.0, "frontier": 3.0}
    confident = position_uncertainty(terms, True, 0.7)
    assert confident.along_m == pytest.approx(math.hypot(*terms.values()))
    assert confident.cross_m == pytest.approx(math.hypot(1.0, 0.5)) and confident.heading == 0.7
    for unsure in (position_uncertainty(terms, False, 0.7), position_uncertainty(terms, True, None)):
        assert unsure.along_m == unsure.cross_m == confident.along_m and unsure.heading is None


def test_a_confident_tracked_pose_is_an_ellipse_along_the_keyframe_s_heading():
    params = UncertaintyParams(keyframe_stddev_m=1.0, odom_drift=0.1)
    tracked = MatchResult(**{**match(spread_m=4.0).__dict__, "keyframe_spacing_m": 6.0, "route_position": (10.0, 5.0, 0.0)})
    then = PoseSample(1_000, (0.0, 0.0, 0.0), yaw(0.0))
    now = PoseSample(1_500, (2.0, 0.0, 0.0), yaw(0.0))
    estimate = estimate_pose(tracked, yaw(math.pi / 2), 1_000, (then, now, 2.0), 0.5, params)  # the route runs +y
    assert estimate.uncertainty.heading == pytest.approx(math.pi / 2)
    assert estimate.uncertainty.cross_m == pytest.approx(math.hypot(1.0, 0.2))  # the keyframe and 2 m of drift
    assert estimate.position_stddev_m == pytest.approx(math.sqrt(1.0 + 0.04 + 16.0 + 3.0))
    xx, xy, yy = estimate.uncertainty.covariance()
    assert yy == pytest.approx(estimate.position_stddev_m**2) and xx == pytest.approx(1.04) and xy == pytest.approx(0.0)
    lost = estimate_pose(replace(tracked, confident=False), yaw(math.pi / 2), 1_000, (then, now, 2.0), 0.5, params)
    assert lost.uncertainty.cross_m == lost.uncertainty.along_m == estimate.position_stddev_m  # every direction
    unknown = estimate_pose(tracked, None, 1_000, None, 0.5, params)  # an older map: no heading to lie along
    assert unknown.uncertainty.heading is None and unknown.uncertainty.cross_m == unknown.uncertainty.along_m
