"""One jump of the planning model (ROBOT_FACTS §10a), vectorised over numpy arrays.

A jump starts at landing ``(xp, zp)``, is launched at angle ``theta`` (rad) and ends at landing ``(x, z)``.
With the virtual horizontal distance ``a = x - xp + dx_foot`` and rise ``b = z - zp + dz_foot`` (m) the flight
time is ``t = sqrt((2/g)(a tan(theta) - b))`` and the launch speed ``v = (a / cos(theta) - r) / t``: the landing
pair and the angle fix the whole jump.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.config import PlannerModel
from shared.flight import FlightModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class JumpModel:
    """Constants of one jump, derived from :class:`~shared.config.PlannerModel`.

    Offsets are hip → point, subtracted from the hip position as in ROBOT_FACTS §10a (m); limits in s, m/s, rad.
    """

    g: float
    r: float
    dx_foot: float
    dz_foot: float
    dx_knee: float
    dz_knee: float
    t_min: float
    t_max: float
    v_min: float
    v_max: float
    th_min: float
    th_max: float

    @classmethod
    def from_config(cls, pm: PlannerModel) -> JumpModel:
        """Derive foot and knee offsets from the flight posture and the planner's 0.17/0.16 link pair."""
        fm = FlightModel.from_config(pm)  # gravity, take-off radius and the foot's offset: the one flight model
        thf = math.radians(pm.flight_theta_deg)
        l1, l2, rf = pm.knee_l1_m, pm.knee_l2_m, pm.flight_r_m
        alpha = math.acos((l2**2 - l1**2 - rf**2) / (-2.0 * l1 * rf))
        gamma = alpha - (thf - math.pi / 2.0)
        return cls(g=fm.g_mps2, r=fm.takeoff_r_m, dx_foot=fm.foot_dx_m, dz_foot=fm.foot_dz_m,
                   dx_knee=l1 * math.sin(gamma), dz_knee=l1 * math.cos(gamma),
                   t_min=pm.t_min_s, t_max=pm.t_max_s, v_min=pm.v_min_mps, v_max=pm.v_max_mps,
                   th_min=math.radians(pm.theta_min_deg), th_max=math.radians(pm.theta_max_deg))

    @property
    def knee_dx(self) -> float:
        """Knee minus foot, horizontal, in flight (m; negative: the knee trails)."""
        return self.dx_foot - self.dx_knee

    @property
    def knee_dz(self) -> float:
        """Knee minus foot, vertical, in flight (m)."""
        return self.dz_foot - self.dz_knee


@dataclass(frozen=True)
class Edge:
    """An obstacle edge a jump may cross: at ``x_m``, to be cleared at ``height_m`` (H + Mv) by foot or knee."""

    x_m: float
    height_m: float
    is_front: bool
    obstacle: int


def flight(jm: JumpModel, xp: ArrayLike, zp: ArrayLike, x: ArrayLike, z: ArrayLike, *,
           theta: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Flight time (s) and launch speed (m/s) of the jump ``(xp, zp) -> (x, z)`` at angle ``theta`` (rad).

    Where the landing lies on or below the launch line the time is NaN.
    """
    a = np.asarray(x) - np.asarray(xp) + jm.dx_foot
    b = np.asarray(z) - np.asarray(zp) + jm.dz_foot
    th = np.asarray(theta, dtype=float)
    s = (2.0 / jm.g) * (a * np.tan(th) - b)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.sqrt(np.where(s > 0.0, s, np.nan))
        v = (a / np.cos(th) - jm.r) / t
    return t, v


def point_height(jm: JumpModel, xp: ArrayLike, zp: ArrayLike, *, theta: ArrayLike, v: ArrayLike,
                 x_at: ArrayLike, knee: bool) -> FloatArray:
    """Height (m) of the foot (or the knee) when it passes ``x_at``; the crossing time may be negative."""
    th = np.asarray(theta, dtype=float)
    dx, dz = (jm.dx_knee, jm.dz_knee) if knee else (jm.dx_foot, jm.dz_foot)
    x0 = np.asarray(xp) + jm.r * np.cos(th) - dx
    z0 = np.asarray(zp) + jm.r * np.sin(th) - dz
    vx = np.asarray(v) * np.cos(th)
    tau = (np.asarray(x_at) - x0) / vx
    return z0 + np.asarray(v) * np.sin(th) * tau - 0.5 * jm.g * tau**2


def margins(jm: JumpModel, xp: ArrayLike, zp: ArrayLike, x: ArrayLike, z: ArrayLike, *, theta: ArrayLike,
            edges: tuple[Edge, ...]) -> FloatArray:
    """Constraint margins of the jump, each ``>= 0`` when satisfied (stacked on the last axis).

    Order: ``t - t_min``, ``t_max - t`` (s), ``v - v_min``, ``v_max - v`` (m/s), then one clearance margin (m)
    per crossed edge. A landing on or below the launch line (NaN time) gives ``-inf`` margins.
    """
    t, v = flight(jm, xp, zp, x, z, theta=theta)
    cols = [t - jm.t_min, jm.t_max - t, v - jm.v_min, jm.v_max - v]
    cols += [point_height(jm, xp, zp, theta=theta, v=v, x_at=e.x_m, knee=not e.is_front) - e.height_m for e in edges]
    out = np.stack(np.broadcast_arrays(*cols), axis=-1)
    return np.where(np.isnan(out), -np.inf, out)
