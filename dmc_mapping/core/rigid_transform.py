"""Rigid transforms (translation + unit quaternion), the little algebra the localizer's outputs need.

``a.compose(b)`` is ``a ∘ b``: ``b`` expressed in ``a``'s parent frame, as tf2 chains them
(``map→odom ∘ odom→base = map→base``). Pure Python, so the core stays free of tf2 and numpy here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dmc_mapping.core.trajectory import Quaternion, Vector3, unit_quaternion

IDENTITY_ROTATION: Quaternion = (0.0, 0.0, 0.0, 1.0)


def quaternion_multiply(a: Quaternion, b: Quaternion) -> Quaternion:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def rotate(q: Quaternion, v: Vector3) -> Vector3:
    """``v`` rotated by the unit quaternion ``q``."""
    x, y, z, _ = quaternion_multiply(quaternion_multiply(q, (v[0], v[1], v[2], 0.0)), conjugate(q))
    return (x, y, z)


def conjugate(q: Quaternion) -> Quaternion:
    return (-q[0], -q[1], -q[2], q[3])


def heading(q: Quaternion) -> float | None:
    """The direction (radians, counterclockwise from x, REP 103) the rotation turns the x axis to, in
    the x-y plane: a robot's heading whatever its roll and pitch; None when it points straight up or down."""
    x, y, _ = rotate(q, (1.0, 0.0, 0.0))
    return math.atan2(y, x) if math.hypot(x, y) > 1e-9 else None


@dataclass(frozen=True)
class RigidTransform:
    """A frame's pose in its parent: the child's origin and orientation, in parent coordinates."""

    translation: Vector3 = (0.0, 0.0, 0.0)
    rotation: Quaternion = IDENTITY_ROTATION

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in self.translation):
            raise ValueError(f"not a translation: {self.translation}")
        unit = unit_quaternion(self.rotation)
        if unit is None:
            raise ValueError(f"not a rotation: quaternion {self.rotation}")
        object.__setattr__(self, "rotation", unit)

    def compose(self, other: RigidTransform) -> RigidTransform:
        """``self ∘ other``: ``other`` (given in this transform's child frame) in its parent frame."""
        moved = rotate(self.rotation, other.translation)
        translation = tuple(a + b for a, b in zip(self.translation, moved, strict=True))
        return RigidTransform(translation, quaternion_multiply(self.rotation, other.rotation))  # type: ignore[arg-type]

    def inverse(self) -> RigidTransform:
        inverse_rotation = conjugate(self.rotation)
        back = rotate(inverse_rotation, self.translation)
        return RigidTransform((-back[0], -back[1], -back[2]), inverse_rotation)
