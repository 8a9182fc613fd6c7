"""Leg and boom kinematics, pure numpy/math, parametrised by the robot config.

Leg plane conventions (ROBOT_FACTS §2): ``a`` points down, ``b`` points backward;
``a = L1 cos q1 + L2 cos(q1+q2)``, ``b = L1 sin q1 + L2 sin(q1+q2)``.  Polar form:
``r = hypot(a, b)``, ``theta = arccos(-b / r)`` in [0, pi]; 90 deg = foot under the hip,
> 90 deg = foot behind the hip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.config import Geometry


@dataclass(frozen=True, slots=True)
class LegGeometry:
    """Link lengths of the leg: thigh ``l1_m`` (hip -> knee) and shank ``l2_m`` (knee -> foot)."""

    l1_m: float
    l2_m: float

    @classmethod
    def from_config(cls, geometry: Geometry) -> LegGeometry:
        return cls(geometry.thigh_length_m, geometry.shank_length_m)


def leg_fk(q1: float, q2: float, leg: LegGeometry) -> tuple[float, float]:
    """Foot offset from the hip in the leg plane: ``(a_down_m, b_back_m)``."""
    q12 = q1 + q2
    return (leg.l1_m * math.cos(q1) + leg.l2_m * math.cos(q12),
            leg.l1_m * math.sin(q1) + leg.l2_m * math.sin(q12))


def leg_polar(q1: float, q2: float, leg: LegGeometry) -> tuple[float, float]:
    """Polar leg state ``(r_m, theta_rad)`` with ``theta = arccos(-b / r)``."""
    a, b = leg_fk(q1, q2, leg)
    r = math.hypot(a, b)
    return r, math.acos(max(-1.0, min(1.0, -b / r)))


def leg_jacobian(q1: float, q2: float, leg: LegGeometry) -> np.ndarray:
    """``d(a, b) / d(q1, q2)`` as a 2x2 array (rows a, b)."""
    s1, c1 = math.sin(q1), math.cos(q1)
    s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
    return np.array([[-leg.l1_m * s1 - leg.l2_m * s12, -leg.l2_m * s12],
                     [leg.l1_m * c1 + leg.l2_m * c12, leg.l2_m * c12]])


def leg_ik(r_m: float, theta_rad: float, leg: LegGeometry) -> tuple[float, float]:
    """Joint targets ``(q1, q2)`` for a polar target (the thesis' ``kinematics_new_frame``).

    ``theta_rad`` may lie outside [0, pi] (the backflip target is shifted by -2 pi).
    """
    l1, l2 = leg.l1_m, leg.l2_m
    c = math.acos((l1 * l1 + l2 * l2 - r_m * r_m) / (2.0 * l1 * l2))
    e = math.acos((r_m * r_m + l2 * l2 - l1 * l1) / (2.0 * r_m * l2))
    return theta_rad - math.pi / 2.0 + (math.pi - c - e), c - math.pi
