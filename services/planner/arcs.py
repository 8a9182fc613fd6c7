"""Rigorous per-arc bounds: a jump from a landing cell to a landing cell, over every θ it might use.

For a box ``xp ∈ [p0, p1]``, ``x ∈ [x0, x1]`` (fixed surfaces, fixed crossed edges) and a θ interval, each
constraint is relaxed by monotone interval bounds (tan, sec, sin, cos are monotone on (0°, 90°)) into a
*necessary* condition for feasibility. The first θ interval that passes gives ``theta_lb``: no feasible jump of
the box launches lower, and since the flight time rises with θ, ``t >= sqrt((2/g)(a tan(theta_lb) - b))`` on the
whole box. That function is concave in ``a``, so its secant over the box's ``a`` range is a valid linear
under-estimator (used by the mixed-integer relaxation); its value at the shortest ``a`` is a constant bound (used
by the cell DP). Clearance uses the exact identity, for a foot start ``S``, a landing ``Q`` and an edge point
``E`` at horizontal distances ``beta = E - S`` and ``d = Q - E``:
``u·beta·d·(beta + d) - q·beta² - 2·p·beta·d - p·d² >= 0`` with ``u = tan θ``, ``p = h_E - z_S``, ``q = h_E - z_Q``.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.planner.jump import Edge, FloatArray, JumpModel

COARSE = 20
REACH_STEPS = np.radians([1e-3, 1e-2, 0.1, 1.0])
MAX_SCAN = 80
THETA_TOL = 2e-6
CORNER_TOL = 1e-12  # relative slack on the exact corner value (floating-point rounding)


@dataclass(frozen=True)
class ArcBoxes:
    """A batch of arcs: start cells ``[p0, p1]`` at ``zp`` and end cells ``[x0, x1]`` at ``z`` (m).

    ``cross`` (arcs × edges, bool) marks the edges each arc crosses.
    """

    p0: FloatArray
    p1: FloatArray
    zp: FloatArray
    x0: FloatArray
    x1: FloatArray
    z: FloatArray
    cross: np.ndarray

    def each(self, fn: Callable[[FloatArray], FloatArray], cross: np.ndarray) -> ArcBoxes:
        """``fn`` applied to every coordinate array, with the crossings ``cross``."""
        return ArcBoxes(fn(self.p0), fn(self.p1), fn(self.zp), fn(self.x0), fn(self.x1), fn(self.z), cross)


@dataclass(frozen=True)
class ArcBounds:
    """Per arc: ``feasible`` (False = proven empty), ``theta_lb`` (rad), the valid ``a`` range (m), the constant
    time bound ``t_lb`` (s) and the secant ``t >= t0 + slope·(a - a0)`` valid on the range."""

    feasible: np.ndarray
    theta_lb: FloatArray
    a_lo: FloatArray
    a_hi: FloatArray
    t_lb: FloatArray
    a0: FloatArray
    t0: FloatArray
    slope: FloatArray


def interval_mul(alo: FloatArray, ahi: FloatArray, blo: FloatArray,
                 bhi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Interval product ``[alo, ahi]·[blo, bhi]`` (elementwise, broadcasting)."""
    p, q, r, s = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return np.minimum(np.minimum(p, q), np.minimum(r, s)), np.maximum(np.maximum(p, q), np.maximum(r, s))



def _isq(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    sq_hi = np.maximum(lo * lo, hi * hi)
    sq_lo = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(lo * lo, hi * hi))
    return sq_lo, sq_hi


def possible(jm: JumpModel, box: ArcBoxes, edges: tuple[Edge, ...], th0: FloatArray,
              th1: FloatArray) -> np.ndarray:
    """Necessary condition for a feasible jump with θ in ``[th0, th1]`` (arrays broadcast against arcs)."""
    c = 2.0 / jm.g
    a_lo = box.x0 - box.p1 + jm.dx_foot
    a_hi = box.x1 - box.p0 + jm.dx_foot
    b = box.z - box.zp + jm.dz_foot
    u0, u1 = np.tan(th0), np.tan(th1)
    s0, s1 = 1.0 / np.cos(th0), 1.0 / np.cos(th1)
    ok = (a_hi > 0) & (c * (a_hi * u1 - b) >= jm.t_min**2) & (c * (a_lo * u0 - b) <= jm.t_max**2)
    # v <= v_max: a·sec - r <= v_max·sqrt(c(a·tan - b)) relaxed to the interval ends; convex in a.
    a_star = ((jm.v_max * c * u1 / (2 * s0)) ** 2 / c + b) / u1
    a_v = np.clip(a_star, a_lo, a_hi)
    def g1(a: FloatArray) -> FloatArray:
        return a * s0 - jm.r - jm.v_max * np.sqrt(np.maximum(c * (a * u1 - b), 0.0))
    ok &= np.minimum(g1(a_v), g1(a_lo)) <= 0
    # v >= v_min: a·sec - r >= v_min·sqrt(c(a·tan - b)); the max over a is at an end or at the kink.
    def h(a: FloatArray) -> FloatArray:
        return a * s1 - jm.r - jm.v_min * np.sqrt(np.maximum(c * (a * u0 - b), 0.0))
    kink = np.clip(b / u0, a_lo, a_hi)
    ok &= np.maximum(np.maximum(h(a_lo), h(a_hi)), h(kink)) >= 0
    if edges and box.cross.any():
        ok &= _clearance_possible(jm, box, edges, (th0, th1, u0, u1))
    return ok


def _clearance_possible(jm: JumpModel, box: ArcBoxes, edges: tuple[Edge, ...],
                        th: tuple[FloatArray, FloatArray, FloatArray, FloatArray]) -> np.ndarray:
    th0, th1, u0, u1 = th
    ok = np.ones(np.broadcast(box.p0, th0).shape, dtype=bool)
    rc_lo, rc_hi = jm.r * np.cos(th1), jm.r * np.cos(th0)
    rs_lo, rs_hi = jm.r * np.sin(th0), jm.r * np.sin(th1)
    for k, e in enumerate(edges):
        mask = box.cross[:, k].reshape(box.p0.shape)
        if not mask.any():
            continue
        xe = e.x_m if e.is_front else e.x_m - jm.knee_dx
        he = e.height_m if e.is_front else e.height_m - jm.knee_dz
        beta = (xe - box.p1 - rc_hi + jm.dx_foot, xe - box.p0 - rc_lo + jm.dx_foot)
        d = (box.x0 - xe, box.x1 - xe)
        alpha = (box.x0 - box.p1 + jm.dx_foot - rc_hi, box.x1 - box.p0 + jm.dx_foot - rc_lo)
        p = (he - box.zp - rs_hi + jm.dz_foot, he - box.zp - rs_lo + jm.dz_foot)
        q = he - box.z
        bd = interval_mul(*beta, *d)
        bda = interval_mul(*bd, *alpha)
        term1 = np.maximum(u0 * bda[1], u1 * bda[1])
        b2 = _isq(*beta)
        term2 = np.where(q >= 0, -q * b2[0], -q * b2[1])
        pbd = interval_mul(*p, *bd)
        d2 = _isq(*d)
        pd2 = interval_mul(*p, *d2)
        upper = term1 + term2 - 2.0 * pbd[0] - pd2[0]
        upper = np.minimum(upper, _corner_clearance(jm, box, (xe, he), th))
        ok &= ~mask | (upper >= 0)
    return ok


def _corner_clearance(jm: JumpModel, box: ArcBoxes, edge: tuple[float, float],
                      th: tuple[FloatArray, FloatArray, FloatArray, FloatArray]) -> FloatArray:
    """The exact maximum of the clearance polynomial ``G`` over the box and θ interval where ``G`` is provably
    monotone in ``xp``, ``x`` and θ there (else ``+inf``, so the interval bound decides).

    ``G = u·β·d·(β+d) − q·β² − 2p·β·d − p·d²`` with ``β = xe − xp − r cos θ + dx_foot``, ``d = x − xe``,
    ``p = he − zp − r sin θ + dz_foot``, ``q = he − z``, ``u = tan θ``. Its partials, bounded by interval
    arithmetic over the whole box, fix the sign of each: ``∂G/∂x = ∂G/∂d``, ``∂G/∂xp = −∂G/∂β`` and
    ``∂G/∂θ = sec²θ·β·d·(β+d) + r sin θ·∂G/∂β + r cos θ·(2β·d + d²)``. Where all three signs are fixed the
    maximum is at one corner, evaluated exactly: the interval bound's dependency over-estimate (it treats β, d
    and β+d as independent) disappears, which keeps the clearance-limited θ lower bound tight on small cells.
    """
    th0, th1, u0, u1 = th
    xe, he = edge
    cos_lo, cos_hi = np.cos(th1), np.cos(th0)
    sin_lo, sin_hi = np.sin(th0), np.sin(th1)
    beta = (xe - box.p1 - jm.r * cos_hi + jm.dx_foot, xe - box.p0 - jm.r * cos_lo + jm.dx_foot)
    d = (box.x0 - xe, box.x1 - xe)
    p = (he - box.zp - jm.r * sin_hi + jm.dz_foot, he - box.zp - jm.r * sin_lo + jm.dz_foot)
    q = he - box.z
    u = (u0, u1)
    two_d = (2.0 * d[0], 2.0 * d[1])
    two_b = (2.0 * beta[0], 2.0 * beta[1])
    # dG/dd = u·β·(β + 2d) − 2p·β − 2p·d = u·β·(β + 2d) − 2p·(β + d)
    ub = interval_mul(*u, *beta)
    g_d = _isub(interval_mul(*ub, beta[0] + two_d[0], beta[1] + two_d[1]), interval_mul(2.0 * p[0], 2.0 * p[1],
                                                                         beta[0] + d[0], beta[1] + d[1]))
    # dG/dβ = u·d·(2β + d) − 2q·β − 2p·d
    ud = interval_mul(*u, *d)
    g_b = _isub(_isub(interval_mul(*ud, two_b[0] + d[0], two_b[1] + d[1]), _iscale(2.0 * q, *beta)),
                interval_mul(2.0 * p[0], 2.0 * p[1], *d))
    # dG/dθ = sec²θ·β·d·(β + d) + r sinθ·dG/dβ + r cosθ·(2β·d + d²)
    sec2 = (1.0 / cos_hi**2, 1.0 / cos_lo**2)
    bd = interval_mul(*beta, *d)
    bda = interval_mul(*bd, beta[0] + d[0], beta[1] + d[1])
    d2 = _isq(*d)
    g_t = _iadd(_iadd(interval_mul(*sec2, *bda), interval_mul(jm.r * sin_lo, jm.r * sin_hi, *g_b)),
                interval_mul(jm.r * cos_lo, jm.r * cos_hi, 2.0 * bd[0] + d2[0], 2.0 * bd[1] + d2[1]))
    known = ((g_d[0] >= 0) | (g_d[1] <= 0)) & ((g_b[0] >= 0) | (g_b[1] <= 0)) & ((g_t[0] >= 0) | (g_t[1] <= 0))
    x_c = np.where(g_d[0] >= 0, box.x1, box.x0)
    xp_c = np.where(g_b[0] >= 0, box.p0, box.p1)  # dG/dxp = −dG/dβ
    th_c = np.where(g_t[0] >= 0, th1, th0)
    b_c = xe - xp_c - jm.r * np.cos(th_c) + jm.dx_foot
    d_c = x_c - xe
    p_c = he - box.zp - jm.r * np.sin(th_c) + jm.dz_foot
    g_c = np.tan(th_c) * b_c * d_c * (b_c + d_c) - q * b_c**2 - 2.0 * p_c * b_c * d_c - p_c * d_c**2
    scale = np.abs(b_c) * np.abs(d_c) * (np.abs(b_c) + np.abs(d_c)) * np.tan(th_c) + 1.0
    return np.where(known, g_c + CORNER_TOL * scale, np.inf)


def _isub(a: tuple[FloatArray, FloatArray], b: tuple[FloatArray, FloatArray]) -> tuple[FloatArray, FloatArray]:
    return a[0] - b[1], a[1] - b[0]


def _iadd(a: tuple[FloatArray, FloatArray], b: tuple[FloatArray, FloatArray]) -> tuple[FloatArray, FloatArray]:
    return a[0] + b[0], a[1] + b[1]


def _iscale(k: FloatArray, lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    return np.minimum(k * lo, k * hi), np.maximum(k * lo, k * hi)


def theta_lower_bound(jm: JumpModel, box: ArcBoxes, edges: tuple[Edge, ...]) -> tuple[np.ndarray, FloatArray,
                                                                                          FloatArray]:
    """Per arc: possibly feasible, the lowest possibly-feasible θ (rad) and the largest possible ``a`` (m).

    Arcs that may launch at θ_min itself are done at once. For the rest a scan keeps ``lo`` (no feasible θ below
    it) and a step ``w``: a failing interval ``[lo, lo + w]`` moves ``lo`` past it, a passing one halves ``w``,
    until ``w`` is below ``THETA_TOL``.
    """
    grid = np.linspace(jm.th_min, jm.th_max, COARSE + 1)
    col = box.each(lambda f: f[:, None], box.cross)
    ok = possible(jm, col, edges, grid[:-1][None, :], grid[1:][None, :])
    feasible = ok.any(axis=1)
    a_hi = np.where(ok, _vmax_reach(jm, col, grid[:-1][None, :], grid[1:][None, :]), -np.inf).max(axis=1)
    lo = grid[np.argmax(ok, axis=1)]
    w = np.full(lo.shape, grid[1] - grid[0])
    at_min = possible(jm, box, edges, np.full(lo.shape, jm.th_min), np.full(lo.shape, jm.th_min))
    active = feasible & ~(at_min & (lo == jm.th_min))
    for _ in range(MAX_SCAN):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        sub = box.each(lambda f: f[idx], box.cross[idx])  # noqa: B023 (used at once)
        hi = np.minimum(lo[idx] + w[idx], jm.th_max)
        passed = possible(jm, sub, edges, lo[idx], hi)
        lo[idx] = np.where(passed, lo[idx], hi)
        w[idx] = np.where(passed, 0.5 * w[idx], w[idx])
        active[idx] = (w[idx] > THETA_TOL) & (lo[idx] < jm.th_max)
    feasible &= lo < jm.th_max
    return feasible, lo, np.minimum(a_hi, _reach_above(jm, box, edges, lo))


def _reach_above(jm: JumpModel, box: ArcBoxes, edges: tuple[Edge, ...], th_lb: FloatArray) -> FloatArray:
    """Largest possible ``a`` (m) for θ >= ``th_lb``, over geometrically growing θ pieces above it."""
    steps = np.concatenate(([0.0], REACH_STEPS, [jm.th_max]))
    reach = np.full(th_lb.shape, -np.inf)
    for s0, s1 in itertools.pairwise(steps):
        lo = np.minimum(th_lb + s0, jm.th_max)
        hi = np.minimum(th_lb + s1, jm.th_max) if s1 < jm.th_max else np.full(th_lb.shape, jm.th_max)
        live = possible(jm, box, edges, lo, hi) & (hi >= lo)
        reach = np.where(live, np.maximum(reach, _vmax_reach(jm, box, lo, hi)), reach)
    return reach


def _vmax_reach(jm: JumpModel, box: ArcBoxes, th0: FloatArray, th1: FloatArray) -> FloatArray:
    """Largest ``a`` (m) satisfying the interval-relaxed speed limit for θ in ``[th0, th1]``."""
    kv = (2.0 / jm.g) * jm.v_max**2
    b = box.z - box.zp + jm.dz_foot
    s0, u1 = 1.0 / np.cos(th0), np.tan(th1)
    qa, qb, qc = s0**2, -(2 * jm.r * s0 + kv * u1), jm.r**2 + kv * b
    disc = np.maximum(qb**2 - 4 * qa * qc, 0.0)
    return np.maximum((-qb + np.sqrt(disc)) / (2 * qa), jm.r / s0)


def arc_bounds(jm: JumpModel, box: ArcBoxes, edges: tuple[Edge, ...]) -> ArcBounds:
    """Rigorous θ lower bound, ``a`` range, constant time bound and secant under-estimator for each arc."""
    feasible, th_lb, a_reach = theta_lower_bound(jm, box, edges)
    c = 2.0 / jm.g
    b = box.z - box.zp + jm.dz_foot
    u = np.tan(th_lb)
    a_lo = np.maximum(box.x0 - box.p1 + jm.dx_foot, 0.0)
    a_hi = np.minimum(box.x1 - box.p0 + jm.dx_foot, a_reach)
    feasible &= a_hi >= a_lo

    def time(a: FloatArray) -> FloatArray:
        return np.sqrt(np.maximum(c * (a * u - b), jm.t_min**2))

    a_kink = (b + jm.t_min**2 / c) / u
    a0 = np.clip(a_kink, a_lo, a_hi)
    t0, t1 = time(a0), time(a_hi)
    with np.errstate(invalid="ignore"):
        slope = np.where(a_hi > a0, (t1 - t0) / np.where(a_hi > a0, a_hi - a0, 1.0), 0.0)
    return ArcBounds(feasible, th_lb, a_lo, a_hi, time(a_lo), a0, t0, slope)
