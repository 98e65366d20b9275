"""From a place match to what a navigation stack reads: the robot's pose in the map frame now,
its uncertainty, and the map→odom correction (REP 105).

A match says "the query image was taken near keyframe K", so the robot's pose at the query stamp
is taken to be K's (the map's odometry pose at K's image stamp). Odometry then carries it to the
newest odometry sample: with ``O_q`` the odometry pose at the query stamp and ``O_now`` the newest,
the pose now is ``K ∘ O_q⁻¹ ∘ O_now`` and the correction is ``map→odom = K ∘ O_q⁻¹``: the same for
every odometry pose, which is what lets tf2 chain it with odom→base. Without odometry, or with a
keyframe whose orientation is unknown (an older live map), the pose is K at the query stamp and no
correction exists.

The position standard deviation combines, in quadrature, what the node knows about the error:

- ``keyframe_stddev_m``: how far a keyframe's recorded pose lies from the robot at the same place
  on another drive (another lane, another line through a corridor): the floor of every match;
- with tracking, the route filter's spread along the route (its belief already weighs ambiguous
  matches; the pose is the route between the keyframes at the belief's peak, so the keyframe
  spacing enters through the belief's grid), and how far the peak lies past the map's end (the
  pose is held at the end keyframe: a live map that has not reached the robot yet);
- without tracking, the matched keyframe's spacing to its neighbours (the robot is anywhere in
  that keyframe's stretch: a uniform error of std ``spacing / sqrt(12)``) and the keyframe term
  inflated as the match grows ambiguous (its margin below ``min_margin``, up to
  ``unconfident_inflation`` times with no runner-up to compare);
- odometry drift over the distance driven since the query (``odom_drift`` per metre);
- while the map grows (a mapper is adding keyframes now), the distance from the belief's peak to
  the newest keyframe (``frontier_m``): a robot mapping as it drives is at that frontier, and a
  track lost there (the place ahead is not mapped yet) is behind it by that much.

Each term is reported (:attr:`PoseEstimate.terms`), so ``localizer/match`` says what the
covariance is made of.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dmc_mapping.core.localization import MatchResult
from dmc_mapping.core.parameters import param, validate_fields
from dmc_mapping.core.rigid_transform import IDENTITY_ROTATION, RigidTransform
from dmc_mapping.core.trajectory import PoseSample


@dataclass(frozen=True)
class UncertaintyParams:
    """The covariance's terms (``core.parameters`` fields; the localizer exposes the first two)."""

    keyframe_stddev_m: float = param(
        5.0, "Position standard deviation (m) of a matched keyframe against the robot; tracking adds the "
        "route filter's spread in quadrature, without tracking it grows up to unconfident_inflation times "
        "(10) as the margin falls below min_margin.", min=0.0, max=1.0e6)  # fmt: skip
    odom_drift: float = param(0.05, "Position standard deviation added per metre driven since the query frame "
                              "(odometry drift), in quadrature.", min=0.0, max=10.0)  # fmt: skip
    unconfident_inflation: float = param(10.0, "keyframe_stddev_m multiplier for a match with no margin at all.",
                                         min=1.0, max=1.0e6)  # fmt: skip

    def validate(self) -> None:
        validate_fields(self)


@dataclass(frozen=True)
class PoseEstimate:
    stamp_ns: int  # the newest odometry stamp the match was carried to, else the query's
    pose: RigidTransform  # the robot (odometry child frame) in the map frame
    map_to_odom: RigidTransform | None  # None without odometry or without the keyframe's orientation
    position_stddev_m: float
    orientation_known: bool
    terms: dict[str, float] = field(default_factory=dict)  # the standard deviations combined (metres)
    carried: bool = False  # composed with odometry from the query stamp to the newest sample


def ambiguity(margin: float, min_margin: float) -> float:
    """0 for a match whose margin reaches ``min_margin``, rising linearly to 1 at margin 0 or when
    there is no runner-up to measure a margin against (nan)."""
    if not math.isfinite(margin):
        return 1.0
    if min_margin <= 0.0:
        return 0.0
    return min(max(1.0 - margin / min_margin, 0.0), 1.0)


def stddev_terms(result: MatchResult, min_margin: float, travelled_m: float, params: UncertaintyParams,
                 frontier_m: float = 0.0) -> dict[str, float]:  # fmt: skip
    """The standard deviations (metres) the position's combines, as the module docstring explains."""
    terms = {"drift": params.odom_drift * abs(travelled_m), "frontier": abs(frontier_m)}
    if math.isfinite(result.spread_m):
        terms.update(keyframe=params.keyframe_stddev_m, spread=result.spread_m, off_map=result.off_map_m)
    else:
        inflation = 1.0 + (params.unconfident_inflation - 1.0) * ambiguity(result.margin, min_margin)
        terms.update(keyframe=params.keyframe_stddev_m * inflation, spacing=result.keyframe_spacing_m / math.sqrt(12.0))
    return terms


def position_stddev(result: MatchResult, min_margin: float, travelled_m: float, params: UncertaintyParams,
                    frontier_m: float = 0.0) -> float:  # fmt: skip
    """The estimate's position standard deviation (metres): :func:`stddev_terms` in quadrature."""
    return math.hypot(*stddev_terms(result, min_margin, travelled_m, params, frontier_m).values())


def estimate_pose(
    result: MatchResult,
    keyframe_orientation: tuple[float, float, float, float] | None,
    query_stamp_ns: int,
    motion: tuple[PoseSample, PoseSample, float] | None,
    min_margin: float,
    params: UncertaintyParams,
    frontier_m: float = 0.0,
) -> PoseEstimate:
    """The robot's pose now from a match. ``motion``: (odometry pose at the query stamp, newest
    odometry pose, metres driven between them; a Trajectory's, so unit quaternions), None without
    odometry around the query; ``frontier_m``: see the module docstring. With tracking the place is
    the route at the belief's peak (``result.route_position``), with the matched keyframe's heading."""
    position = result.route_position if result.route_position is not None else result.position
    if keyframe_orientation is not None:
        try:
            keyframe = RigidTransform(position, keyframe_orientation)
        except ValueError:  # a zero quaternion in an old map: the orientation is unknown after all
            keyframe_orientation = None
    if keyframe_orientation is None or motion is None:
        terms = stddev_terms(result, min_margin, 0.0, params, frontier_m)
        keyframe = RigidTransform(position, keyframe_orientation or IDENTITY_ROTATION)
        return PoseEstimate(query_stamp_ns, keyframe, None, math.hypot(*terms.values()),
                            keyframe_orientation is not None, terms)  # fmt: skip
    then, newest, travelled = motion
    odom_then = RigidTransform(then.position, then.orientation)  # a Trajectory's poses: unit quaternions
    odom_now = RigidTransform(newest.position, newest.orientation)
    map_to_odom = keyframe.compose(odom_then.inverse())
    terms = stddev_terms(result, min_margin, travelled, params, frontier_m)
    stamp_ns = max(newest.stamp_ns, query_stamp_ns)  # odometry that ends before the query holds its last pose
    return PoseEstimate(stamp_ns, map_to_odom.compose(odom_now), map_to_odom, math.hypot(*terms.values()), True,
                        terms, carried=newest.stamp_ns >= query_stamp_ns)  # fmt: skip
