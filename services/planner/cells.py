"""Layered landing cells and the arcs between them: a rigorous lower bound by a min-plus DP, and pruning.

Layer ``n`` holds the cells landing ``n`` may lie in (layer 0 is the start point, layer N the goal). An arc of
jump ``n`` joins a cell of layer ``n-1`` to a cell of layer ``n``; its constant time bound comes from
:mod:`services.planner.arcs`. Every chain of landings lies in some chain of arcs, so the shortest arc chain is a
valid lower bound; an arc whose best chain through it exceeds the incumbent cannot hold an optimum and is pruned.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from services.planner.arcs import ArcBounds, ArcBoxes, arc_bounds
from services.planner.course_model import CourseModel
from services.planner.jump import FloatArray, JumpModel


@dataclass(frozen=True)
class Layer:
    """Landing cells ``[lo, hi]`` (m) at height ``z`` (m) on segment ``seg`` (-1: the start point)."""

    lo: FloatArray
    hi: FloatArray
    z: FloatArray
    seg: np.ndarray

    @property
    def size(self) -> int:
        return int(self.lo.size)

    def take(self, idx: np.ndarray) -> Layer:
        return Layer(self.lo[idx], self.hi[idx], self.z[idx], self.seg[idx])


@dataclass(frozen=True)
class Arcs:
    """The arcs of one jump: cell indices in the previous and next layer, and their bounds."""

    src: np.ndarray
    dst: np.ndarray
    bounds: ArcBounds


def initial_layers(cm: CourseModel, n_jumps: int, cell_m: float) -> list[Layer]:
    """Every allowed segment cut into cells of at most ``cell_m`` (m) for each inner landing."""
    lo, hi, z, seg = [], [], [], []
    for i, s in enumerate(cm.segments):
        k = max(1, int(np.ceil((s.hi_m - s.lo_m) / cell_m)))
        edges = np.linspace(s.lo_m, s.hi_m, k + 1)
        lo.append(edges[:-1])
        hi.append(edges[1:])
        z.append(np.full(k, s.height_m))
        seg.append(np.full(k, i))
    inner = Layer(np.concatenate(lo), np.concatenate(hi), np.concatenate(z), np.concatenate(seg))
    start = Layer(np.array([cm.start_x_m]), np.array([cm.start_x_m]), np.array([cm.start_z_m]), np.array([-1]))
    g = cm.goal_x_m
    goal = Layer(np.array([g]), np.array([g]), np.array([0.0]), np.array([cm.goal_segment]))
    return [start] + [inner] * (n_jumps - 1) + [goal]


def _candidates(cm: CourseModel, a: Layer, b: Layer, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of cells that a forward jump of at most ``reach`` (m) could join."""
    order = np.argsort(b.lo)
    blo = b.lo[order]
    first = np.searchsorted(blo, a.lo - np.max(b.hi - b.lo), side="left")
    last = np.searchsorted(blo, a.hi + reach, side="right")
    counts = np.maximum(last - first, 0)
    src = np.repeat(np.arange(a.size), counts)
    offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    dst = order[np.repeat(first, counts) + offs]
    keep = (b.hi[dst] > a.lo[src]) & (b.seg[dst] >= a.seg[src])
    return src[keep], dst[keep]


class BoundCache:
    """Arc bounds already computed, keyed by the arc's cell pair (cells only ever split, so most are reused)."""

    def __init__(self) -> None:
        self._index: dict[bytes, int] = {}
        self._all: ArcBounds | None = None  # every bound computed, in index order
        self.computed = 0
        """Arc bounds computed so far (the bound's unit of work)."""

    def lookup(self, cm: CourseModel, jm: JumpModel, keys: FloatArray) -> ArcBounds:
        """Bounds for each row ``(p0, p1, zp, x0, x1, z)`` of ``keys``, computing only the unseen ones."""
        if keys.shape[0] == 0:  # no arc can join these layers (e.g. one jump cannot reach the goal)
            e = np.zeros(0)
            return ArcBounds(np.zeros(0, dtype=bool), e, e, e, e, e, e, e)
        raw = [row.tobytes() for row in keys]
        missing = [i for i, k in enumerate(raw) if k not in self._index]
        if missing:
            new = keys[missing]
            ex = np.array([e.x_m for e in cm.edges])
            cross = (new[:, 1:2] < ex[None, :]) & (ex[None, :] < new[:, 3:4])
            box = ArcBoxes(new[:, 0], new[:, 1], new[:, 2], new[:, 3], new[:, 4], new[:, 5], cross)
            base = self.computed
            fresh = arc_bounds(jm, box, cm.edges)
            old = self._all
            self._all = fresh if old is None else ArcBounds(
                *(np.concatenate((getattr(old, f), getattr(fresh, f))) for f in _FIELDS))
            self.computed += len(missing)
            for j, i in enumerate(missing):
                self._index.setdefault(raw[i], base + j)
        every = self._all
        assert every is not None
        idx = np.fromiter((self._index[k] for k in raw), dtype=int, count=len(raw))
        return _take(every, idx)


_FIELDS = ("feasible", "theta_lb", "a_lo", "a_hi", "t_lb", "a0", "t0", "slope")


def _take(b: ArcBounds, idx: np.ndarray) -> ArcBounds:
    return ArcBounds(*(getattr(b, f)[idx] for f in _FIELDS))


def build_arcs(cm: CourseModel, jm: JumpModel, layers: list[Layer], reach: float,
               cache: BoundCache) -> list[Arcs]:
    """Arcs of every jump with their rigorous bounds; arcs proven infeasible are dropped."""
    out = []
    for a, b in itertools.pairwise(layers):
        s, d = _candidates(cm, a, b, reach)
        keys = np.stack((a.lo[s], a.hi[s], a.z[s], b.lo[d], b.hi[d], b.z[d]), axis=1)
        bounds = cache.lookup(cm, jm, keys)
        ok = np.flatnonzero(bounds.feasible)
        out.append(Arcs(s[ok], d[ok], _take(bounds, ok)))
    return out


def arc_boxes(cm: CourseModel, a: Layer, b: Layer, arc: Arcs) -> ArcBoxes:
    """The boxes of ``arc`` (cells of layers ``a`` → ``b``) with the edges each crosses."""
    p0, p1, x0, x1 = a.lo[arc.src], a.hi[arc.src], b.lo[arc.dst], b.hi[arc.dst]
    ex = np.array([e.x_m for e in cm.edges])
    cross = (p1[:, None] < ex[None, :]) & (ex[None, :] < x0[:, None])
    return ArcBoxes(p0, p1, a.z[arc.src], x0, x1, b.z[arc.dst], cross)


def shifted_costs(jm: JumpModel, layers: list[Layer], arcs: list[Arcs], mu: FloatArray) -> list[FloatArray]:
    """Per arc, a lower bound (s) on ``t + mu[n]·x - mu[n-1]·xp`` over the arc's box.

    The shifted terms telescope (``mu`` is 0 at the fixed start and goal), so any ``mu`` keeps the chain sum a
    valid bound; ``mu`` near the incumbent's marginal costs makes the bound second-order tight near it. The
    secant part is linear in ``(xp, a)`` and is minimised over the vertices of the box polygon.
    """
    out = []
    for n, arc in enumerate(arcs, 1):
        a_lay, b_lay, bd = layers[n - 1], layers[n], arc.bounds
        m0, m1 = mu[n - 1], mu[n]
        p0, p1 = a_lay.lo[arc.src], a_lay.hi[arc.src]
        x0, x1 = b_lay.lo[arc.dst], b_lay.hi[arc.dst]
        shift_min = np.minimum(m1 * x0, m1 * x1) - np.maximum(m0 * p0, m0 * p1)
        const = bd.t_lb + shift_min
        lin = _min_over_polygon(jm, (p0, p1), (x0, x1), (bd.a_lo, bd.a_hi),
                                (bd.t0 - bd.slope * bd.a0 - m1 * jm.dx_foot, bd.slope + m1, m1 - m0))
        out.append(np.maximum(const, lin))
    return out


def _min_over_polygon(jm: JumpModel, xp: tuple[FloatArray, FloatArray], x: tuple[FloatArray, FloatArray],
                      a: tuple[FloatArray, FloatArray],
                      coef: tuple[FloatArray, FloatArray, float]) -> FloatArray:
    """Min of ``c0 + ca·a + cp·xp`` over ``xp ∈ [p0,p1]``, ``a ∈ [a0,a1]``, ``xp + a - dx_foot ∈ [x0,x1]``."""
    c0, ca, cp = coef
    s_lo, s_hi = x[0] + jm.dx_foot, x[1] + jm.dx_foot
    cands = []
    for pv in xp:
        cands += [(pv, av) for av in a] + [(pv, sv - pv) for sv in (s_lo, s_hi)]
    for av in a:
        cands += [(sv - av, av) for sv in (s_lo, s_hi)]
    best = np.full(np.broadcast(c0, xp[0]).shape, np.inf)
    eps = 1e-12
    for pv, av in cands:
        inside = (pv >= xp[0] - eps) & (pv <= xp[1] + eps) & (av >= a[0] - eps) & (av <= a[1] + eps)
        inside &= (pv + av >= s_lo - eps) & (pv + av <= s_hi + eps)
        best = np.where(inside, np.minimum(best, c0 + ca * av + cp * pv), best)
    return best


def dp_bound(layers: list[Layer], arcs: list[Arcs],
             costs: list[FloatArray]) -> tuple[float, list[FloatArray], list[FloatArray]]:
    """Shortest arc chain (s) under per-arc ``costs``, the best chain value through each arc (s) and through
    each cell (s, per layer)."""
    n = len(arcs)
    fwd = [np.zeros(1)] + [np.full(layers[k].size, np.inf) for k in range(1, n + 1)]
    for k, a in enumerate(arcs):
        np.minimum.at(fwd[k + 1], a.dst, fwd[k][a.src] + costs[k])
    bwd = [np.full(layers[k].size, np.inf) for k in range(n)] + [np.zeros(1)]
    for k in range(n - 1, -1, -1):
        np.minimum.at(bwd[k], arcs[k].src, costs[k] + bwd[k + 1][arcs[k].dst])
    through = [fwd[k][a.src] + costs[k] + bwd[k + 1][a.dst] for k, a in enumerate(arcs)]
    return float(fwd[n][0]), through, [f + b for f, b in zip(fwd, bwd)]


def prune(layers: list[Layer], arcs: list[Arcs], through: list[FloatArray],
          limit: float) -> tuple[list[Layer], list[Arcs], list[np.ndarray]]:
    """Drop arcs whose best chain exceeds ``limit`` (s) and the cells no surviving arc touches; also returns the
    indices of the kept arcs of each jump (to carry per-arc values along)."""
    keep_arcs = [t <= limit for t in through]
    used = [np.zeros(layer.size, dtype=bool) for layer in layers]
    for k, (a, m) in enumerate(zip(arcs, keep_arcs)):
        used[k][a.src[m]] = True
        used[k + 1][a.dst[m]] = True
    new_index = [np.cumsum(u) - 1 for u in used]
    new_layers = [layer.take(np.flatnonzero(u)) for layer, u in zip(layers, used)]
    new_arcs, kept = [], []
    for k, (a, m) in enumerate(zip(arcs, keep_arcs)):
        idx = np.flatnonzero(m)
        new_arcs.append(Arcs(new_index[k][a.src[m]], new_index[k + 1][a.dst[m]], _take(a.bounds, idx)))
        kept.append(idx)
    return new_layers, new_arcs, kept


def split(layer: Layer, mask: np.ndarray) -> Layer:
    """Halve the cells selected by ``mask``."""
    mid = 0.5 * (layer.lo + layer.hi)
    lo = np.concatenate((layer.lo[~mask], layer.lo[mask], mid[mask]))
    hi = np.concatenate((layer.hi[~mask], mid[mask], layer.hi[mask]))
    z = np.concatenate((layer.z[~mask], layer.z[mask], layer.z[mask]))
    seg = np.concatenate((layer.seg[~mask], layer.seg[mask], layer.seg[mask]))
    return Layer(lo, hi, z, seg)
