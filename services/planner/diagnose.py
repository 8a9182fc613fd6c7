"""Infeasibility reports: name the obstacle or restricted area that stops the chain, with the numbers."""

from __future__ import annotations

import math

import numpy as np

from services.planner.course_model import CourseModel
from services.planner.jump import FloatArray, JumpModel
from services.planner.primal import Grid


def max_height_over(jm: JumpModel, xp: FloatArray, zp: FloatArray, x_edge: float) -> float:
    """Highest foot height (m) over ``x_edge`` from any of the landings ``(xp, zp)``, at full speed, any θ."""
    th = np.linspace(jm.th_min, jm.th_max, 201)[None, :]
    x0 = xp[:, None] + jm.r * np.cos(th) - jm.dx_foot
    z0 = zp[:, None] + jm.r * np.sin(th) - jm.dz_foot
    vx, vz = jm.v_max * np.cos(th), jm.v_max * np.sin(th)
    tau = np.maximum((x_edge - x0) / vx, 0.0)
    tau_cap = np.minimum(tau, jm.t_max)
    return float(np.max(z0 + vz * tau_cap - 0.5 * jm.g * tau_cap**2)) if xp.size else -math.inf


def reachable(cost: FloatArray) -> np.ndarray:
    """Grid landings reachable from grid point 0 with any number of jumps."""
    seen = np.zeros(cost.shape[0], dtype=bool)
    seen[0] = True
    frontier = seen.copy()
    while frontier.any():
        nxt = np.isfinite(cost[frontier]).any(axis=0) & ~seen
        seen |= nxt
        frontier = nxt
    return seen


def diagnose(cm: CourseModel, jm: JumpModel, grid: Grid, cost: FloatArray, n_jumps: int) -> str:
    """One readable sentence on why no ``n_jumps`` chain reaches the goal."""
    seen = reachable(cost)
    if seen[-1]:
        hops = _fewest_hops(cost)
        return (f"the goal {cm.goal_x_m} m needs at least {hops} jumps; {n_jumps} requested"
                if hops > n_jumps else f"no {n_jumps}-jump chain reaches the goal {cm.goal_x_m} m")
    x_far = float(grid.x[seen].max())
    course = cm.course
    for i, o in sorted(enumerate(course.obstacles), key=lambda io: io[1].x_m):
        if o.back_m <= x_far:
            continue
        before = seen & (grid.x < o.front_m)
        apex = max_height_over(jm, grid.x[before], grid.z[before], o.front_m)
        need = o.height_m + course.clearance_margin_m
        if apex < need:
            return (f"obstacle {i} (H={o.height_m:.2f} m) needs apex {need:.2f} m; "
                    f"max reachable {apex:.2f} m")
        break
    nxt = grid.x[~seen & (grid.x > x_far)]
    gap_to = float(nxt.min()) if nxt.size else cm.goal_x_m
    for i, r in enumerate(course.restricted):
        if r.x_m + r.half_width_m > x_far and r.x_m - r.half_width_m < gap_to:
            return (f"restricted area {i} (x={r.x_m:.2f}±{r.half_width_m:.2f} m) cannot be jumped: last reachable "
                    f"landing x={x_far:.3f} m, next allowed landing x={gap_to:.3f} m")
    for i, o in enumerate(course.obstacles):
        if x_far < o.back_m and o.front_m < gap_to + 1.0:
            return (f"obstacle {i} (H={o.height_m:.2f} m, x={o.front_m:.2f}..{o.back_m:.2f} m) cannot be passed: "
                    f"last reachable landing x={x_far:.3f} m")
    return f"the goal cannot be reached: last reachable landing x={x_far:.3f} m, next allowed x={gap_to:.3f} m"


def _fewest_hops(cost: FloatArray) -> int:
    frontier = np.zeros(cost.shape[0], dtype=bool)
    frontier[0] = True
    for hops in range(1, cost.shape[0] + 1):
        frontier = np.asarray(np.isfinite(cost[frontier]).any(axis=0))
        if frontier[-1]:
            return hops
    return cost.shape[0]
