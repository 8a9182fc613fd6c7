"""Guess-free primal: a min-plus DP over a landing grid, then an SLSQP polish with the segment sequence fixed.

The cost of a jump depends only on its two landings (the cheapest angle is the smallest feasible one, because the
flight time rises with θ), so a DP with exactly N layers over grid landings picks a segment sequence; the polish
then moves the landings and angles continuously. Neither step proves anything: the bound lives in ``bound.py``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from services.planner.course_model import CourseModel
from services.planner.jump import Edge, FloatArray, JumpModel, flight, margins

THETA_GRID = 41
BISECT_STEPS = 40
SAFETY = 1e-9


@dataclass(frozen=True)
class Grid:
    """Grid landings: x (m), z (m) and segment index (-1 for the start point, index 0)."""

    x: FloatArray
    z: FloatArray
    seg: np.ndarray


@dataclass(frozen=True)
class Candidate:
    """A feasible chain: landings (N+1 incl. start, m), angles (N, rad) and segment indices (N)."""

    x: FloatArray
    z: FloatArray
    theta: FloatArray
    segs: tuple[int, ...]
    total_s: float


def build_grid(cm: CourseModel, step_m: float) -> Grid:
    """Landing points every ``step_m`` (m) on each segment, endpoints included, start point first."""
    xs, zs, ss = [np.array([cm.start_x_m])], [np.array([cm.start_z_m])], [np.array([-1])]
    for i, s in enumerate(cm.segments):
        n = max(1, int(np.ceil((s.hi_m - s.lo_m) / step_m)))
        x = np.linspace(s.lo_m, s.hi_m, n + 1) if s.hi_m > s.lo_m else np.array([s.lo_m])
        xs.append(x)
        zs.append(np.full_like(x, s.height_m))
        ss.append(np.full(x.shape, i))
    return Grid(np.concatenate(xs), np.concatenate(zs), np.concatenate(ss))


def min_angle(jm: JumpModel, xp: FloatArray, zp: FloatArray, x: FloatArray, z: FloatArray, *,
              edges: tuple[Edge, ...]) -> FloatArray:
    """Smallest feasible launch angle (rad) per landing pair, NaN where none is found on the θ grid.

    A θ grid finds the first feasible angle, bisection sharpens it against the previous (infeasible) one.
    """
    th = np.linspace(jm.th_min, jm.th_max, THETA_GRID)
    mg = margins(jm, xp[..., None], zp[..., None], x[..., None], z[..., None], theta=th, edges=edges)
    ok = mg.min(axis=-1) >= 0.0
    k = np.argmax(ok, axis=-1)
    found = ok.any(axis=-1)
    lo = th[np.maximum(k - 1, 0)]
    hi = th[k]
    need = found & (k > 0)
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        good = margins(jm, xp, zp, x, z, theta=mid, edges=edges).min(axis=-1) >= 0.0
        hi = np.where(need & good, mid, hi)
        lo = np.where(need & ~good, mid, lo)
    return np.where(found, hi, np.nan)


def pair_costs(cm: CourseModel, jm: JumpModel, grid: Grid) -> tuple[FloatArray, FloatArray]:
    """Dense cost (s) and angle (rad) matrices ``[from, to]`` of the cheapest jump between grid landings."""
    m = grid.x.size
    cost = np.full((m, m), np.inf)
    theta = np.full((m, m), np.nan)
    groups = [np.flatnonzero(grid.seg == s) for s in range(-1, len(cm.segments))]
    reach = max_reach(jm, cm)
    for gi in groups:
        for gj in groups[1:]:
            xp, x = grid.x[gi][:, None], grid.x[gj][None, :]
            if x.max() <= xp.min() or x.min() - xp.max() > reach:
                continue
            edges = cm.crossed(float(xp.max()), float(x.min()))
            zp = np.broadcast_to(grid.z[gi][:, None], (gi.size, gj.size))
            z = np.broadcast_to(grid.z[gj][None, :], (gi.size, gj.size))
            xpb, xb = np.broadcast_arrays(xp, x)
            live = (xb > xpb) & (xb - xpb <= reach)
            th = np.full(xb.shape, np.nan)
            th[live] = min_angle(jm, xpb[live], zp[live], xb[live], z[live], edges=edges)
            t, _ = flight(jm, xpb, zp, xb, z, theta=np.where(np.isnan(th), jm.th_min, th))
            cost[np.ix_(gi, gj)] = np.where(np.isnan(th), np.inf, t)
            theta[np.ix_(gi, gj)] = th
    return cost, theta


def max_reach(jm: JumpModel, cm: CourseModel) -> float:
    """Upper bound (m) on the horizontal length of any jump (largest drop, speed limit, θ_min)."""
    drop = max([0.0, *(s.height_m for s in cm.segments), cm.start_z_m])
    b = -drop + jm.dz_foot
    t = (jm.v_max + np.sqrt(jm.v_max**2 + 2 * jm.g * (jm.r - b))) / jm.g
    return float((jm.r + jm.v_max * min(t, jm.t_max)) * np.cos(jm.th_min) + abs(jm.dx_foot))


def dp_values(cost: FloatArray, n_max: int) -> tuple[FloatArray, np.ndarray]:
    """Min-plus DP from grid point 0: ``value[n, j]`` (s) of the best n-jump chain to ``j`` and its argmins."""
    m = cost.shape[0]
    value = np.full((n_max + 1, m), np.inf)
    arg = np.zeros((n_max + 1, m), dtype=int)
    value[0, 0] = 0.0
    for n in range(1, n_max + 1):
        tot = value[n - 1][:, None] + cost
        arg[n] = np.argmin(tot, axis=0)
        value[n] = tot[arg[n], np.arange(m)]
    return value, arg


def dp_chain(grid: Grid, theta: FloatArray, value: FloatArray, arg: np.ndarray, *, n: int,
             goal: int) -> Candidate:
    """Backtrack the n-jump DP chain ending at grid point ``goal``."""
    idx = [goal]
    for k in range(n, 0, -1):
        idx.append(int(arg[k, idx[-1]]))
    idx.reverse()
    th = np.array([theta[i, j] for i, j in itertools.pairwise(idx)])
    return Candidate(grid.x[idx], grid.z[idx], th, tuple(int(grid.seg[i]) for i in idx[1:]),
                     float(value[n, goal]))


def chain_edges(cm: CourseModel, segs: tuple[int, ...]) -> list[tuple[Edge, ...]]:
    """Edges crossed by each jump of a segment sequence (fixed by the sequence)."""
    out = []
    prev_hi = cm.start_x_m
    for s in segs:
        seg = cm.segments[s]
        out.append(cm.crossed(prev_hi, seg.lo_m))
        prev_hi = seg.hi_m
    return out


def polish(cm: CourseModel, jm: JumpModel, cand: Candidate) -> Candidate | None:
    """SLSQP over the inner landings and all angles, with the segment sequence fixed; None if it fails."""
    n = len(cand.segs)
    edges = chain_edges(cm, cand.segs)
    z = cand.z
    x_end = cand.x[-1]

    def unpack(v: FloatArray) -> tuple[FloatArray, FloatArray]:
        return np.concatenate(([cand.x[0]], v[: n - 1], [x_end])), v[n - 1:]

    def total(v: FloatArray) -> float:
        x, th = unpack(v)
        a = x[1:] - x[:-1] + jm.dx_foot
        b = z[1:] - z[:-1] + jm.dz_foot
        return float(np.sum(np.sqrt(np.maximum((2 / jm.g) * (a * np.tan(th) - b), 1e-12))))

    def cons(v: FloatArray) -> FloatArray:
        x, th = unpack(v)
        a = x[1:] - x[:-1] + jm.dx_foot
        b = z[1:] - z[:-1] + jm.dz_foot
        s = (2 / jm.g) * (a * np.tan(th) - b)
        parts = [s - (jm.t_min + SAFETY) ** 2]
        for k in range(n):
            if s[k] <= 0:
                parts.append(np.full(3 + len(edges[k]), s[k]))
            else:
                parts.append(margins(jm, x[k], z[k], x[k + 1], z[k + 1], theta=th[k], edges=edges[k])[1:] - SAFETY)
        return np.concatenate(parts)

    bounds = [(cm.segments[s].lo_m, cm.segments[s].hi_m) for s in cand.segs[:-1]]
    bounds += [(jm.th_min, jm.th_max)] * n
    v0 = np.concatenate((cand.x[1:-1], np.clip(cand.theta, jm.th_min, jm.th_max)))
    res = minimize(total, v0, method="SLSQP", bounds=bounds, constraints=[{"type": "ineq", "fun": cons}],
                   options={"ftol": 1e-13, "maxiter": 300})
    x, th = unpack(res.x)
    if not np.all(cons(res.x) >= -0.5 * SAFETY):
        return None
    return Candidate(x, z, th, cand.segs, total(res.x))
