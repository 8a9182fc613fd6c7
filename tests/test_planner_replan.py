"""Planner instances (cached grid tables), fast replanning with the quick bound, the fixed-sequence polish,
the take-off fields, and the course validation the planner relies on (services/planner, shared.config)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from services.planner import checker
from services.planner.bound import CellToGo
from services.planner.cli import as_json
from services.planner.core import Planner, PlanOptions, plan
from services.planner.course_model import snap_start
from services.planner.jobs import to_message
from services.planner.jump import JumpModel, point_height
from services.planner.polish import _EdgeRows, _terms
from shared.config import (
    Course,
    Obstacle,
    RestrictedArea,
    course_from_spec,
    load_course,
    load_robot,
    resolve_course_path,
)
from shared.errors import ConfigError
from shared.messages import AreaSpec, CourseSpec, ObstacleSpec

SEED_OPT = 5.6516627
QUICK = PlanOptions(quick_bound=True)


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def seed_course() -> Course:
    return load_course(resolve_course_path("seed_parkour"))


@pytest.fixture(scope="module")
def planner(seed_course, robot) -> Planner:
    p = Planner(seed_course, robot, PlanOptions(bound_rounds=1))
    p.prepare_replanning()
    return p


@pytest.fixture(scope="module")
def seed_plan(planner):
    return planner.plan()


def _check(course, robot, p, start=None):
    return checker.check(course, robot.planner, [(j.t_s, j.v_mps, j.theta_deg) for j in p.jumps],
                         start=start or (p.start_x_m, p.start_z_m),
                         reported=[(j.x_land_m, j.z_land_m) for j in p.jumps])


def test_planner_instance_plans_the_seed_optimum(seed_plan, seed_course, robot):
    assert seed_plan.objective_s == pytest.approx(SEED_OPT, abs=1e-6)
    assert seed_plan.bound_s <= seed_plan.objective_s
    assert _check(seed_course, robot, seed_plan) == []


@pytest.mark.parametrize("dx", [-0.05, 0.0, 0.05])
def test_quick_replans_are_valid_and_honest(planner, seed_plan, seed_course, robot, dx):
    for k, j in enumerate(seed_plan.jumps[:-1], 1):
        start = (j.x_land_m + dx, j.z_land_m)
        r = planner.replan(start, k, QUICK)
        assert r.status in ("optimal", "feasible"), r.message
        assert r.start_x_m == pytest.approx(snap_start(seed_course, *start))  # off a box edge: from the edge
        assert _check(seed_course, robot, r) == []
        assert r.jumps[-1].x_land_m == pytest.approx(seed_course.goal_x_m, abs=1e-9)
        assert 0.0 < r.bound_s <= r.objective_s
        assert r.status == ("optimal" if r.gap <= 1e-4 else "feasible")
        if dx == 0.0:  # the rest of an optimal plan is optimal for the rest: same count, same total
            assert r.n_jumps == 12 - k
            rest = sum(q.t_s for q in seed_plan.jumps[k:])
            assert r.objective_s == pytest.approx(rest, abs=1e-6)


def test_quick_replan_bound_is_below_the_certified_rest(planner, seed_plan):
    # The last jumps are certified by the full bound; the quick bound may not exceed those optima.
    for k in (10, 11):
        j = seed_plan.jumps[k - 1]
        full = planner.replan((j.x_land_m, j.z_land_m), k, PlanOptions(bound_rounds=16))
        quick = planner.replan((j.x_land_m, j.z_land_m), k, QUICK)
        assert full.status == "optimal"
        assert quick.bound_s <= full.objective_s + 1e-9
        assert quick.objective_s == pytest.approx(full.objective_s, abs=1e-9)


def test_replan_matches_a_fresh_plan(planner, seed_course, robot):
    start = (3.1, 0.0)
    cached = planner.replan(start, 5, QUICK)
    fresh = plan(seed_course, robot, start=start, options=replace(QUICK, n_jumps=7))
    assert cached.n_jumps == fresh.n_jumps == 7
    assert cached.objective_s == pytest.approx(fresh.objective_s, abs=1e-9)


def test_replan_past_the_course_count_still_plans_to_the_goal(planner, seed_course, robot):
    r = planner.replan((7.0, 0.0), 12, QUICK)  # recovery hops used the course's 12 jumps: the goal is still ahead
    assert r.status in ("optimal", "feasible"), r.message
    assert r.jumps[-1].x_land_m == pytest.approx(seed_course.goal_x_m, abs=1e-9)
    assert _check(seed_course, robot, r) == []


def test_cell_bound_is_below_every_checked_rest(planner, seed_plan):
    cells = CellToGo(planner.model, planner.jm, 0.04)
    for k, j in enumerate(seed_plan.jumps[:-1], 1):
        rest = sum(q.t_s for q in seed_plan.jumps[k:])
        assert cells.bound((j.x_land_m, j.z_land_m), 12 - k) <= rest + 1e-9
    assert cells.bound((7.1, 0.0), 1) >= 0.2 - 1e-12  # at least t_min
    assert math.isinf(cells.bound((7.25, 0.0), 1))  # nothing lies ahead of a start past the goal


def test_closed_form_height_matches_the_ballistic_chain(robot):
    jm = JumpModel.from_config(robot.planner)
    rng = np.random.default_rng(3)
    xp, x = rng.uniform(0, 1, 50), rng.uniform(1.2, 2.0, 50)
    zp, z = rng.uniform(0, 0.3, 50), rng.uniform(0, 0.3, 50)
    th = rng.uniform(jm.th_min, jm.th_max, 50)
    for knee in (False, True):
        er = _EdgeRows(np.arange(50), np.full(50, 1.1), np.zeros(50),
                       np.full(50, jm.dx_knee if knee else jm.dx_foot), np.full(50, jm.dz_knee if knee else jm.dz_foot))
        t, cons = _terms(jm, xp, x, th, zp=zp, z=z, er=er)
        s = t**2
        v = (x - xp + jm.dx_foot) / np.cos(th) / t - jm.r / t
        ok = s > 1e-6
        want = point_height(jm, xp, zp, theta=th, v=v, x_at=1.1, knee=knee)
        assert np.allclose(cons[-50:][ok] + 1e-9, want[ok], atol=1e-9)


def test_takeoff_fields_are_contact_points(seed_plan, robot):
    jm = JumpModel.from_config(robot.planner)
    contacts = [(seed_plan.start_x_m, seed_plan.start_z_m)] + [(j.x_land_m, j.z_land_m) for j in seed_plan.jumps]
    for j, (cx, cz) in zip(seed_plan.jumps, contacts):
        assert (j.x_takeoff_m, j.z_takeoff_m) == (cx, cz)
        th = math.radians(j.theta_deg)
        assert j.x0_foot_m == pytest.approx(cx + jm.r * math.cos(th) - jm.dx_foot)
        assert j.z0_foot_m == pytest.approx(cz + jm.r * math.sin(th) - jm.dz_foot)
    msg = to_message(seed_plan, 1, 0, 0)
    assert [(pj.x_takeoff_m, pj.z_takeoff_m) for pj in msg.jumps] == contacts[:-1]
    import json
    first = json.loads(as_json(seed_plan))["jumps"][1]
    assert first["x_takeoff"] == pytest.approx(contacts[1][0]) and "x0_foot" in first


# ----------------------------------------------------------------------------------------------- validation
def _spec(**kw) -> CourseSpec:
    base = {"stamp_ns": 0, "seq": 0, "name": "t", "start_x_m": 0.0, "goal_x_m": 2.0, "edge_margin_m": 0.03,
                "clearance_margin_m": 0.05, "n_jumps": 0, "obstacles": (ObstacleSpec(1.0, 0.1, 0.1),),
                "restricted": (AreaSpec(1.5, 0.1),)}
    base.update(kw)
    return CourseSpec(**base)


@pytest.mark.parametrize(("kw", "field"), [
    ({"goal_x_m": math.nan}, "goal_x_m"),
    ({"start_x_m": -math.inf}, "start_x_m"),
    ({"clearance_margin_m": math.nan}, "clearance_margin_m"),
    ({"obstacles": (ObstacleSpec(1.0, math.inf, 0.1),)}, "obstacles[0].height_m"),
    ({"restricted": (AreaSpec(math.nan, 0.1),)}, "restricted[0].x_m"),
    ({"goal_x_m": 1.0}, "goal_x_m"),                 # on the box
    ({"goal_x_m": 1.07}, "goal_x_m"),                # within the edge margin behind it
    ({"goal_x_m": 1.55}, "goal_x_m"),                # in the restricted area
])
def test_bad_courses_are_rejected_naming_the_field(kw, field):
    with pytest.raises(ConfigError) as err:
        course_from_spec(_spec(**kw))
    assert field in str(err.value)


def test_course_built_in_code_is_validated_by_the_planner(robot):
    bad = Course(name="t", start_x_m=0.0, goal_x_m=2.0, edge_margin_m=0.03, clearance_margin_m=0.05,
                 obstacles=[Obstacle(1.0, 0.1, 0.1)], restricted=[RestrictedArea(2.0, 0.1)])
    with pytest.raises(ConfigError, match="restricted area 0"):
        Planner(bad, robot)
