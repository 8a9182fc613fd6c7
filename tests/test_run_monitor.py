"""``hopper run``'s bus monitor: the jump count and the planned landings follow the plan the controller adopted;
and its summary measures each landing in the estimate the controller saw it in."""

from __future__ import annotations

import dataclasses
import math
import threading
import time

from hopper_cli.run import Monitor
from hopper_cli.run_summary import summarize
from shared import messages as m
from shared import topics as t
from shared.mcap_io import LogRecord


def _plan(plan_id: int, first_jump: int, lands: list[float]) -> m.Plan:
    jumps = tuple(m.PlanJump(t_s=0.4, v_mps=1.5, theta_deg=65.0, x_takeoff_m=0.0, z_takeoff_m=0.0, x_land_m=x,
                             z_land_m=0.0, surface=0, surface_height_m=0.0, staging_theta_deg=115.0) for x in lands)
    return m.Plan(stamp_ns=0, seq=plan_id, plan_id=plan_id, course_name="t", status="optimal", objective_s=1.0,
                  bound_s=1.0, gap=0.0, solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0, first_jump=first_jump,
                  jumps=jumps, message="")


def _ev(event: str, to_state: str, jump: int, **values: float) -> m.ControllerEvent:
    return m.ControllerEvent(stamp_ns=0, seq=0, event=event, from_state="", to_state=to_state, jump=jump,
                             values=values)


def _adopt(mon: Monitor, plan: m.Plan, jump: int) -> None:
    mon.on_plan(plan)
    mon.on_event(_ev("plan_adopted", "STAGING", jump, plan_id=float(plan.plan_id), first_jump=float(plan.first_jump),
                     n_jumps=float(plan.first_jump + len(plan.jumps))))


def test_a_replan_that_drops_a_jump_ends_the_run_at_the_new_count() -> None:
    mon = Monitor(n_jumps=3)
    _adopt(mon, _plan(1, 0, [0.3, 0.7, 1.4]), 0)
    _adopt(mon, _plan(2, 2, [1.1, 1.4]), 2)  # a short landing: two more jumps (4 in all)
    assert mon.n_jumps == 4
    _adopt(mon, _plan(3, 2, [1.4]), 2)  # the foot slid forward: one jump reaches the goal again
    assert mon.n_jumps == 3
    mon.on_event(_ev("transition", "EXERTION", 2))
    assert mon.planned(2) == (1.4, 0.0)
    mon.on_event(_ev("transition", "FLIGHT", 3))
    assert not mon.finished.is_set()
    mon.on_event(_ev("transition", "REPOSITION", 3))
    assert mon.finished.is_set()


def test_a_plan_the_controller_ignored_does_not_count() -> None:
    mon = Monitor(n_jumps=3)
    _adopt(mon, _plan(1, 0, [0.3, 0.7, 1.4]), 0)
    mon.on_plan(_plan(2, 1, [0.6, 1.0, 1.4]))  # arrived in flight: the controller kept plan 1
    mon.on_event(_ev("plan_ignored", "FLIGHT", 1, plan_id=2.0))
    assert mon.n_jumps == 3
    mon.on_event(_ev("transition", "EXERTION", 1))
    assert mon.planned(1) == (0.7, 0.0)


def test_an_adoption_seen_before_its_plan_takes_the_plan_when_it_arrives() -> None:
    """The plan and the controller's plan_adopted event come from two publishers: the event can arrive first (in
    lockstep the controller adopts a replan on the tick it arrives).  The landing is judged against that plan."""
    mon = Monitor(n_jumps=3)
    _adopt(mon, _plan(1, 0, [0.3, 0.7, 1.4]), 0)
    mon.on_event(_ev("plan_adopted", "STAGING", 1, plan_id=2.0, first_jump=1.0, n_jumps=3.0))
    mon.on_event(_ev("transition", "EXERTION", 1))  # launched before the monitor has the plan
    assert math.isnan(mon.planned(1)[0])
    mon.on_plan(_plan(2, 1, [0.75, 1.4]))
    assert mon.planned(1) == (0.75, 0.0)


def _foot_state(stamp_ns: int, x: float) -> m.FootState:
    return m.FootState(stamp_ns=stamp_ns, seq=stamp_ns // 2_000_000, valid=True, foot_x_m=x, foot_z_m=0.0,
                       hip_x_m=x, hip_z_m=0.2, knee_x_m=x, knee_z_m=0.1, vx_mps=0.0, vz_mps=0.0,
                       foot_speed_mps=0.0, r_m=0.2, theta_rad=1.5, contact=False, contact_source="torque",
                       hip_pos_rad=0.0, knee_pos_rad=0.0, hip_vel_radps=0.0, knee_vel_radps=0.0, hip_tau_nm=0.0,
                       knee_tau_nm=0.0, yaw_pos_rad=0.0)


def test_the_summary_measures_a_landing_in_the_estimate_of_its_event_even_when_logged_after_it() -> None:
    """The recorder may log the TOUCHDOWN event before the estimate it answers: the landing is still measured
    in that estimate (same stamp), not in the one before (so two identical runs give identical summaries)."""
    ms = 1_000_000
    msgs: list[tuple[str, m.Message]] = [
        (t.PLAN.key(), _plan(1, 0, [0.5])),
        (t.CONTROLLER_EVENTS.key(), dataclasses.replace(_ev("transition", "EXERTION", 0), stamp_ns=0)),
        (t.CONTROLLER_EVENTS.key(), dataclasses.replace(_ev("transition", "FLIGHT", 1), stamp_ns=100 * ms)),
        (t.FOOT_STATE.key(), _foot_state(398 * ms, 0.497)),
        (t.CONTROLLER_EVENTS.key(), dataclasses.replace(_ev("transition", "TOUCHDOWN", 1), stamp_ns=400 * ms)),
        (t.FOOT_STATE.key(), _foot_state(400 * ms, 0.503)),
    ]
    records = [LogRecord(key, i, msg.stamp_ns, i, m.encode(msg), msg) for i, (key, msg) in enumerate(msgs)]
    (jump,) = summarize(records).jumps
    assert jump.x_measured == 0.503 and abs(jump.error_m - 0.003) < 1e-12
    assert abs(jump.flight_time_s - 0.3) < 1e-12


def test_the_summary_judges_a_launch_logged_before_its_plan_against_the_plan_the_controller_adopted() -> None:
    """The controller can adopt a plan and launch on the same tick, and the recorder may log its events before the
    planner's Plan (two publishers): the jump still counts, against the adopted plan, not a stale earlier one."""
    ms = 1_000_000
    ev = t.CONTROLLER_EVENTS.key()
    msgs: list[tuple[str, m.Message]] = [
        (t.PLAN.key(), _plan(1, 0, [0.5, 0.9])),
        (ev, _ev("plan_adopted", "STAGING", 0, plan_id=1.0, first_jump=0.0, n_jumps=2.0)),
        (ev, dataclasses.replace(_ev("transition", "EXERTION", 0), stamp_ns=2 * ms)),
        (ev, dataclasses.replace(_ev("transition", "TOUCHDOWN", 1), stamp_ns=400 * ms)),
        (t.FOOT_STATE.key(), _foot_state(400 * ms, 0.49)),
        (ev, _ev("plan_adopted", "STAGING", 1, plan_id=2.0, first_jump=1.0, n_jumps=2.0)),  # a replan ...
        (ev, dataclasses.replace(_ev("transition", "EXERTION", 1), stamp_ns=800 * ms)),  # ... launched on at once
        (t.PLAN.key(), _plan(2, 1, [0.95])),  # logged after the launch
        (ev, dataclasses.replace(_ev("transition", "TOUCHDOWN", 2), stamp_ns=1200 * ms)),
        (t.FOOT_STATE.key(), _foot_state(1200 * ms, 0.96)),
    ]
    records = [LogRecord(key, i, msg.stamp_ns, i, m.encode(msg), msg) for i, (key, msg) in enumerate(msgs)]
    s = summarize(records, goal_x_m=0.95)
    assert [(j.jump, j.x_planned, j.x_measured) for j in s.jumps] == [(1, 0.5, 0.49), (2, 0.95, 0.96)]
    assert s.reached_goal


def _landed_foot(stamp_ns: int, x: float, z: float) -> m.FootState:
    return dataclasses.replace(_foot_state(stamp_ns, x), foot_z_m=z)


def test_the_live_monitor_judges_a_touchdown_on_the_estimate_of_its_tick_whatever_arrives_first() -> None:
    """The touchdown event and the estimates come on two subscriptions: under load the event arrived while the
    monitor's latest estimate was still one from the flight (z = +0.122 m), and a good landing was failed.  The
    monitor now waits for the estimate stamped at the event's tick and judges that one."""
    mon = Monitor(n_jumps=3)
    _adopt(mon, _plan(1, 0, [0.3, 0.7, 1.4]), 0)
    mon.on_event(_ev("transition", "EXERTION", 0))
    mon.on_event(_ev("transition", "FLIGHT", 1))
    mon.on_foot(_landed_foot(10_000, 0.2, 0.122))  # in the air
    mon.on_event(dataclasses.replace(_ev("transition", "TOUCHDOWN", 1), stamp_ns=20_000))
    assert not mon.failure and not any("touchdown" in ln for ln in mon.lines)  # waits for its tick's estimate
    mon.on_foot(_landed_foot(20_000, 0.301, 0.001))  # the touchdown tick's estimate
    mon.on_foot(_landed_foot(24_000, 0.305, 0.0))
    assert not mon.failure, mon.failure
    (line,) = [ln for ln in mon.lines if "touchdown" in ln]
    assert "x = 0.301 m" in line and "error +0.1 cm" in line
    # the estimates came first, but the one of the touchdown tick was lost (a state topic drops under load): the
    # first one after it (the foot is down), never the in-flight one before it
    mon.on_event(_ev("transition", "EXERTION", 1))
    mon.on_event(_ev("transition", "FLIGHT", 2))
    mon.on_foot(_landed_foot(36_000, 0.65, 0.157))
    mon.on_foot(_landed_foot(44_000, 0.702, 0.0))
    mon.on_event(dataclasses.replace(_ev("transition", "TOUCHDOWN", 2), stamp_ns=40_000))
    assert not mon.failure, mon.failure
    assert "jump 2/3: touchdown at x = 0.702 m" in mon.lines[-1]
    # the estimate of the tick itself, when it is there
    mon.on_event(_ev("transition", "EXERTION", 2))
    mon.on_event(_ev("transition", "FLIGHT", 3))
    mon.on_foot(_landed_foot(60_000, 1.39, 0.3))
    mon.on_foot(_landed_foot(64_000, 1.41, 0.0))
    mon.on_event(dataclasses.replace(_ev("transition", "TOUCHDOWN", 3), stamp_ns=60_000))
    assert mon.failure.startswith("jump 3 missed its landing: foot at z = +0.300 m")


def test_a_touchdown_still_waiting_at_the_end_is_judged_on_the_estimates_that_came() -> None:
    mon = Monitor(n_jumps=1)
    _adopt(mon, _plan(1, 0, [0.3]), 0)
    mon.on_event(_ev("transition", "EXERTION", 0))
    mon.on_event(_ev("transition", "FLIGHT", 1))
    mon.on_foot(_landed_foot(10_000, 0.29, 0.0))
    mon.on_event(dataclasses.replace(_ev("transition", "TOUCHDOWN", 1), stamp_ns=20_000))
    assert not any("touchdown" in ln for ln in mon.lines)
    mon.flush_landings(timeout_s=0.05)  # none comes: judged on the latest there is
    assert any("jump 1/1: touchdown at x = 0.290 m" in ln for ln in mon.lines) and not mon.failure


def test_the_last_landing_waits_at_the_end_for_its_estimate_that_lags_behind_the_events() -> None:
    """The run ends on the last landing's events; this process's estimate subscription lagged 0.4 s behind them under
    load (FIFO lockstep, a normal-priority monitor), and the latest estimate it had was in the air."""
    mon = Monitor(n_jumps=1)
    _adopt(mon, _plan(1, 0, [0.3]), 0)
    mon.on_event(_ev("transition", "EXERTION", 0))
    mon.on_event(_ev("transition", "FLIGHT", 1))
    mon.on_foot(_landed_foot(10_000, 0.15, 0.13))  # in the air
    mon.on_event(dataclasses.replace(_ev("transition", "TOUCHDOWN", 1), stamp_ns=20_000))
    late = threading.Thread(target=lambda: [mon.on_foot(_landed_foot(s, 0.3, 0.0)) for s in (16_000, 20_000, 24_000)])
    late.start()  # the lagging estimates arrive while the run ends
    mon.flush_landings(timeout_s=30.0)
    late.join()
    assert not mon.failure, mon.failure
    assert any("jump 1/1: touchdown at x = 0.300 m" in ln for ln in mon.lines)


def test_the_arm_waits_for_the_first_plan_as_long_as_it_is_given_and_says_what_it_waited_for() -> None:
    """``hopper run`` gives the arm the rest of its --timeout-s (a first plan took over 60 s beside two CPU hogs);
    without a plan adopted within it, one clear error naming what did not come."""
    from hopper_cli import run as run_cli
    from shared.errors import HopperError

    class NoDeaths:
        log_dir = "logs"

        def dead(self) -> list[object]:
            return []

    mon = Monitor(n_jumps=3)
    mon.bridge_ready.set()
    t0 = time.monotonic()
    try:
        run_cli._arm(None, mon, NoDeaths(), lambda s: None, timeout_s=0.5)  # type: ignore[arg-type]
    except HopperError as exc:
        assert "not armed: no sign of the controller's plan adopted within 0 s (the rest of --timeout-s)" in str(exc)
    else:
        raise AssertionError("armed without a plan")
    assert time.monotonic() - t0 >= 0.5  # waited the time it was given


def test_a_landing_off_its_surface_after_a_box_moved_in_flight_is_no_failure() -> None:
    """A changing world (issue 18): the box under the planned landing moved while the leg flew; it lands on the floor,
    the run says why and goes on (the replan from there says what changed).  Without a move it is a failure."""
    mon = Monitor(n_jumps=2)
    plan = dataclasses.replace(_plan(1, 0, [0.9, 1.6]), jumps=tuple(
        dataclasses.replace(j, z_land_m=0.3 if k == 0 else 0.0) for k, j in enumerate(_plan(1, 0, [0.9, 1.6]).jumps)))
    _adopt(mon, plan, 0)
    mon.on_event(_ev("transition", "EXERTION", 0))
    mon.on_event(_ev("transition", "FLIGHT", 1))
    mon.on_moved(m.ObstacleMove(stamp_ns=0, seq=0, box=1, x_m=1.3, speed_mps=0.0, reason="by hand"))
    mon.on_foot(_landed_foot(20_000, 0.9, 0.0))
    mon.on_event(dataclasses.replace(_ev("transition", "TOUCHDOWN", 1), stamp_ns=20_000))
    assert not mon.failure, mon.failure
    assert mon.moved_in_flight == 1
    assert any("landed off its planned surface" in ln and "box 1 moved to 1.300 m during its flight" in ln
               for ln in mon.lines)
    # the next jump: no move in its flight, so a landing off its surface ends the run
    mon.on_event(_ev("transition", "EXERTION", 1))
    mon.on_event(_ev("transition", "FLIGHT", 2))
    mon.on_foot(_landed_foot(40_000, 1.6, 0.2))
    mon.on_event(dataclasses.replace(_ev("transition", "TOUCHDOWN", 2), stamp_ns=40_000))
    assert mon.failure.startswith("jump 2 missed its landing")
