"""Second-order arc bounds: the jump's Lagrangian bounded over a box by an interval mean-value form.

For jump ``n`` from a take-off ``xp`` to a landing ``x`` at angle ``θ`` the *Lagrangian*
``L = t + μ_n·x − μ_{n−1}·xp + Σ_j λ_j·g_j`` (constraints ``g_j <= 0``: the time and speed limits and the
clearance of every crossed edge) is at most ``t + μ_n·x − μ_{n−1}·xp`` at every feasible point when ``λ >= 0``.
So, for *any* ``μ`` and ``λ >= 0``, a lower bound on ``min L`` over an arc's box (θ pieces proven infeasible by
:func:`services.planner.arcs.possible` dropped) is a valid shifted arc cost for the cell DP: the shifts telescope.
With ``μ, λ`` the incumbent's KKT multipliers, ``L`` is stationary at the incumbent, and the mean-value form
``L(y) >= L(c) + G·(y − c)`` (``G`` an interval enclosure of ``∇L`` over the box, computed by forward-mode
interval arithmetic, and ``c`` the box corner where ``L`` is monotone) loses only O(h²) near it, where the
constant cell bounds lose O(h) at optima on two active limits at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from services.planner.arcs import ArcBoxes, possible
from services.planner.arcs import interval_mul as _imul
from services.planner.course_model import CourseModel
from services.planner.jump import Edge, FloatArray, JumpModel
from services.planner.primal import Candidate

PIECES = 4
"""Initial θ pieces per arc."""
SPLITS = 6
"""Times the lowest θ piece of every arc is halved."""
ACTIVE_TOL = 1e-6
"""A constraint within this margin (s, m/s or m) at the incumbent gets a multiplier."""
SAFETY = 1e-12
"""Subtracted from every bound (s) against floating-point rounding of the point evaluation."""


@dataclass(frozen=True)
class D:
    """Interval value ``[lo, hi]``, gradient ``[glo, ghi]`` (axis 0: d/dxp, d/dx, d/dθ) and Hessian
    ``[hlo, hhi]`` (axes 0, 1) of a function over a box: second-order forward-mode interval arithmetic."""

    lo: FloatArray
    hi: FloatArray
    glo: FloatArray
    ghi: FloatArray
    hlo: FloatArray | None
    hhi: FloatArray | None

    def __add__(self, o: D | FloatArray | float) -> D:
        if isinstance(o, D):
            if self.hlo is None or o.hlo is None or self.hhi is None or o.hhi is None:
                return D(self.lo + o.lo, self.hi + o.hi, self.glo + o.glo, self.ghi + o.ghi, None, None)
            return D(self.lo + o.lo, self.hi + o.hi, self.glo + o.glo, self.ghi + o.ghi, self.hlo + o.hlo,
                     self.hhi + o.hhi)
        return D(self.lo + o, self.hi + o, self.glo, self.ghi, self.hlo, self.hhi)

    def __neg__(self) -> D:
        if self.hlo is None or self.hhi is None:
            return D(-self.hi, -self.lo, -self.ghi, -self.glo, None, None)
        return D(-self.hi, -self.lo, -self.ghi, -self.glo, -self.hhi, -self.hlo)

    def __sub__(self, o: D | FloatArray | float) -> D:
        return self + (-o)

    def scale(self, k: FloatArray | float) -> D:
        """Times a constant ``k`` (per element)."""
        k = np.asarray(k, dtype=float)
        pairs = [(np.minimum(k * lo, k * hi), np.maximum(k * lo, k * hi))
                 for lo, hi in ((self.lo, self.hi), (self.glo, self.ghi))]
        if self.hlo is None or self.hhi is None:
            return D(*pairs[0], *pairs[1], None, None)
        h = (np.minimum(k * self.hlo, k * self.hhi), np.maximum(k * self.hlo, k * self.hhi))
        return D(*pairs[0], *pairs[1], *h)

    def __mul__(self, o: D) -> D:
        lo, hi = _imul(self.lo, self.hi, o.lo, o.hi)
        g1, g2 = _imul(self.lo, self.hi, o.glo, o.ghi), _imul(o.lo, o.hi, self.glo, self.ghi)
        if self.hlo is None or o.hlo is None or self.hhi is None or o.hhi is None:
            return D(lo, hi, g1[0] + g2[0], g1[1] + g2[1], None, None)
        h1, h2 = _imul(self.lo, self.hi, o.hlo, o.hhi), _imul(o.lo, o.hi, self.hlo, self.hhi)
        c1, c2 = _outer(self, o), _outer(o, self)
        return D(lo, hi, g1[0] + g2[0], g1[1] + g2[1], h1[0] + h2[0] + c1[0] + c2[0], h1[1] + h2[1] + c1[1] + c2[1])

    def apply(self, val: tuple[FloatArray, FloatArray], d1: tuple[FloatArray, FloatArray],
              d2: tuple[FloatArray, FloatArray]) -> D:
        """``f(self)`` given enclosures of ``f``, ``f'`` and ``f''`` over the value range (chain rule)."""
        g = _imul(*d1, self.glo, self.ghi)
        if self.hlo is None or self.hhi is None:
            return D(val[0], val[1], g[0], g[1], None, None)
        h1, h2 = _imul(*d1, self.hlo, self.hhi), _imul(*d2, *_outer(self, self))
        return D(val[0], val[1], g[0], g[1], h1[0] + h2[0], h1[1] + h2[1])

    def sqrt(self) -> D:
        """``sqrt(self)`` for a positive interval (NaN where it is not)."""
        ok = self.lo > 0
        lo, hi = np.where(ok, self.lo, np.nan), np.where(ok, self.hi, np.nan)
        r_lo, r_hi = np.sqrt(lo), np.sqrt(hi)
        return self.apply((r_lo, r_hi), (0.5 / r_hi, 0.5 / r_lo), (-0.25 / (lo * r_lo), -0.25 / (hi * r_hi)))

    def square(self) -> D:
        lo = np.where((self.lo <= 0) & (self.hi >= 0), 0.0, np.minimum(self.lo**2, self.hi**2))
        two = np.full(self.lo.shape, 2.0)
        return self.apply((lo, np.maximum(self.lo**2, self.hi**2)), (2 * self.lo, 2 * self.hi), (two, two))


def _outer(a: D, b: D) -> tuple[FloatArray, FloatArray]:
    """Interval outer product of the gradients, ``∇a ∇bᵀ`` (3 × 3 × ...)."""
    return _imul(a.glo[:, None], a.ghi[:, None], b.glo[None, :], b.ghi[None, :])


def _var(lo: FloatArray, hi: FloatArray, axis: int, hess: bool = True) -> D:
    """Coordinate ``axis`` over ``[lo, hi]``; the Hessian is tracked only if ``hess``."""
    g = np.zeros((3, *lo.shape))
    g[axis] = 1.0
    if not hess:
        return D(lo, hi, g, g.copy(), None, None)
    h = np.zeros((3, 3, *lo.shape))
    return D(lo, hi, g, g.copy(), h, h.copy())


def _theta_fn(th0: FloatArray, th1: FloatArray, f: str, hess: bool = True) -> D:
    """tan, sec, sin or cos of θ in ``[th0, th1]`` ⊂ (0, π/2), where each and its first two derivatives are
    monotone, so their enclosures are their values at the ends."""
    th = _var(th0, th1, 2, hess)
    if f == "tan":
        vals = [np.tan(v) for v in (th0, th1)]
        d1 = [1 + u**2 for u in vals]
        d2 = [2 * (1 + u**2) * u for u in vals]
    elif f == "sec":
        vals = [1 / np.cos(v) for v in (th0, th1)]
        d1 = [sc * np.tan(v) for sc, v in zip(vals, (th0, th1))]
        d2 = [sc * np.tan(v) ** 2 + sc**3 for sc, v in zip(vals, (th0, th1))]
    elif f == "sin":
        vals = [np.sin(v) for v in (th0, th1)]
        d1 = [np.cos(th1), np.cos(th0)]
        d2 = [-vals[1], -vals[0]]
    else:
        vals = [np.cos(th1), np.cos(th0)]
        d1 = [-np.sin(th1), -np.sin(th0)]
        d2 = [-vals[1], -vals[0]]
    return th.apply((vals[0], vals[1]), (d1[0], d1[1]), (d2[0], d2[1]))


@dataclass(frozen=True)
class Box3:
    """Arc pieces: take-off ``[p0, p1]`` at ``zp``, landing ``[x0, x1]`` at ``z`` (m), θ in ``[th0, th1]``."""

    p0: FloatArray
    p1: FloatArray
    zp: FloatArray
    x0: FloatArray
    x1: FloatArray
    z: FloatArray
    th0: FloatArray
    th1: FloatArray


def constraint_terms(jm: JumpModel, b: Box3, edges: tuple[Edge, ...], which: list[int] | None = None,
                     hess: bool = True) -> tuple[D, list[D | None]]:
    """The flight time ``t`` (s) and constraints ``g_j <= 0``, written without divisions (each is the
    constraint times a positive factor, so its sign is unchanged wherever the jump exists):
    ``t_min − t``, ``t − t_max`` (s), ``v_min·t − (a·secθ − r)``, ``(a·secθ − r) − v_max·t`` (m), then for every
    course edge (foot over a front edge, knee over a back edge) ``(H_e − z0 − tanθ·β)·α² + (a·tanθ − b)·β²``
    (m³, the clearance times ``α²``; ``β`` the edge's distance from the point's ballistic start, ``α`` the
    foot's horizontal flight). Only the constraints in ``which`` (default all) are built; the rest are None."""
    want = set(range(4 + len(edges))) if which is None else set(which)
    xp, x, th = _var(b.p0, b.p1, 0, hess), _var(b.x0, b.x1, 1, hess), (b.th0, b.th1)
    tan = _theta_fn(*th, "tan", hess)
    a = x - xp + jm.dx_foot
    rise = a * tan - (b.z - b.zp + jm.dz_foot)
    t = rise.scale(2.0 / jm.g).sqrt()
    g: list[D | None] = [-t + jm.t_min if 0 in want else None, t - jm.t_max if 1 in want else None]
    reach = a * _theta_fn(*th, "sec", hess) - jm.r if want & {2, 3} else None
    g += [t.scale(jm.v_min) - reach if reach is not None and 2 in want else None,
          reach - t.scale(jm.v_max) if reach is not None and 3 in want else None]
    if not want - {0, 1, 2, 3}:
        return t, g + [None] * len(edges)
    sin, cos = _theta_fn(*th, "sin", hess), _theta_fn(*th, "cos", hess)
    alpha2 = (a - cos.scale(jm.r)).square()
    for i, e in enumerate(edges):
        if 4 + i not in want:
            g.append(None)
            continue
        dx, dz = (jm.dx_foot, jm.dz_foot) if e.is_front else (jm.dx_knee, jm.dz_knee)
        beta = -(xp + cos.scale(jm.r)) + (e.x_m + dx)
        short = -(sin.scale(jm.r) + tan * beta) + (e.height_m - b.zp + dz)
        g.append(short * alpha2 + rise * beta.square())
    return t, g


def lagrangian(jm: JumpModel, b: Box3, edges: tuple[Edge, ...], mu: tuple[float, float], lam: FloatArray, *,
               hess: bool = True) -> D:
    """``t + μ1·x − μ0·xp + Σ λ_j g_j`` over the boxes; ``lam`` is (pieces × (4 + edges)), 0 for inactive;
    the Hessian enclosure only if ``hess``."""
    used = [j for j in range(lam.shape[1]) if np.any(lam[:, j] > 0)]
    t, g = constraint_terms(jm, b, edges, used, hess)
    out = t + _var(b.x0, b.x1, 1, hess).scale(mu[1]) - _var(b.p0, b.p1, 0, hess).scale(mu[0])
    for j in used:
        gj = g[j]
        assert gj is not None
        out = out + gj.scale(lam[:, j])
    return out


def taylor_bound(jm: JumpModel, b: Box3, edges: tuple[Edge, ...], mu: tuple[float, float],
                 lam: FloatArray) -> FloatArray:
    """A lower bound (s) on the Lagrangian over each box.

    Directions where the gradient enclosure has one sign are fixed at the minimising face; over the rest the
    second-order form ``L(c) + ∇L(c)·d + ½ dᵀ H d`` (``c`` the centre, ``d = y − c``, ``H`` the interval Hessian
    of the whole box) is bounded term by term. The better of that and the interval value is returned; ``-inf``
    where the box reaches a singularity (a flight time not bounded away from 0).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        return _taylor(jm, b, edges, mu, lam)


def _taylor(jm: JumpModel, b: Box3, edges: tuple[Edge, ...], mu: tuple[float, float], lam: FloatArray) -> FloatArray:
    whole = lagrangian(jm, b, edges, mu, lam)
    lo = np.stack((b.p0, b.x0, b.th0))
    hi = np.stack((b.p1, b.x1, b.th1))
    lo, hi = np.where(whole.ghi <= 0, hi, lo), np.where(whole.glo >= 0, lo, hi)
    c = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    pt = lagrangian(jm, Box3(c[0], c[0], b.zp, c[1], c[1], b.z, c[2], c[2]), edges, mu, lam, hess=False)
    lin = -(np.abs(pt.glo) * half).sum(axis=0)
    dd = half[:, None] * half[None, :]
    diag = np.eye(3, dtype=bool).reshape((3, 3) + (1,) * (half.ndim - 1))
    assert whole.hlo is not None and whole.hhi is not None
    quad_lo = np.where(diag, np.minimum(whole.hlo, 0.0) * dd, -np.maximum(np.abs(whole.hlo), np.abs(whole.hhi)) * dd)
    best = np.fmax(pt.lo + lin + 0.5 * quad_lo.sum(axis=(0, 1)), whole.lo) - SAFETY
    return np.where(np.isnan(best), -np.inf, best)


def multipliers(cm: CourseModel, jm: JumpModel, cand: Candidate) -> tuple[FloatArray, FloatArray]:
    """KKT multipliers of the incumbent: ``mu`` (N+1, s/m, 0 at start and goal) and ``lam`` (N × (4 + edges),
    >= 0, only on active constraints), by bounded least squares on the stationarity of every jump.

    Any values keep the bound valid; these make each jump's Lagrangian stationary at the incumbent (up to
    the θ limits and the segment ends, which the cells and θ pieces hold as box limits).
    """
    n = len(cand.segs)
    grads, cols = [], []
    for k in range(n):
        xp, x, th = (np.array([v]) for v in (cand.x[k], cand.x[k + 1], cand.theta[k]))
        pt = Box3(xp, xp, np.array([cand.z[k]]), x, x, np.array([cand.z[k + 1]]), th, th)
        t, g_all = constraint_terms(jm, pt, cm.edges, hess=False)
        g = [gj for gj in g_all if gj is not None]
        grads.append((t.glo[:, 0], np.stack([gj.glo[:, 0] for gj in g])))
        crossed = [cand.x[k] < e.x_m < cand.x[k + 1] for e in cm.edges]
        cols += [(k, j) for j, gj in enumerate(g) if gj.lo[0] > -ACTIVE_TOL and (j < 4 or crossed[j - 4])]
    # rows: dθ_k for every jump, then dx_k for the inner landings (both jumps' terms; mu cancels)
    amat = np.zeros((2 * n - 1, len(cols)))
    rhs = np.concatenate(([-grads[k][0][2] for k in range(n)],
                          [-(grads[k - 1][0][1] + grads[k][0][0]) for k in range(1, n)]))
    for c, (k, j) in enumerate(cols):
        amat[k, c] = grads[k][1][j, 2]
        if k >= 1:
            amat[n + k - 1, c] += grads[k][1][j, 0]
        if k + 1 < n:
            amat[n + k, c] += grads[k][1][j, 1]
    extra, lo, hi = _limit_columns(cm, jm, cand)
    amat = np.hstack((amat, extra))
    lo = np.concatenate((np.zeros(len(cols)), lo))
    hi = np.concatenate((np.full(len(cols), np.inf), hi))
    lam = np.zeros((n, 4 + len(cm.edges)))
    if not (np.all(np.isfinite(amat)) and np.all(np.isfinite(rhs))):
        return np.zeros(n + 1), lam  # a degenerate incumbent: no shift is still a valid bound
    if amat.shape[1]:
        sol = lsq_linear(amat, rhs, bounds=(lo, hi)).x
        for c, (k, j) in enumerate(cols):
            lam[k, j] = sol[c]
    mu = np.zeros(n + 1)
    for k in range(1, n):
        mu[k] = -(grads[k - 1][0][1] + lam[k - 1] @ grads[k - 1][1][:, 1])
    return mu, lam


def _limit_columns(cm: CourseModel, jm: JumpModel, cand: Candidate) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Columns (and their bounds) for the incumbent's θ at a limit and landings at a segment end."""
    n = len(cand.segs)
    cols, lo, hi = [], [], []
    for k in range(n):
        for limit, sign in ((jm.th_min, 1.0), (jm.th_max, -1.0)):
            if abs(cand.theta[k] - limit) < ACTIVE_TOL:
                col = np.zeros(2 * n - 1)
                col[k] = -sign
                cols.append(col)
                lo.append(0.0)
                hi.append(np.inf)
    for k in range(1, n):
        s = cm.segments[cand.segs[k - 1]]
        for end, sign in ((s.hi_m, 1.0), (s.lo_m, -1.0)):
            if abs(cand.x[k] - end) < ACTIVE_TOL:
                col = np.zeros(2 * n - 1)
                col[n + k - 1] = sign
                cols.append(col)
                lo.append(0.0)
                hi.append(np.inf)
    if not cols:
        return np.zeros((2 * n - 1, 0)), np.zeros(0), np.zeros(0)
    return np.stack(cols, axis=1), np.array(lo), np.array(hi)


def arc_costs(jm: JumpModel, box: ArcBoxes, edges: tuple[Edge, ...], th_lb: FloatArray, *,
              mu: tuple[float, float], lam: FloatArray) -> FloatArray:
    """Lower bound (s) on the shifted time ``t + μ1·x − μ0·xp`` of each arc over its feasible part.

    θ from ``th_lb`` (no feasible jump below) to θ_max is cut into ``PIECES``; pieces that
    :func:`~services.planner.arcs.possible` rules out are dropped, and the lowest piece of each arc is halved
    ``SPLITS`` times. ``lam`` (4 + edges) is zeroed on edges an arc does not cross.
    """
    m = box.p0.size
    lam_arc = np.broadcast_to(lam, (m, lam.size)).copy()
    lam_arc[:, 4:] *= box.cross
    edges_th = np.linspace(0.0, 1.0, PIECES + 1)
    th0 = th_lb[:, None] + (jm.th_max - th_lb)[:, None] * edges_th[None, :-1]
    th1 = th_lb[:, None] + (jm.th_max - th_lb)[:, None] * edges_th[None, 1:]
    val = _pieces(jm, box, edges, np.repeat(np.arange(m), PIECES), th=(th0.ravel(), th1.ravel()), mu=mu,
                  lam_arc=lam_arc)
    lo_all, hi_all, v_all = th0, th1, val.reshape(m, PIECES)
    rows = np.arange(m)
    for _ in range(SPLITS):
        j = np.argmin(v_all, axis=1)
        a, b = lo_all[rows, j], hi_all[rows, j]
        mid = 0.5 * (a + b)
        live = np.isfinite(v_all[rows, j])
        idx = np.flatnonzero(live)
        if idx.size == 0:
            break
        both = _pieces(jm, box, edges, np.concatenate((idx, idx)),
                       th=(np.concatenate((a[idx], mid[idx])), np.concatenate((mid[idx], b[idx]))), mu=mu,
                       lam_arc=lam_arc)
        left, right = np.full(m, np.inf), np.full(m, np.inf)
        left[idx], right[idx] = both[:idx.size], both[idx.size:]
        v_all = v_all.copy()
        v_all[rows, j] = np.where(live, left, v_all[rows, j])
        hi_all = hi_all.copy()
        hi_all[rows, j] = np.where(live, mid, b)
        lo_all = np.concatenate((lo_all, np.where(live, mid, a)[:, None]), axis=1)
        hi_all = np.concatenate((hi_all, b[:, None]), axis=1)
        v_all = np.concatenate((v_all, right[:, None]), axis=1)
    return v_all.min(axis=1)


def _pieces(jm: JumpModel, box: ArcBoxes, edges: tuple[Edge, ...], arc: np.ndarray, *,
            th: tuple[FloatArray, FloatArray],
            mu: tuple[float, float], lam_arc: FloatArray) -> FloatArray:
    """Bounds (s) of the pieces ``(arc[i], [th0[i], th1[i]])`` with ``th = (th0, th1)``; ``inf`` where proven
    infeasible."""
    th0, th1 = th
    sub = ArcBoxes(box.p0[arc], box.p1[arc], box.zp[arc], box.x0[arc], box.x1[arc], box.z[arc], box.cross[arc])
    ok = possible(jm, sub, edges, th0, th1)
    b3 = Box3(sub.p0, sub.p1, sub.zp, sub.x0, sub.x1, sub.z, th0, th1)
    lam = lam_arc[arc]
    val = taylor_bound(jm, b3, edges, mu, lam)
    if np.any(lam > 0):  # far from the incumbent's θ the multipliers can only hurt: λ = 0 is valid too
        val = np.fmax(val, taylor_bound(jm, b3, edges, mu, np.zeros_like(lam)))
    return np.where(ok, val, np.inf)


class LagrangeCosts:
    """The Lagrangian arc bounds of one incumbent, memoised per jump and cell pair (cells only ever split)."""

    def __init__(self, cm: CourseModel, jm: JumpModel, cand: Candidate) -> None:
        self.cm, self.jm = cm, jm
        self.mu, self.lam = multipliers(cm, jm, cand)
        self._memo: list[dict[bytes, float]] = [{} for _ in cand.segs]

    def costs(self, k: int, box: ArcBoxes, th_lb: FloatArray) -> FloatArray:
        """Bounds (s) for the arcs ``box`` of jump ``k`` (0-based) with rigorous θ lower bounds ``th_lb``."""
        keys = np.stack((box.p0, box.p1, box.zp, box.x0, box.x1, box.z), axis=1)
        raw = [row.tobytes() for row in keys]
        memo = self._memo[k]
        miss = np.array([i for i, r in enumerate(raw) if r not in memo], dtype=int)
        if miss.size:
            sub = ArcBoxes(box.p0[miss], box.p1[miss], box.zp[miss], box.x0[miss], box.x1[miss], box.z[miss],
                           box.cross[miss])
            val = arc_costs(self.jm, sub, self.cm.edges, th_lb[miss], mu=(self.mu[k], self.mu[k + 1]), lam=self.lam[k])
            for i, v in zip(miss.tolist(), val.tolist()):
                memo[raw[i]] = v
        return np.fromiter((memo[r] for r in raw), dtype=float, count=len(raw))
