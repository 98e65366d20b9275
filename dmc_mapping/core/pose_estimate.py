"""From a place match to what a navigation stack reads: the robot's pose in the map frame now,
its uncertainty, and the map→odom correction (REP 105).

A match says "the query image was taken near keyframe K", so the robot's pose at the query stamp
is taken to be K's (the map's odometry pose at K's image stamp). Odometry then carries it to the
newest odometry sample: with ``O_q`` the odometry pose at the query stamp and ``O_now`` the newest,
the pose now is ``K ∘ O_q⁻¹ ∘ O_now`` and the correction is ``map→odom = K ∘ O_q⁻¹``: the same for
every odometry pose, which is what lets tf2 chain it with odom→base. Without odometry, or with a
keyframe whose orientation is unknown (an older live map), the pose is K at the query stamp and no
correction exists.

The position's uncertainty combines, in quadrature, what the node knows about the error; each
term is reported (:attr:`PoseEstimate.terms`), so ``localizer/match`` says what the covariance is
made of:

- ``keyframe_stddev_m``: how far a keyframe's recorded pose lies from the robot at the same place
  on another drive (another lane, another line through a corridor, the map's own pose error): the
  floor of every match, in every direction;
- with tracking, the route filter's spread along the route (``result.spread_m``: for a held track
  the RMS about its peak of the sharpened belief, see ``RouteFilter.peak_rms``; for an unconfident
  one the whole belief's), the keyframe spacing there (``spacing / sqrt(12)``: the belief's peak is
  one grid cell of about that size, the robot anywhere in it), and how far the peak lies past the
  map's end (the pose is held at the end keyframe: a live map that has not reached the robot yet);
- without tracking, the matched keyframe's spacing to its neighbours (the robot is anywhere in
  that keyframe's stretch) and the keyframe term inflated as the match grows ambiguous (its margin
  below ``min_margin``, up to ``unconfident_inflation`` times with no runner-up to compare);
- odometry drift over the distance driven since the query (``odom_drift`` per metre), in every direction;
- while the map grows (a mapper is adding keyframes now), the distance from the belief's peak to
  the newest keyframe (``frontier_m``): a robot mapping as it drives is at that frontier, and a
  track lost there (the place ahead is not mapped yet) is behind it by that much.

A place match on a route is uncertain along it and hardly across it (the road, the rail, the
corridor bound the rest), so a **confident** match's covariance is an ellipse in the map frame,
rotated by the route's heading there (the matched keyframe's recorded heading): along the route
every term in quadrature (:data:`ALONG_TRACK_TERMS` and the others), across it only the terms that
are not along-track. An unconfident match, or one whose keyframe has no heading, gets the whole
in every direction: the robot may be anywhere the belief reaches, round the route's bends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dmc_mapping.core.localization import MatchResult
from dmc_mapping.core.parameters import param, validate_fields
from dmc_mapping.core.rigid_transform import IDENTITY_ROTATION, RigidTransform, heading
from dmc_mapping.core.trajectory import PoseSample


@dataclass(frozen=True)
class UncertaintyParams:
    """The covariance's terms (``core.parameters`` fields; the localizer exposes the first two)."""

    keyframe_stddev_m: float = param(
        1.0, "Position standard deviation (m) of a matched keyframe against the robot at the same place (another "
        "lane, the map's own pose error: set it to the mapping run's GPS error for a GPS-made map); the whole "
        "across the route of a confident match, tracking adds the route filter's spread along it, without "
        "tracking it grows up to unconfident_inflation times (10) as the margin falls below min_margin.",
        min=0.0, max=1.0e6)  # fmt: skip
    odom_drift: float = param(0.05, "Position standard deviation added per metre driven since the query frame "
                              "(odometry drift), in quadrature.", min=0.0, max=10.0)  # fmt: skip
    unconfident_inflation: float = param(10.0, "keyframe_stddev_m multiplier for a match with no margin at all.",
                                         min=1.0, max=1.0e6)  # fmt: skip

    def validate(self) -> None:
        validate_fields(self)


#: the terms that lie along the map's route: the belief is over path position, a keyframe's stretch
#: of route, the route past the map's end, the route behind a growing map's frontier
ALONG_TRACK_TERMS = frozenset({"spread", "spacing", "off_map", "frontier"})


@dataclass(frozen=True)
class PositionUncertainty:
    """The x-y position's standard deviations: ``along_m`` along the route at ``heading`` (radians,
    map frame, REP 103), ``cross_m`` across it; ``heading`` None: ``along_m`` in every direction."""

    along_m: float
    cross_m: float
    heading: float | None = None

    def covariance(self) -> tuple[float, float, float]:
        """(xx, xy, yy) of the 2x2 covariance: the ellipse of ``along_m`` x ``cross_m`` turned to ``heading``."""
        along, cross = self.along_m**2, self.cross_m**2
        if self.heading is None:
            return along, 0.0, along
        c, s = math.cos(self.heading), math.sin(self.heading)
        return along * c * c + cross * s * s, (along - cross) * c * s, along * s * s + cross * c * c


@dataclass(frozen=True)
class PoseEstimate:
    stamp_ns: int  # the newest odometry stamp the match was carried to, else the query's
    pose: RigidTransform  # the robot (odometry child frame) in the map frame
    map_to_odom: RigidTransform | None  # None without odometry or without the keyframe's orientation
    uncertainty: PositionUncertainty
    orientation_known: bool
    terms: dict[str, float] = field(default_factory=dict)  # the standard deviations combined (metres)
    carried: bool = False  # composed with odometry from the query stamp to the newest sample

    @property
    def position_stddev_m(self) -> float:
        """The largest standard deviation of the position (along the route, or in every direction)."""
        return self.uncertainty.along_m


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
    terms = {"drift": params.odom_drift * abs(travelled_m), "frontier": abs(frontier_m),
             "spacing": result.keyframe_spacing_m / math.sqrt(12.0)}  # fmt: skip
    if math.isfinite(result.spread_m):
        terms.update(keyframe=params.keyframe_stddev_m, spread=result.spread_m, off_map=result.off_map_m)
    else:
        inflation = 1.0 + (params.unconfident_inflation - 1.0) * ambiguity(result.margin, min_margin)
        terms.update(keyframe=params.keyframe_stddev_m * inflation)
    return terms


def position_uncertainty(terms: dict[str, float], confident: bool, route_heading: float | None) -> PositionUncertainty:
    """The terms combined (see the module docstring): along the route all of them in quadrature;
    across it, for a confident match with a known ``route_heading``, only those not along-track."""
    along = math.hypot(*terms.values())
    if not confident or route_heading is None:
        return PositionUncertainty(along, along)
    cross = math.hypot(*(value for name, value in terms.items() if name not in ALONG_TRACK_TERMS))
    return PositionUncertainty(along, cross, route_heading)


def position_stddev(result: MatchResult, min_margin: float, travelled_m: float, params: UncertaintyParams,
                    frontier_m: float = 0.0) -> float:  # fmt: skip
    """The estimate's largest position standard deviation (metres): :func:`stddev_terms` in quadrature."""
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
    the route at the belief's peak (``result.route_position``), with the matched keyframe's heading,
    which is also the route's direction the covariance's ellipse lies along."""
    position = result.route_position if result.route_position is not None else result.position
    if keyframe_orientation is not None:
        try:
            keyframe = RigidTransform(position, keyframe_orientation)
        except ValueError:  # a zero quaternion in an old map: the orientation is unknown after all
            keyframe_orientation = None
    route_heading = heading(keyframe.rotation) if keyframe_orientation is not None else None
    if keyframe_orientation is None or motion is None:
        terms = stddev_terms(result, min_margin, 0.0, params, frontier_m)
        keyframe = RigidTransform(position, keyframe_orientation or IDENTITY_ROTATION)
        return PoseEstimate(query_stamp_ns, keyframe, None, position_uncertainty(terms, result.confident, route_heading),
                            keyframe_orientation is not None, terms)  # fmt: skip
    then, newest, travelled = motion
    odom_then = RigidTransform(then.position, then.orientation)  # a Trajectory's poses: unit quaternions
    odom_now = RigidTransform(newest.position, newest.orientation)
    map_to_odom = keyframe.compose(odom_then.inverse())
    terms = stddev_terms(result, min_margin, travelled, params, frontier_m)
    stamp_ns = max(newest.stamp_ns, query_stamp_ns)  # odometry that ends before the query holds its last pose
    return PoseEstimate(stamp_ns, map_to_odom.compose(odom_now), map_to_odom,
                        position_uncertainty(terms, result.confident, route_heading), True, terms,
                        carried=newest.stamp_ns >= query_stamp_ns)  # fmt: skip
