"""Local polish of a chain with its segment sequence fixed: SLSQP with exact (complex-step) Jacobians.

Variables are the inner landing x (m) and every launch angle θ (rad); the start and the goal landing are fixed.
Each jump's constraints (``s = t² >= t_min²``, ``s <= t_max²``, ``v_min <= v <= v_max``, and the foot or knee
height over every edge it crosses) depend only on its own take-off x, landing x and θ, so three vectorised
complex-step passes (perturbing every take-off, every landing, every angle at once) give the whole Jacobian to
machine precision. The height of a point over an edge is evaluated in closed form:
``h = z0 + u·D − D²·(a·u − b)/L²`` with ``u = tan θ``, ``D`` the horizontal distance from the point's ballistic
start to the edge and ``L = a − r·cos θ`` the foot's horizontal flight distance.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from services.planner.blas import single_thread
from services.planner.course_model import CourseModel
from services.planner.jump import Edge, FloatArray, JumpModel
from services.planner.primal import Candidate

SAFETY = 1e-9
STEP = 1e-30
S_FLOOR = 1e-12


@dataclass(frozen=True)
class _EdgeRows:
    """The crossed edges of a fixed sequence, flattened: jump index, edge x (m), required height (m), and the
    hip → point offsets (m) of the foot (front edge) or knee (back edge)."""

    jump: np.ndarray
    x: FloatArray
    h: FloatArray
    dx: FloatArray
    dz: FloatArray

    @classmethod
    def build(cls, jm: JumpModel, edges: list[tuple[Edge, ...]]) -> _EdgeRows:
        rows = [(k, e) for k, es in enumerate(edges) for e in es]
        return cls(np.array([k for k, _ in rows], dtype=int), np.array([e.x_m for _, e in rows]),
                   np.array([e.height_m for _, e in rows]),
                   np.array([jm.dx_foot if e.is_front else jm.dx_knee for _, e in rows]),
                   np.array([jm.dz_foot if e.is_front else jm.dz_knee for _, e in rows]))


def chain_edges(cm: CourseModel, segs: tuple[int, ...]) -> list[tuple[Edge, ...]]:
    """Edges crossed by each jump of a segment sequence (fixed by the sequence)."""
    out = []
    prev_hi = cm.start_x_m
    for s in segs:
        seg = cm.segments[s]
        out.append(cm.crossed(prev_hi, seg.lo_m))
        prev_hi = seg.hi_m
    return out


def _terms(jm: JumpModel, xp: np.ndarray, x: np.ndarray, th: np.ndarray, *, zp: FloatArray, z: FloatArray,
           er: _EdgeRows) -> tuple[np.ndarray, np.ndarray]:
    """Per-jump flight time (s) and all constraint margins (``>= 0`` when met); works on complex inputs."""
    a = x - xp + jm.dx_foot
    b = z - zp + jm.dz_foot
    u, cos, sin = np.tan(th), np.cos(th), np.sin(th)
    q = a * u - b
    s = (2.0 / jm.g) * q
    s = np.where(s.real > S_FLOOR, s, S_FLOOR)
    t = np.sqrt(s)
    v = (a / cos - jm.r) / t
    k = er.jump
    d = er.x - xp[k] - jm.r * cos[k] + er.dx
    lx = a[k] - jm.r * cos[k]
    h = zp[k] + jm.r * sin[k] - er.dz + u[k] * d - d * d * q[k] / (lx * lx)
    cons = np.concatenate((s - (jm.t_min + SAFETY) ** 2, jm.t_max**2 - s, v - jm.v_min - SAFETY,
                           jm.v_max - v - SAFETY, h - er.h - SAFETY))
    return t, cons


class _Problem:
    """The fixed-sequence NLP: value, gradient, constraints and Jacobian from one memoised evaluation."""

    def __init__(self, cm: CourseModel, jm: JumpModel, cand: Candidate) -> None:
        self.jm, self.n = jm, len(cand.segs)
        self.x_first, self.x_last = float(cand.x[0]), float(cand.x[-1])
        self.zp, self.z = cand.z[:-1], cand.z[1:]
        self.er = _EdgeRows.build(jm, chain_edges(cm, cand.segs))
        self._key: bytes | None = None
        self._val: tuple[float, FloatArray, FloatArray, FloatArray] | None = None

    def unpack(self, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Landings (N+1, m) and angles (N, rad) from the variable vector."""
        n = self.n
        return np.concatenate(([self.x_first], v[: n - 1], [self.x_last])), v[n - 1:]

    def evaluate(self, v: FloatArray) -> tuple[float, FloatArray, FloatArray, FloatArray]:
        """Σt (s), its gradient, the constraint margins and their Jacobian at ``v``."""
        key = v.tobytes()
        if key == self._key and self._val is not None:
            return self._val
        n = self.n
        x, th = self.unpack(v)
        xp, xl = x[:-1], x[1:]
        terms = functools.partial(_terms, self.jm, zp=self.zp, z=self.z, er=self.er)
        t, cons = terms(xp, xl, th)
        dt_dxp, dc_dxp = (np.imag(f) / STEP for f in terms(xp + 1j * STEP, xl, th))
        dt_dx, dc_dx = (np.imag(f) / STEP for f in terms(xp, xl + 1j * STEP, th))
        dt_dth, dc_dth = (np.imag(f) / STEP for f in terms(xp, xl, th + 1j * STEP))
        grad = np.zeros(2 * n - 1)
        grad[: n - 1] = dt_dx[:-1] + dt_dxp[1:]
        grad[n - 1:] = dt_dth
        jump_of_row = np.concatenate([np.arange(n)] * 4 + [self.er.jump])
        jac = np.zeros((cons.size, 2 * n - 1))
        rows = np.arange(cons.size)
        land = jump_of_row < n - 1
        jac[rows[land], jump_of_row[land]] += dc_dx[land]
        take = jump_of_row > 0
        jac[rows[take], jump_of_row[take] - 1] += dc_dxp[take]
        jac[rows, n - 1 + jump_of_row] = dc_dth
        self._key, self._val = key, (float(np.sum(t.real)), grad, cons.real, jac)
        return self._val


def polish(cm: CourseModel, jm: JumpModel, cand: Candidate, *, max_iter: int = 200) -> Candidate | None:
    """SLSQP over the inner landings and all angles, with the segment sequence fixed; None if it fails."""
    prob = _Problem(cm, jm, cand)
    n = prob.n
    bounds = [(cm.segments[s].lo_m, cm.segments[s].hi_m) for s in cand.segs[:-1]]
    bounds += [(jm.th_min, jm.th_max)] * n
    v0 = np.concatenate((cand.x[1:-1], np.clip(cand.theta, jm.th_min, jm.th_max)))
    with single_thread():
        res = minimize(lambda v: prob.evaluate(v)[0], v0, jac=lambda v: prob.evaluate(v)[1], method="SLSQP",
                       bounds=bounds, constraints=[{"type": "ineq", "fun": lambda v: prob.evaluate(v)[2],
                                                    "jac": lambda v: prob.evaluate(v)[3]}],
                       options={"ftol": 1e-13, "maxiter": max_iter})
    vx = np.clip(res.x, [b[0] for b in bounds], [b[1] for b in bounds])
    total, _, cons, _ = prob.evaluate(vx)
    if not np.all(cons >= -0.5 * SAFETY):
        return None
    x, th = prob.unpack(vx)
    return Candidate(x, cand.z, th, cand.segs, total)
