"""Guess-free primal: a min-plus DP over a landing grid (then ``polish.py`` moves the landings continuously).

The cost of a jump depends only on its two landings (the cheapest angle is the smallest feasible one, because the
flight time rises with θ). The grid pair costs and the backward DP tables ("value to go with n jumps left") depend
only on the course, so they are computed once per course; a start anywhere on the course only adds one row (the
jumps from the start to every grid landing). Nothing here proves anything: the bound lives in ``bound.py``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from services.planner.course_model import CourseModel
from services.planner.jump import Edge, FloatArray, JumpModel, flight, margins

THETA_GRID = 41
BISECT_STEPS = 24  # 24 halvings of a 0.5° step: 5e-10 rad, far below what the polish then moves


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
              edges: tuple[Edge, ...], cross: np.ndarray | None = None) -> FloatArray:
    """Smallest feasible launch angle (rad) per landing pair, NaN where none is found on the θ grid.

    A θ grid finds the first feasible angle, bisection sharpens it against the previous (infeasible) one.
    ``cross`` (pairs × edges, bool) selects the edges each pair crosses; default: all of ``edges``.
    """
    def worst(mg: FloatArray, mask: np.ndarray | None) -> FloatArray:
        if mask is not None:
            mg = np.concatenate((mg[..., :4], np.where(mask, mg[..., 4:], np.inf)), axis=-1)
        return mg.min(axis=-1)

    th = np.linspace(jm.th_min, jm.th_max, THETA_GRID)
    mg = margins(jm, xp[..., None], zp[..., None], x[..., None], z[..., None], theta=th, edges=edges)
    ok = worst(mg, None if cross is None else cross[..., None, :]) >= 0.0
    k = np.argmax(ok, axis=-1)
    found = ok.any(axis=-1)
    lo = th[np.maximum(k - 1, 0)]
    hi = th[k]
    need = found & (k > 0)
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        good = worst(margins(jm, xp, zp, x, z, theta=mid, edges=edges), cross) >= 0.0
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


def start_costs(cm: CourseModel, jm: JumpModel, grid: Grid, start: tuple[float, float]) -> tuple[FloatArray,
                                                                                                 FloatArray]:
    """Cost (s) and angle (rad) of the cheapest jump from ``start = (x, z)`` (m) to every grid landing
    (inf/NaN where none is found, and for the grid's own start point)."""
    sx, sz = start
    cost = np.full(grid.x.size, np.inf)
    theta = np.full(grid.x.size, np.nan)
    live = np.flatnonzero((grid.seg >= 0) & (grid.x > sx) & (grid.x - sx <= max_reach(jm, cm)))
    if live.size == 0:
        return cost, theta
    edges = tuple(e for e in cm.edges if sx < e.x_m < grid.x[live].max())
    ex = np.array([e.x_m for e in edges])
    cross = (sx < ex[None, :]) & (ex[None, :] < grid.x[live][:, None])
    xp, zp = np.full(live.size, sx), np.full(live.size, sz)
    th = min_angle(jm, xp, zp, grid.x[live], grid.z[live], edges=edges, cross=cross)
    t, _ = flight(jm, xp, zp, grid.x[live], grid.z[live], theta=np.where(np.isnan(th), jm.th_min, th))
    cost[live] = np.where(np.isnan(th), np.inf, t)
    theta[live] = th
    return cost, theta


@dataclass
class ToGo:
    """Backward DP over the grid: ``value[n, j]`` (s) is the best n-jump chain from landing ``j`` to the goal
    (the last grid point) and ``nxt[n, j]`` its next landing. Grows on demand with :meth:`extend`."""

    cost: FloatArray
    value: FloatArray
    nxt: np.ndarray

    @classmethod
    def start(cls, cost: FloatArray) -> ToGo:
        value = np.full((1, cost.shape[0]), np.inf)
        value[0, -1] = 0.0
        return cls(cost, value, np.zeros((1, cost.shape[0]), dtype=int))

    def extend(self, n_max: int) -> None:
        """Compute the tables up to ``n_max`` jumps left."""
        if self.value.shape[0] > n_max:
            return
        rows_v, rows_a = [self.value], [self.nxt]
        last = self.value[-1]
        for _ in range(self.value.shape[0], n_max + 1):
            tot = self.cost + last[None, :]
            arg = np.argmin(tot, axis=1)
            last = tot[np.arange(arg.size), arg]
            rows_v.append(last[None, :])
            rows_a.append(arg[None, :])
        self.value, self.nxt = np.concatenate(rows_v), np.concatenate(rows_a)

    def totals(self, first: FloatArray, n_max: int) -> FloatArray:
        """Best total (s) from a start with jump costs ``first`` (to every grid landing), for n = 0..n_max."""
        self.extend(n_max - 1)
        out = np.full(n_max + 1, np.inf)
        out[1:] = np.min(first[None, :] + self.value[:n_max], axis=1)
        return out

    def alternatives(self, grid: Grid, theta: FloatArray, start: tuple[float, float], *, first: FloatArray,
                     first_theta: FloatArray, n: int, limit: float) -> list[Candidate]:
        """The best n-jump chain through each (landing k, segment) pair, one per distinct segment sequence,
        ascending, those with totals (s) below ``limit`` only: other surface sequences for the polish to try.

        A forward min-plus pass from the start gives the best k-jump value at every grid landing; with the
        value to go it gives the best chain through each landing (n passes of the cost matrix).
        """
        self.extend(n - 1)
        m = self.cost.shape[0]
        fwd = [first]
        back = [np.full(m, -1)]
        for _ in range(1, n):
            live = np.flatnonzero(np.isfinite(fwd[-1]))  # only landings reachable so far (a replan's few)
            if live.size == 0:
                fwd.append(np.full(m, np.inf))
                back.append(np.full(m, -1))
                continue
            tot = fwd[-1][live][:, None] + self.cost[live]
            arg = np.argmin(tot, axis=0)
            fwd.append(tot[arg, np.arange(m)])
            back.append(live[arg])
        seen: dict[tuple[int, ...], Candidate] = {}
        n_seg = int(grid.seg.max()) + 1
        for k in range(1, n):  # landing k (1-based) of n-1 inner landings
            through = fwd[k - 1] + self.value[n - k]
            best = np.full(n_seg, np.inf)
            np.minimum.at(best, grid.seg[1:], through[1:])
            for sgi in np.flatnonzero(best < limit):
                cand_idx = np.flatnonzero(grid.seg == sgi)
                j = int(cand_idx[np.argmin(through[cand_idx])])
                idx = [j]
                for kk in range(k - 1, 0, -1):
                    idx.insert(0, int(back[kk][idx[0]]))
                for left in range(n - k, 0, -1):
                    idx.append(int(self.nxt[left, idx[-1]]))
                segs = tuple(int(grid.seg[i]) for i in idx)
                if segs in seen:
                    continue
                th = [float(first_theta[idx[0]])] + [float(theta[a, b]) for a, b in itertools.pairwise(idx)]
                x = np.concatenate(([start[0]], grid.x[idx]))
                z = np.concatenate(([start[1]], grid.z[idx]))
                seen[segs] = Candidate(x, z, np.array(th), segs, float(through[j]))
        return sorted(seen.values(), key=lambda c: c.total_s)

    def chain(self, grid: Grid, theta: FloatArray, start: tuple[float, float], *, first: FloatArray,
              first_theta: FloatArray, n: int) -> Candidate:
        """The best n-jump chain from ``start`` (m), first jump costs/angles ``first``/``first_theta``."""
        self.extend(n - 1)
        j = int(np.argmin(first + self.value[n - 1]))
        total = float(first[j] + self.value[n - 1, j])
        idx, th = [j], [float(first_theta[j])]
        for k in range(n - 1, 0, -1):
            nxt = int(self.nxt[k, idx[-1]])
            th.append(float(theta[idx[-1], nxt]))
            idx.append(nxt)
        x = np.concatenate(([start[0]], grid.x[idx]))
        z = np.concatenate(([start[1]], grid.z[idx]))
        return Candidate(x, z, np.array(th), tuple(int(grid.seg[i]) for i in idx), total)
