"""The planner's ballistic model of one jump's flight (ROBOT_FACTS §10a), for the tools that draw or chain plans.

From the take-off contact ``(x, z)`` the hip is ``planner.takeoff_r_m`` along the launch angle theta and the foot
hangs at the flight posture (``planner.flight_r_m`` at ``planner.flight_theta_deg``); the foot then flies at the
launch speed v along theta and falls at ``planner.g_mps2``.  The planner's vectorised optimiser
(``services/planner/jump.py``) solves the same model for the launch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.config import PlannerModel


@dataclass(frozen=True, slots=True)
class FlightModel:
    """The model's constants: gravity (m/s^2), take-off radius (m) and the foot's offset from the hip (m)."""

    g_mps2: float
    takeoff_r_m: float
    foot_dx_m: float
    foot_dz_m: float

    @classmethod
    def from_config(cls, pm: PlannerModel) -> FlightModel:
        thf = math.radians(pm.flight_theta_deg)
        return cls(pm.g_mps2, pm.takeoff_r_m, pm.flight_r_m * math.cos(thf), pm.flight_r_m * math.sin(thf))

    def lift_off(self, x_m: float, z_m: float, theta_rad: float) -> tuple[float, float]:
        """Where the foot's flight begins for a take-off contact at (``x_m``, ``z_m``) launched at ``theta_rad``."""
        return (x_m + self.takeoff_r_m * math.cos(theta_rad) - self.foot_dx_m,
                z_m + self.takeoff_r_m * math.sin(theta_rad) - self.foot_dz_m)

    def landing_x(self, x_m: float, theta_rad: float, v_mps: float, t_s: float) -> float:
        """The foot's x (m) after a flight of ``t_s`` from the contact at ``x_m`` (the next contact of a plan)."""
        return self.lift_off(x_m, 0.0, theta_rad)[0] + v_mps * t_s * math.cos(theta_rad)

    def arc(self, x_m: float, z_m: float, theta_rad: float, v_mps: float,
            t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The foot's flight at the times ``t_s`` (s from lift-off): x = x0 + v t cos, z = z0 + v t sin - g t^2 / 2."""
        x0, z0 = self.lift_off(x_m, z_m, theta_rad)
        return (x0 + v_mps * math.cos(theta_rad) * t_s,
                z0 + v_mps * math.sin(theta_rad) * t_s - 0.5 * self.g_mps2 * t_s * t_s)
