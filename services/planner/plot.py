"""Draw a plan: the course boxes, restricted areas, and the planned foot and knee arcs (matplotlib Agg)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.planner.core import Plan
from services.planner.jump import JumpModel
from shared.config import Course, RobotConfig

SAMPLES = 60


def arcs(robot: RobotConfig, p: Plan) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per jump, sampled (foot x, foot z, knee x, knee z) in m over the flight."""
    jm = JumpModel.from_config(robot.planner)
    out = []
    x, z = p.start_x_m, p.start_z_m
    for j in p.jumps:
        th = math.radians(j.theta_deg)
        tau = np.linspace(0.0, j.t_s, SAMPLES)
        vx, vz = j.v_mps * math.cos(th), j.v_mps * math.sin(th)
        hx, hz = x + jm.r * math.cos(th), z + jm.r * math.sin(th)
        fx, fz = hx - jm.dx_foot + vx * tau, hz - jm.dz_foot + vz * tau - 0.5 * jm.g * tau**2
        kx, kz = hx - jm.dx_knee + vx * tau, hz - jm.dz_knee + vz * tau - 0.5 * jm.g * tau**2
        out.append((fx, fz, kx, kz))
        x, z = j.x_land_m, j.z_land_m
    return out


def plot_plan(course: Course, robot: RobotConfig, p: Plan, path: str | Path) -> None:
    """Write a PNG of the course (every lap) and the plan (none for an infeasible course) to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    course = course.unrolled()
    fig, ax = plt.subplots(figsize=(12, 3.5))
    ax.plot([p.start_x_m, course.goal_x_m], [p.start_z_m, 0.0], "k^", ms=6, label="start, goal")
    for o in course.obstacles:
        ax.add_patch(plt.Rectangle((o.front_m, 0.0), o.width_m, o.height_m, color="0.6"))
    for r in course.restricted:
        ax.axvspan(r.x_m - r.half_width_m, r.x_m + r.half_width_m, ymax=0.05, color="tab:red", alpha=0.4)
    for k, (fx, fz, kx, kz) in enumerate(arcs(robot, p)):
        ax.plot(fx, fz, color="tab:blue", lw=1.2, label="foot" if k == 0 else None)
        ax.plot(kx, kz, color="tab:orange", lw=0.8, ls="--", label="knee" if k == 0 else None)
    ax.plot([j.x_land_m for j in p.jumps], [j.z_land_m for j in p.jumps], "k.", ms=5)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal")
    ax.set_title(f"{p.course_name}: Σt = {p.objective_s:.6f} s, gap {p.gap:.1e} ({p.status})" if p.jumps else
                 f"{p.course_name}: infeasible: {p.message}"[:160])
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
