"""The cvxpy mixed-integer relaxation (services/planner/relaxation.py) with the cell bound's shifted cuts, on the
arcs the DP leaves below the target: a valid bound (below the seed optimum) that is at least the DP's own."""

from __future__ import annotations

import numpy as np
import pytest

from services.planner import bound, cells
from services.planner.core import Planner, PlanOptions
from services.planner.course_model import build_course_model
from services.planner.lagrange import LagrangeCosts
from services.planner.primal import Candidate, max_reach
from services.planner.relaxation import milp_bound
from shared.config import load_course, load_robot, resolve_course_path

SEED_OPT = 5.6516627


@pytest.fixture(scope="module")
def seed_round5():
    robot = load_robot()
    course = load_course(resolve_course_path("seed_parkour"))
    planner = Planner(course, robot)
    p = planner.plan(options=PlanOptions(bound_rounds=1, milp_max_arcs=0))
    cm, jm = build_course_model(course), planner.jm
    x = np.array([p.start_x_m] + [j.x_land_m for j in p.jumps])
    z = np.array([p.start_z_m] + [j.z_land_m for j in p.jumps])
    cand = Candidate(x, z, np.radians([j.theta_deg for j in p.jumps]), tuple(j.surface for j in p.jumps),
                     p.objective_s)
    lag = LagrangeCosts(cm, jm, cand)
    target = cand.total_s * (1.0 - 1e-4)
    layers = cells.initial_layers(cm, len(p.jumps), 0.04)
    cache, reach = cells.BoundCache(), max_reach(jm, cm)
    for _ in range(4):  # four refinements: the fifth round's layers
        arcs = cells.build_arcs(cm, jm, layers, reach, cache)
        costs, _ = bound._costs(cm, jm, layers, arcs, lag=lag, target=target)
        _, through, _ = cells.dp_bound(layers, arcs, costs)
        layers, arcs, kept = cells.prune(layers, arcs, through, cand.total_s + 1e-9)
        costs = [c[k] for c, k in zip(costs, kept)]
        _, _, cv = cells.dp_bound(layers, arcs, costs)
        want = [(v < target) & (la.hi - la.lo > 1e-7) for la, v in zip(layers, cv)]
        layers = [layers[0], *(cells.split(la, w) for la, w in zip(layers[1:-1], want[1:-1])), layers[-1]]
    arcs = cells.build_arcs(cm, jm, layers, reach, cache)
    costs, _ = bound._costs(cm, jm, layers, arcs, lag=lag, target=target)
    dp, through, _ = cells.dp_bound(layers, arcs, costs)
    return cm, jm, lag, layers, arcs, costs, through, dp, target


def test_shifted_milp_is_valid_and_at_least_the_dp(seed_round5):
    cm, jm, lag, layers, arcs, costs, through, dp, target = seed_round5
    assert dp < target, "round 5 must still be open for this test to mean anything"
    value = bound._milp_below_target(cm, jm, layers, arcs, costs=costs, through=through, mu=lag.mu,
                                     target=target, max_arcs=5000)
    assert value <= SEED_OPT + 1e-7
    assert value >= dp - 1e-9
    below = [t < target for t in through]
    n_below = sum(int(b.sum()) for b in below)
    assert 0 < n_below < sum(a.src.size for a in arcs)
    # the cuts matter: without them the same arcs give a much weaker bound
    sub_layers, sub_arcs, _ = cells.prune(layers, arcs, [np.where(b, t, np.inf) for b, t in zip(below, through)],
                                       target)
    plain = min(milp_bound(cm, jm, sub_layers, sub_arcs, max_nodes=bound.MILP_NODES), target)
    assert plain < value


def test_too_many_arcs_or_none_below(seed_round5):
    cm, jm, lag, layers, arcs, costs, through, _, target = seed_round5
    kw = {"costs": costs, "through": through, "mu": lag.mu, "target": target}
    assert bound._milp_below_target(cm, jm, layers, arcs, max_arcs=1, **kw) == -np.inf
    assert bound._milp_below_target(cm, jm, layers, arcs, max_arcs=5000,
                                    **{**kw, "through": [t + 10.0 for t in through]}) == target
