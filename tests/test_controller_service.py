"""The live controller shell on a loopback router: estimates in, commands out (matching source_seq), safe
hold on stale input / stop / no plan, the state queryable, replan requests, the rate trigger, bad payloads,
and the console script as a subprocess."""

from __future__ import annotations

import dataclasses
import math
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import zenoh

from services.controller.core import HOLD_LABEL
from services.controller.main import ControllerService
from shared import messages as m
from shared import topics
from shared.config import RobotConfig, load_robot
from shared.kinematics import LegGeometry, leg_ik
from shared.runtime import Service, query_status
from shared.zenoh_config import ZenohSettings

ROBOT = load_robot()
LEG = LegGeometry.from_config(ROBOT.geometry)
TIMEOUT = 10.0


def robot_with(**control: Any) -> RobotConfig:
    return dataclasses.replace(ROBOT, control=dataclasses.replace(ROBOT.control, **control))


def plan(first_jump: int = 0, n: int = 2, plan_id: int = 1, v: float = 2.0, request_id: int = -1) -> m.Plan:
    jumps = tuple(m.PlanJump(t_s=0.4, v_mps=v, theta_deg=65.0, x_takeoff_m=0.5 * i, z_takeoff_m=0.0,
                             x_land_m=0.5 * (i + 1), z_land_m=0.0, surface=-1, surface_height_m=0.0,
                             staging_theta_deg=115.0) for i in range(first_jump, first_jump + n))
    return m.Plan(stamp_ns=time.monotonic_ns(), seq=0, plan_id=plan_id, course_name="test", status="optimal",
                  objective_s=0.4 * n, bound_s=0.0, gap=0.0, solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0,
                  first_jump=first_jump, jumps=jumps, message="", request_id=request_id)


def foot(seq: int, r: float, theta_deg: float, tau: tuple[float, float] = (0.0, 0.0), x: float = 0.0) -> m.FootState:
    """A still leg at polar (r, theta) (zero joint velocities: foot speed 0)."""
    q1, q2 = leg_ik(r, math.radians(theta_deg), LEG)
    return m.FootState(stamp_ns=time.monotonic_ns(), seq=seq, valid=True, foot_x_m=x, foot_z_m=0.0, hip_x_m=x,
                       hip_z_m=0.15, knee_x_m=x, knee_z_m=0.1, vx_mps=0.0, vz_mps=0.0, foot_speed_mps=0.0, r_m=r,
                       theta_rad=math.radians(theta_deg), contact=False, contact_source="torque", hip_pos_rad=q1,
                       knee_pos_rad=q2, hip_vel_radps=0.0, knee_vel_radps=0.0, hip_tau_nm=tau[0],
                       knee_tau_nm=tau[1], yaw_pos_rad=0.0)


STAGED = (0.145, 115.0)       # r just outside the launch window: stays in STAGING
LAUNCH = (0.13, 115.0)
CYCLE = [((0.205, 115.0), (0.0, 0.0)), ((0.16, 95.0), (0.0, 5.0)), ((0.14, 110.0), (0.0, 0.0)),
         ((0.14, 115.0), (0.0, 0.0))]  # takeoff, impact, landed, aligned


class Node:
    """The test's own node: publishes estimates/plans/stops, collects commands/events/replans."""

    def __init__(self, svc: Service) -> None:
        self.svc = svc
        self.foot = svc.publisher(topics.FOOT_STATE)
        self.plan = svc.publisher(topics.PLAN)
        self.stop = svc.publisher(topics.STOP)
        self.commands: queue.Queue[m.JointCommand] = svc.fifo(topics.JOINT_COMMAND)
        self.events: queue.Queue[m.ControllerEvent] = svc.fifo(topics.CONTROLLER_EVENTS)
        self.replans: queue.Queue[m.ReplanRequest] = svc.fifo(topics.REPLAN_REQUEST)
        self.seq = 0

    def send(self, r_theta: tuple[float, float], tau: tuple[float, float] = (0.0, 0.0), x: float = 0.0) -> int:
        self.seq += 1
        self.foot.put(foot(self.seq, *r_theta, tau=tau, x=x))
        return self.seq

    def answer(self, seq: int, timeout: float = TIMEOUT) -> m.JointCommand:
        """The next command answering estimate ``seq`` (older ones are skipped)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                cmd = self.commands.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f"no command answering estimate {seq} within {timeout} s")
            if cmd.source_seq == seq:
                return cmd

    def step(self, r_theta: tuple[float, float], tau: tuple[float, float] = (0.0, 0.0), x: float = 0.0
             ) -> m.JointCommand:
        return self.answer(self.send(r_theta, tau, x))

    def event(self, name: str, detail: str | None = None, timeout: float = TIMEOUT) -> m.ControllerEvent:
        """The next event called ``name`` (with that ``detail``, if given); others are skipped."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                ev = self.events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f"no controller event {name!r} within {timeout} s")
            if ev.event == name and (detail is None or ev.detail == detail):
                return ev


@contextmanager
def running(router: ZenohSettings, wait_until: Callable[..., Any], robot: RobotConfig = ROBOT,
            with_plan: bool = True, time_mode: str = "realtime") -> Iterator[tuple[ControllerService, Node]]:
    """A tester node and an in-process controller (own thread), wired up both ways."""
    with Service("tester", router) as tsvc:
        tester = Node(tsvc)
        ctl = ControllerService(robot, router, time_mode=time_mode)
        with ctl:
            thread = threading.Thread(target=ctl.run, name="controller-loop", daemon=True)
            thread.start()
            try:
                for pub in (tester.foot, tester.plan, tester.stop, ctl._cmd_pub, ctl._ev_pub):
                    wait_until(pub.has_subscribers, timeout=TIMEOUT, what=f"subscribers of {pub.key}")
                if with_plan:
                    tester.plan.put(plan())
                yield ctl, tester
            finally:
                ctl.svc.stop_event.set()
                thread.join(TIMEOUT)
        assert not thread.is_alive()


def test_every_estimate_gets_its_command_at_500_hz(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    robot = robot_with(rate_hz=500.0, trigger="estimate")
    with running(router, wait_until, robot) as (ctl, t):
        wait_until(lambda: t.step(STAGED).state == "STAGING", what="plan adopted")
        q_des = leg_ik(ROBOT.states.staging.r_m or 0.0, math.radians(115.0), LEG)
        for _ in range(100):
            cmd = t.step(STAGED)
            assert cmd.state == "STAGING" and cmd.jump == 0
            assert (cmd.hip.q_des_rad, cmd.knee.q_des_rad) == pytest.approx(q_des, abs=1e-12)
            assert (cmd.hip.kp_nm_per_rad, cmd.knee.kp_nm_per_rad) == ROBOT.states.staging.kp
        cmd = t.step(LAUNCH)
        assert cmd.state == "EXERTION" and cmd.hip.kp_nm_per_rad == 0.0 and cmd.knee.tau_ff_nm > 1.0
        ev = t.event("transition")
        assert (ev.from_state, ev.to_state, ev.jump) == ("STAGING", "EXERTION", 0)
        assert ev.values["r_m"] == pytest.approx(0.13) and ev.values["force_n"] > 0.0
        assert ctl.svc.counters.dropped_bad == 0


def test_stale_input_holds_then_resumes(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    with running(router, wait_until) as (_ctl, t):
        wait_until(lambda: t.step(STAGED).state == "STAGING", what="running in STAGING")
        last = t.seq
        held = t.answer(last)  # the same estimate again, now stale: the safe hold
        while held.state != HOLD_LABEL:
            held = t.answer(last)
        assert (held.hip.kp_nm_per_rad, held.knee.kp_nm_per_rad) == ROBOT.states.reposition.kp
        assert (held.hip.q_des_rad, held.knee.q_des_rad) == pytest.approx(
            leg_ik(0.14, math.radians(115.0), LEG), abs=1e-12)
        ev = t.event("hold", "stale")
        assert (ev.detail, ev.values) == ("stale", {})
        assert t.step(STAGED).state == "STAGING"
        assert t.event("resume").to_state == "STAGING"


def test_stop_request_holds_for_good(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    with running(router, wait_until) as (_ctl, t):
        wait_until(lambda: t.step(STAGED).state == "STAGING", what="running in STAGING")
        t.stop.put(m.StopRequest(stamp_ns=time.monotonic_ns(), seq=0, reason="test"))
        assert t.event("stop").to_state == HOLD_LABEL
        for _ in range(5):
            assert t.step(LAUNCH).state == HOLD_LABEL  # a perfect launch pose, but stopped


def test_no_plan_holds(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    with running(router, wait_until, with_plan=False) as (ctl, t):
        cmd = t.step(LAUNCH)
        assert cmd.state == HOLD_LABEL
        ev = t.event("hold")
        assert (ev.detail, ev.values) == ("no_plan", {})
        assert (cmd.hip.q_des_rad, cmd.knee.q_des_rad) == pytest.approx(leg_ik(0.13, math.radians(115.0), LEG))
        assert ctl.core.hold_reason == "no_plan"


def test_plan_is_fetched_from_the_planner_queryable(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    with Service("planner-stub", router) as stub:
        stub.queryable(topics.PLAN_QUERY, lambda q: plan(plan_id=5))
        with running(router, wait_until, with_plan=False) as (ctl, t):
            wait_until(lambda: t.step(STAGED).state == "STAGING", what="the queried plan adopted")
            assert ctl.core.plan_id == 5


def _query_state(session: zenoh.Session) -> list[m.ControllerEvent]:
    replies = session.get(topics.CONTROLLER_STATE_QUERY.key(), consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=TIMEOUT)
    return [m.decode(r.ok.payload.to_bytes(), m.ControllerEvent) for r in replies if r.ok is not None]


def test_state_queryable_answers_state_jump_and_last_events(router: ZenohSettings,
                                                            wait_until: Callable[..., Any]) -> None:
    with running(router, wait_until) as (_ctl, t):
        wait_until(lambda: t.step(STAGED).state == "STAGING", what="running in STAGING")
        t.step(LAUNCH)
        for r_theta, tau in CYCLE[:1]:
            t.step(r_theta, tau)
        replies = _query_state(t.svc.session)
        (snap,) = [r for r in replies if r.event == "state"]
        assert (snap.from_state, snap.to_state, snap.jump) == ("FLIGHT", "FLIGHT", 1)
        assert snap.values["plan_id"] == 1.0 and snap.values["n_jumps"] == 2.0 and snap.values["commands"] >= 3
        names = [(r.event, r.to_state) for r in replies if r.event != "state"]
        assert ("plan_adopted", "STAGING") in names
        assert names[-2:] == [("transition", "EXERTION"), ("transition", "FLIGHT")]
        (status,) = [st for st in query_status(t.svc.session) if st.service == "controller"]
        assert status.info["jump"] == 1.0 and status.info["clip_count"] == 0.0
        assert status.info["commands"] >= status.received["foot_state"] >= 3  # + stale re-ticks, if any


def test_replan_request_and_answer_over_the_bus(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    robot = robot_with(feedback="replan", replan_timeout_s=5.0)
    with running(router, wait_until, robot) as (ctl, t):
        wait_until(lambda: t.step(STAGED).state == "STAGING", what="running in STAGING")
        t.step(LAUNCH)
        for r_theta, tau in CYCLE:
            cmd = t.step(r_theta, tau, x=0.48)
        assert cmd.state == "STAGING" and cmd.jump == 1
        req = t.replans.get(timeout=TIMEOUT)
        assert (req.next_jump, req.x_m) == (1, 0.48)
        assert t.step(LAUNCH).state == "STAGING"  # waits for the planner's answer
        t.plan.put(plan(first_jump=1, n=1, plan_id=2, v=2.4))
        wait_until(lambda: t.step(LAUNCH).state == "EXERTION", what="launch with the new plan")
        seen: list[m.ControllerEvent] = []
        while not seen or (seen[-1].event, seen[-1].to_state, seen[-1].jump) != ("transition", "EXERTION", 1):
            seen.append(t.events.get(timeout=TIMEOUT))
        assert [e.values["plan_id"] for e in seen if e.event == "plan_adopted"] == [1.0, 2.0]
        assert "replan_request" in [e.event for e in seen]
        assert seen[-1].values["v_des_mps"] == 2.4 and ctl.core.plan_id == 2


def plan_wait_tokens(svc: Service) -> set[str]:
    """Services showing a plan-wait liveliness token now."""
    replies = svc.session.liveliness().get(topics.PLAN_WAIT.pattern(svc.ns), timeout=1.0)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


def test_lockstep_holds_each_answer_until_its_plan_arrives(router: ZenohSettings,
                                                           wait_until: Callable[..., Any]) -> None:
    """Lockstep: the first estimate is answered only once the first plan is there, and the estimate after a replan
    request only once the plan answering that request (by id) is there, so the plan takes effect on the same tick
    whatever the planner's wall time; meanwhile the plan-wait token is shown, and no stale re-tick goes out."""
    robot = robot_with(feedback="replan", replan_timeout_s=5.0, input_staleness_s=0.01)
    with running(router, wait_until, robot, with_plan=False, time_mode="lockstep") as (ctl, t):
        # shown from the start (no plan yet); its declaration reaches the router a moment after the controller's
        wait_until(lambda: "controller" in plan_wait_tokens(t.svc), what="the plan-wait token shown before any plan")
        seq = t.send(STAGED)
        wait_until(lambda: ctl.plans.waits == 1, what="the controller waiting for its first plan")
        assert t.commands.empty()  # holds its answer (a realtime controller would send a no_plan hold)
        t.plan.put(plan())
        first = t.answer(seq)
        assert first.state == "STAGING" and ctl.core.plan_id == 1  # the plan was adopted on this very tick
        wait_until(lambda: "controller" not in plan_wait_tokens(t.svc), what="the token gone")
        t.step(LAUNCH)
        for r_theta, tau in CYCLE:
            cmd = t.step(r_theta, tau, x=0.48)
        assert cmd.state == "STAGING" and cmd.jump == 1
        req = t.replans.get(timeout=TIMEOUT)
        # shown with the request, and held until its answer (none sent yet), before the next estimate
        wait_until(lambda: "controller" in plan_wait_tokens(t.svc), what="the plan-wait token shown with the request")
        seq = t.send(LAUNCH)
        wait_until(lambda: ctl.plans.waits == 2, what="the controller waiting for the replan")
        t.plan.put(plan(first_jump=1, n=1, plan_id=2, v=2.4, request_id=req.request_id + 7))  # answers another ask
        t.plan.put(plan(first_jump=1, n=1, plan_id=3, v=2.6, request_id=req.request_id))
        cmd = t.answer(seq)
        assert cmd.state == "EXERTION" and ctl.core.plan_id == 3  # launched with the answer, on the next tick
        assert t.commands.empty() and ctl.plans.wait_timeouts == 0  # one answer per estimate: no stale re-ticks
        wait_until(lambda: "controller" not in plan_wait_tokens(t.svc), what="the token gone")


def test_lockstep_plan_wait_is_stuck_without_a_planner_and_ticks_on(router: ZenohSettings,
                                                                   wait_until: Callable[..., Any]) -> None:
    """No planner ever on the bus: the first tick waits (a planner may still be starting) until lockstep.stuck_s,
    counts it, then holds (no_plan) and answers every later estimate at once."""
    robot = dataclasses.replace(ROBOT, lockstep=dataclasses.replace(ROBOT.lockstep, stuck_s=0.2))
    with running(router, wait_until, robot, with_plan=False, time_mode="lockstep") as (ctl, t):
        cmd = t.step(STAGED)
        assert cmd.state == HOLD_LABEL and ctl.plans.wait_timeouts == 1
        assert t.step(STAGED).state == HOLD_LABEL and ctl.plans.waits == 1


def test_rate_trigger_repeats_the_latest_estimate_until_it_is_stale(router: ZenohSettings,
                                                                   wait_until: Callable[..., Any]) -> None:
    robot = robot_with(trigger="rate", rate_hz=500.0)
    with running(router, wait_until, robot) as (_ctl, t):
        wait_until(lambda: t.step(STAGED).state == "STAGING", what="plan adopted")
        seq = t.send(STAGED)
        states = [t.answer(seq).state for _ in range(3)]  # one estimate, several ticks
        assert states[0] == "STAGING"
        while states[-1] != HOLD_LABEL:  # no newer estimate: stale after control.input_staleness_s
            states.append(t.answer(seq).state)
        assert set(states) == {"STAGING", HOLD_LABEL}
        assert t.step(STAGED).state == "STAGING"


def test_bad_payloads_are_dropped_and_counted(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    with running(router, wait_until) as (ctl, t):
        for junk in (b"", b"\xff garbage", m.encode(m.StopRequest(1, 1, "wrong type on foot_state"))):
            t.foot.put_raw(junk)
        wait_until(lambda: ctl.svc.counters.dropped_bad >= 3, what="3 bad payloads counted")
        assert t.step(STAGED).state == "STAGING"
        assert not ctl.core._stopped  # the StopRequest on the wrong key did nothing


def test_console_script_serves_and_stops_on_sigint(router: ZenohSettings, spawn: Any,
                                                   wait_until: Callable[..., Any]) -> None:
    proc = spawn("hopper-controller", "--connect", router.connect[0], "--log-level", "WARNING",
                 "--set", "control.rate_hz=500")
    with Service("tester", router) as tsvc:
        t = Node(tsvc)
        wait_until(lambda: _query_state(tsvc.session), timeout=30.0, what="the controller's state queryable")
        wait_until(t.foot.has_subscribers, timeout=TIMEOUT, what="the controller's FootState subscription")
        t.plan.put(plan())
        wait_until(lambda: t.step(STAGED).state == "STAGING", what="a STAGING command")
        proc.signal(signal.SIGINT)
        assert proc.wait(TIMEOUT) == 0


@pytest.mark.parametrize("argv", [["--set", "control.rate_hz=-1"], ["--set", "nosuch.field=1"],
                                  ["--robot", "/nonexistent/robot.toml"], ["--connect", "udp/127.0.0.1"]])
def test_console_script_config_errors_exit_2_with_one_line(argv: list[str], spawn: Any) -> None:
    proc = spawn("hopper-controller", *argv)
    assert proc.wait(30.0) == 2
    err = proc.stderr().strip()
    assert err.startswith("hopper-controller: error:") and "\n" not in err and "Traceback" not in err
