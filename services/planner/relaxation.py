"""The formulation of record: a cvxpy mixed-integer relaxation over landing-cell arcs, solved by HiGHS.

Binary ``y[e]`` picks arc ``e`` (jump ``n`` from a cell of landing ``n-1`` to a cell of landing ``n``); which
cells are picked fixes the surfaces and therefore the issue's ``δa``/``δb`` (past front/back edge) binaries.
Continuous, disaggregated ``xp[e]``, ``x[e]``, ``t[e]`` hold the take-off and landing x (m) and the flight time
(s) of the picked arc. Flow conservation makes the picks a chain; per-cell x conservation makes consecutive
jumps share their landing exactly. The time obeys the arc's constant bound and its secant under-estimator in
``a = x - xp + dx_foot`` (valid on the arc's box, see :mod:`services.planner.arcs`). The optimum is a valid lower
bound on Σt, at least as tight as the cell DP it refines.
"""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from services.planner.cells import Arcs, Layer
from services.planner.course_model import CourseModel
from services.planner.jump import JumpModel


def _incidence(arcs: list[Arcs], layers: list[Layer], offsets: list[int], n_arcs: int,
               k: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(into, out of) cell matrices for inner layer ``k``: rows are cells, columns are arcs."""
    into = sp.csr_matrix((np.ones(arcs[k - 1].dst.size), (arcs[k - 1].dst, offsets[k - 1] + np.arange(
        arcs[k - 1].dst.size))), shape=(layers[k].size, n_arcs))
    out = sp.csr_matrix((np.ones(arcs[k].src.size), (arcs[k].src, offsets[k] + np.arange(arcs[k].src.size))),
                        shape=(layers[k].size, n_arcs))
    return into, out


def build_problem(cm: CourseModel, jm: JumpModel, layers: list[Layer], arcs: list[Arcs], *,
                  shifted: tuple[list[np.ndarray], np.ndarray] | None = None) -> cp.Problem:
    """The mixed-integer relaxation; its optimal value is a lower bound on the N-jump optimum (s).

    ``shifted = (costs, mu)`` adds the cell bound's Lagrangian cuts: per arc ``e`` of jump ``n``, ``costs[n][e]``
    is a valid lower bound of ``t + mu[n+1]·x - mu[n]·xp`` over the arc's box, so ``t_e >= costs·y_e -
    mu[n+1]·x_e + mu[n]·xp_e`` (the disaggregated ``x_e``, ``xp_e`` vanish with ``y_e``). Summed over a chain the
    ``mu`` terms cancel exactly (consecutive jumps share their landing), so the relaxation is at least as tight as
    the shifted cell DP, without its freedom to move a landing within a cell between two jumps.
    """
    sizes = [a.src.size for a in arcs]
    offsets = [0, *np.cumsum(sizes).tolist()]
    m = offsets[-1]
    cat = lambda f: np.concatenate([f(k, a) for k, a in enumerate(arcs)])  # noqa: E731
    p_lo, p_hi = cat(lambda k, a: layers[k].lo[a.src]), cat(lambda k, a: layers[k].hi[a.src])
    x_lo, x_hi = cat(lambda k, a: layers[k + 1].lo[a.dst]), cat(lambda k, a: layers[k + 1].hi[a.dst])
    b = {f: cat(lambda k, a, f=f: getattr(a.bounds, f)) for f in ("a_lo", "a_hi", "t_lb", "a0", "t0", "slope")}
    y = cp.Variable(m, boolean=True)
    xp, x, t = cp.Variable(m), cp.Variable(m), cp.Variable(m)
    a = x - xp + jm.dx_foot * y
    cons = [xp >= cp.multiply(p_lo, y), xp <= cp.multiply(p_hi, y),
            x >= cp.multiply(x_lo, y), x <= cp.multiply(x_hi, y),
            a >= cp.multiply(b["a_lo"], y), a <= cp.multiply(b["a_hi"], y),
            t >= cp.multiply(b["t_lb"], y),
            t >= cp.multiply(b["t0"] - b["slope"] * b["a0"], y) + cp.multiply(b["slope"], a),
            cp.sum(y[offsets[0]:offsets[1]]) == 1]
    if shifted is not None:
        costs, mu = shifted
        lag = np.concatenate(costs)
        m0 = np.concatenate([np.full(a.src.size, mu[k]) for k, a in enumerate(arcs)])
        m1 = np.concatenate([np.full(a.src.size, mu[k + 1]) for k, a in enumerate(arcs)])
        finite = np.isfinite(lag)
        cons.append(t >= cp.multiply(np.where(finite, lag, 0.0), y) - cp.multiply(m1, x) + cp.multiply(m0, xp))
        if not finite.all():
            cons.append(y[np.flatnonzero(~finite)] == 0)
    for k in range(1, len(layers) - 1):
        into, out = _incidence(arcs, layers, offsets, m, k)
        cons += [into @ y == out @ y, into @ x == out @ xp]
    return cp.Problem(cp.Minimize(cp.sum(t)), cons)


def milp_bound(cm: CourseModel, jm: JumpModel, layers: list[Layer], arcs: list[Arcs], *,
               max_nodes: int, shifted: tuple[list[np.ndarray], np.ndarray] | None = None) -> float:
    """Solve the relaxation with HiGHS within ``max_nodes`` branch-and-bound nodes (a work limit, so the result
    does not depend on the machine's load); returns its proven dual bound (s), ``-inf`` if none was proven."""
    prob = build_problem(cm, jm, layers, arcs, shifted=shifted)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            # HiGHS's own output off (its C-level banner on fd 1 would corrupt ``hopper plan --json``)
            prob.solve(solver=cp.HIGHS, mip_rel_gap=1e-9, mip_max_nodes=max(int(max_nodes), 1), threads=1,
                       output_flag=False, log_to_console=False)
    except cp.SolverError:
        return -np.inf
    if prob.status == cp.INFEASIBLE:  # no chain of these arcs at all
        return np.inf
    extra = prob.solver_stats.extra_stats if prob.solver_stats is not None else None
    dual = getattr(extra, "mip_dual_bound", None)
    if dual is not None and np.isfinite(dual):
        return float(dual)
    if prob.status == cp.OPTIMAL and prob.value is not None:
        return float(prob.value) * (1.0 - 1e-9)
    return -np.inf
