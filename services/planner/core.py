"""Planner core: ``plan(course, robot, start, options) -> Plan``. Pure: no I/O, no clock except solve timing.

Pipeline (build / solve / report):

1. **build**: the course model (segments, edges) and the jump constants from the robot config;
2. **solve**: the guess-free primal (landing-grid DP, then SLSQP with the segment sequence fixed), accepted only
   if the independent checker passes it; then the rigorous lower bound (cell branch-and-bound with a shifted DP,
   and the cvxpy mixed-integer relaxation on the surviving arcs);
3. **report**: a frozen :class:`Plan` with status ``optimal`` (gap <= ``gap_tol``), ``feasible`` or
   ``infeasible`` (with a message naming the obstacle or area that cannot be passed).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import numpy as np

from services.planner import checker, primal
from services.planner.bound import lower_bound, proves_infeasible
from services.planner.course_model import CourseModel, build_course_model
from services.planner.diagnose import diagnose
from services.planner.jump import JumpModel, flight
from services.planner.relaxation import milp_bound
from shared.config import Course, RobotConfig
from shared.errors import PlanningError

Status = Literal["optimal", "feasible", "infeasible"]


@dataclass(frozen=True)
class PlanOptions:
    """Planner settings.

    :param n_jumps: plan exactly this many jumps; ``None``: the course's ``n_jumps`` (full course only), else
        chosen by ``choose_n`` over ``1..n_max``.
    :param choose_n: ``"fewest"`` jumps that reach the goal, or the ``"fastest"`` total over the range (the
        certificate then covers the chosen N).
    :param grid_m: landing grid step of the primal DP (m).
    :param cell_m: initial cell width of the bound (m).
    :param gap_tol: relative gap at which the plan is reported optimal.
    :param bound_budget_s: wall-clock budget of the bound (s); the gap reached is reported either way.
    :param bound_rounds: also stop the bound after this many refinement rounds (deterministic runs).
    :param milp_max_arcs: solve the cvxpy relaxation only when at most this many arcs survive.
    """

    n_jumps: int | None = None
    choose_n: Literal["fewest", "fastest"] = "fewest"
    n_max: int = 40
    grid_m: float = 0.01
    cell_m: float = 0.04
    gap_tol: float = 1e-4
    bound_budget_s: float = 10.0
    bound_rounds: int | None = None
    milp_max_arcs: int = 600


@dataclass(frozen=True)
class JumpPlan:
    """One planned jump: flight time (s), launch speed (m/s), launch angle (deg), take-off foot point and landing
    (m), landing segment index and surface height (m), and the staging angle 180° − θ (deg)."""

    t_s: float
    v_mps: float
    theta_deg: float
    x_takeoff_m: float
    z_takeoff_m: float
    x_land_m: float
    z_land_m: float
    surface: int
    surface_height_m: float
    staging_theta_deg: float


@dataclass(frozen=True)
class Plan:
    """A planner result. ``objective_s`` is Σt (s), ``bound_s`` a proven lower bound on the optimum for this N,
    ``gap`` the relative gap ``(objective - bound) / objective``; ``message`` explains an infeasible course."""

    jumps: list[JumpPlan]
    status: Status
    objective_s: float
    bound_s: float
    gap: float
    solve_time_s: float
    n_jumps: int
    start_x_m: float
    start_z_m: float
    course_name: str
    message: str

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/msgpack friendly); non-finite floats become ``None``."""
        def clean(v: Any) -> Any:
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, list):
                return [clean(x) for x in v]
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            return v
        return clean(asdict(self))


def plan(course: Course, robot: RobotConfig, start: tuple[float, float] | None = None,
         options: PlanOptions | None = None) -> Plan:
    """Plan the course (or its rest, from a measured landing ``start = (x, z)`` in m).

    :raises ConfigError: if the course or the start is invalid for the planner.
    """
    t0 = time.perf_counter()
    opts = options or PlanOptions()
    cm = build_course_model(course, start)
    jm = JumpModel.from_config(robot.planner)
    grid = primal.build_grid(cm, opts.grid_m)
    cost, theta = primal.pair_costs(cm, jm, grid)
    n, values, args = _choose_n(cm, course, start, opts, cost)
    goal = grid.x.size - 1
    if not math.isfinite(values[n, goal]):
        proven = proves_infeasible(cm, jm, n, cell_m=opts.cell_m)
        note = "proven by the cell bound" if proven else "the landing grid found no plan; not proven infeasible"
        return _infeasible(cm, n, f"{diagnose(cm, jm, grid, cost, n)} ({note})", t0)
    cand = _best_primal(cm, jm, robot, primal.dp_chain(grid, theta, values, args, n=n, goal=goal))
    budget = max(opts.bound_budget_s - (time.perf_counter() - t0), 0.0)
    res = lower_bound(cm, jm, cand, cand.total_s, tol=opts.gap_tol, cell_m=opts.cell_m, budget_s=budget,
                      max_rounds=opts.bound_rounds)
    lb = res.lower_s
    left = opts.bound_budget_s - (time.perf_counter() - t0)
    n_arcs = sum(a.src.size for a in res.arcs)
    if (cand.total_s - lb) > opts.gap_tol * cand.total_s and n_arcs <= opts.milp_max_arcs and left > 0:
        lb = max(lb, milp_bound(cm, jm, res.layers, res.arcs, time_limit_s=left))
    lb = min(lb, cand.total_s)
    return _report(cm, jm, cand, lb, opts=opts, t0=t0)


def replan(course: Course, robot: RobotConfig, landing: tuple[float, float], jumps_done: int,
           options: PlanOptions | None = None) -> Plan:
    """Plan the rest of the course from a measured landing ``(x, z)`` (m) after ``jumps_done`` jumps.

    With a course ``n_jumps`` the rest first gets exactly the remaining count; if that cannot reach the goal (or
    the course has no count) N is chosen as in :func:`plan` (fewest jumps by default).
    """
    opts = options or PlanOptions()
    if opts.n_jumps is not None:
        return plan(course, robot, start=landing, options=opts)
    if course.n_jumps is not None:
        remaining = course.n_jumps - jumps_done
        if remaining < 1:
            raise PlanningError(f"{jumps_done} jumps done; the course has only {course.n_jumps}")
        fixed = plan(course, robot, start=landing, options=replace(opts, n_jumps=remaining))
        if fixed.status != "infeasible":
            return fixed
    return plan(course, robot, start=landing, options=opts)


def _choose_n(cm: CourseModel, course: Course, start: tuple[float, float] | None, opts: PlanOptions,
              cost: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    fixed = opts.n_jumps if opts.n_jumps is not None else (course.n_jumps if start is None else None)
    values, args = primal.dp_values(cost, fixed if fixed is not None else opts.n_max)
    if fixed is not None:
        return fixed, values, args
    finite = np.flatnonzero(np.isfinite(values[1:, -1])) + 1
    if finite.size == 0:
        return opts.n_max, values, args
    n = int(finite[0]) if opts.choose_n == "fewest" else int(finite[np.argmin(values[finite, -1])])
    return n, values, args


def _best_primal(cm: CourseModel, jm: JumpModel, robot: RobotConfig, cand: primal.Candidate) -> primal.Candidate:
    """The polished chain if the checker accepts it, else the DP grid chain (which the checker must accept)."""
    for c in (primal.polish(cm, jm, cand), cand):
        if c is not None and not _violations(cm, jm, robot, c):
            return c
    raise PlanningError(f"no checker-valid plan for {cm.name}: " + "; ".join(_violations(cm, jm, robot, cand)))


def _violations(cm: CourseModel, jm: JumpModel, robot: RobotConfig, c: primal.Candidate) -> list[str]:
    t, v = flight(jm, c.x[:-1], c.z[:-1], c.x[1:], c.z[1:], theta=c.theta)
    jumps = list(zip(t.tolist(), v.tolist(), np.degrees(c.theta).tolist()))
    return checker.check(cm.course, robot.planner, jumps, start=(cm.start_x_m, cm.start_z_m),
                         reported=list(zip(c.x[1:].tolist(), c.z[1:].tolist())))


def _report(cm: CourseModel, jm: JumpModel, c: primal.Candidate, lb: float, *, opts: PlanOptions,
            t0: float) -> Plan:
    t, v = flight(jm, c.x[:-1], c.z[:-1], c.x[1:], c.z[1:], theta=c.theta)
    jumps = []
    for k in range(len(c.segs)):
        th = float(c.theta[k])
        jumps.append(JumpPlan(
            t_s=float(t[k]), v_mps=float(v[k]), theta_deg=math.degrees(th),
            x_takeoff_m=float(c.x[k] + jm.r * math.cos(th) - jm.dx_foot),
            z_takeoff_m=float(c.z[k] + jm.r * math.sin(th) - jm.dz_foot),
            x_land_m=float(c.x[k + 1]), z_land_m=float(c.z[k + 1]), surface=c.segs[k],
            surface_height_m=cm.segments[c.segs[k]].height_m, staging_theta_deg=180.0 - math.degrees(th)))
    obj = float(np.sum(t))
    gap = max(obj - lb, 0.0) / obj
    status: Status = "optimal" if gap <= opts.gap_tol else "feasible"
    msg = "certified optimal" if status == "optimal" else f"bound budget spent; gap {gap:.2e} > {opts.gap_tol:g}"
    return Plan(jumps, status, obj, lb, gap, time.perf_counter() - t0, len(jumps), cm.start_x_m, cm.start_z_m,
                cm.name, msg)


def _infeasible(cm: CourseModel, n: int, message: str, t0: float) -> Plan:
    return Plan([], "infeasible", math.inf, math.inf, math.inf, time.perf_counter() - t0, n, cm.start_x_m,
                cm.start_z_m, cm.name, message)
