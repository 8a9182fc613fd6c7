"""Independent plan checker: recomputes the ballistic chain from (t, v, θ) alone, in plain numpy.

It shares no code with the planner: it derives the foot and knee offsets itself from the robot's planner model
(ROBOT_FACTS §10a) and checks every bound, the landing heights, edge margins, restricted areas, the goal, and the
foot clearance over every crossed front edge and the knee clearance over every crossed back edge (the knee's
crossing time may be negative relative to the foot's take-off).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.config import Course, PlannerModel

TOL = 1e-6


@dataclass(frozen=True)
class Landing:
    """A recomputed landing (m) and the foot/knee height margins (m) over the edges the jump crossed."""

    x_m: float
    z_m: float
    clearances: tuple[tuple[str, float], ...]


def _offsets(pm: PlannerModel) -> tuple[np.ndarray, np.ndarray]:
    """Hip → foot and hip → knee offsets in flight posture (m), subtracted from the hip as in §10a."""
    thf = np.deg2rad(pm.flight_theta_deg)
    foot = pm.flight_r_m * np.array([np.cos(thf), np.sin(thf)])
    alpha = np.arccos((pm.knee_l2_m**2 - pm.knee_l1_m**2 - pm.flight_r_m**2) / (-2 * pm.knee_l1_m * pm.flight_r_m))
    gamma = alpha - (thf - np.pi / 2)
    knee = pm.knee_l1_m * np.array([np.sin(gamma), np.cos(gamma)])
    return foot, knee


def _height_over(p0: np.ndarray, vel: np.ndarray, g: float, x_at: float) -> float:
    """Height (m) of a ballistic point starting at ``p0`` with velocity ``vel`` when it passes ``x_at``."""
    tau = (x_at - p0[0]) / vel[0]
    return float(p0[1] + vel[1] * tau - 0.5 * g * tau * tau)


def _ground(course: Course, x: float) -> float:
    for o in course.obstacles:
        if o.front_m <= x <= o.back_m:
            return o.height_m
    return 0.0


def chain(course: Course, pm: PlannerModel, jumps: Sequence[tuple[float, float, float]],
          start: tuple[float, float]) -> list[Landing]:
    """Recompute every landing and crossed-edge clearance from ``(t_s, v_mps, theta_deg)`` per jump."""
    foot, knee = _offsets(pm)
    contact = np.array(start, dtype=float)
    out: list[Landing] = []
    for t, v, th_deg in jumps:
        th = math.radians(th_deg)
        u = np.array([math.cos(th), math.sin(th)])
        hip_launch = contact + pm.takeoff_r_m * u
        f0, k0, vel = hip_launch - foot, hip_launch - knee, v * u
        land = f0 + vel * t + np.array([0.0, -0.5 * pm.g_mps2 * t * t])
        clear: list[tuple[str, float]] = []
        for i, o in enumerate(course.obstacles):
            need = o.height_m + course.clearance_margin_m
            if contact[0] < o.front_m < land[0]:
                foot_z = _height_over(f0, vel, pm.g_mps2, o.front_m)
                clear.append((f"foot over front edge of obstacle {i}", foot_z - need))
            if contact[0] < o.back_m < land[0]:
                knee_z = _height_over(k0, vel, pm.g_mps2, o.back_m)
                clear.append((f"knee over back edge of obstacle {i}", knee_z - need))
        out.append(Landing(float(land[0]), float(land[1]), tuple(clear)))
        contact = land
    return out


def check(course: Course, pm: PlannerModel, jumps: Sequence[tuple[float, float, float]], *,
          start: tuple[float, float] | None = None,
          reported: Sequence[tuple[float, float]] | None = None, tol: float = TOL) -> list[str]:
    """All violations of the plan, as readable strings; an empty list means the plan is valid.

    :param jumps: ``(t_s, v_mps, theta_deg)`` per jump.
    :param start: first take-off landing ``(x, z)`` (m); default the course's start point.
    :param reported: the plan's own landings ``(x, z)``; each must match the recomputed one.
    :param tol: tolerance in the unit of each quantity (s, m/s, deg, m).
    """
    st = course.start_point() if start is None else start
    course = course.unrolled()  # every lap's boxes
    if not jumps:
        return ["plan has no jumps"]
    bad: list[str] = []
    limits = (("t", pm.t_min_s, pm.t_max_s), ("v", pm.v_min_mps, pm.v_max_mps),
              ("theta", pm.theta_min_deg, pm.theta_max_deg))
    for n, jump in enumerate(jumps, 1):
        for (name, lo, hi), val in zip(limits, jump):
            if not (math.isfinite(val) and lo - tol <= val <= hi + tol):
                bad.append(f"jump {n}: {name} = {val:.9g} outside [{lo}, {hi}]")
    landings = chain(course, pm, jumps, st)
    prev_x = st[0]
    for n, ld in enumerate(landings, 1):
        bad += _check_landing(course, n, ld, prev_x, tol)
        prev_x = ld.x_m
    last = landings[-1]
    if abs(last.x_m - course.goal_x_m) > tol:
        bad.append(f"last landing x = {last.x_m:.9g} m is not the goal {course.goal_x_m} m")
    if reported is not None:
        if len(reported) != len(landings):
            bad.append(f"{len(reported)} reported landings for {len(landings)} jumps")
        for n, (ld, (rx, rz)) in enumerate(zip(landings, reported), 1):
            if abs(ld.x_m - rx) > tol or abs(ld.z_m - rz) > tol:
                bad.append(f"jump {n}: reported landing ({rx:.6f}, {rz:.6f}) but the chain gives "
                           f"({ld.x_m:.6f}, {ld.z_m:.6f})")
    return bad


def _check_landing(course: Course, n: int, ld: Landing, prev_x: float, tol: float) -> list[str]:
    bad: list[str] = []
    x, z = ld.x_m, ld.z_m
    if x <= prev_x:
        bad.append(f"jump {n}: lands at x = {x:.6f} m, not beyond its take-off {prev_x:.6f} m")
    if x > course.goal_x_m + tol:
        bad.append(f"jump {n}: lands at x = {x:.6f} m, beyond the goal")
    ground = _ground(course, x)
    if abs(z - ground) > tol:
        bad.append(f"jump {n}: lands at z = {z:.6f} m but the surface at x = {x:.6f} m is at {ground} m")
    for i, o in enumerate(course.obstacles):
        for name, e in (("front", o.front_m), ("back", o.back_m)):
            if abs(x - e) < course.edge_margin_m - tol:
                bad.append(f"jump {n}: lands {abs(x - e):.4f} m from the {name} edge of obstacle {i} "
                           f"(margin {course.edge_margin_m} m)")
    for i, r in enumerate(course.restricted):
        if abs(x - r.x_m) < r.half_width_m - tol:
            bad.append(f"jump {n}: lands at x = {x:.6f} m inside restricted area {i}")
    for what, margin in ld.clearances:
        if margin < -tol:
            bad.append(f"jump {n}: {what} short by {-margin * 1000:.3f} mm")
    return bad
