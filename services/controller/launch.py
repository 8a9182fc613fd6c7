"""The launch: the desired speed (the plan's, or the thesis feedback's) and the exertion force of a launch model.

A :class:`LaunchModel` turns a jump and the launch speed wanted along the leg into the force frozen on entry
to EXERTION; ``control.launch_model`` picks one: ``energy`` (the thesis, :class:`EnergyLaunch`) or ``table``
(identified, :class:`LaunchTable`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Protocol

from services.controller.plans import Jump
from shared.config import RobotConfig


class LaunchModel(Protocol):
    def force_n(self, jump: Jump, v_mps: float, stroke_m: float) -> float:
        """Exertion force (N) along the leg that launches ``jump`` at ``v_mps`` from a ``stroke_m`` push."""
        ...


@dataclass(frozen=True, slots=True)
class EnergyLaunch:
    """The thesis' model: the push's work gives the launch energy, ``F = m v^2 / (2 d)``."""

    mass_kg: float

    def force_n(self, jump: Jump, v_mps: float, stroke_m: float) -> float:
        return self.mass_kg * v_mps * v_mps / (2.0 * stroke_m)


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """Piecewise-linear y(x) through ascending ``xs``, held constant beyond the ends."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect.bisect_right(xs, x) - 1
    w = (x - xs[i]) / (xs[i + 1] - xs[i])
    return ys[i] + w * (ys[i + 1] - ys[i])


@dataclass(frozen=True, slots=True)
class LaunchTable:
    """Identified launch model: exertion force (N) for a desired launch speed (m/s) at a planned launch angle
    (deg), by inverting each angle's speed(force) row and interpolating linearly between the angles (held
    constant outside the table).  With tables for other landing heights (``dz_m``, ``v_dz_mps``; the base table
    is the one for dz = 0) the forces of the tables are interpolated at the jump's height difference (held
    outside)."""

    theta_deg: tuple[float, ...]
    force_n_grid: tuple[float, ...]
    v_mps: tuple[tuple[float, ...], ...]
    dz_m: tuple[float, ...] = ()
    v_dz_mps: tuple[tuple[tuple[float, ...], ...], ...] = ()

    @classmethod
    def from_config(cls, robot: RobotConfig) -> LaunchTable:
        t = robot.control.launch_table
        return cls(t.theta_deg, t.force_n, t.v_mps, t.dz_m, t.v_dz_mps)

    def _force(self, v_mps: float, launch_deg: float, table: tuple[tuple[float, ...], ...]) -> float:
        per_angle = tuple(_interp(v_mps, row, self.force_n_grid) for row in table)
        if len(per_angle) == 1:
            return per_angle[0]
        return _interp(launch_deg, self.theta_deg, per_angle)

    def force_for(self, v_mps: float, launch_deg: float, dz_m: float = 0.0) -> float:
        """Force (N) that launches at ``v_mps`` at ``launch_deg`` (180 deg - staging angle) onto a landing
        ``dz_m`` above the take-off."""
        if not self.dz_m:
            return self._force(v_mps, launch_deg, self.v_mps)
        heights = sorted([(0.0, self.v_mps), *zip(self.dz_m, self.v_dz_mps, strict=True)])
        return _interp(dz_m, tuple(h for h, _ in heights),
                       tuple(self._force(v_mps, launch_deg, table) for _, table in heights))

    def force_n(self, jump: Jump, v_mps: float, stroke_m: float) -> float:
        return self.force_for(v_mps, 180.0 - jump.theta_s_deg, jump.dz_m)


def launch_model(robot: RobotConfig) -> LaunchModel:
    """The model ``control.launch_model`` names."""
    if robot.control.launch_model == "table":
        return LaunchTable.from_config(robot)
    return EnergyLaunch(robot.masses.exertion_mass_kg)


@dataclass(frozen=True, slots=True)
class LandingFeedback:
    """The thesis feedback (ROBOT_FACTS §9), measured on entry to STAGING before ``jump``: the remaining step
    from the measured foot to the planned landing (m), less the leg's own reach at take-off and landing."""

    jump: int
    dx_m: float
    dz_m: float


def thesis_feedback(jump: Jump, k: int, x_now_m: float, r_m: float, flight_r_m: float) -> LandingFeedback:
    """The step still to go for jump ``k`` from ``x_now_m`` (yaw arc - r cos(theta)) with the leg at ``r_m``."""
    dx = abs((jump.x_land_m - x_now_m) - (-r_m * math.cos(jump.theta_s_rad) + flight_r_m * math.cos(jump.theta_f_rad)))
    dz = jump.dz_m - (-r_m * math.sin(jump.theta_s_rad) + flight_r_m * math.sin(jump.theta_f_rad))
    return LandingFeedback(k, dx, dz)


def launch_speed(jump: Jump, feedback: LandingFeedback | None, k: int, *, g_mps2: float,
                 v_min_mps: float) -> tuple[float, bool]:
    """(desired launch speed in m/s, whether it came from the thesis feedback) of jump ``k``."""
    if feedback is None or feedback.jump != k:
        return jump.v_mps, False
    alpha = math.pi - jump.theta_s_rad
    arg = (feedback.dx_m * math.tan(alpha) - feedback.dz_m) / (g_mps2 / 2.0)
    if not arg > 0.0:  # no ballistic solution for this step: keep the plan's speed
        return jump.v_mps, False
    return max(v_min_mps, feedback.dx_m / (math.sqrt(arg) * math.cos(alpha))), True


@dataclass(frozen=True, slots=True)
class Exertion:
    """The launch frozen on entry to EXERTION: speeds (m/s), force (N) along the leg and its (a, b) parts, stroke
    (m), and whether the speed came from the thesis feedback."""

    v_des_mps: float
    v_real_mps: float
    force_n: float
    force_ab_n: tuple[float, float]
    stroke_m: float
    from_feedback: bool


class Launcher:
    """The launch of each jump: the thesis feedback measured on entry to STAGING and the force at EXERTION."""

    def __init__(self, robot: RobotConfig, flight_r_m: float) -> None:
        self._robot = robot
        self._model = launch_model(robot)
        self._flight_r_m = flight_r_m
        self._feedback: LandingFeedback | None = None

    def staged(self, jump: Jump | None, k: int, yaw_rad: float, r_m: float, theta_rad: float) -> None:
        """On entry to STAGING before jump ``k`` (ROBOT_FACTS §9): with ``control.feedback = "thesis"`` measure the
        remaining step from x_now = yaw arc - r cos(theta); ``jump`` None: no jump to correct."""
        self._feedback = None
        if self._robot.control.feedback != "thesis" or jump is None:
            return
        x_now = self._robot.geometry.parkour_length_per_turn_m * yaw_rad / (2.0 * math.pi) - r_m * math.cos(theta_rad)
        self._feedback = thesis_feedback(jump, k, x_now, r_m, self._flight_r_m)

    def exert(self, jump: Jump, k: int, r_m: float, theta_rad: float) -> Exertion:
        """Freeze the launch: d = r_takeoff - r, v with the angle correction, F of the launch model."""
        v_des, from_feedback = launch_speed(jump, self._feedback, k, g_mps2=self._robot.control.g_feedback_mps2,
                                            v_min_mps=self._robot.planner.v_min_mps)
        ratio = math.sin(2.0 * jump.theta_s_rad) / math.sin(2.0 * theta_rad)
        v_real = v_des * math.sqrt(ratio) if ratio > 0.0 else v_des
        stroke = self._robot.triggers.takeoff_r_m - r_m
        force = self._model.force_n(jump, v_real, stroke)
        return Exertion(v_des, v_real, force, (force * math.sin(theta_rad), -force * math.cos(theta_rad)), stroke,
                        from_feedback)
