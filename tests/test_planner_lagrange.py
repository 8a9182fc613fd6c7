"""Validity of the second-order (Lagrangian, interval Taylor) arc bounds: no feasible jump in an arc's box may
have a shifted time below the arc's bound, on the seed course and on random courses and rig geometries."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.planner import cells, lagrange
from services.planner.arcs import arc_bounds
from services.planner.core import Planner, PlanOptions
from services.planner.jump import JumpModel, flight, margins
from services.planner.primal import Candidate, max_reach
from shared.config import Course, Obstacle, load_course, load_robot, resolve_course_path


def _arcs_near_incumbent(planner: Planner, cell_m: float) -> tuple:
    """The seed-style setting: the incumbent, its multipliers and every arc of the cell layers."""
    p = planner.plan(options=PlanOptions(bound_rounds=1, milp_max_arcs=0))
    assert p.jumps, p.message
    cm, jm = planner.model, planner.jm
    x = np.array([p.start_x_m] + [j.x_land_m for j in p.jumps])
    z = np.array([p.start_z_m] + [j.z_land_m for j in p.jumps])
    th = np.radians([j.theta_deg for j in p.jumps])
    cand = Candidate(x, z, th, tuple(j.surface for j in p.jumps), p.objective_s)
    mu, lam = lagrange.multipliers(cm, jm, cand)
    layers = cells.initial_layers(cm, len(p.jumps), cell_m)
    arcs = cells.build_arcs(cm, jm, layers, max_reach(jm, cm), cells.BoundCache())
    return cm, jm, cand, mu, lam, layers, arcs


def _violations(cm, jm: JumpModel, mult, layers, arcs, *, rng: np.random.Generator,
                max_arcs: int) -> tuple[int, int]:
    """(feasible samples tested, samples below their arc's bound) over up to ``max_arcs`` arcs per jump."""
    mu, lam = mult
    tested = bad = 0
    for k, arc in enumerate(arcs):
        pick = rng.choice(arc.src.size, size=min(max_arcs, arc.src.size), replace=False)
        sub = cells.Arcs(arc.src[pick], arc.dst[pick], cells._take(arc.bounds, pick))
        box = cells.arc_boxes(cm, layers[k], layers[k + 1], sub)
        bound = lagrange.arc_costs(jm, box, cm.edges, sub.bounds.theta_lb, mu=(mu[k], mu[k + 1]), lam=lam[k])
        m = 400
        i = np.repeat(np.arange(sub.src.size), m)
        xp = box.p0[i] + rng.random(i.size) * (box.p1[i] - box.p0[i])
        x = box.x0[i] + rng.random(i.size) * (box.x1[i] - box.x0[i])
        th = jm.th_min + rng.random(i.size) ** 2 * (jm.th_max - jm.th_min)
        mg = margins(jm, xp, box.zp[i], x, box.z[i], theta=th, edges=cm.edges)
        need = np.concatenate((np.ones((i.size, 4), dtype=bool), box.cross[i]), axis=1)
        ok = np.all(np.where(need, mg >= 0, True), axis=1)
        t, _ = flight(jm, xp, box.zp[i], x, box.z[i], theta=th)
        val = t + mu[k + 1] * x - mu[k] * xp
        tested += int(ok.sum())
        bad += int(np.sum(ok & (val < bound[i] - 1e-9)))
    return tested, bad


def test_lagrangian_bound_valid_on_seed_course() -> None:
    robot = load_robot()
    planner = Planner(load_course(resolve_course_path("seed_parkour")), robot)
    cm, jm, _, mu, lam, layers, arcs = _arcs_near_incumbent(planner, 0.04)
    assert np.any(lam > 0), "the seed optimum has active clearance and speed limits"
    tested, bad = _violations(cm, jm, (mu, lam), layers, arcs, rng=np.random.default_rng(1), max_arcs=60)
    assert tested > 1000
    assert bad == 0


@pytest.mark.parametrize("seed", range(3))
def test_lagrangian_bound_valid_on_random_courses_and_rigs(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    robot = load_robot()
    pm = replace(robot.planner, g_mps2=float(rng.uniform(4.0, 11.0)), takeoff_r_m=float(rng.uniform(0.15, 0.25)),
                 flight_r_m=float(rng.uniform(0.15, 0.19)), flight_theta_deg=float(rng.uniform(88.0, 98.0)))
    robot = replace(robot, planner=pm)
    goal = 1.8
    obst = [Obstacle(0.7, float(rng.uniform(0.05, 0.25)), float(rng.uniform(0.1, 0.3))),
            Obstacle(1.3, float(rng.uniform(0.05, 0.2)), 0.12)]
    course = Course(name=f"random_{seed}", start_x_m=0.0, goal_x_m=goal, edge_margin_m=0.03,
                    clearance_margin_m=0.05, n_jumps=None, obstacles=obst)
    planner = Planner(course, robot)
    try:
        cm, jm, _, mu, lam, layers, arcs = _arcs_near_incumbent(planner, 0.05)
    except AssertionError:
        pytest.skip("random course infeasible for this rig")
    tested, bad = _violations(cm, jm, (mu, lam), layers, arcs, rng=rng, max_arcs=40)
    assert tested > 200
    assert bad == 0
    proven = planner.plan(options=PlanOptions(bound_rounds=3, milp_max_arcs=0, bound_work=1_000_000))
    brute = Planner(course, robot, PlanOptions(grid_m=0.005)).plan(
        options=PlanOptions(grid_m=0.005, bound_rounds=1, milp_max_arcs=0))
    assert proven.bound_s <= min(proven.objective_s, brute.objective_s) + 1e-9


def test_taylor_bound_is_second_order_at_the_optimum() -> None:
    """Around the seed optimum, halving the cells cuts the arc-bound slack about fourfold (not twofold)."""
    robot = load_robot()
    planner = Planner(load_course(resolve_course_path("seed_parkour")), robot)
    cm, jm, cand, mu, lam, *_ = _arcs_near_incumbent(planner, 0.04)
    t, _ = flight(jm, cand.x[:-1], cand.z[:-1], cand.x[1:], cand.z[1:], theta=cand.theta)
    ex = np.array([e.x_m for e in cm.edges])

    def slack(h: float) -> float:
        total = 0.0
        for k in (1, 6, 9):  # the jumps on an active clearance (9: and on the speed limit)
            lo_hi = []
            for v, fixed in ((cand.x[k], k == 0), (cand.x[k + 1], k == len(cand.segs) - 1)):
                lo_hi.append((v, v) if fixed else (v - h / 2, v + h / 2))
            (p0, p1), (x0, x1) = lo_hi
            one = lambda v: np.array([v])  # noqa: E731
            box = cells.ArcBoxes(one(p0), one(p1), one(cand.z[k]), one(x0), one(x1), one(cand.z[k + 1]),
                                 ((p1 < ex) & (ex < x0))[None, :])
            th_lb = arc_bounds(jm, box, cm.edges).theta_lb
            b = lagrange.arc_costs(jm, box, cm.edges, th_lb, mu=(mu[k], mu[k + 1]), lam=lam[k])[0]
            exact = t[k] + mu[k + 1] * cand.x[k + 1] - mu[k] * cand.x[k]
            assert b <= exact + 1e-9
            total += exact - b
        return total

    s1, s2 = slack(0.004), slack(0.002)
    assert s2 < s1 / 3.0
