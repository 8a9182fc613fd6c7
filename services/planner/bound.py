"""Rigorous lower bound: branch-and-bound over landing cells with a Lagrangian-shifted min-plus DP.

Each round bounds every arc (cell pair) rigorously, runs the DP, prunes arcs that cannot beat the incumbent and
halves the cells whose best chain is still below the target ``ub·(1 - tol)``. The shift ``mu`` (the incumbent's
marginal cost of each landing) telescopes out of the chain sum, so it changes no value, only how tight the
per-arc bounds are near the incumbent.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.planner import cells
from services.planner.course_model import CourseModel
from services.planner.jump import FloatArray, JumpModel, flight
from services.planner.primal import Candidate, max_reach, min_angle

FD_STEP_M = 1e-6
MIN_CELL_M = 1e-7
ROUND_GROWTH = 4.0


@dataclass(frozen=True)
class BoundResult:
    """The best proven lower bound (s), the surviving layers and arcs, and the rounds run."""

    lower_s: float
    layers: list[cells.Layer]
    arcs: list[cells.Arcs]
    rounds: int


def _jump_time(cm: CourseModel, jm: JumpModel, start: tuple[float, float], end: tuple[float, float]) -> float:
    """Cheapest flight time (s) from landing ``start`` to ``end`` (m), NaN if none is found."""
    (xp, zp), (x, z) = start, end
    th = min_angle(jm, np.array([xp]), np.array([zp]), np.array([x]), np.array([z]), edges=cm.crossed(xp, x))
    if np.isnan(th[0]):
        return np.nan
    return float(flight(jm, xp, zp, x, z, theta=th)[0][0])


def _derivative(f: Callable[[float], float], x: float) -> float:
    """Central (else one-sided) finite difference of ``f`` at ``x``; NaN if undefined on both sides.

    The jump time is a smooth function of the landing beyond the segment too, so no clipping is needed.
    """
    a, b = x - FD_STEP_M, x + FD_STEP_M
    fa, fx, fb = f(a), f(x), f(b)
    for (p, fp), (q, fq) in (((a, fa), (b, fb)), ((x, fx), (b, fb)), ((a, fa), (x, fx))):
        if q > p and np.isfinite(fp) and np.isfinite(fq):
            return (fq - fp) / (q - p)
    return np.nan


def marginal_costs(cm: CourseModel, jm: JumpModel, cand: Candidate) -> FloatArray:
    """``mu[n] = -d t_n / d x_n`` (s/m) at the incumbent (else ``d t_{n+1} / d x_n``), 0 at start and goal."""
    n = len(cand.segs)
    mu = np.zeros(n + 1)
    x, z = cand.x, cand.z
    for k in range(1, n):
        d_in = _derivative(lambda v, k=k: _jump_time(cm, jm, (x[k - 1], z[k - 1]), (v, z[k])), x[k])
        d_out = _derivative(lambda v, k=k: _jump_time(cm, jm, (v, z[k]), (x[k + 1], z[k + 1])), x[k])
        mu[k] = -d_in if np.isfinite(d_in) else (d_out if np.isfinite(d_out) else 0.0)
    return mu


def lower_bound(cm: CourseModel, jm: JumpModel, cand: Candidate, ub: float, *, tol: float, cell_m: float,
                budget_s: float, max_rounds: int | None = None) -> BoundResult:
    """Raise a valid lower bound on the N-jump optimum until it is within ``tol`` of ``ub``, the time budget
    (s) would be overrun by the next round, or ``max_rounds`` rounds ran."""
    t_end = time.perf_counter() + budget_s
    n = len(cand.segs)
    mu = marginal_costs(cm, jm, cand)
    reach = max_reach(jm, cm)
    cache = cells.BoundCache()
    layers = cells.initial_layers(cm, n, cell_m)
    target = ub * (1.0 - tol)
    best = -np.inf
    rounds = 0
    while True:
        rounds += 1
        t_round = time.perf_counter()
        arcs = cells.build_arcs(cm, jm, layers, reach, cache)
        costs = cells.shifted_costs(jm, layers, arcs, mu)
        lb, through, _ = cells.dp_bound(layers, arcs, costs)
        best = max(best, lb)
        now = time.perf_counter()
        last = now - t_round
        out_of_rounds = max_rounds is not None and rounds >= max_rounds
        if best >= target or out_of_rounds or now + ROUND_GROWTH * last > t_end:
            return BoundResult(best, layers, arcs, rounds)
        layers, arcs = cells.prune(layers, arcs, through, ub + 1e-9)
        costs = cells.shifted_costs(jm, layers, arcs, mu)
        _, _, cell_value = cells.dp_bound(layers, arcs, costs)
        grown = [layers[0]]
        for layer, value in zip(layers[1:-1], cell_value[1:-1]):
            grown.append(cells.split(layer, (value < target) & (layer.hi - layer.lo > MIN_CELL_M)))
        layers = [*grown, layers[-1]]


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
