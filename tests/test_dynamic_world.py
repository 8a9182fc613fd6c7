"""A changing world (issue 18), part by part: scenario files and their player, the tracker's core, the planner's
tracked world and its re-answers, the controller's adoption of a newer world's plan, and the sim's mocap boxes."""

from __future__ import annotations

import math
import queue
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import pytest

from services.controller.plans import Offer, PlanBook
from services.planner.world import MEDIAN_VIEWS, World
from services.sim.core import SimCore
from services.tracker.core import TrackerCore
from shared import messages as m
from shared import topics as t
from shared.config import Tracker, load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.errors import ConfigError
from shared.runtime import Service
from shared.scenario import Move, Scenario, ScenarioPlayer, load_scenario
from shared.zenoh_config import ZenohSettings
from tests.conftest import poll_until

ROBOT = load_robot(resolve_robot_path("sim_rt"))
COURSE = load_course(resolve_course_path("mppc_dynamic"))


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "scenario.toml"
    p.write_text(textwrap.dedent(text))
    return p


# ------------------------------------------------------------------------------------------------ scenario files
def test_the_example_scenario_loads_and_fits_its_course() -> None:
    sc = load_scenario("mppc_dynamic")
    assert sc.course == "mppc_dynamic" and len(sc.move) == 2
    assert {COURSE.obstacles[mv.box].height_m for mv in sc.move} == {0.2, 0.3}  # MPPC: two boxes, one 0.3 m high
    sc.check_course(COURSE)


@pytest.mark.parametrize(("body", "field", "words"), [
    ("[[move]]\nbox = 0\nx_m = 1.0\n", "move[0].at_s", "exactly one of"),
    ("[[move]]\nbox = 0\nx_m = 1.0\nat_s = 1.0\nafter_landing = 2\n", "move[0].at_s", "exactly one of"),
    ("[[move]]\nbox = 0\nx_m = 1.0\nat_s = 1.0\ndelay_s = 0.5\n", "move[0].delay_s", "after_landing only"),
    ("[[move]]\nbox = 0\nx_m = 1.0\nat_s = -1.0\n", "move[0].at_s", ">="),
    ("[[move]]\nbox = 0\nx_m = 1.0\nat_s = 1.0\nspeed_mps = 50.0\n", "move[0].speed_mps", "<="),
    ("[[move]]\nbox = 0\nx = 1.0\nat_s = 1.0\n", "move[0].x", "unknown field"),
])
def test_a_bad_scenario_names_the_field(tmp_path: Path, body: str, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_scenario(_write(tmp_path, f'name = "bad"\n{body}'))
    assert err.value.field == field and words in str(err.value)
    assert str(tmp_path / "scenario.toml") in str(err.value)


def test_a_scenario_must_fit_its_course() -> None:
    with pytest.raises(ConfigError) as err:
        Scenario("s", move=[Move(box=5, x_m=1.0, at_s=1.0)]).check_course(COURSE)
    assert err.value.field == "move[0].box" and "2 obstacles" in str(err.value)
    with pytest.raises(ConfigError) as err:  # onto the other box
        Scenario("s", move=[Move(box=0, x_m=2.05, at_s=1.0)]).check_course(COURSE)
    assert err.value.field == "move[0].x_m" and "overlaps" in str(err.value)
    with pytest.raises(ConfigError) as err:  # onto the goal
        Scenario("s", move=[Move(box=0, x_m=COURSE.goal_x_m, at_s=1.0)]).check_course(COURSE)
    assert err.value.field == "move[0].x_m" and "goal" in str(err.value)


# ------------------------------------------------------------------------------------------------ the player
def test_timed_and_landing_moves_start_when_due() -> None:
    sc = Scenario("s", move=[Move(box=0, x_m=1.5, at_s=0.5), Move(box=1, x_m=2.4, after_landing=1, delay_s=0.1)])
    p = ScenarioPlayer(COURSE.obstacles, sc)
    dt = 0.004
    started: list[tuple[float, int]] = []
    for k in range(400):  # stance until 0.2 s, a 0.3 s flight, then stance again
        ts = k * dt
        contact = not 0.2 <= ts < 0.5
        started += [(ts, s.box) for s in p.step(ts, contact)]
    assert [b for _, b in started] == [0, 1]
    assert started[0][0] == pytest.approx(0.5)
    assert started[1][0] == pytest.approx(0.6)  # landing at 0.5 s + 0.1 s
    assert p.landings == 1 and p.pending == 0
    assert p.x_m == [1.5, 2.4]


def test_stance_flicker_is_no_landing() -> None:
    p = ScenarioPlayer(COURSE.obstacles, Scenario("s", move=[Move(box=0, x_m=1.5, after_landing=1)]))
    for k in range(100):  # contact lost for 20 ms now and then: no flight
        assert p.step(k * 0.004, k % 10 not in (0, 1, 2, 3, 4)) == []
    assert p.landings == 0 and p.x_m[0] == COURSE.obstacles[0].x_m


def test_a_box_slides_at_its_speed_and_stops_where_it_goes() -> None:
    p = ScenarioPlayer(COURSE.obstacles, Scenario("s", move=[Move(box=1, x_m=2.3, at_s=1.0, speed_mps=0.5)]))
    p.step(1.0, True)
    p.step(1.2, True)
    assert p.x_m[1] == pytest.approx(2.1)
    p.step(2.0, True)
    assert p.x_m[1] == 2.3
    assert p.idle  # nothing waits or moves: the sim's tick skips the player (and the mocap writes) from here
    assert not ScenarioPlayer(COURSE.obstacles, Scenario("s", move=[Move(box=0, x_m=1.5, at_s=9.0)])).idle


def test_a_hand_move_checks_its_box_and_values() -> None:
    p = ScenarioPlayer(COURSE.obstacles)
    s = p.hand(0, 1.2, 0.0, 3.0, "test")
    assert (s.box, s.from_m, s.to_m, p.x_m[0]) == (0, COURSE.obstacles[0].x_m, 1.2, 1.2)
    for args, field in (((9, 1.0, 0.0), "box"), ((0, math.nan, 0.0), "x_m"), ((0, 1.0, -1.0), "speed_mps")):
        with pytest.raises(ConfigError) as err:
            p.hand(*args, 3.0, "test")
        assert err.value.field == field


# ------------------------------------------------------------------------------------------------ tracker
def _view(stamp_s: float, xs: list[float], seq: int = 0) -> m.ObstaclePoses:
    return m.ObstaclePoses(stamp_ns=round(stamp_s * 1e9), seq=seq, source="sim", poses=tuple(
        m.ObstaclePose(i, x, o.height_m, o.width_m) for i, (x, o) in enumerate(zip(xs, COURSE.obstacles))))


def test_the_tracker_reports_each_view_late_and_noisy_the_same_every_time() -> None:
    settings = Tracker(latency_s=0.02, noise_m=0.002, seed=3)
    runs = []
    for _ in range(2):
        core = TrackerCore(settings)
        out = []
        for k in range(10):
            out += [(round(v.stamp_ns * 1e-6), v.poses[0].x_m) for v in core.observe(_view(k * 0.01, [0.9, 2.0]))]
        runs.append(out)
    assert runs[0] == runs[1]  # seeded
    assert [ms for ms, _ in runs[0]] == list(range(0, 80, 10))  # views of 0..70 ms out by 90 ms: 20 ms late
    errors = [x - 0.9 for _, x in runs[0]]
    assert 0.0 < max(abs(e) for e in errors) < 0.01 and len(set(errors)) == len(errors)


def test_the_tracker_drops_views_out_of_order_or_not_finite() -> None:
    core = TrackerCore(Tracker(latency_s=0.0, noise_m=0.0))
    assert len(core.observe(_view(1.0, [0.9, 2.0]))) == 1
    assert core.observe(_view(0.5, [0.9, 2.0])) == []
    assert core.observe(_view(1.1, [math.nan, 2.0])) == []
    assert core.dropped == 2
    (v,) = core.observe(_view(1.2, [1.0, 2.0]))
    assert v.source == "tracker" and v.poses[0].x_m == 1.0 and v.stamp_ns == round(1.2e9)


# ------------------------------------------------------------------------------------------------ planner's world
def _hold(w: World, t0: float, xs: list[float], n: int = MEDIAN_VIEWS) -> list[list[str]]:
    """``n`` views 10 ms apart of the boxes at ``xs``; the changes each made."""
    return [w.update(_view(t0 + 0.01 * k, xs)) for k in range(n)]


def test_the_world_moves_a_box_beyond_the_deadband_only() -> None:
    w = World(COURSE, deadband_m=0.01)
    assert _hold(w, 0.0, [0.905, 2.0]) == [[]] * MEDIAN_VIEWS and w.rev == 0  # within the deadband
    changes = _hold(w, 0.1, [0.9, 2.05])
    assert changes[: MEDIAN_VIEWS // 2] == [[]] * (MEDIAN_VIEWS // 2)  # the median moves after half the window
    assert changes[MEDIAN_VIEWS // 2] == ["box 1 moved 2.000 -> 2.050 m"] and not any(changes[MEDIAN_VIEWS // 2 + 1:])
    assert w.rev == 1 and w.course.obstacles[1].x_m == 2.05
    # a tracked box is known within the deadband: the margins take it in, once
    assert w.course.edge_margin_m == pytest.approx(COURSE.edge_margin_m + 0.01)
    assert w.course.clearance_margin_m == pytest.approx(COURSE.clearance_margin_m + 0.01)
    for k, x in enumerate((2.1, 2.2, 2.3)):  # a slide: many revisions, one move when told
        _hold(w, 0.2 + k * 0.1, [0.9, x])
    assert w.rev == 4
    assert w.changes_between(0, 4) == "box 1 moved 2.000 -> 2.300 m"
    assert w.changes_between(2, 4) == "box 1 moved 2.100 -> 2.300 m"
    assert w.changes_between(4, 4) == ""
    assert w.course.edge_margin_m == pytest.approx(COURSE.edge_margin_m + 0.01)


def test_single_noisy_views_never_move_a_box() -> None:
    """A box at rest 4 mm from where the planner took it (stopped mid-slide), and every fifth view 9 mm further out
    (beyond the 1 cm deadband alone): the median of the views stays within it, so no revision (real time: ten
    noise revisions in 60 s before the median)."""
    w = World(COURSE, deadband_m=0.01)
    _hold(w, 0.0, [0.9, 2.296])  # taken there (2.000 -> 2.296: one revision)
    assert w.rev == 1
    for k in range(200):
        w.update(_view(1.0 + 0.01 * k, [0.9, 2.309 if k % 5 == 0 else 2.300]))
    assert w.rev == 1 and w.course.obstacles[1].x_m == 2.296


def test_a_view_that_breaks_the_course_is_refused_and_the_course_stays() -> None:
    w = World(COURSE, deadband_m=0.01)
    with pytest.raises(ConfigError) as err:
        _hold(w, 0.0, [1.95, 2.0])  # box 0 onto box 1
    assert "overlaps" in str(err.value) and "box 0 moved" in str(err.value)
    assert w.rev == 0 and w.course is COURSE
    with pytest.raises(ConfigError) as err:
        w.update(m.ObstaclePoses(stamp_ns=0, seq=1, source="tracker", poses=(m.ObstaclePose(7, 1.0, 0.2, 0.2),)))
    assert err.value.field == "poses.box"


# ------------------------------------------------------------------------------------------------ controller
def _plan(plan_id: int, first_jump: int, request_id: int, world_rev: int, x0: float = 0.0) -> m.Plan:
    jumps = tuple(m.PlanJump(t_s=0.5, v_mps=1.8, theta_deg=65.0, x_takeoff_m=x0 + 0.5 * k, z_takeoff_m=0.0,
                             x_land_m=x0 + 0.5 * (k + 1), z_land_m=0.0, surface=0, surface_height_m=0.0,
                             staging_theta_deg=115.0) for k in range(3 - first_jump))
    return m.Plan(stamp_ns=0, seq=plan_id, plan_id=plan_id, course_name="c", status="feasible", objective_s=1.0,
                  bound_s=0.9, gap=0.1, solve_time_s=0.0, start_x_m=x0, start_z_m=0.0, first_jump=first_jump,
                  jumps=jumps, message="", request_id=request_id, world_rev=world_rev)


def test_the_controller_adopts_a_newer_worlds_answer_before_the_launch_only() -> None:
    book = PlanBook(ROBOT, 93.0)
    assert book.offer(_plan(1, 0, -1, 0), k=0, may_restart=True) is Offer.ADOPTED
    ask = book.ask(1, 1.0, 0.5, 0.0)
    assert ask is not None and ask.world_rev == 0
    assert book.offer(_plan(2, 1, ask.request_id, 0), k=1, may_restart=False) is Offer.ADOPTED
    # the certificate of the same answer (same world) stays ignored, as before
    assert book.offer(_plan(3, 1, ask.request_id, 0), k=1, may_restart=False) is Offer.IGNORED
    # a box moved: the planner re-answers the same request for world 2 -- adopted while jump 1 has not launched
    assert book.offer(_plan(4, 1, ask.request_id, 2, x0=0.1), k=1, may_restart=False, launching=True) is Offer.IGNORED
    assert book.offer(_plan(4, 1, ask.request_id, 2, x0=0.1), k=1, may_restart=False) is Offer.ADOPTED
    assert book.plan_id == 4 and book.world_rev == 2 and book.jumps[1].x_land_m == pytest.approx(0.6)
    assert book.offer(_plan(5, 1, ask.request_id, 1), k=1, may_restart=False) is Offer.IGNORED  # an older world
    assert book.offer(_plan(6, 1, ask.request_id + 1, 3), k=1, may_restart=False) is Offer.IGNORED  # not asked
    assert book.offer(_plan(7, 1, ask.request_id, 3), k=2, may_restart=False) is Offer.IGNORED  # jump 1 flown
    nxt = book.ask(2, 2.0, 1.0, 0.0)
    assert nxt is not None and nxt.world_rev == 2  # the planner says what changed since the plan flown


# ------------------------------------------------------------------------------------------------ the sim's boxes
def test_the_sim_moves_a_mocap_box_and_shows_where_it_stands() -> None:
    sc = Scenario("s", move=[Move(box=1, x_m=2.3, at_s=0.02)])
    core = SimCore(ROBOT, COURSE, scenario=sc)
    body = core.model.body("obstacle1").id
    before = core.obstacle_poses(0)
    assert before.source == "sim" and [p.x_m for p in before.poses] == [0.9, 2.0]
    while core.time_s < 0.03:
        core.step()
    (mv,) = core.take_moves()
    assert (mv.box, mv.to_m) == (1, 2.3) and "scenario" in mv.why
    assert core.obstacle_poses(1).poses[1].x_m == 2.3
    radius = ROBOT.geometry.parkour_radius_m
    pos = core.data.xpos[body]  # the physics moved the body: it sits at 2.3 m of arc on the circle
    assert math.atan2(pos[0], -pos[1]) * radius == pytest.approx(2.3, abs=1e-6)
    core.hand_move(0, 1.2, 0.0, "test")
    core.step()
    assert math.atan2(*(core.data.xpos[core.model.body("obstacle0").id][:2] * [1, -1])) * radius == pytest.approx(1.2)


def test_a_box_moved_under_a_resting_foot_lets_it_fall() -> None:
    """The physics sees the moved box: a foot resting on the 0.3 m box drops off it when the box goes."""
    from services.sim import model as mdl
    from shared.kinematics import LegGeometry, leg_fk

    ob = COURSE.obstacles[1]
    core = SimCore(ROBOT, COURSE)
    hip, knee = core.data.qpos[2], core.data.qpos[3]
    a, b = leg_fk(hip, knee, LegGeometry.from_config(ROBOT.geometry))
    pitch = mdl.pitch_for_foot_height(a, ob.height_m + 0.005, ROBOT)
    core.set_pose(mdl.Pose(mdl.yaw_for_foot_x(pitch, a, b, ob.x_m, ROBOT), pitch, hip, knee))
    for _ in range(100):
        core.step()
    assert core.truth().foot_z_m == pytest.approx(ob.height_m, abs=0.01)
    core.hand_move(1, 2.9, 0.0, "test")
    for _ in range(200):
        core.step()
    truth = core.truth()  # off the box's top (the unpowered leg folds onto the floor beside it)
    assert truth.foot_z_m < ob.height_m - 0.1 and not truth.contact


# ------------------------------------------------------------------------------------------------ the planner shell
def test_the_planner_re_answers_the_last_request_when_a_box_moves(router: ZenohSettings) -> None:
    from services.planner.main import PlannerShell

    with Service("planner", router) as svc, Service("probe", router) as probe:
        plans: queue.Queue[m.Plan] = probe.fifo(t.PLAN)
        shell = PlannerShell(svc, ROBOT, COURSE)
        shell.start()
        first = poll_until(lambda: shell.active, timeout=60.0, what="the start-up plan")
        land = first.jumps[0]
        req = m.ReplanRequest(stamp_ns=time.monotonic_ns(), seq=1, request_id=4, x_m=land.x_land_m, z_m=land.z_land_m,
                              next_jump=1)
        shell.on_replan(req)
        answer = poll_until(lambda: shell.active if shell.active.request_id == 4 else None, timeout=60.0,
                            what="the answer")
        assert answer.world_rev == 0 and "world rev" not in answer.message
        for k in range(MEDIAN_VIEWS):  # within the deadband: nothing
            shell.on_obstacles(_view(1.0 + 0.01 * k, [0.9, 2.003]))
        for k in range(MEDIAN_VIEWS):
            shell.on_obstacles(replace(_view(1.1 + 0.01 * k, [0.9, 2.3]), source="tracker"))
        moved = poll_until(lambda: shell.active if shell.active.world_rev == 1 else None, timeout=60.0,
                           what="the re-answer")
        assert (moved.request_id, moved.first_jump) == (4, 1)
        assert "world rev 1: box 1 moved 2.000 -> 2.300 m" in moved.message
        # the landing after a flight during which the box moved: the asker flew world 0, so the answer says so
        later = m.ReplanRequest(stamp_ns=time.monotonic_ns(), seq=2, request_id=5, x_m=moved.jumps[0].x_land_m,
                                z_m=moved.jumps[0].z_land_m, next_jump=2, world_rev=0)
        shell.on_replan(later)
        after = poll_until(lambda: shell.active if shell.active.request_id == 5 else None, timeout=60.0,
                           what="the landing's answer")
        assert after.world_rev == 1 and "box 1 moved 2.000 -> 2.300 m" in after.message
        assert shell.info()["world_rev"] == 1.0 and shell.info()["world_updates"] == 1.0
        got = []
        while not plans.empty():
            got.append(plans.get_nowait())
        assert any(p.plan_id == moved.plan_id for p in got)  # published on the bus


def test_the_plot_draws_moved_boxes_where_they_ended_and_where_they_stood() -> None:
    from hopper_cli.plot import CourseView

    view = CourseView("c", 0.0, 3.6, [(0.8, 1.0, 0.2), (1.9, 2.1, 0.3)], [])
    moves = [m.ObstacleMove(stamp_ns=k, seq=k, box=1, x_m=x, speed_mps=0.0, reason="scenario") for k, x in
             enumerate((2.2, 2.3))] + [m.ObstacleMove(stamp_ns=9, seq=9, box=7, x_m=1.0, speed_mps=0.0, reason="x")]
    after = view.with_moves(moves)
    assert after.obstacles[0] == (0.8, 1.0, 0.2)
    assert after.obstacles[1] == pytest.approx((2.2, 2.4, 0.3))
    assert after.moved_from == [(1.9, 2.1, 0.3)]  # where it stood first, once
