"""The polar leg state the controller's triggers read, and two small numeric helpers."""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.config import RobotConfig
from shared.errors import ConfigError
from shared.kinematics import LegGeometry
from shared.messages import ControllerState as State


@dataclass(frozen=True, slots=True)
class LegSample:
    """Polar leg state of one tick: r (m), theta (rad), foot speed (m/s), Jacobian d(a, b)/d(q1, q2)."""

    r_m: float
    theta_rad: float
    speed_mps: float
    j00: float
    j01: float
    j10: float
    j11: float

    def jt_force(self, fa: float, fb: float) -> tuple[float, float]:
        """The joint torques ``tau = J(q)^T F`` (Nm) of the foot force (``fa``, ``fb``) (N) at this sample."""
        return (self.j00 * fa + self.j10 * fb, self.j01 * fa + self.j11 * fb)


def leg_sample(q1: float, q2: float, qd1: float, qd2: float, *, l1: float, l2: float) -> LegSample:
    """r, theta = arccos(-b/r), |J q_dot| and J from joint angles (rad), velocities (rad/s), links (m)."""
    s1, c1 = math.sin(q1), math.cos(q1)
    q12 = q1 + q2
    s12, c12 = math.sin(q12), math.cos(q12)
    a = l1 * c1 + l2 * c12
    b = l1 * s1 + l2 * s12
    r = math.sqrt(a * a + b * b)
    j01 = -l2 * s12
    j00 = -l1 * s1 + j01
    j11 = l2 * c12
    j10 = l1 * c1 + j11
    va = j00 * qd1 + j01 * qd2
    vb = j10 * qd1 + j11 * qd2
    cos_t = -b / r
    theta = math.acos(1.0 if cos_t > 1.0 else -1.0 if cos_t < -1.0 else cos_t)
    return LegSample(r, theta, math.sqrt(va * va + vb * vb), j00, j01, j10, j11)


def toward(value: float, goal: float, step: float) -> float:
    """``value`` moved toward ``goal`` by at most ``step`` (>= 0)."""
    return value + min(step, max(-step, goal - value))


def finite(*values: float) -> bool:
    """True when no value is NaN or +-inf."""
    return all(v - v == 0.0 for v in values)


def checked_targets(robot: RobotConfig, leg: LegGeometry) -> tuple[dict[State, float], float]:
    """Target radius of every PD state (m) and the flight angle (deg); ConfigError when unusable."""
    lo, hi = abs(leg.l1_m - leg.l2_m), leg.l1_m + leg.l2_m
    radius = {}
    for st in (State.STAGING, State.FLIGHT, State.TOUCHDOWN, State.REPOSITION):
        r = getattr(robot.states, st.name.lower()).r_m
        if r is None or not lo < r < hi:
            raise ConfigError(f"states.{st.name.lower()}.r_m", f"needs a target radius in ({lo:g}, {hi:g}) m", r)
        radius[st] = r
    theta_f = robot.states.flight.theta_deg
    if theta_f is None:
        raise ConfigError("states.flight.theta_deg", "needs the flight target angle")
    if robot.triggers.takeoff_r_m <= robot.triggers.launch_r_max_m:
        raise ConfigError("triggers.takeoff_r_m", "must exceed launch_r_max_m (the exertion stroke)",
                          robot.triggers.takeoff_r_m)
    return radius, theta_f
