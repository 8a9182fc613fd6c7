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
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import numpy as np

from services.planner import checker, primal
from services.planner.bound import CellToGo, lower_bound, proves_infeasible
from services.planner.cells import BoundCache
from services.planner.course_model import CourseModel, build_course_model
from services.planner.diagnose import diagnose
from services.planner.jump import JumpModel, flight
from services.planner.polish import polish
from shared.config import Course, RobotConfig
from shared.errors import ConfigError, PlanningError

Status = Literal["optimal", "feasible", "infeasible"]
LOOSEN = (0.05, 0.01)
"""Speed limits widened (m/s) and clearances lowered (m) for the grid that only picks a sequence to polish."""
MAX_GRID_POINTS = 2500
"""The planner refuses a course with more grid landings (its dense pair tables grow with the square)."""
ARC_CACHE_MAX = 2_000_000
"""Arc bounds a Planner keeps for its replans (~150 bytes each) before it starts a fresh cache."""
ALT_TOL = 0.01
"""Other surface sequences whose grid chain is within this fraction of the best grid chain are polished too."""
ALT_MAX = 3
"""At most this many other sequences are polished (best grid value first)."""
NUDGES = ((2e-3, 0.0), (0.0, 0.02), (1e-2, 0.1))
"""Restarts of a failed polish: (angle raise in rad, fraction of the way to the segment's middle)."""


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
    :param bound_work: work budget of the bound, in arc bounds computed (cell arcs and Lagrangian arcs; the seed
        course certifies in about 0.3 million). Work, not time: the same course gets the same plan, bound and
        status on a quiet or a loaded machine. The gap reached is reported either way.
    :param bound_rounds: also stop the bound after this many refinement rounds (deterministic runs).
    :param milp_max_arcs: each bound round, solve the cvxpy relaxation over the arcs on chains below the target
        when there are at most this many (0: never).
    :param quick_bound: report only the planner's cached cell bound (a few ms, gap of a few %; for replanning
        within a control deadline) instead of the budgeted certificate.
    :param cancel: polled during the bound; when it returns true the solve raises
        :class:`~services.planner.bound.BoundCancelled` (a service's newer job is waiting).
    """

    n_jumps: int | None = None
    choose_n: Literal["fewest", "fastest"] = "fewest"
    n_max: int = 40
    grid_m: float = 0.01
    cell_m: float = 0.04
    gap_tol: float = 1e-4
    bound_work: int = 300_000
    bound_rounds: int | None = None
    milp_max_arcs: int = 600
    quick_bound: bool = False
    cancel: Callable[[], bool] | None = None


@dataclass(frozen=True)
class JumpPlan:
    """One planned jump: flight time (s), launch speed (m/s), launch angle (deg); ``x/z_takeoff_m`` the contact
    point the jump leaves from (the previous landing, as in the bus ``PlanJump``), ``x0/z0_foot_m`` the foot's
    ballistic start in the flight posture (contact + r·(cos θ, sin θ) − hip→foot offset), the landing (m), the
    landing segment index (of the whole course's segments) and surface height (m), and the staging angle
    180° − θ (deg)."""

    t_s: float
    v_mps: float
    theta_deg: float
    x_takeoff_m: float
    z_takeoff_m: float
    x0_foot_m: float
    z0_foot_m: float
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
    bound_work: int = 0
    """Work the bound took (arc bounds computed); the budget is counted in it."""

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


def padded_course(course: Course, pad_m: float) -> Course:
    """``course`` with the robot's landing pad added to its edge margin (``planner.landing_pad_m``).

    A box already narrower than twice the course's margin has no landing room anyway (one to clear, not to land on).

    :raises ConfigError: if the pad takes the last landing room from a box the course lets the robot land on.
    """
    if pad_m <= 0.0:
        return course
    margin = course.edge_margin_m + pad_m
    for i, o in enumerate(course.obstacles):
        if 2.0 * margin >= o.width_m > 2.0 * course.edge_margin_m:
            raise ConfigError("planner.landing_pad_m", f"leaves obstacle {i} ({o.width_m} m wide) no landing room: "
                              f"edge_margin_m {course.edge_margin_m} + pad must stay below half its width", pad_m)
    return replace(course, edge_margin_m=margin)


class Planner:
    """A course prepared for planning, pure: the landing grid, its pair costs and the DP value-to-go tables are
    computed once (they depend only on the course and the robot model); each plan or replan then only adds the
    jumps from its start to every grid landing, a table look-up for the rest, and the polish.

    :raises ConfigError: if the course is invalid for the planner.
    """

    def __init__(self, course: Course, robot: RobotConfig, options: PlanOptions | None = None) -> None:
        self.course = course
        self.options = options or PlanOptions()
        pm = robot.planner
        # with a speed or angle reserve this planner plans within v_max - reserve and theta_max - reserve, and keeps
        # a full-range one to fall back on
        self._full: Planner | None = None
        if pm.v_reserve_mps > 0.0 or pm.theta_reserve_deg > 0.0:
            full_pm = replace(pm, v_reserve_mps=0.0, theta_reserve_deg=0.0)
            self._full = Planner(course, replace(robot, planner=full_pm), options)
            pm = replace(full_pm, v_max_mps=max(pm.v_min_mps, pm.v_max_mps - pm.v_reserve_mps),
                         theta_max_deg=max(pm.theta_min_deg, pm.theta_max_deg - pm.theta_reserve_deg))
            robot = replace(robot, planner=pm)
        self.robot = robot
        # what the landings must respect: every lap unrolled, the robot's landing pad added to the edge margin
        self._course = padded_course(course.unrolled(), pm.landing_pad_m)
        self.jm = JumpModel.from_config(pm)
        self.model = self._course_model()
        self.grid = _GridDP(self.model, self.jm, self.options.grid_m)
        self._loose: _GridDP | None = None
        self._cell_togo: CellToGo | None = None
        self._arc_cache = BoundCache()  # arc bounds of cell pairs: a function of the course and jump model only

    def _course_model(self, start: tuple[float, float] | None = None) -> CourseModel:
        """The landing segments and edges from ``start`` (default the course start), with the robot's slide."""
        return build_course_model(self._course, start, self.robot.planner.landing_slide_m)

    def _tiers(self) -> tuple[Planner, ...]:
        """The planners to try in order: within the speed reserve, then the full range (if there is a reserve)."""
        return (self,) if self._full is None else (self, self._full)

    def plan(self, start: tuple[float, float] | None = None, options: PlanOptions | None = None) -> Plan:
        """Plan the course (or its rest, from a measured landing ``start = (x, z)`` in m).

        ``options.grid_m`` is the planner's (fixed at construction); the other options apply per call.  With
        ``planner.v_reserve_mps`` the plan keeps that speed in reserve when it can, else uses the full range (and
        a free jump count is the full range's).

        :raises ConfigError: if the start is invalid (not finite, or not before the goal).
        """
        t0 = time.perf_counter()
        opts = options or self.options
        fixed = opts.n_jumps if opts.n_jumps is not None else (self.course.n_jumps if start is None else None)
        tiers = [(tier, tier._course_model(start)) for tier in self._tiers()]
        full, full_cm = tiers[-1]
        if fixed is None and len(tiers) > 1:  # N chosen by the full range: a reserve never adds a jump
            totals = full.grid.totals((full_cm.start_x_m, full_cm.start_z_m), opts.n_max)
            n = _choose_n(totals, opts)
            fixed = n if math.isfinite(totals[n]) else None
        for tier, cm in tiers:
            result = tier._solve(cm, fixed, opts, t0)
            if isinstance(result, Plan):
                return result
        assert isinstance(result, int)  # every tier failed: the last tier's fewest-jumps hint
        return _infeasible_plan(full_cm, full.jm, result, opts, t0)

    def replan(self, landing: tuple[float, float], jumps_done: int, options: PlanOptions | None = None) -> Plan:
        """Plan the rest of the course from a measured landing ``(x, z)`` (m) after ``jumps_done`` jumps.

        With a course ``n_jumps`` the rest first gets exactly the remaining count (within the speed reserve, then
        the full range); if that cannot reach the goal, the course has no count, or the robot already used the
        count (a recovery hop after a missed landing) N is chosen as in :meth:`plan` (fewest jumps by default):
        the goal still has to be reached.

        :raises ConfigError: if the landing is invalid (not finite, or not before the goal).
        """
        t0 = time.perf_counter()
        opts = options or self.options
        remaining = self.course.n_jumps - jumps_done if self.course.n_jumps is not None else 0
        if opts.n_jumps is None and remaining >= 1:
            for tier in self._tiers():
                result = tier._solve(tier._course_model(landing), remaining, opts, t0)
                if isinstance(result, Plan):
                    return result
        return self.plan(landing, opts)

    def _solve(self, cm: CourseModel, fixed: int | None, opts: PlanOptions, t0: float) -> Plan | int:
        """The plan from the start of ``cm`` with ``fixed`` (else chosen) N, or the N the grid found no chain for.

        When the grid has no chain of a fixed N (tight chains, e.g. full speed and clearance at once, can fall
        between grid points), the loosened grid picks the sequence and the polish must make it feasible.
        """
        st = (cm.start_x_m, cm.start_z_m)
        offset = len(self.model.segments) - len(cm.segments)
        totals = self.grid.totals(st, fixed if fixed is not None else opts.n_max)
        n = fixed if fixed is not None else _choose_n(totals, opts)
        if math.isfinite(totals[n]):
            cand = _best_primal(cm, self.jm, self.robot, self.grid.chain(st, n, offset))
            if cand is None:
                raise PlanningError(f"no checker-valid plan for {cm.name} from the grid chain")
            cand = self._try_alternatives(cm, (st, n, offset), cand, float(totals[n]))
        elif fixed is not None and math.isfinite(self._loosened().totals(st, n)[n]):
            cand = _best_primal(cm, self.jm, self.robot, self._loosened().chain(st, n, offset), polished_only=True)
            if cand is None:
                return n
        else:
            return n
        work = 0
        if opts.quick_bound:
            lb = min(self._cells().bound(st, n), cand.total_s)
        else:
            if self._arc_cache.computed > ARC_CACHE_MAX:  # memory stays bounded over a long run of replans
                self._arc_cache = BoundCache()
            lb, work = _bound(cm, self.jm, cand, opts, self._arc_cache)
        return _report(cm, self.jm, cand, lb, opts=opts, t0=t0, offset=offset, work=work)

    def _try_alternatives(self, cm: CourseModel, where: tuple[tuple[float, float], int, int],
                          cand: primal.Candidate, grid_best: float) -> primal.Candidate:
        """The best of ``cand`` and the polished chains of other surface sequences near the grid's best.

        The grid prices a tight jump (speed and clearance limits both active) by a grid point near it, a few
        ms off, so the grid's best sequence is not always the polished best: on MPPC's dynamic_1 replan 8 the
        grid's second sequence (over the 0.3 m box to the floor, not onto it) polishes 1.4 ms lower.
        """
        st, n, offset = where  # the start, the jump count and the start model's segment offset
        alts = self.grid.alternatives(st, n, offset, grid_best * (1.0 + ALT_TOL))
        for alt in [a for a in alts if a.segs != cand.segs][:ALT_MAX]:
            other = _best_primal(cm, self.jm, self.robot, alt, polished_only=True)
            if other is not None and other.total_s < cand.total_s:
                cand = other
        return cand

    def prepare_replanning(self) -> None:
        """Build the tables replanning uses (loosened grid, cell bound) now, so that no replan pays for them."""
        self._loosened()
        self._cells()
        if self._full is not None:
            self._full.prepare_replanning()

    def _loosened(self) -> _GridDP:
        """The grid DP with loosened limits (``LOOSEN``), built on first use."""
        if self._loose is None:
            self._loose = _GridDP(self.model, self.jm, self.options.grid_m, loosen=LOOSEN)
        return self._loose

    def _cells(self) -> CellToGo:
        """The per-course cell bound, built on first use."""
        if self._cell_togo is None:
            self._cell_togo = CellToGo(self.model, self.jm, self.options.cell_m)
        return self._cell_togo


class _GridDP:
    """Grid pair costs and value-to-go tables of one course; ``loosen = (dv, dh)`` widens the speed limits by
    ``dv`` (m/s) and lowers every clearance height by ``dh`` (m), to pick sequences for the polish only."""

    def __init__(self, model: CourseModel, jm: JumpModel, grid_m: float,
                 loosen: tuple[float, float] = (0.0, 0.0)) -> None:
        dv, dh = loosen
        self.jm = replace(jm, v_min=jm.v_min - dv, v_max=jm.v_max + dv)
        self.model = replace(model, edges=tuple(replace(e, height_m=e.height_m - dh) for e in model.edges))
        self.grid = primal.build_grid(self.model, grid_m)
        if self.grid.x.size > MAX_GRID_POINTS:
            raise ConfigError("goal_x_m", f"course {model.name} is too long to plan: {self.grid.x.size} grid landings "
                              f"at {grid_m} m (at most {MAX_GRID_POINTS}, ~{_grid_mb(MAX_GRID_POINTS):.0f} MB of "
                              "tables); plan fewer laps or a shorter goal", model.goal_x_m)
        self.cost, self.theta = primal.pair_costs(self.model, self.jm, self.grid)
        self.togo = primal.ToGo.start(self.cost)
        self._last_row: tuple[tuple[float, float], np.ndarray, np.ndarray] | None = None

    def _first_row(self, start: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Jump costs (s) and angles (rad) from ``start`` to every grid landing (the last start's are kept)."""
        if start == (self.model.start_x_m, self.model.start_z_m):
            return self.cost[0], self.theta[0]
        if self._last_row is None or self._last_row[0] != start:
            self._last_row = (start, *primal.start_costs(self.model, self.jm, self.grid, start))
        return self._last_row[1], self._last_row[2]

    def totals(self, start: tuple[float, float], n_max: int) -> np.ndarray:
        """Best grid total (s) from ``start`` for N = 0..n_max (inf where none)."""
        return self.togo.totals(self._first_row(start)[0], n_max)

    def alternatives(self, start: tuple[float, float], n: int, offset: int, limit: float) -> list[primal.Candidate]:
        """Best grid chains of distinct surface sequences from ``start`` below ``limit`` (s), renumbered for a
        model missing ``offset`` segments (:meth:`primal.ToGo.alternatives`)."""
        first, first_th = self._first_row(start)
        alts = self.togo.alternatives(self.grid, self.theta, start, first=first, first_theta=first_th, n=n,
                                      limit=limit)
        return [replace(c, segs=tuple(s - offset for s in c.segs)) for c in alts]

    def chain(self, start: tuple[float, float], n: int, offset: int) -> primal.Candidate:
        """The best n-jump grid chain from ``start``, its segments renumbered for a model missing ``offset``."""
        first, first_th = self._first_row(start)
        c = self.togo.chain(self.grid, self.theta, start, first=first, first_theta=first_th, n=n)
        return replace(c, segs=tuple(s - offset for s in c.segs))


def _grid_mb(points: int) -> float:
    """Memory (MB) of the grid tables of ``points`` landings: cost and angle matrices plus the DP's temporaries."""
    return 4 * 8 * points**2 / 1e6


def plan(course: Course, robot: RobotConfig, start: tuple[float, float] | None = None,
         options: PlanOptions | None = None) -> Plan:
    """Plan the course (or its rest, from ``start = (x, z)``, m) with a fresh :class:`Planner`.

    :raises ConfigError: if the course or the start is invalid for the planner.
    """
    return Planner(course, robot, options).plan(start)


def replan(course: Course, robot: RobotConfig, landing: tuple[float, float], jumps_done: int,
           options: PlanOptions | None = None) -> Plan:
    """:meth:`Planner.replan` with a fresh :class:`Planner` (keep one per course to replan fast)."""
    return Planner(course, robot, options).replan(landing, jumps_done)


def _choose_n(totals: np.ndarray, opts: PlanOptions) -> int:
    """The fewest jumps reaching the goal, or the fastest total, from the DP totals per N."""
    finite = np.flatnonzero(np.isfinite(totals[1:])) + 1
    if finite.size == 0:
        return opts.n_max
    return int(finite[0]) if opts.choose_n == "fewest" else int(finite[np.argmin(totals[finite])])


def _bound(cm: CourseModel, jm: JumpModel, cand: primal.Candidate, opts: PlanOptions,
           cache: BoundCache) -> tuple[float, int]:
    """A proven lower bound (s) on the N-jump optimum from the start of ``cm``, within the options' work budget,
    and the work it took (arc bounds)."""
    res = lower_bound(cm, jm, cand, cand.total_s, tol=opts.gap_tol, cell_m=opts.cell_m, work_budget=opts.bound_work,
                      max_rounds=opts.bound_rounds, cancel=opts.cancel, milp_max_arcs=opts.milp_max_arcs, cache=cache)
    return min(res.lower_s, cand.total_s), res.work


def _infeasible_plan(cm: CourseModel, jm: JumpModel, n: int, opts: PlanOptions, t0: float) -> Plan:
    """The infeasible report: a grid from the start of ``cm`` names the blocker; the cell bound may prove it."""
    grid = primal.build_grid(cm, opts.grid_m)
    cost, _ = primal.pair_costs(cm, jm, grid)
    proven = proves_infeasible(cm, jm, n, cell_m=opts.cell_m)
    note = "proven by the cell bound" if proven else "the landing grid found no plan; not proven infeasible"
    return _infeasible(cm, n, f"{diagnose(cm, jm, grid, cost, n)} ({note})", t0)


def _best_primal(cm: CourseModel, jm: JumpModel, robot: RobotConfig, cand: primal.Candidate, *,
                 polished_only: bool = False) -> primal.Candidate | None:
    """The polished chain if the checker accepts it, else the grid chain if allowed and accepted, else None.

    SLSQP started exactly on a grid chain can stall on an active-set corner and end infeasible (seen on a seed
    replan: the grid chain, 0.7 % worse, came back); it is then restarted from slightly nudged starts.
    """
    for c in (_polish_restarts(cm, jm, cand), None if polished_only else cand):
        if c is not None and not _violations(cm, jm, robot, c):
            return c
    return None


def _polish_restarts(cm: CourseModel, jm: JumpModel, cand: primal.Candidate) -> primal.Candidate | None:
    """:func:`polish` from the grid chain, else from each of ``NUDGES`` (angles raised by a few mrad, inner
    landings moved a little toward their segment's middle); the first that succeeds."""
    out = polish(cm, jm, cand)
    if out is not None:
        return out
    mids = np.array([0.5 * (cm.segments[s].lo_m + cm.segments[s].hi_m) for s in cand.segs[:-1]])
    for dth, w in NUDGES:
        x = cand.x.copy()
        x[1:-1] = (1.0 - w) * x[1:-1] + w * mids
        nudged = replace(cand, x=x, theta=np.clip(cand.theta + dth, jm.th_min, jm.th_max))
        out = polish(cm, jm, nudged)
        if out is not None:
            return out
    return None


def _violations(cm: CourseModel, jm: JumpModel, robot: RobotConfig, c: primal.Candidate) -> list[str]:
    t, v = flight(jm, c.x[:-1], c.z[:-1], c.x[1:], c.z[1:], theta=c.theta)
    jumps = list(zip(t.tolist(), v.tolist(), np.degrees(c.theta).tolist()))
    return checker.check(cm.course, robot.planner, jumps, start=(cm.start_x_m, cm.start_z_m),
                         reported=list(zip(c.x[1:].tolist(), c.z[1:].tolist())))


def _report(cm: CourseModel, jm: JumpModel, c: primal.Candidate, lb: float, *, opts: PlanOptions,
            t0: float, offset: int, work: int) -> Plan:
    t, v = flight(jm, c.x[:-1], c.z[:-1], c.x[1:], c.z[1:], theta=c.theta)
    jumps = []
    for k in range(len(c.segs)):
        th = float(c.theta[k])
        jumps.append(JumpPlan(
            t_s=float(t[k]), v_mps=float(v[k]), theta_deg=math.degrees(th),
            x_takeoff_m=float(c.x[k]), z_takeoff_m=float(c.z[k]),
            x0_foot_m=float(c.x[k] + jm.r * math.cos(th) - jm.dx_foot),
            z0_foot_m=float(c.z[k] + jm.r * math.sin(th) - jm.dz_foot),
            x_land_m=float(c.x[k + 1]), z_land_m=float(c.z[k + 1]), surface=c.segs[k] + offset,
            surface_height_m=cm.segments[c.segs[k]].height_m, staging_theta_deg=180.0 - math.degrees(th)))
    obj = float(np.sum(t))
    gap = max(obj - lb, 0.0) / obj
    status: Status = "optimal" if gap <= opts.gap_tol else "feasible"
    msg = "certified optimal" if status == "optimal" else (
        "quick cell bound (not yet certified)" if opts.quick_bound else
        f"bound work budget spent ({work} arc bounds); gap {gap:.2e} > {opts.gap_tol:g}")
    return Plan(jumps, status, obj, lb, gap, time.perf_counter() - t0, len(jumps), cm.start_x_m, cm.start_z_m,
                cm.name, msg, work)


def _infeasible(cm: CourseModel, n: int, message: str, t0: float) -> Plan:
    return Plan([], "infeasible", math.inf, math.inf, math.inf, time.perf_counter() - t0, n, cm.start_x_m,
                cm.start_z_m, cm.name, message)
