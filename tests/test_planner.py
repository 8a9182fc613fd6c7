"""Planner core, checker, infeasibility reports, replanning and CLI (services/planner)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from services.planner import checker
from services.planner.cli import run_cli
from services.planner.core import Plan, Planner, PlanOptions, plan, replan
from services.planner.course_model import build_course_model, snap_start
from shared.config import (
    Course,
    Obstacle,
    RestrictedArea,
    load_course,
    load_robot,
    resolve_course_path,
    resolve_robot_path,
)
from shared.errors import ConfigError

KNOWN = {"course0": 1.1718852, "course1": 1.1724241, "seed_parkour": 5.6516627}
# Budgets count work (arc bounds), never time: every result here is the same on a quiet or a loaded machine.
FAST = PlanOptions(bound_work=1_000_000, bound_rounds=16, milp_max_arcs=0)
SEED = PlanOptions(bound_work=3_000_000, bound_rounds=16, milp_max_arcs=0)


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def plans(robot) -> dict[str, Plan]:
    return {name: plan(load_course(resolve_course_path(name)), robot, options=SEED if name == "seed_parkour" else FAST)
            for name in KNOWN}


def _jumps(p: Plan) -> list[tuple[float, float, float]]:
    return [(j.t_s, j.v_mps, j.theta_deg) for j in p.jumps]


def _check(course: Course, robot, p: Plan, jumps=None) -> list[str]:
    return checker.check(course, robot.planner, jumps if jumps is not None else _jumps(p),
                         start=(p.start_x_m, p.start_z_m))


@pytest.mark.parametrize("name", list(KNOWN))
def test_known_optimum_and_valid_bound(plans, robot, name):
    p = plans[name]
    course = load_course(resolve_course_path(name))
    assert p.objective_s == pytest.approx(KNOWN[name], abs=1e-6)
    assert p.bound_s <= p.objective_s + 1e-12
    assert p.bound_s <= KNOWN[name] + 1e-6
    assert p.gap == pytest.approx((p.objective_s - p.bound_s) / p.objective_s)
    assert p.n_jumps == course.n_jumps
    assert _check(course, robot, p) == []


@pytest.mark.parametrize("name", ["course0", "course1"])
def test_short_courses_certified(plans, name):
    assert plans[name].status == "optimal"
    assert plans[name].gap <= 1e-4


def test_seed_course_certified_from_a_cold_start(plans):
    p = plans["seed_parkour"]
    assert p.status == "optimal" and p.gap <= 1e-4, p.message
    assert p.bound_s >= KNOWN["seed_parkour"] * (1.0 - 1e-4)
    assert [j.surface for j in p.jumps] == [0, 1, 2, 3, 4, 4, 5, 6, 7, 8, 9, 9]
    assert p.jumps[9].theta_deg == pytest.approx(75.85068, abs=1e-4)


def test_plan_fields_and_dict(plans):
    p = plans["course0"]
    j = p.jumps[1]
    assert j.staging_theta_deg == pytest.approx(180.0 - j.theta_deg)
    assert j.surface_height_m == pytest.approx(0.2)
    assert j.z_land_m == pytest.approx(0.2)
    d = p.to_dict()
    assert d["status"] == "optimal" and len(d["jumps"]) == 3
    json.dumps(d)


# ----------------------------------------------------------------------------------------------- checker
def test_checker_rejects_shifted_landing(plans, robot):
    p = plans["seed_parkour"]
    course = load_course(resolve_course_path("seed_parkour"))
    jumps = _jumps(p)
    t, v, th = jumps[3]
    jumps[3] = (t, v + 0.01, th)
    assert any("jump" in m for m in _check(course, robot, p, jumps))
    reported = [(j.x_land_m, j.z_land_m) for j in p.jumps]
    reported[5] = (reported[5][0] + 0.01, reported[5][1])
    bad = checker.check(course, robot.planner, _jumps(p), reported=reported)
    assert any("reported landing" in m for m in bad)


def test_checker_rejects_clearance_cut_by_1mm(plans, robot):
    p = plans["seed_parkour"]
    base = load_course(resolve_course_path("seed_parkour"))
    assert _check(base, robot, p) == []
    # Jump 10's foot clearance over obstacle 5's front edge is active: raise the box by 1 mm.
    obst = list(base.obstacles)
    o = obst[5]
    obst[5] = Obstacle(o.x_m, o.height_m + 0.001, o.width_m)
    bad = _check(replace(base, obstacles=obst), robot, p)
    assert any("foot over front edge of obstacle 5 short by" in m for m in bad)
    assert any("surface" in m for m in bad)


def test_checker_rejects_landing_in_restricted_area(plans, robot):
    p = plans["course0"]
    base = load_course(resolve_course_path("course0"))
    x1 = p.jumps[0].x_land_m
    bad = _check(replace(base, restricted=[RestrictedArea(x1, 0.05)]), robot, p)
    assert any("restricted area 0" in m for m in bad)


def test_checker_rejects_speed_over_limit(plans, robot):
    p = plans["seed_parkour"]
    course = load_course(resolve_course_path("seed_parkour"))
    jumps = _jumps(p)
    t, v, th = jumps[2]
    assert v == pytest.approx(2.8, abs=1e-6)
    jumps[2] = (t, v + 1e-4, th)
    assert any("v = " in m for m in _check(course, robot, p, jumps))


def test_checker_knee_may_cross_before_foot_take_off(robot):
    # The knee arc starts 0.145 m behind the foot: the chain over a back edge must use the knee's own arc.
    course = load_course(resolve_course_path("course0"))
    jumps = [(0.2, 2.0, 80.0)]
    landings = checker.chain(course, robot.planner, jumps, (0.0, 0.0))
    assert len(landings) == 1 and landings[0].clearances == ()


# ----------------------------------------------------------------------------------------------- infeasible
def _course(obstacles, restricted=(), goal=2.0, n=None) -> Course:
    c = Course(name="t", start_x_m=0.0, goal_x_m=goal, edge_margin_m=0.03, clearance_margin_m=0.05, n_jumps=n,
               obstacles=list(obstacles), restricted=list(restricted))
    c.validate()
    return c


@pytest.mark.parametrize(("course", "needle"), [
    (_course([Obstacle(0.6, 0.1, 0.1), Obstacle(1.2, 0.40, 0.1)]), "obstacle 1 (H=0.40 m) needs apex 0.45 m"),
    (_course([Obstacle(0.8, 0.6, 0.2)]), "obstacle 0 (H=0.60 m) needs apex 0.65 m"),
    (_course([Obstacle(0.5, 0.1, 0.1), Obstacle(1.0, 0.1, 0.1), Obstacle(1.5, 0.5, 0.1)], goal=2.5),
     "obstacle 2 (H=0.50 m)"),
    (_course([], [RestrictedArea(1.0, 0.6)]), "restricted area 0"),
])
def test_infeasibility_report_names_the_blocker(robot, course, needle):
    p = plan(course, robot, options=FAST)
    assert p.status == "infeasible"
    assert needle in p.message
    assert "max reachable" in p.message or "restricted" in p.message


def test_too_few_jumps_is_reported(robot):
    p = plan(load_course(resolve_course_path("seed_parkour")), robot, options=PlanOptions(n_jumps=5))
    assert p.status == "infeasible" and "at least" in p.message


# ----------------------------------------------------------------------------------------------- choose N
def test_choose_fewest_jumps(robot):
    course = replace(load_course(resolve_course_path("course0")), n_jumps=None)
    p = plan(course, robot, options=FAST)
    assert p.n_jumps == 3  # 1.4 m with a 0.2 m box: two jumps cannot reach the goal
    assert _check(course, robot, p) == []
    assert plan(course, robot, options=replace(FAST, n_jumps=2)).status == "infeasible"
    fastest = plan(course, robot, options=replace(FAST, choose_n="fastest", n_max=6))
    assert fastest.objective_s <= p.objective_s + 1e-9
    assert _check(course, robot, fastest) == []


# ----------------------------------------------------------------------------------------------- replanning
def test_replan_from_every_perturbed_landing_certified(plans, robot):
    """Issue 3: replanning from every landing of the seed plan, moved by ±5 cm, returns certified plans."""
    course = load_course(resolve_course_path("seed_parkour"))
    seed = plans["seed_parkour"]
    planner = Planner(course, robot, SEED)
    for k, j in enumerate(seed.jumps[:-1], 1):
        for dx in (-0.05, 0.05):
            r = planner.replan((j.x_land_m + dx, j.z_land_m), k)
            where = f"landing {k} {dx:+.2f} m"
            assert r.status == "optimal" and r.gap <= 1e-4, f"{where}: {r.message}"
            assert r.bound_s <= r.objective_s + 1e-12
            # a start at box height just past the box's edge is planned from the edge (snap_start)
            assert r.start_x_m == pytest.approx(snap_start(course, j.x_land_m + dx, j.z_land_m))
            assert _check(course, robot, r) == [], where
            assert r.jumps[-1].x_land_m == pytest.approx(course.goal_x_m, abs=1e-9)


def test_replan_whose_grid_chain_stalls_the_polish_is_certified(plans, robot):
    """Landing 5 moved by +2.5 cm: SLSQP from the exact grid chain ends infeasible; the nudged restart finds the
    optimum (a finer grid agrees) and the bound certifies it (it stalled at a 0.8 % gap with the grid chain)."""
    course = load_course(resolve_course_path("seed_parkour"))
    j = plans["seed_parkour"].jumps[4]
    r = Planner(course, robot, SEED).replan((j.x_land_m + 0.025, j.z_land_m), 5)
    assert r.status == "optimal", r.message
    assert r.objective_s == pytest.approx(3.3113454, abs=1e-6)
    assert _check(course, robot, r) == []


def test_replan_module_function_matches_planner(plans, robot):
    course = load_course(resolve_course_path("seed_parkour"))
    j = plans["seed_parkour"].jumps[9]
    a = replan(course, robot, (j.x_land_m + 0.05, j.z_land_m), 10, FAST)
    b = Planner(course, robot, FAST).replan((j.x_land_m + 0.05, j.z_land_m), 10)
    assert a.status == b.status == "optimal"
    assert a.objective_s == pytest.approx(b.objective_s, abs=1e-12)


# ----------------------------------------------------------------------------------------------- model / CLI
def test_course_model_segments():
    cm = build_course_model(load_course(resolve_course_path("seed_parkour")))
    assert len(cm.segments) == 10
    assert cm.segments[8].lo_m == pytest.approx(5.88) and cm.segments[8].hi_m == pytest.approx(5.92)
    assert [s.obstacle for s in cm.segments] == [-1, 0, -1, 2, -1, 3, 4, -1, 5, -1]


def test_course_model_rejects_bad_start():
    with pytest.raises(ConfigError):
        build_course_model(load_course(resolve_course_path("course0")), start=(2.0, 0.0))
    with pytest.raises(ConfigError):
        build_course_model(load_course(resolve_course_path("course0")), start=(math.nan, 0.0))


def test_a_start_on_a_box_edge_is_planned_from_the_box_top():
    course = load_course(resolve_course_path("course0"))  # box 0.65-0.75 m, 0.2 m high
    edge = build_course_model(course, start=(0.642, 0.197))  # foot resting on the front edge, from the box
    assert edge.start_x_m == pytest.approx(0.65)
    assert build_course_model(course, start=(0.642, 0.0)).start_x_m == pytest.approx(0.642)  # on the floor
    assert build_course_model(course, start=(0.61, 0.197)).start_x_m == pytest.approx(0.61)  # beyond the margin
    assert build_course_model(course, start=(0.70, 0.2)).start_x_m == pytest.approx(0.70)  # on top: unchanged
    p = replan(course, load_robot(), (0.642, 0.197), 2, options=FAST)
    assert p.status == "optimal" and p.jumps[0].x_takeoff_m == pytest.approx(0.65)


def test_replan_after_the_courses_jump_count_still_plans_to_the_goal():
    course = load_course(resolve_course_path("course0"))  # 3 jumps
    r = replan(course, load_robot(), (0.30, 0.0), 3, options=FAST)  # a recovery hop used the third jump
    assert r.status == "optimal" and r.jumps[-1].x_land_m == pytest.approx(course.goal_x_m, abs=1e-9)
    assert _check(course, load_robot(), r) == []


def test_cli_json(capsys):
    assert run_cli(["course0", "--robot", "thesis_leg_v2", "--json", "--work", "1000000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "optimal"
    assert out["objective"] == pytest.approx(KNOWN["course0"], abs=1e-6)
    assert set(out["jumps"][0]) >= {"t", "v", "theta_deg", "x_land", "z_land"}


def test_cli_table_and_plot(capsys, tmp_path):
    png = tmp_path / "c1.png"
    assert run_cli(["course1", "--robot", "thesis_leg_v2", "--plot", str(png), "--work", "1000000"]) == 0
    out = capsys.readouterr().out
    assert "objective 1.1724241" in out and "gap" in out
    assert png.stat().st_size > 1000


@pytest.mark.parametrize("argv", [["missing_course.toml"], ["course0", "--jumps", "zero"], ["course0", "--jumps", "0"],
                                  ["course0", "--robot", "/nonexistent/robot.toml"], []])
def test_cli_bad_args(capsys, argv):
    assert run_cli(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_jump_model_knee_offsets(robot):
    from services.planner.jump import JumpModel
    jm = JumpModel.from_config(robot.planner)
    assert jm.dx_knee == pytest.approx(0.1360265, abs=1e-7)
    assert jm.dz_knee == pytest.approx(0.1019647, abs=1e-7)
    assert np.hypot(jm.knee_dx, jm.knee_dz) == pytest.approx(np.hypot(0.145, 0.068), abs=2e-3)


def test_the_robots_landing_pad_keeps_every_landing_further_from_the_box_edges() -> None:
    course = load_course(resolve_course_path("seed_parkour"))
    tuned = load_robot(resolve_robot_path("sim_tuned"))

    def with_pad(pad: float) -> Any:
        return replace(tuned, planner=replace(tuned.planner, landing_pad_m=pad))

    edges = [e for o in course.obstacles for e in (o.front_m, o.back_m)]

    def closest(p: Plan) -> float:
        return min(abs(j.x_land_m - e) for j in p.jumps for e in edges)

    pad = 0.015
    plain, far = plan(course, with_pad(0.0)), plan(course, with_pad(pad))
    assert plain.status == far.status == "optimal"
    assert closest(plain) < course.edge_margin_m + pad - 1e-3  # the bare plan lands inside the pad ...
    assert closest(far) >= course.edge_margin_m + pad - 1e-6  # ... the padded one never does
    with pytest.raises(ConfigError) as err:
        plan(course, with_pad(0.025))  # the 0.1 m boxes would have no landing room
    assert err.value.field == "planner.landing_pad_m"


def test_a_speed_reserve_is_kept_when_it_can_be_and_given_up_when_it_cannot() -> None:
    course = load_course(resolve_course_path("course1"))
    robot = load_robot()
    pm = robot.planner

    def with_(**kw: float) -> Any:
        return replace(robot, planner=replace(pm, **kw))

    full = plan(course, robot)
    top = max(j.v_mps for j in full.jumps)  # 2.54 m/s of 2.8
    reserve = pm.v_max_mps - 2.5  # binds: the reserved range ends below the full plan's fastest jump
    kept = plan(course, with_(v_reserve_mps=reserve))
    assert kept.status == "optimal" and top > 2.5
    assert max(j.v_mps for j in kept.jumps) <= 2.5 + 1e-6
    assert kept.objective_s > full.objective_s  # it pays in flight time
    # a reserve that leaves no plan of the course's jump count (nothing is feasible below 2.45 m/s): the full
    # range is used instead
    fallback = plan(course, with_(v_reserve_mps=pm.v_max_mps - 2.3))
    assert fallback.status == "optimal" and fallback.objective_s == pytest.approx(full.objective_s, rel=1e-6)


def test_a_speed_reserve_never_adds_a_jump_to_a_free_count_plan() -> None:
    course = load_course(resolve_course_path("course1"))
    robot = load_robot()
    start = (0.256, 0.0)
    capped = plan(course, replace(robot, planner=replace(robot.planner, v_max_mps=2.5)), start=start)
    assert len(capped.jumps) == 3  # within 2.5 m/s the rest takes three jumps ...
    reserved = plan(course, replace(robot, planner=replace(robot.planner, v_reserve_mps=0.3)), start=start)
    assert len(reserved.jumps) == 2  # ... but the full range needs two, so the reserve gives way
    assert reserved.status == "optimal"


def test_an_angle_reserve_keeps_the_landing_before_a_tall_box_off_the_angle_limit() -> None:
    """The seed course in real time: a hop planned to land at 5.700 m, where the jump over the 0.35 m box needs all
    80 deg, landed 1.5 cm further and left no jump at all.  With the reserve the landing keeps the angle margin."""
    course = load_course(resolve_course_path("seed_parkour"))
    tuned = load_robot(resolve_robot_path("sim_tuned"))
    start, n = (5.444, 0.0), 4  # a foot that slid back from its landing before the box (the run's replan)

    def with_(reserve: float) -> Any:
        return replace(tuned, planner=replace(tuned.planner, theta_reserve_deg=reserve))

    full, kept = (plan(course, with_(r), start=start, options=PlanOptions(n_jumps=n)) for r in (0.0, 2.5))
    assert full.status == kept.status == "optimal"
    assert max(j.theta_deg for j in full.jumps) == pytest.approx(80.0, abs=1e-6)  # the bare plan needs the limit
    assert max(j.theta_deg for j in kept.jumps) <= 77.5 + 1e-6
    assert kept.jumps[0].x_land_m < full.jumps[0].x_land_m - 0.03  # the hop stops short of the box
    # from its landing 2 cm long, the jump over the box still exists (in the full range)
    late = (kept.jumps[0].x_land_m + 0.02, 0.0)
    assert plan(course, with_(2.5), start=late, options=PlanOptions(n_jumps=n - 1)).status != "infeasible"
    # a reserve that leaves nothing within it gives way to the full range (of speed too: sim_tuned keeps 0.03 m/s)
    bare = replace(tuned, planner=replace(tuned.planner, v_reserve_mps=0.0))
    assert plan(course, with_(20.0), start=start, options=PlanOptions(n_jumps=n)).objective_s == pytest.approx(
        plan(course, bare, start=start, options=PlanOptions(n_jumps=n)).objective_s, rel=1e-6)


def test_the_landing_slide_keeps_room_ahead_of_every_landing_not_behind_it() -> None:
    course = load_course(resolve_course_path("seed_parkour"))
    tuned = load_robot(resolve_robot_path("sim_tuned"))
    slid = replace(tuned, planner=replace(tuned.planner, landing_pad_m=0.005, landing_slide_m=0.02))
    p = plan(course, slid)
    assert p.status == "optimal" and len(p.jumps) == 12
    obstacles = sorted(course.obstacles, key=lambda o: o.x_m)
    for j in p.jumps:
        ahead = min((e - j.x_land_m for o in obstacles for e in (o.front_m, o.back_m) if e >= j.x_land_m),
                    default=math.inf)
        behind = min((j.x_land_m - e for o in obstacles for e in (o.front_m, o.back_m) if e <= j.x_land_m),
                     default=math.inf)
        assert ahead >= course.edge_margin_m + 0.005 + 0.02 - 1e-6, (j, ahead)
        assert behind >= course.edge_margin_m + 0.005 - 1e-6, (j, behind)
    # the 10 cm box's landing moves back within its top: [front + 3.5 cm, back - 5.5 cm]
    box = obstacles[0]
    on_box = [j for j in p.jumps if j.surface_height_m == box.height_m and box.front_m < j.x_land_m < box.back_m]
    assert on_box and all(j.x_land_m <= box.back_m - 0.055 + 1e-6 for j in on_box)
    cm = build_course_model(course, slide_m=0.02)
    top = next(sg for sg in cm.segments if sg.height_m == box.height_m)
    assert top.hi_m == pytest.approx(box.back_m - course.edge_margin_m - 0.02)
    assert top.lo_m == pytest.approx(box.front_m + course.edge_margin_m)


def test_the_status_does_not_depend_on_the_clock(robot, monkeypatch):
    """Issue 18: the bound's budget counts work, not time. A clock that runs 1000 s per reading (a machine
    slowed a millionfold) gives exactly the plan, bound, status and work of the real clock."""
    course = load_course(resolve_course_path("course1"))
    opts = PlanOptions(bound_work=200_000, milp_max_arcs=0)
    real = plan(course, robot, options=opts)
    assert real.status == "optimal" and real.bound_work > 0
    import time as time_module
    fake = iter(range(0, 10**12, 1000))
    for name in ("perf_counter", "process_time", "monotonic", "time"):
        monkeypatch.setattr(time_module, name, lambda: float(next(fake)))
    slow = plan(course, robot, options=opts)
    monkeypatch.undo()
    assert slow.solve_time_s >= 1000.0  # the fake clock was read
    assert (slow.status, slow.objective_s, slow.bound_s, slow.gap, slow.bound_work) == (
        real.status, real.objective_s, real.bound_s, real.gap, real.bound_work)
    assert _jumps(slow) == _jumps(real)


def test_a_small_work_budget_stops_the_bound_at_the_same_place_every_time(robot):
    course = load_course(resolve_course_path("course1"))
    runs = [plan(course, robot, options=PlanOptions(bound_work=500, milp_max_arcs=0)) for _ in range(2)]
    assert runs[0].status == "feasible" and "work budget" in runs[0].message
    assert runs[0].bound_work < 1000  # the first round (553 arc bounds) runs whatever the budget; no second
    assert (runs[0].bound_s, runs[0].bound_work) == (runs[1].bound_s, runs[1].bound_work)
