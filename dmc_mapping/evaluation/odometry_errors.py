"""Odometry with the errors a real robot's has, for honest tracking figures.

The route filter moves its belief by the odometry's distance, so tracking figures measured with
exact odometry (a frame folder's index, a synthetic bag's ground truth) flatter it: with exact
steps the motion model alone nearly determines the place once acquired. These errors are seeded,
so a figure can be reproduced:

- ``scale``: every step is ``1 + scale`` times as long (wheel radius, a map whose path is longer);
- ``noise``: white noise on every step, standard deviation ``noise`` (metres, or frames for a
  folder), so the path length random-walks as wheel odometry's does;
- ``drift_deg_per_100m``: a heading error growing with the distance driven (poses only), so the
  odometry's positions bend away from the route;
- ``drop``: this share of the samples never arrives (a frame without odometry at all).

Pure numpy: ``evaluate localization`` degrades a folder's frame steps or a bag's odometry, ``evaluate
live-localization`` the odometry it replays to the node.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dmc_mapping.core.rigid_transform import RigidTransform
from dmc_mapping.core.trajectory import PoseSample


@dataclass(frozen=True)
class OdometryErrors:
    scale: float = 0.0
    noise: float = 0.0
    drift_deg_per_100m: float = 0.0
    drop: float = 0.0
    seed: int = 0

    def validate(self) -> None:
        for name in ("scale", "noise", "drift_deg_per_100m", "drop"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"odometry {name} must be finite, got {getattr(self, name)}")
        if self.scale <= -1.0:
            raise ValueError(f"odometry scale error {self.scale} must be > -1 (a step must keep its direction)")
        if self.noise < 0.0:
            raise ValueError(f"odometry noise {self.noise} must be >= 0")
        if not 0.0 <= self.drop < 1.0:
            raise ValueError(f"odometry drop share {self.drop} must lie in [0, 1)")

    @property
    def exact(self) -> bool:
        return self.scale == 0.0 and self.noise == 0.0 and self.drift_deg_per_100m == 0.0 and self.drop == 0.0

    def describe(self) -> str:
        if self.exact:
            return "exact"
        parts = [f"scale {self.scale:+.1%}"] if self.scale else []
        parts += [f"noise {self.noise:g} per step"] if self.noise else []
        parts += [f"drift {self.drift_deg_per_100m:g} deg/100 m"] if self.drift_deg_per_100m else []
        parts += [f"{self.drop:.0%} dropped"] if self.drop else []
        return ", ".join(parts) + f" (seed {self.seed})"


def degrade_path(path: Sequence[float], errors: OdometryErrors) -> np.ndarray:
    """A 1-D path (e.g. frame indices) with scale error and step noise; dropped samples are NaN.
    Heading drift needs poses: refused here."""
    errors.validate()
    if errors.drift_deg_per_100m:
        raise ValueError("odometry drift bends a route in the plane: it needs poses, not a path of frame steps")
    path = np.asarray(path, dtype=np.float64)
    if path.size == 0:
        return path
    rng = np.random.default_rng(errors.seed)
    steps = np.diff(path) * (1.0 + errors.scale) + rng.normal(0.0, errors.noise, path.size - 1) * (errors.noise > 0)
    degraded = path[0] + np.concatenate([[0.0], np.cumsum(steps)])
    dropped = rng.random(path.size) < errors.drop
    dropped[0] = False
    degraded[dropped] = np.nan
    return degraded


def _yaw_quaternion(angle: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(angle / 2.0), math.cos(angle / 2.0))


def degrade_poses(samples: Sequence[PoseSample], errors: OdometryErrors) -> list[PoseSample]:
    """Poses in stamp order with the errors applied to every step (in the plane; z follows the
    scale); dropped samples are left out (never the first)."""
    errors.validate()
    if not samples:
        return []
    rng = np.random.default_rng(errors.seed)
    first = samples[0]
    out = [first]
    position = np.asarray(first.position, dtype=np.float64)
    travelled = 0.0
    drift_per_m = math.radians(errors.drift_deg_per_100m) / 100.0
    for previous, sample in itertools.pairwise(samples):
        step = np.asarray(sample.position, dtype=np.float64) - np.asarray(previous.position, dtype=np.float64)
        travelled += float(np.linalg.norm(step))
        heading_error = drift_per_m * travelled
        cos, sin = math.cos(heading_error), math.sin(heading_error)
        step = (1.0 + errors.scale) * np.array([cos * step[0] - sin * step[1], sin * step[0] + cos * step[1], step[2]])
        if errors.noise > 0.0:
            step[:2] += rng.normal(0.0, errors.noise, 2)
        position = position + step
        keep = rng.random() >= errors.drop
        if keep:
            rotation = RigidTransform((0.0, 0.0, 0.0), _yaw_quaternion(heading_error)).compose(
                RigidTransform((0.0, 0.0, 0.0), sample.orientation)).rotation  # fmt: skip
            out.append(PoseSample(sample.stamp_ns, (float(position[0]), float(position[1]), float(position[2])),
                                  rotation))  # fmt: skip
    return out


def add_odometry_arguments(parser) -> None:  # an argparse parser or group
    """The command-line options of :class:`OdometryErrors` (``evaluate localization``, ``live-localization``)."""
    parser.add_argument("--odom-scale", type=float, default=0.0,
                        help="odometry scale error: every step 1 + this as long (0.05: 5 %% long)")
    parser.add_argument("--odom-noise", type=float, default=0.0,
                        help="white noise on every odometry step, std (metres; frames for image folders)")
    parser.add_argument("--odom-drift", type=float, default=0.0,
                        help="odometry heading drift, degrees per 100 m (bags only)")
    parser.add_argument("--odom-drop", type=float, default=0.0, help="share of odometry samples dropped")
    parser.add_argument("--odom-seed", type=int, default=0, help="seed of the odometry errors")


def odometry_errors_from_args(args) -> OdometryErrors:
    errors = OdometryErrors(scale=args.odom_scale, noise=args.odom_noise, drift_deg_per_100m=args.odom_drift,
                            drop=args.odom_drop, seed=args.odom_seed)  # fmt: skip
    errors.validate()
    return errors
