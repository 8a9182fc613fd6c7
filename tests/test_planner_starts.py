"""Issue 18 (and the planner parts of 16/17): MPPC's missed optimum, starts anywhere, narrow boxes, laps, bounded
courses, and the `hopper plan` CLI's defaults and edge cases."""

from __future__ import annotations

import json
import tracemalloc
from dataclasses import replace

import pytest

from services.planner import checker
from services.planner.cli import run_cli
from services.planner.core import Planner, PlanOptions, plan
from shared import messages as m
from shared.config import (
    Course,
    Obstacle,
    RestrictedArea,
    course_from_spec,
    course_to_spec,
    load_course,
    load_robot,
    resolve_course_path,
    resolve_robot_path,
)
from shared.errors import ConfigError

MPPC_X = 4.897342927856124
MPPC_BEST = 1.6563122  # a 2 mm grid search plus polish (issue 18); hopper used to return 1.6576828, feasible


@pytest.fixture(scope="module")
def thesis():
    return load_robot(resolve_robot_path("thesis_leg_v2"))


def mppc_course(**kw) -> Course:
    """MPPC dynamic_1 replan 8, built from the numbers of issue 18."""
    base = {"name": "mppc_dynamic_1_replan_8", "start_x_m": MPPC_X, "start_z_m": 0.2, "goal_x_m": MPPC_X + 2.0,
                "edge_margin_m": 0.03, "clearance_margin_m": 0.05, "n_jumps": 3,
                "obstacles": [Obstacle(4.8, 0.2, 0.2), Obstacle(5.384, 0.3, 0.201)]}
    return Course(**{**base, **kw})  # type: ignore[arg-type]


def mppc_robot(thesis):
    """MPPC's planner model: take-off r 0.19, flight r 0.17 at 94°, a 0.15/0.15 knee, g 8.0665, v <= 2.7."""
    pm = replace(thesis.planner, takeoff_r_m=0.19, flight_r_m=0.17, flight_theta_deg=94.0, knee_l1_m=0.15,
                 knee_l2_m=0.15, g_mps2=8.0665, v_max_mps=2.7)
    return replace(thesis, planner=pm)


def test_mppc_replan_8_finds_the_optimum_and_certifies_it(thesis):
    robot = mppc_robot(thesis)
    course = mppc_course()
    p = plan(course, robot, start=(MPPC_X, 0.2), options=PlanOptions(n_jumps=3))
    assert p.objective_s <= MPPC_BEST
    assert p.status == "optimal" and p.gap <= 1e-4, p.message
    assert [j.z_land_m for j in p.jumps] == [0.0, 0.0, 0.0]  # over the 0.3 m box, not onto it
    assert checker.check(course, robot.planner, [(j.t_s, j.v_mps, j.theta_deg) for j in p.jumps],
                         start=(MPPC_X, 0.2)) == []


def test_mppc_files_match_the_issue_and_the_cli_plans_them(capsys, thesis):
    assert load_course(resolve_course_path("mppc_dynamic_1_replan_8")) == replace(mppc_course(), start_z_m=0.0,
                                                                                  start_box=0)
    assert load_robot(resolve_robot_path("mppc_model")).planner == mppc_robot(thesis).planner
    code = run_cli(["mppc_dynamic_1_replan_8", "--robot", "mppc_model", "--start", str(MPPC_X), "0.2",
                    "--jumps", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["robot"] == "mppc_model"
    assert out["status"] == "optimal" and out["objective"] <= MPPC_BEST


def test_a_course_start_on_a_box_equals_the_same_start_given_by_hand(thesis):
    robot = mppc_robot(thesis)
    by_box = plan(mppc_course(start_z_m=0.0, start_box=0), robot, options=PlanOptions(quick_bound=True))
    by_hand = plan(mppc_course(start_x_m=4.5, start_z_m=0.0), robot, start=(MPPC_X, 0.2),
                   options=PlanOptions(quick_bound=True))
    assert (by_box.start_x_m, by_box.start_z_m) == (MPPC_X, 0.2)
    assert by_box.objective_s == by_hand.objective_s


def test_a_start_inside_a_restricted_area_is_planned_out_of_it(thesis):
    course = Course(name="t", start_x_m=0.5, goal_x_m=2.0, edge_margin_m=0.03, clearance_margin_m=0.05,
                    obstacles=[Obstacle(1.2, 0.1, 0.2)], restricted=[RestrictedArea(0.5, 0.2)])
    p = plan(course, thesis, options=PlanOptions(milp_max_arcs=0))
    assert p.status == "optimal"
    assert all(abs(j.x_land_m - 0.5) >= 0.2 for j in p.jumps)
    assert checker.check(course, thesis.planner, [(j.t_s, j.v_mps, j.theta_deg) for j in p.jumps]) == []


def test_a_box_narrower_than_twice_the_margin_is_cleared_not_landed_on(thesis):
    course = Course(name="t", start_x_m=0.0, goal_x_m=1.6, edge_margin_m=0.03, clearance_margin_m=0.05,
                    obstacles=[Obstacle(0.8, 0.1, 0.021)])  # MPPC's tracker reported a 0.021 m box
    p = plan(course, thesis, options=PlanOptions(milp_max_arcs=0))
    assert p.status == "optimal"
    assert all(abs(j.x_land_m - 0.8) >= 0.0105 + 0.03 - 1e-9 for j in p.jumps)
    jumps = [(j.t_s, j.v_mps, j.theta_deg) for j in p.jumps]
    assert checker.check(course, thesis.planner, jumps) == []
    # the checker does see the box: a plan landing on its top breaks the edge margin
    assert checker.check(course, thesis.planner, jumps[:1], reported=[(0.8, 0.1)]) != []


@pytest.mark.parametrize(("kw", "field"), [
    ({"start_x_m": 4.85, "start_z_m": 0.0}, "obstacles[0].x_m"),  # on the floor under a box
    ({"start_z_m": 0.25}, "start_z_m"),                           # no box top at that height
    ({"start_z_m": 0.0, "start_box": 5}, "start_box"),
    ({"start_z_m": 0.0, "start_box": 1}, "start_x_m"),             # not on that box
])
def test_bad_starts_are_refused_naming_the_field(kw, field):
    with pytest.raises(ConfigError) as err:
        mppc_course(**kw).validate()
    assert err.value.field == field


def test_course_start_fields_survive_the_bus():
    course = mppc_course(start_z_m=0.0, start_box=0)
    assert course_from_spec(m.decode(m.encode(course_to_spec(course)))) == course


# --------------------------------------------------------------------------------------------- laps
def test_two_lap_seed_course_is_the_circle_described_once(thesis):
    one = load_course(resolve_course_path("seed_parkour"))
    two = load_course(resolve_course_path("seed_parkour_2laps"))
    assert two.obstacles == one.obstacles and two.restricted == one.restricted and two.laps == 2
    unrolled = two.unrolled()
    assert unrolled.goal_x_m == pytest.approx(2 * one.goal_x_m)
    assert [o.x_m for o in unrolled.obstacles] == pytest.approx(
        [o.x_m for o in one.obstacles] + [o.x_m + 7.2 for o in one.obstacles])
    p = plan(two, thesis, options=PlanOptions(quick_bound=True))
    assert p.status != "infeasible" and p.n_jumps == 24
    first = plan(one, thesis, options=PlanOptions(quick_bound=True))
    # lap 2 lands on the copies of lap 1's surfaces (the same boxes come round again)
    assert [j.z_land_m for j in p.jumps] == [j.z_land_m for j in first.jumps] * 2
    assert checker.check(two, thesis.planner, [(j.t_s, j.v_mps, j.theta_deg) for j in p.jumps]) == []


def test_laps_must_describe_the_circle_once():
    seed = load_course(resolve_course_path("seed_parkour"))
    with pytest.raises(ConfigError) as err:
        replace(seed, laps=2, goal_x_m=14.4, obstacles=[*seed.obstacles, Obstacle(8.0, 0.1, 0.1)]).validate()
    assert err.value.field == "obstacles[6].x_m"
    with pytest.raises(ConfigError) as err:
        replace(seed, goal_x_m=14.4).validate()  # one lap of 7.2 m
    assert err.value.field == "goal_x_m"


# ------------------------------------------------------------------------------------ bounded jobs
def test_a_course_too_long_to_plan_is_refused_before_any_table_is_built(thesis):
    seed = load_course(resolve_course_path("seed_parkour"))
    huge = replace(seed, laps=10, goal_x_m=72.0, n_jumps=None)
    huge.validate()  # a valid course ...
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError) as err:
            Planner(huge, thesis)  # ... but too long for the planner's tables
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "too long to plan" in str(err.value)
    assert peak < 50e6


def test_the_planner_dos_course_is_refused_on_the_bus():
    seed = load_course(resolve_course_path("seed_parkour"))
    spec = replace(course_to_spec(seed), goal_x_m=1e6)
    with pytest.raises(ConfigError) as err:
        course_from_spec(m.decode(m.encode(spec)))
    assert err.value.field == "goal_x_m"


@pytest.mark.parametrize("goal", ["1e308", "1e6", "50"])
def test_hopper_plan_with_an_absurd_goal_gives_one_line(tmp_path, capsys, goal):
    text = resolve_course_path("course0").read_text().replace("goal_x_m = 1.4", f"goal_x_m = {goal}")
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert run_cli([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "goal_x_m" in err and "Traceback" not in err


# ------------------------------------------------------------------------------------------- CLI
def test_one_jump_is_an_infeasible_report_with_a_plot(tmp_path, capsys):
    png = tmp_path / "one.png"
    assert run_cli(["course0", "--jumps", "1", "--plot", str(png)]) == 1
    out = capsys.readouterr().out
    assert "infeasible" in out and "needs at least 3 jumps" in out
    assert png.stat().st_size > 1000


def test_plan_and_run_default_to_the_same_robot_and_say_which(capsys):
    from hopper_cli import hardware
    assert hardware.default_robot(False) == "sim_rt"  # what `hopper run` flies without --robot (in the sim)
    assert run_cli(["course0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["robot"] == "sim_rt"
    assert run_cli(["course0"]) == 0
    assert "(robot sim_rt)" in capsys.readouterr().out.splitlines()[0]


def test_the_sim_places_a_two_lap_courses_boxes_once_on_the_circle():
    from services.sim.model import build_mjcf
    robot = load_robot(resolve_robot_path("sim_tuned"))
    two = load_course(resolve_course_path("seed_parkour_2laps"))
    xml = build_mjcf(robot, two)
    assert xml.count('mocap="true"') == len(two.obstacles) == 6  # one mocap body per box
    assert build_mjcf(robot, load_course(resolve_course_path("seed_parkour"))) == xml.replace(
        "seed_parkour_2laps", "seed_parkour")
    with pytest.raises(ConfigError) as err:
        build_mjcf(robot, replace(two, lap_m=7.0, goal_x_m=14.0))
    assert err.value.field == "lap_m"
