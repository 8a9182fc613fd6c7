"""A restarted controller never re-flies the course (issue 16): a fresh core joins its first plan at the jump whose
take-off point the measured foot stands at, or refuses and holds (services/controller/resume.py)."""

from __future__ import annotations

import dataclasses
import math

from services.controller import resume
from services.controller.core import HOLD_LABEL, ControllerCore, Inputs, State
from shared import messages as m
from shared.config import load_robot
from shared.kinematics import LegGeometry, leg_ik

ROBOT = load_robot()
LEG = LegGeometry.from_config(ROBOT.geometry)
TOL = ROBOT.control.resume_tol_m
STAGING_DEG = (115.0, 110.0, 105.0, 100.0)  # a different staging angle per jump: the target shows which one flies


def plan(first_jump: int = 0, n: int = 4, plan_id: int = 1) -> m.Plan:
    """Jumps of 0.5 m from x = 0.25 m (the course start), all on the floor."""
    jumps = tuple(m.PlanJump(t_s=0.4, v_mps=2.0, theta_deg=180.0 - STAGING_DEG[i], x_takeoff_m=0.25 + 0.5 * i,
                             z_takeoff_m=0.0, x_land_m=0.75 + 0.5 * i, z_land_m=0.0, surface=0, surface_height_m=0.0,
                             staging_theta_deg=STAGING_DEG[i]) for i in range(first_jump, first_jump + n))
    return m.Plan(stamp_ns=0, seq=0, plan_id=plan_id, course_name="test", status="optimal", objective_s=0.4 * n,
                  bound_s=0.0, gap=0.0, solve_time_s=0.0, start_x_m=0.25, start_z_m=0.0, first_jump=first_jump,
                  jumps=jumps, message="", request_id=-1 if first_jump == 0 else 7)


def standing(foot_x_m: float, t: float = 0.0, **kw: object) -> Inputs:
    """The leg crouched and still, the foot on the floor at ``foot_x_m``."""
    q1, q2 = leg_ik(0.14, math.radians(110.0), LEG)
    return Inputs(t, q1, q2, 0.0, 0.0, 0.0, 0.0, 0.0, foot_x_m=foot_x_m, foot_z_m=0.0, **kw)  # type: ignore[arg-type]


def staging_target(jump: int) -> tuple[float, float]:
    return leg_ik(ROBOT.states.staging.r_m or 0.14, math.radians(STAGING_DEG[jump]), LEG)


def test_decide_finds_the_jump_the_foot_takes_off_for() -> None:
    p = plan()
    d = resume.decide(p, 0.27, 0.0, TOL)
    assert (d.action, d.next_jump) == ("start", 0)
    d = resume.decide(p, 1.28, 0.01, TOL)  # at the landing of jump 2 = the take-off of jump 3 (index 2)
    assert (d.action, d.next_jump) == ("resume", 2) and "jump 3 of 4" in d.reason
    d = resume.decide(plan(first_jump=2, n=2), 1.25, 0.0, TOL)
    assert (d.action, d.next_jump) == ("start", 2)  # a replan's first jump keeps its global index
    for x, words in ((0.5, "from the nearest take-off"), (2.26, "at the goal"), (math.nan, "no valid foot")):
        d = resume.decide(p, x, 0.0, TOL)
        assert d.action == "refuse" and d.next_jump == -1 and words in d.reason, (x, d)


def test_a_restarted_controller_resumes_at_the_jump_the_foot_stands_at() -> None:
    """The issue's restart: the planner still offers the course plan from jump 0, the foot stands where jump 2
    landed.  The old core flew jump 0 again from there; the fresh one stages for jump 3 (index 2)."""
    core = ControllerCore(ROBOT)
    cmd, events = core.step(dataclasses.replace(standing(1.27), plan=plan()))
    adopted = [e for e in events if e.event == "plan_adopted"]
    assert len(adopted) == 1 and adopted[0].values["resumed_at_jump"] == 2.0
    assert core.k == 2 and core.state is State.STAGING and cmd.state == State.STAGING.value
    assert (cmd.hip.q_des_rad, cmd.knee.q_des_rad) == staging_target(2) != staging_target(0)
    assert core.snapshot()["n_jumps"] == 4.0 and cmd.jump == 2


def test_a_restart_after_a_replan_adopts_the_active_plan() -> None:
    """Restarted after a replan, the old core ignored the active plan (first jump 2, a replan's answer) and held for
    good; the fresh one flies it from its first jump."""
    core = ControllerCore(ROBOT)
    cmd, events = core.step(dataclasses.replace(standing(1.25), plan=plan(first_jump=2, n=2, plan_id=5)))
    assert core.plan_id == 5 and core.k == 2 and cmd.state == State.STAGING.value
    assert "plan_ignored" not in [e.event for e in events]


def test_a_foot_at_no_take_off_point_refuses_and_holds() -> None:
    core = ControllerCore(ROBOT)
    cmd, events = core.step(dataclasses.replace(standing(1.0), plan=plan()))  # between two jumps
    assert cmd.state == HOLD_LABEL and core.plan_id == -1 and core.hold_reason == "no_plan"
    assert [e.event for e in events].count("resume_refused") == 1
    for i in range(1, 200):  # it stays put, whatever comes (no launch, no second refusal event)
        cmd, events = core.step(standing(1.0, t=0.002 * i))
        assert cmd.state == HOLD_LABEL and not events
    cmd, events = core.step(dataclasses.replace(standing(0.76, t=0.5), plan=plan(plan_id=2)))  # moved to a take-off
    assert core.plan_id == 2 and core.k == 1 and cmd.state == State.STAGING.value


def test_an_invalid_estimate_waits_and_a_fresh_start_is_unchanged() -> None:
    core = ControllerCore(ROBOT)
    cmd, _ = core.step(dataclasses.replace(standing(1.27), valid=False, plan=plan()))
    assert cmd.state == HOLD_LABEL and core.plan_id == -1  # judged only on a valid estimate
    core.step(standing(1.27, t=0.002))
    assert core.k == 2
    fresh = ControllerCore(ROBOT)
    fresh.step(dataclasses.replace(standing(0.25), plan=plan()))  # at the course start: the normal start
    assert fresh.k == 0 and fresh.plan_id == 1
