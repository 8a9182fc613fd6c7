"""Rigorous lower bound: branch-and-bound over landing cells with a Lagrangian-shifted min-plus DP.

Each round bounds every arc (cell pair) rigorously, runs the DP, prunes arcs that cannot beat the incumbent and
halves the cells whose best chain is still below the target ``ub·(1 - tol)``. The shift ``mu`` (the incumbent's
KKT multiplier of each landing) telescopes out of the chain sum, so it changes no value, only how tight the per-arc
bounds are near the incumbent. Arcs on chains below the target also get the second-order Lagrangian bound of
:mod:`services.planner.lagrange` (the better of the two is used; both are valid).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.planner import cells
from services.planner.course_model import CourseModel
from services.planner.jump import FloatArray, JumpModel
from services.planner.lagrange import LagrangeCosts
from services.planner.primal import Candidate, max_reach
from services.planner.relaxation import milp_bound

MIN_CELL_M = 1e-7
ROUND_GROWTH = 1.0  # stop when one more round with as much work as the last would overrun the budget
MILP_NODES = 2000  # branch-and-bound node limit of the final MILP (a work limit: no clock decides a status)


class BoundCancelled(Exception):
    """Raised by :func:`lower_bound` when its ``cancel`` callback turns true (newer work is waiting)."""


@dataclass(frozen=True)
class BoundResult:
    """The best proven lower bound (s), the surviving layers and arcs, the rounds run and the work done (arc
    bounds computed: cell arcs plus Lagrangian arcs)."""

    lower_s: float
    layers: list[cells.Layer]
    arcs: list[cells.Arcs]
    rounds: int
    work: int = 0


def lower_bound(cm: CourseModel, jm: JumpModel, cand: Candidate, ub: float, *, tol: float, cell_m: float,
                work_budget: int, max_rounds: int | None = None,
                cancel: Callable[[], bool] | None = None, milp_max_arcs: int = 0,
                cache: cells.BoundCache | None = None) -> BoundResult:
    """Raise a valid lower bound on the N-jump optimum until it is within ``tol`` of ``ub``, the work budget
    (arc bounds computed) would be overrun by a next round as big as the last, or ``max_rounds`` rounds ran.

    The budget counts work, never time: the same course gives the same bound and status on a quiet or a loaded
    machine (the final MILP has a node limit, ``MILP_NODES``, for the same reason).

    ``cache``: arc bounds already computed for this course and jump model (a :class:`Planner` keeps one, so a
    replan reuses every cell pair an earlier plan bounded; a reused bound is not counted as work).

    When the rounds stop short of the target and at most ``milp_max_arcs`` arcs lie on chains below it, those
    arcs go to the cvxpy mixed-integer relaxation (:mod:`services.planner.relaxation`) with the last round's
    shifted cuts: every chain through another arc already reaches the target, so ``min(MILP, target)`` is a
    valid bound, and the MILP's exact landing coupling makes it at least as tight as the DP on those arcs.
    (Run every round it never changed a result on the seed course's replans but doubled their time.)

    :raises BoundCancelled: as soon as ``cancel()`` is true (checked before every jump's arc bounds).
    """
    n = len(cand.segs)
    lag = LagrangeCosts(cm, jm, cand)
    reach = max_reach(jm, cm)
    cache = cells.BoundCache() if cache is None else cache
    computed0 = cache.computed
    layers = cells.initial_layers(cm, n, cell_m)
    target = ub * (1.0 - tol)
    best = -np.inf
    rounds = 0
    lag_work = 0
    while True:
        rounds += 1
        before = cache.computed - computed0 + lag_work
        arcs = cells.build_arcs(cm, jm, layers, reach, cache)
        costs, done = _costs(cm, jm, layers, arcs, lag=lag, target=target, cancel=cancel)
        lag_work += done
        lb, through, _ = cells.dp_bound(layers, arcs, costs)
        best = max(best, lb)
        work = cache.computed - computed0 + lag_work
        out_of_rounds = max_rounds is not None and rounds >= max_rounds
        if best >= target or out_of_rounds or work + ROUND_GROWTH * (work - before) > work_budget:
            if best < target and milp_max_arcs > 0:  # the last chance: exact landing coupling on few arcs
                best = max(best, _milp_below_target(cm, jm, layers, arcs, costs=costs, through=through, mu=lag.mu,
                                                    target=target, max_arcs=milp_max_arcs))
            return BoundResult(best, layers, arcs, rounds, work)
        layers, arcs, kept = cells.prune(layers, arcs, through, ub + 1e-9)
        costs = [c[k] for c, k in zip(costs, kept)]  # an arc's valid bound stays valid: no second evaluation
        _, _, cell_value = cells.dp_bound(layers, arcs, costs)
        want = [(v < target) & (layer.hi - layer.lo > MIN_CELL_M) for layer, v in zip(layers, cell_value)]
        layers = [layers[0], *(cells.split(la, w) for la, w in zip(layers[1:-1], want[1:-1])), layers[-1]]


def _milp_below_target(cm: CourseModel, jm: JumpModel, layers: list[cells.Layer], arcs: list[cells.Arcs], *,
                       costs: list[FloatArray], through: list[FloatArray], mu: FloatArray, target: float,
                       max_arcs: int) -> float:
    """``min(MILP, target)`` (s) over the arcs whose best chain is below ``target``; ``-inf`` when they are too
    many (more than ``max_arcs``)."""
    below = [t < target for t in through]
    count = sum(int(b.sum()) for b in below)
    if count > max_arcs:
        return -np.inf
    if count == 0:
        return target
    sub_layers, sub_arcs, _ = cells.prune(layers, arcs, [np.where(b, t, np.inf) for b, t in zip(below, through)],
                                       target)
    sub_costs = [c[b] for c, b in zip(costs, below)]
    value = milp_bound(cm, jm, sub_layers, sub_arcs, max_nodes=MILP_NODES, shifted=(sub_costs, mu))
    return min(value, target)


def _costs(cm: CourseModel, jm: JumpModel, layers: list[cells.Layer], arcs: list[cells.Arcs], *,
           lag: LagrangeCosts, target: float,
           cancel: Callable[[], bool] | None = None) -> tuple[list[FloatArray], int]:
    """Per arc the better of two valid bounds (s) on its shifted time: the cell bound and the Lagrangian's; and
    how many Lagrangian arc bounds were computed (work).

    The Lagrangian's is computed only for arcs whose best chain under the cell bound is below ``target``: a
    chain through any other arc already reaches ``target``, whichever valid costs the rest get.
    """
    shifted = cells.shifted_costs(jm, layers, arcs, lag.mu)
    _, through, _ = cells.dp_bound(layers, arcs, shifted)
    out = []
    work = 0
    for k, (cost, arc, thr) in enumerate(zip(shifted, arcs, through)):
        if cancel is not None and cancel():
            raise BoundCancelled
        sel = np.flatnonzero(thr < target)
        if sel.size:
            box = cells.arc_boxes(cm, layers[k], layers[k + 1], arc)
            sub = cells.ArcBoxes(*(getattr(box, f)[sel] for f in ("p0", "p1", "zp", "x0", "x1", "z", "cross")))
            cost = cost.copy()
            cost[sel] = np.maximum(cost[sel], lag.costs(k, sub, arc.bounds.theta_lb[sel]))
            work += int(sel.size)
        out.append(cost)
    return out, work


def proves_infeasible(cm: CourseModel, jm: JumpModel, n_jumps: int, *, cell_m: float) -> bool:
    """True if no chain of ``n_jumps`` arcs survives the rigorous arc tests: no plan of that length exists."""
    layers = cells.initial_layers(cm, n_jumps, cell_m)
    arcs = cells.build_arcs(cm, jm, layers, max_reach(jm, cm), cells.BoundCache())
    lb, _, _ = cells.dp_bound(layers, arcs, [a.bounds.t_lb for a in arcs])
    return not np.isfinite(lb)


class CellToGo:
    """A cheap, per-course lower bound for replanning: a backward min-plus DP over landing cells.

    The inner cells (every allowed segment cut into ``cell_m`` pieces) and the rigorous constant bound of every
    cell-to-cell arc depend only on the course, so ``value[k, c]`` (s), a lower bound on any k-jump chain from a
    landing in cell ``c`` to the goal, is computed once. A start then only needs its own arcs to every cell.
    """

    def __init__(self, cm: CourseModel, jm: JumpModel, cell_m: float) -> None:
        self.cm, self.jm = cm, jm
        layers = cells.initial_layers(cm, 2, cell_m)
        self.inner, self.goal = layers[1], layers[2]
        self.reach = max_reach(jm, cm)
        self.cache = cells.BoundCache()
        self.step = cells.build_arcs(cm, jm, [self.inner, self.inner], self.reach, self.cache)[0]
        last = cells.build_arcs(cm, jm, [self.inner, self.goal], self.reach, self.cache)[0]
        first = np.full(self.inner.size, np.inf)
        np.minimum.at(first, last.src, last.bounds.t_lb)
        self.value = first[None, :]

    def _extend(self, k_max: int) -> None:
        rows = [self.value]
        last = self.value[-1]
        for _ in range(self.value.shape[0], k_max):
            nxt = np.full(self.inner.size, np.inf)
            np.minimum.at(nxt, self.step.src, self.step.bounds.t_lb + last[self.step.dst])
            rows.append(nxt[None, :])
            last = nxt
        self.value = np.concatenate(rows)

    def _first_jump(self, start: tuple[float, float], lo: FloatArray, hi: FloatArray,
                    z: FloatArray) -> FloatArray:
        """A valid bound (s) on a jump from ``start`` to a landing in each cell ``[lo, hi]`` at ``z`` (m).

        It drops the speed and clearance limits: ``t² = (2/g)(a·tan θ − b)`` is increasing in ``a`` and linear in
        ``tan θ``, so its minimum over the cell and ``[θ_min, θ_max]`` is at ``a_lo`` and an end of the θ range;
        cells out of reach (or not ahead of the start) get ``inf``.
        """
        jm, (sx, sz) = self.jm, start
        a_lo = lo - sx + jm.dx_foot
        b = z - sz + jm.dz_foot
        s = (2.0 / jm.g) * np.minimum(a_lo * np.tan(jm.th_min) - b, a_lo * np.tan(jm.th_max) - b)
        t = np.sqrt(np.maximum(s, jm.t_min**2))
        return np.where((hi > sx) & (lo - sx <= self.reach), t, np.inf)

    def bound(self, start: tuple[float, float], n_jumps: int) -> float:
        """Lower bound (s) on every ``n_jumps``-jump chain from the landing ``start = (x, z)`` (m) to the goal."""
        if n_jumps == 1:
            g = self.goal
            return float(self._first_jump(start, g.lo, g.hi, g.z)[0])
        self._extend(n_jumps - 1)
        first = self._first_jump(start, self.inner.lo, self.inner.hi, self.inner.z)
        return float(np.min(first + self.value[n_jumps - 2]))
