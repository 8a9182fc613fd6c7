"""Validity of the rigorous arc tests in :mod:`services.planner.arcs`: ``possible`` is a *necessary* condition
(no feasible jump in a box and θ interval it rules out), and the exact corner maximum of the clearance
polynomial is never below the polynomial at any point of the box."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.planner.arcs import ArcBoxes, _corner_clearance, possible
from services.planner.jump import Edge, JumpModel, margins
from shared.config import load_robot


def _rig(rng: np.random.Generator) -> JumpModel:
    pm = load_robot().planner
    pm = replace(pm, g_mps2=float(rng.uniform(4.0, 11.0)), takeoff_r_m=float(rng.uniform(0.15, 0.25)),
                 flight_r_m=float(rng.uniform(0.15, 0.19)), flight_theta_deg=float(rng.uniform(86.0, 98.0)))
    return JumpModel.from_config(pm)


def _boxes_around_edge(rng: np.random.Generator, n: int, edge_x: float) -> tuple[ArcBoxes, np.ndarray, np.ndarray]:
    """Small random boxes (0.1–20 mm cells) with the take-off before and the landing after ``edge_x``, and
    random θ intervals (0.001°–3°) in [65°, 85°]."""
    w0 = 10.0 ** rng.uniform(-4, np.log10(0.02), n)
    w1 = 10.0 ** rng.uniform(-4, np.log10(0.02), n)
    p0 = edge_x - rng.uniform(0.05, 0.7, n)
    x0 = edge_x + rng.uniform(0.0, 0.6, n)
    zp = rng.choice([0.0, 0.1, 0.2], n)
    z = rng.choice([0.0, 0.1, 0.2, 0.3], n)
    th0 = np.radians(rng.uniform(65.0, 84.9, n))
    th1 = np.minimum(th0 + np.radians(10.0 ** rng.uniform(-3, np.log10(3.0), n)), np.radians(85.0))
    box = ArcBoxes(p0, p0 + w0, zp, x0, x0 + w1, z, np.ones((n, 1), dtype=bool))
    return box, th0, th1


def _samples(rng: np.random.Generator, box: ArcBoxes, th0: np.ndarray, th1: np.ndarray,
             per_box: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``per_box`` uniform points (take-off x, landing x, θ) in every box and θ interval, with their box index."""
    i = np.repeat(np.arange(th0.size), per_box)
    u = rng.random((3, i.size))
    xp = box.p0[i] + u[0] * (box.p1[i] - box.p0[i])
    x = box.x0[i] + u[1] * (box.x1[i] - box.x0[i])
    th = th0[i] + u[2] * (th1[i] - th0[i])
    return i, xp, x, th


@pytest.mark.parametrize("seed", range(4))
def test_possible_never_rules_out_a_feasible_jump(seed: int) -> None:
    rng = np.random.default_rng(7 + seed)
    jm = _rig(rng)
    edge = Edge(x_m=1.0, height_m=float(rng.uniform(0.1, 0.45)), is_front=bool(seed % 2), obstacle=0)
    box, th0, th1 = _boxes_around_edge(rng, 4000, edge.x_m)
    ok = possible(jm, box, (edge,), th0, th1)
    i, xp, x, th = _samples(rng, box, th0, th1)
    mg = margins(jm, xp, box.zp[i], x, box.z[i], theta=th, edges=(edge,))
    feasible = np.all(mg >= 0, axis=1)
    assert feasible.sum() > 500, "the sample must hold feasible jumps to test anything"
    assert not np.any(feasible & ~ok[i]), "possible() ruled out a box holding a feasible jump"


@pytest.mark.parametrize("seed", range(4))
def test_corner_clearance_is_the_maximum_over_the_box(seed: int) -> None:
    rng = np.random.default_rng(70 + seed)
    jm = _rig(rng)
    xe, he = 1.0, float(rng.uniform(0.1, 0.45))
    box, th0, th1 = _boxes_around_edge(rng, 4000, xe)
    corner = _corner_clearance(jm, box, (xe, he), (th0, th1, np.tan(th0), np.tan(th1)))
    known = np.isfinite(corner)
    assert known.mean() > 0.5, "the monotone case should be the common one on small boxes"
    i, xp, x, th = _samples(rng, box, th0, th1)
    beta = xe - xp - jm.r * np.cos(th) + jm.dx_foot
    d = x - xe
    p = he - box.zp[i] - jm.r * np.sin(th) + jm.dz_foot
    q = he - box.z[i]
    g = np.tan(th) * beta * d * (beta + d) - q * beta**2 - 2.0 * p * beta * d - p * d**2
    assert np.all(g[known[i]] <= corner[i][known[i]] + 1e-12)
