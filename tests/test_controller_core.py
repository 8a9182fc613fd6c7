"""The controller core: every state x trigger (with exact-threshold edges), entry targets, exertion, feedback
modes, backflip, torque limit, safe hold (NaN, stale, stop, no plan) and plan handling.

Exact edges: the test computes the sample the core sees with the core's own :func:`leg_sample`, then sets
the config threshold to exactly that value (inclusive windows must fire, strict ones must not) or to the
next float beyond it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.controller.core import HOLD_LABEL, ControllerCore, Inputs, State, leg_sample
from shared import messages as m
from shared.config import (
    AlignTimeout,
    ClimbGains,
    DescentTouchdown,
    FlightPlacement,
    ReplanDrift,
    RobotConfig,
    SettledTouchdown,
    StandingLaunch,
    TargetSlew,
    load_robot,
)
from shared.errors import ConfigError
from shared.kinematics import LegGeometry, leg_ik, leg_jacobian, leg_polar

ROBOT = load_robot()
LEG = LegGeometry.from_config(ROBOT.geometry)
L1, L2 = LEG.l1_m, LEG.l2_m
TH_S = 115.0          # staging angle of both test jumps (deg)
CLIMB_Z = 0.25        # jump 1 climbs 0.25 m > contact.climb_height_m


def make_plan(n: int = 2, plan_id: int = 1, first_jump: int = 0, *, v: float = 2.0, theta_s: float = TH_S,
              climb_z: float = CLIMB_Z) -> m.Plan:
    """``n`` jumps of 0.5 m each; the second jump of the course climbs ``climb_z``."""
    jumps = []
    for i in range(first_jump, first_jump + n):
        z0 = 0.0 if i <= 1 else climb_z
        z1 = climb_z if i >= 1 else 0.0
        jumps.append(m.PlanJump(t_s=0.4, v_mps=v, theta_deg=180.0 - theta_s, x_takeoff_m=0.5 * i, z_takeoff_m=z0,
                                x_land_m=0.5 * (i + 1), z_land_m=z1, surface=0, surface_height_m=z1,
                                staging_theta_deg=theta_s))
    return m.Plan(stamp_ns=0, seq=0, plan_id=plan_id, course_name="test", status="optimal", objective_s=0.4 * n,
                  bound_s=0.0, gap=0.0, solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0, first_jump=first_jump,
                  jumps=tuple(jumps), message="")


def robot_with(robot: RobotConfig = ROBOT, **sections: dict[str, Any]) -> RobotConfig:
    """A copy of ``robot`` with fields of sections replaced: ``robot_with(triggers={"takeoff_r_m": 0.2})``."""
    return dataclasses.replace(robot, **{name: dataclasses.replace(getattr(robot, name), **fields)
                                         for name, fields in sections.items()})


def pose(r: float, theta_deg: float, speed: float = 0.0, tau: tuple[float, float] = (0.0, 0.0), *,
         t: float = 0.0, yaw: float = 0.0, **kw: Any) -> Inputs:
    """Inputs for a polar leg pose; the foot moves at about ``speed`` m/s along the leg."""
    q1, q2 = leg_ik(r, math.radians(theta_deg), LEG)
    s = leg_sample(q1, q2, 0.0, 0.0, l1=L1, l2=L2)
    th = math.radians(theta_deg)
    va, vb = speed * math.sin(th), -speed * math.cos(th)
    det = s.j00 * s.j11 - s.j01 * s.j10
    qd1 = (s.j11 * va - s.j01 * vb) / det
    qd2 = (-s.j10 * va + s.j00 * vb) / det
    return Inputs(t, q1, q2, qd1, qd2, tau[0], tau[1], yaw, **kw)


def seen(inp: Inputs) -> Any:
    """The polar sample the core computes from ``inp``."""
    return leg_sample(inp.hip_pos_rad, inp.knee_pos_rad, inp.hip_vel_radps, inp.knee_vel_radps, l1=L1, l2=L2)


def theta_err(inp: Inputs, theta_s: float = TH_S) -> float:
    return abs(math.degrees(seen(inp).theta_rad) - theta_s)


UP = math.inf
DOWN = -math.inf

# canonical samples that fire each trigger with the default config
LAUNCH = pose(0.13, TH_S)
TAKEOFF = pose(0.205, TH_S, speed=1.0)
IMPACT = pose(0.16, 95.0, speed=1.0, tau=(0.0, 5.0))
LANDED = pose(0.14, 110.0, speed=0.0)
ALIGNED = pose(0.14, TH_S, speed=0.0)
DRIVE = {State.EXERTION: LAUNCH, State.FLIGHT: TAKEOFF, State.TOUCHDOWN: IMPACT, State.REPOSITION: LANDED,
         State.STAGING: ALIGNED}
ORDER = [State.STAGING, State.EXERTION, State.FLIGHT, State.TOUCHDOWN, State.REPOSITION]


def core_in(state: State, robot: RobotConfig = ROBOT, plan: m.Plan | None = None,
            jumps_done: int = 0) -> ControllerCore:
    """A core driven (through real ticks) into ``state`` after ``jumps_done`` full jump cycles."""
    core = ControllerCore(robot, plan or make_plan())
    for _ in range(jumps_done):
        for nxt in [*ORDER[1:], State.STAGING]:
            final = core.k >= core.n_jumps
            core.step(pose(0.14, ROBOT.states.final_staging_theta_deg) if final and nxt is State.STAGING
                      else DRIVE[nxt])
            assert core.state is nxt
    for nxt in ORDER[1:ORDER.index(state) + 1]:
        core.step(DRIVE[nxt])
        assert core.state is nxt, f"could not drive to {nxt}"
    return core


# ------------------------------------------------------------------------------------- the table
@dataclass(frozen=True)
class Case:
    """From ``state``, the tick ``inputs(robot)`` leads to ``expect``; ``tune(sample)`` edits the config."""

    name: str
    state: State
    make: Callable[[], Inputs]
    expect: State
    tune: Callable[[Inputs], dict[str, dict[str, Any]]] | None = None
    jumps_done: int = 0
    n_jumps: int = 2
    climb_z: float = CLIMB_Z


def _sp(i: Inputs) -> float:
    return seen(i).speed_mps


def _r(i: Inputs) -> float:
    return seen(i).r_m


SLOW = pose(0.13, TH_S, speed=0.002)
NEAR = pose(0.14, TH_S, speed=0.01)  # at the staging pose, too fast to launch
MOVING = pose(0.14, TH_S, speed=0.05)
CASES = [
    # STAGING -> EXERTION: speed < 0.003 and 0.12 <= r <= 0.14 and |theta - theta_s| <= 2 deg and k < N
    Case("launch", State.STAGING, lambda: LAUNCH, State.EXERTION),
    Case("launch speed == max (strict)", State.STAGING, lambda: SLOW, State.STAGING,
         lambda i: {"triggers": {"launch_speed_max_mps": _sp(i)}}),
    Case("launch speed just below max", State.STAGING, lambda: SLOW, State.EXERTION,
         lambda i: {"triggers": {"launch_speed_max_mps": math.nextafter(_sp(i), UP)}}),
    Case("launch speed too high", State.STAGING, lambda: pose(0.13, TH_S, speed=0.01), State.STAGING),
    Case("launch r == r_min (inclusive)", State.STAGING, lambda: pose(0.121, TH_S), State.EXERTION,
         lambda i: {"triggers": {"launch_r_min_m": _r(i)}}),
    Case("launch r just below r_min", State.STAGING, lambda: pose(0.121, TH_S), State.STAGING,
         lambda i: {"triggers": {"launch_r_min_m": math.nextafter(_r(i), UP)}}),
    Case("launch r == r_max (inclusive)", State.STAGING, lambda: pose(0.139, TH_S), State.EXERTION,
         lambda i: {"triggers": {"launch_r_max_m": _r(i)}}),
    Case("launch r just above r_max", State.STAGING, lambda: pose(0.139, TH_S), State.STAGING,
         lambda i: {"triggers": {"launch_r_max_m": math.nextafter(_r(i), DOWN)}}),
    Case("launch r too short", State.STAGING, lambda: pose(0.115, TH_S), State.STAGING),
    Case("launch theta error == tol (inclusive)", State.STAGING, lambda: pose(0.13, TH_S + 1.9), State.EXERTION,
         lambda i: {"triggers": {"launch_theta_tol_deg": theta_err(i)}}),
    Case("launch theta error just over tol", State.STAGING, lambda: pose(0.13, TH_S - 1.9), State.STAGING,
         lambda i: {"triggers": {"launch_theta_tol_deg": math.nextafter(theta_err(i), DOWN)}}),
    Case("launch theta 3 deg off", State.STAGING, lambda: pose(0.13, TH_S + 3.0), State.STAGING),
    Case("launch after the last jump (plan ran out)", State.STAGING,
         lambda: pose(0.13, ROBOT.states.final_staging_theta_deg), State.STAGING, jumps_done=2),
    Case("launch of the second of two jumps", State.STAGING, lambda: LAUNCH, State.EXERTION, jumps_done=1),
    # EXERTION -> FLIGHT: r >= 0.20
    Case("takeoff", State.EXERTION, lambda: TAKEOFF, State.FLIGHT),
    Case("takeoff r == r_takeoff (inclusive)", State.EXERTION, lambda: pose(0.19, TH_S, 1.0), State.FLIGHT,
         lambda i: {"triggers": {"takeoff_r_m": _r(i)}}),
    Case("takeoff r just short", State.EXERTION, lambda: pose(0.19, TH_S, 1.0), State.EXERTION,
         lambda i: {"triggers": {"takeoff_r_m": math.nextafter(_r(i), UP)}}),
    Case("still pushing", State.EXERTION, lambda: pose(0.17, TH_S, 1.0), State.EXERTION),
    # FLIGHT -> TOUCHDOWN: any |tau| > threshold and r <= 0.17
    Case("touchdown (knee torque)", State.FLIGHT, lambda: IMPACT, State.TOUCHDOWN),
    Case("touchdown (hip torque)", State.FLIGHT, lambda: pose(0.16, 95.0, tau=(-1.5, 0.0)), State.TOUCHDOWN),
    Case("torque == threshold (strict)", State.FLIGHT, lambda: pose(0.16, 95.0, tau=(1.0, -1.0)), State.FLIGHT,
         lambda i: {"contact": {"threshold_nm": 1.0}}),
    Case("torque just over threshold", State.FLIGHT, lambda: pose(0.16, 95.0, tau=(0.0, math.nextafter(1.0, UP))),
         State.TOUCHDOWN, lambda i: {"contact": {"threshold_nm": 1.0}}),
    Case("contact r == r_max (inclusive)", State.FLIGHT, lambda: pose(0.169, 95.0, tau=(0, 2)), State.TOUCHDOWN,
         lambda i: {"triggers": {"touchdown_r_max_m": _r(i)}}),
    Case("contact torque but leg not compressed", State.FLIGHT, lambda: pose(0.169, 95.0, tau=(0, 2)), State.FLIGHT,
         lambda i: {"triggers": {"touchdown_r_max_m": math.nextafter(_r(i), DOWN)}}),
    Case("flying, no torque", State.FLIGHT, lambda: pose(0.16, 95.0), State.FLIGHT),
    Case("climb jump uses the climb threshold", State.FLIGHT, lambda: pose(0.16, 95.0, tau=(0.0, 0.6)),
         State.TOUCHDOWN, jumps_done=1),
    Case("climb threshold == torque (strict)", State.FLIGHT, lambda: pose(0.16, 95.0, tau=(0.0, 0.5)),
         State.FLIGHT, jumps_done=1),
    Case("a climb of exactly climb_height_m keeps the normal threshold", State.FLIGHT,
         lambda: pose(0.16, 95.0, tau=(0.0, 0.6)), State.FLIGHT, jumps_done=1, climb_z=ROBOT.contact.climb_height_m),
    Case("0.6 Nm is no contact on a flat jump", State.FLIGHT, lambda: pose(0.16, 95.0, tau=(0.0, 0.6)),
         State.FLIGHT),
    # TOUCHDOWN -> REPOSITION: r <= 0.15 and speed < 0.1
    Case("landed", State.TOUCHDOWN, lambda: LANDED, State.REPOSITION),
    Case("landed r == r_max (inclusive)", State.TOUCHDOWN, lambda: pose(0.149, 100.0), State.REPOSITION,
         lambda i: {"triggers": {"landed_r_max_m": _r(i)}}),
    Case("landed r just over", State.TOUCHDOWN, lambda: pose(0.149, 100.0), State.TOUCHDOWN,
         lambda i: {"triggers": {"landed_r_max_m": math.nextafter(_r(i), DOWN)}}),
    Case("landed speed == max (strict)", State.TOUCHDOWN, lambda: pose(0.14, 100.0, 0.05), State.TOUCHDOWN,
         lambda i: {"triggers": {"landed_speed_max_mps": _sp(i)}}),
    Case("landed speed just below max", State.TOUCHDOWN, lambda: pose(0.14, 100.0, 0.05), State.REPOSITION,
         lambda i: {"triggers": {"landed_speed_max_mps": math.nextafter(_sp(i), UP)}}),
    Case("still absorbing", State.TOUCHDOWN, lambda: pose(0.14, 100.0, 0.5), State.TOUCHDOWN),
    # REPOSITION -> STAGING: speed < 0.1 and |theta - theta_s| <= 5 deg
    Case("aligned", State.REPOSITION, lambda: ALIGNED, State.STAGING),
    Case("align speed == max (strict)", State.REPOSITION, lambda: MOVING, State.REPOSITION,
         lambda i: {"triggers": {"align_speed_max_mps": _sp(i)}}),
    Case("align speed just below max", State.REPOSITION, lambda: MOVING, State.STAGING,
         lambda i: {"triggers": {"align_speed_max_mps": math.nextafter(_sp(i), UP)}}),
    Case("align theta error == tol (inclusive)", State.REPOSITION, lambda: pose(0.14, TH_S - 4.9), State.STAGING,
         lambda i: {"triggers": {"align_theta_tol_deg": theta_err(i)}}),
    Case("align theta error just over tol", State.REPOSITION, lambda: pose(0.14, TH_S + 4.9), State.REPOSITION,
         lambda i: {"triggers": {"align_theta_tol_deg": math.nextafter(theta_err(i), DOWN)}}),
    Case("not yet aligned", State.REPOSITION, lambda: pose(0.14, 105.0), State.REPOSITION),
    Case("after the last jump the final staging angle applies", State.REPOSITION,
         lambda: pose(0.14, ROBOT.states.final_staging_theta_deg), State.STAGING, jumps_done=1, n_jumps=2),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_trigger_table(case: Case) -> None:
    inp = case.make()
    robot = robot_with(**case.tune(inp)) if case.tune else ROBOT
    core = core_in(case.state, robot, make_plan(case.n_jumps, climb_z=case.climb_z), case.jumps_done)
    k_before = core.k
    cmd, events = core.step(inp)
    assert core.state is case.expect
    assert cmd.state == case.expect.value
    transitions = [e for e in events if e.event == "transition"]
    if case.expect is case.state:
        assert transitions == []
        assert core.k == k_before
    else:
        (ev,) = transitions
        flight = case.expect is State.FLIGHT  # k goes up on entry to FLIGHT; events carry k after the entry
        assert (ev.from_state, ev.to_state, ev.jump) == (case.state.value, case.expect.value, k_before + flight)
        assert ev.values["r_m"] == pytest.approx(seen(inp).r_m, abs=0.0)
        assert ev.values["speed_mps"] == seen(inp).speed_mps
        assert core.k == k_before + flight


SAFETY = [
    ("nan position", lambda i: dataclasses.replace(i, hip_pos_rad=math.nan), "invalid"),
    ("nan velocity", lambda i: dataclasses.replace(i, knee_vel_radps=math.nan), "invalid"),
    ("inf torque", lambda i: dataclasses.replace(i, hip_tau_nm=math.inf), "invalid"),
    ("nan yaw", lambda i: dataclasses.replace(i, yaw_pos_rad=math.nan), "invalid"),
    ("estimate marked invalid", lambda i: dataclasses.replace(i, valid=False), "invalid"),
    ("stale input", lambda i: dataclasses.replace(
        i, age_s=math.nextafter(ROBOT.control.input_staleness_s, UP)), "stale"),
    ("nan age", lambda i: dataclasses.replace(i, age_s=math.nan), "stale"),
    ("stop request", lambda i: dataclasses.replace(i, stop=True), "stop"),
]


@pytest.mark.parametrize("state", ORDER)
@pytest.mark.parametrize(("name", "spoil", "reason"), SAFETY, ids=[s[0] for s in SAFETY])
def test_bad_input_holds_in_every_state(state: State, name: str, spoil: Callable[[Inputs], Inputs],
                                        reason: str) -> None:
    """A tick that would fire the trigger, spoiled: no transition, safe posture instead."""
    core = core_in(state)
    target = core._target
    k = core.k
    nxt = ORDER[(ORDER.index(state) + 1) % len(ORDER)]
    cmd, events = core.step(spoil(DRIVE[nxt]))
    assert core.state is state and core.k == k
    assert cmd.state == HOLD_LABEL
    assert core.hold_reason == reason
    assert [e.event for e in events if e.event in ("hold", "transition")] == ["hold"]
    g = ROBOT.states.reposition
    assert (cmd.hip.kp_nm_per_rad, cmd.knee.kp_nm_per_rad) == g.kp
    assert (cmd.hip.kd_nms_per_rad, cmd.knee.kd_nms_per_rad) == g.kd
    assert cmd.hip.tau_ff_nm == 0.0 and cmd.knee.tau_ff_nm == 0.0
    held_q = (cmd.hip.q_des_rad, cmd.knee.q_des_rad)
    if state is State.EXERTION:  # no joint target in EXERTION: hold where the leg is, or last was
        here = spoil(DRIVE[nxt])
        usable = reason != "invalid"
        assert held_q == ((here.hip_pos_rad, here.knee_pos_rad) if usable else (LAUNCH.hip_pos_rad,
                                                                                 LAUNCH.knee_pos_rad))
    else:
        assert held_q == target
    assert all(math.isfinite(v) for v in (*held_q, cmd.hip.tau_ff_nm, cmd.knee.tau_ff_nm))


def test_input_exactly_at_the_staleness_limit_is_fresh() -> None:
    core = core_in(State.STAGING)
    cmd, _ = core.step(dataclasses.replace(LAUNCH, age_s=ROBOT.control.input_staleness_s))
    assert cmd.state == State.EXERTION.value


def test_stale_hold_resumes_but_stop_is_latched() -> None:
    core = core_in(State.STAGING)
    assert core.step(dataclasses.replace(LAUNCH, age_s=1.0))[0].state == HOLD_LABEL
    cmd, events = core.step(LAUNCH)
    assert cmd.state == State.EXERTION.value
    assert [e.event for e in events][:1] == ["resume"]
    core.step(dataclasses.replace(TAKEOFF, stop=True))
    for inp in (TAKEOFF, IMPACT, LANDED):
        cmd, events = core.step(inp)
        assert cmd.state == HOLD_LABEL and core.hold_reason == "stop"
        assert events == []  # one hold event, not one per tick
    assert core.state is State.EXERTION


def test_no_plan_holds_where_the_leg_is_then_starts_with_the_plan() -> None:
    core = ControllerCore(ROBOT)
    cmd, events = core.step(LAUNCH)
    assert cmd.state == HOLD_LABEL and core.hold_reason == "no_plan"
    assert (cmd.hip.q_des_rad, cmd.knee.q_des_rad) == (LAUNCH.hip_pos_rad, LAUNCH.knee_pos_rad)
    assert [e.event for e in events] == ["hold"]
    cmd, events = core.step(dataclasses.replace(NEAR, plan=make_plan()))
    assert [e.event for e in events] == ["plan_adopted", "resume"]
    assert cmd.state == State.STAGING.value
    assert (cmd.hip.q_des_rad, cmd.knee.q_des_rad) == leg_ik(0.14, math.radians(TH_S), LEG)


def test_nothing_known_gives_damping_only() -> None:
    cmd, _ = ControllerCore(ROBOT).step(dataclasses.replace(LAUNCH, hip_pos_rad=math.nan))
    assert (cmd.hip.kp_nm_per_rad, cmd.knee.kp_nm_per_rad) == (0.0, 0.0)
    assert (cmd.hip.kd_nms_per_rad, cmd.knee.kd_nms_per_rad) == ROBOT.states.reposition.kd


# ------------------------------------------------------------------------------------- entry targets
def _q_des(cmd: Any) -> tuple[float, float]:
    return cmd.hip.q_des_rad, cmd.knee.q_des_rad


def _gains(cmd: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    return (cmd.hip.kp_nm_per_rad, cmd.knee.kp_nm_per_rad), (cmd.hip.kd_nms_per_rad, cmd.knee.kd_nms_per_rad)


def test_targets_and_gains_set_on_entry() -> None:
    s = ROBOT.states
    plan = make_plan(2, theta_s=112.0)
    core = ControllerCore(ROBOT, plan)
    launch = pose(0.13, 112.0)
    cmd, _ = core.step(pose(0.13, 112.0, speed=0.1))
    assert _q_des(cmd) == leg_ik(s.staging.r_m, math.radians(112.0), LEG)
    assert _gains(cmd) == (s.staging.kp, s.staging.kd)
    cmd, _ = core.step(launch)
    assert _gains(cmd) == (s.exertion.kp, s.exertion.kd)
    cmd, _ = core.step(pose(0.205, 112.0, 1.0))
    assert core.k == 1 and cmd.jump == 1
    assert _q_des(cmd) == leg_ik(s.flight.r_m, math.radians(s.flight.theta_deg), LEG)
    assert _gains(cmd) == (s.flight.kp, s.flight.kd)
    cmd, _ = core.step(IMPACT)  # the touchdown target uses the raised k: the next jump's staging angle
    assert _q_des(cmd) == leg_ik(s.touchdown.r_m, math.radians(112.0), LEG)
    assert _gains(cmd) == (s.touchdown.kp, s.touchdown.kd)
    cmd, _ = core.step(LANDED)
    assert _q_des(cmd) == leg_ik(s.reposition.r_m, math.radians(112.0), LEG)
    assert _gains(cmd) == (s.reposition.kp, s.reposition.kd)
    # the PD torque at the measured state: kp (q* - q) - kd qd
    inp = pose(0.145, 108.0, 0.3)
    cmd, _ = core.step(inp)
    q1d, q2d = leg_ik(s.reposition.r_m, math.radians(112.0), LEG)
    assert cmd.tau_hip_nm == pytest.approx(s.reposition.kp[0] * (q1d - inp.hip_pos_rad)
                                           - s.reposition.kd[0] * inp.hip_vel_radps, abs=1e-12)
    assert cmd.tau_knee_nm == pytest.approx(s.reposition.kp[1] * (q2d - inp.knee_pos_rad)
                                            - s.reposition.kd[1] * inp.knee_vel_radps, abs=1e-12)


def test_touchdown_after_a_climb_takes_the_climb_gains_and_after_a_flat_jump_its_own() -> None:
    climb = ClimbGains(kp=(4.0, 9.0), kd=(0.6, 0.3), min_rise_m=0.05)
    robot = robot_with(states={"touchdown_climb": climb})
    s = robot.states
    # make_plan: jump 1 is flat (0 -> 0), jump 2 climbs CLIMB_Z
    core = core_in(State.TOUCHDOWN, robot)
    cmd, _ = core.step(IMPACT)
    assert core.k == 1 and _gains(cmd) == (s.touchdown.kp, s.touchdown.kd)
    core = core_in(State.TOUCHDOWN, robot, jumps_done=1)
    cmd, _ = core.step(IMPACT)
    assert core.k == 2 and _gains(cmd) == (climb.kp, climb.kd)
    # the target stays TOUCHDOWN's, and REPOSITION goes back to its own gains
    plain, _ = core_in(State.TOUCHDOWN, ROBOT, jumps_done=1).step(IMPACT)
    assert _q_des(cmd) == _q_des(plain) and _gains(plain) == (s.touchdown.kp, s.touchdown.kd)
    cmd, _ = core.step(LANDED)
    assert core.state is State.REPOSITION and _gains(cmd) == (s.reposition.kp, s.reposition.kd)
    # a rise below min_rise_m is not a climb
    low = core_in(State.TOUCHDOWN, robot, plan=make_plan(climb_z=0.04), jumps_done=1)
    cmd, _ = low.step(IMPACT)
    assert _gains(cmd) == (s.touchdown.kp, s.touchdown.kd)
    with pytest.raises(ConfigError) as err:
        ClimbGains(kp=(4.0, -1.0), kd=(0.6, 0.3)).validate()
    assert "kp" in err.value.field


def test_last_touchdown_targets_the_final_staging_angle() -> None:
    core = core_in(State.TOUCHDOWN, plan=make_plan(1))
    assert core.k == 1
    assert core._target == leg_ik(0.15, math.radians(ROBOT.states.final_staging_theta_deg), LEG)


# ------------------------------------------------------------------------------------- exertion
def test_exertion_force_is_frozen_and_torque_uses_each_ticks_jacobian() -> None:
    robot = robot_with(servos={"torque_limit_nm": 1e9})
    core = ControllerCore(robot, make_plan(2, v=2.2))
    inp = pose(0.128, TH_S + 1.0)
    cmd, events = core.step(inp)
    s0 = seen(inp)
    v_real = 2.2 * math.sqrt(math.sin(2 * math.radians(TH_S)) / math.sin(2 * s0.theta_rad))
    stroke = robot.triggers.takeoff_r_m - s0.r_m
    force = robot.masses.exertion_mass_kg * v_real ** 2 / (2 * stroke)
    (ev,) = [e for e in events if e.event == "transition"]
    assert ev.values["v_des_mps"] == 2.2 and ev.detail == "plan"
    assert ev.values["v_real_mps"] == pytest.approx(v_real, rel=1e-12)
    assert ev.values["force_n"] == pytest.approx(force, rel=1e-12)
    fvec = (force * math.sin(s0.theta_rad), -force * math.cos(s0.theta_rad))
    ticks = [(inp, cmd)] + [(later, core.step(later)[0]) for later in (pose(0.16, 118.0, 1.5), pose(0.19, 121.0, 2.0))]
    for later, c in ticks:
        tau = leg_jacobian(later.hip_pos_rad, later.knee_pos_rad, LEG).T @ fvec
        assert c.state == State.EXERTION.value
        assert (c.hip.tau_ff_nm, c.knee.tau_ff_nm) == pytest.approx(tuple(tau), abs=1e-12)
        assert (c.tau_hip_nm, c.tau_knee_nm) == pytest.approx(tuple(tau), abs=1e-12)
    assert ticks[1][1].hip.tau_ff_nm != pytest.approx(ticks[2][1].hip.tau_ff_nm)
    assert abs(cmd.tau_hip_nm) < 1e-9  # the force is radial: the hip torque starts at ~0


# ------------------------------------------------------------------------------------- feedback
def landed_core(mode: str, plan: m.Plan | None = None) -> ControllerCore:
    """A core in REPOSITION after jump 0 of a 2-jump plan, in feedback ``mode``."""
    return core_in(State.REPOSITION, robot_with(control={"feedback": mode}), plan)


def test_thesis_feedback_recomputes_the_launch_speed_from_the_yaw_arc() -> None:
    core = landed_core("thesis")
    yaw = 0.35
    align = pose(0.125, TH_S + 2.0, yaw=yaw)
    core.step(align)
    assert core.state is State.STAGING
    # ROBOT_FACTS §9, written out independently
    s = seen(align)
    r, th = s.r_m, s.theta_rad
    ths, thf, rf = math.radians(TH_S), math.radians(87.0), 0.17
    x_now = 7.2 * yaw / (2 * math.pi) - r * math.cos(th)
    dx = abs((1.0 - x_now) - (-r * math.cos(ths) + rf * math.cos(thf)))
    dz = (CLIMB_Z - 0.0) - (-r * math.sin(ths) + rf * math.sin(thf))
    alpha = math.pi - ths
    big_t = math.sqrt((dx * math.tan(alpha) - dz) / (9.80665 / 2))
    v_des = max(1.5, dx / (big_t * math.cos(alpha)))
    _, events = core.step(LAUNCH)
    (ev,) = [e for e in events if e.event == "transition"]
    assert ev.to_state == State.EXERTION.value and ev.jump == 1
    assert ev.detail == "feedback"
    assert ev.values["v_des_mps"] == pytest.approx(v_des, rel=1e-12)
    assert v_des != 2.0


def test_thesis_feedback_keeps_the_minimum_speed() -> None:
    core = landed_core("thesis", make_plan(climb_z=0.0))
    core.step(pose(0.125, TH_S, yaw=2 * math.pi * 0.95 / 7.2))  # a short flat step is left
    _, events = core.step(LAUNCH)
    (ev,) = [e for e in events if e.event == "transition"]
    assert ev.values["v_des_mps"] == ROBOT.planner.v_min_mps


def test_feedback_off_uses_the_planned_speed() -> None:
    core = landed_core("off")
    core.step(pose(0.125, TH_S, yaw=0.35))
    _, events = core.step(LAUNCH)
    (ev,) = [e for e in events if e.event == "transition"]
    assert ev.values["v_des_mps"] == 2.0 and ev.detail == "plan"


def test_replan_mode_asks_and_waits_then_adopts_an_answer_in_time() -> None:
    core = landed_core("replan")
    cmd, events = core.step(dataclasses.replace(ALIGNED, t_s=10.0, foot_x_m=0.52, foot_z_m=0.01))
    assert cmd.replan is not None
    assert (cmd.replan.x_m, cmd.replan.z_m, cmd.replan.next_jump) == (0.52, 0.01, 1)
    assert "replan_request" in [e.event for e in events]
    # the launch waits for the answer
    assert core.step(dataclasses.replace(LAUNCH, t_s=10.01))[0].state == State.STAGING.value
    answer = make_plan(1, plan_id=7, first_jump=1, v=2.5, theta_s=113.0)
    cmd, events = core.step(dataclasses.replace(pose(0.13, 113.0), t_s=10.0 + ROBOT.control.replan_timeout_s,
                                                plan=answer))
    assert [e.event for e in events][:1] == ["plan_adopted"]
    assert core.plan_id == 7 and core.n_jumps == 2
    assert cmd.state == State.EXERTION.value
    (ev,) = [e for e in events if e.event == "transition"]
    assert ev.values["v_des_mps"] == 2.5


def test_a_replan_is_answered_only_by_the_plan_with_its_request_id() -> None:
    """A late answer to an earlier request for the same jump (or its certified copy) is not this request's answer;
    a plan without a request id (-1) still is."""
    core = landed_core("replan")
    cmd, _ = core.step(dataclasses.replace(ALIGNED, t_s=10.0, foot_x_m=0.52, foot_z_m=0.01))
    assert cmd.replan is not None and core.pending_request == cmd.replan.request_id
    other = dataclasses.replace(make_plan(1, plan_id=7, first_jump=1), request_id=cmd.replan.request_id + 1)
    cmd2, events = core.step(dataclasses.replace(LAUNCH, t_s=10.01, plan=other))
    assert events[0].event == "plan_ignored" and cmd2.state == State.STAGING.value and core.plan_id == 1
    mine = dataclasses.replace(make_plan(1, plan_id=8, first_jump=1), request_id=cmd.replan.request_id)
    _, events = core.step(dataclasses.replace(LAUNCH, t_s=10.02, plan=mine))
    assert events[0].event == "plan_adopted" and core.plan_id == 8 and core.pending_request is None


def test_a_replan_answer_from_jump_0_does_not_restart_the_course() -> None:
    """Before the first launch a course plan replaces the plan, but a replan's answer (a request id) never does:
    its certified copy arrives when nothing waits for it."""
    core = ControllerCore(ROBOT, make_plan(2))
    copy = dataclasses.replace(make_plan(3, plan_id=2, theta_s=110.0), request_id=0)
    _, events = core.step(dataclasses.replace(SLOW, plan=copy))
    assert events[0].event == "plan_ignored" and core.plan_id == 1 and core.n_jumps == 2


def test_replan_mode_keeps_the_old_plan_after_the_timeout() -> None:
    core = landed_core("replan")
    core.step(dataclasses.replace(ALIGNED, t_s=10.0, foot_x_m=0.52, foot_z_m=0.0))
    late = 10.0 + math.nextafter(ROBOT.control.replan_timeout_s, UP) + 1e-9
    cmd, events = core.step(dataclasses.replace(LAUNCH, t_s=late))
    assert [e.event for e in events] == ["replan_timeout", "transition"]
    assert cmd.state == State.EXERTION.value
    assert events[-1].values["v_des_mps"] == 2.0
    _, events = core.step(dataclasses.replace(TAKEOFF, t_s=late + 0.01, plan=make_plan(1, plan_id=9, first_jump=1)))
    assert events[0].event == "plan_ignored" and core.plan_id == 1


def test_replan_needs_the_estimators_foot_position() -> None:
    core = landed_core("replan")
    cmd, events = core.step(ALIGNED)  # foot_x/z NaN: nothing to replan from
    assert cmd.replan is None and "replan_request" not in [e.event for e in events]
    assert core.step(LAUNCH)[0].state == State.EXERTION.value


def _replanned_to(core: ControllerCore, x_m: float, t_s: float) -> None:
    """Answer the core's pending replan with jump 1 taking off at ``x_m``."""
    answer = make_plan(1, plan_id=core.plan_id + 1, first_jump=1)
    answer = dataclasses.replace(answer, jumps=(dataclasses.replace(answer.jumps[0], x_takeoff_m=x_m),))
    _, events = core.step(dataclasses.replace(pose(0.14, 100.0), t_s=t_s, plan=answer))
    assert "plan_adopted" in [e.event for e in events]


def test_a_foot_that_slid_off_the_takeoff_point_asks_for_a_new_plan_before_launching() -> None:
    robot = robot_with(control={"feedback": "replan", "replan_drift": ReplanDrift(True, 0.01, 2)})
    core = core_in(State.REPOSITION, robot)
    cmd, _ = core.step(dataclasses.replace(ALIGNED, t_s=10.0, foot_x_m=0.5, foot_z_m=0.0))
    assert cmd.replan is not None
    _replanned_to(core, 0.5, 10.01)
    # the plan takes off at x = 0.5; the settled foot is 0.5 + 0.02: no launch, a new request from there
    cmd, events = core.step(dataclasses.replace(LAUNCH, t_s=10.02, foot_x_m=0.52, foot_z_m=0.0))
    assert cmd.state == State.STAGING.value and cmd.replan is not None and cmd.replan.x_m == 0.52
    (drift,) = [e for e in events if e.event == "takeoff_drift"]
    assert drift.values["drift_m"] == pytest.approx(0.02)
    _replanned_to(core, 0.52, 10.03)
    cmd, _ = core.step(dataclasses.replace(LAUNCH, t_s=10.04, foot_x_m=0.525, foot_z_m=0.0))  # within 1 cm
    assert cmd.state == State.EXERTION.value and cmd.replan is None


def test_drift_replans_are_bounded_per_jump_and_off_by_default() -> None:
    robot = robot_with(control={"feedback": "replan", "replan_drift": ReplanDrift(True, 0.01, 1)})
    core = core_in(State.REPOSITION, robot)
    core.step(dataclasses.replace(ALIGNED, t_s=10.0, foot_x_m=0.5, foot_z_m=0.0))
    _replanned_to(core, 0.5, 10.01)
    assert core.step(dataclasses.replace(LAUNCH, t_s=10.02, foot_x_m=0.6, foot_z_m=0.0))[0].replan is not None
    _replanned_to(core, 0.5, 10.03)  # an answer that still misses the foot: the one allowed drift replan is spent
    cmd, _ = core.step(dataclasses.replace(LAUNCH, t_s=10.04, foot_x_m=0.6, foot_z_m=0.0))
    assert cmd.state == State.EXERTION.value and cmd.replan is None
    assert not ROBOT.control.replan_drift.enabled  # the thesis config: no drift check
    plain = core_in(State.REPOSITION, robot_with(control={"feedback": "replan"}))
    plain.step(dataclasses.replace(ALIGNED, t_s=10.0, foot_x_m=0.5, foot_z_m=0.0))
    _replanned_to(plain, 0.5, 10.01)
    assert plain.step(dataclasses.replace(LAUNCH, t_s=10.02, foot_x_m=0.7, foot_z_m=0.0))[0].state == "EXERTION"


def test_a_settled_leg_outside_the_angle_window_goes_to_staging_after_the_align_timeout() -> None:
    off = pose(0.14, TH_S - 8.0)  # settled, 8 deg outside the 5 deg window
    thesis = core_in(State.REPOSITION)
    for i in range(100):
        thesis.step(dataclasses.replace(off, t_s=10.0 + 0.1 * i))
    assert thesis.state is State.REPOSITION  # the thesis rule waits for ever
    robot = robot_with(triggers={"align_timeout": AlignTimeout(True, 0.5)})
    core = core_in(State.REPOSITION, robot)
    core.step(dataclasses.replace(off, t_s=10.0))
    core.step(dataclasses.replace(off, t_s=10.4))
    moving = pose(0.14, TH_S - 8.0, speed=0.5)
    core.step(dataclasses.replace(moving, t_s=10.45))  # moving again: the settled stretch starts over
    core.step(dataclasses.replace(off, t_s=10.6))
    core.step(dataclasses.replace(off, t_s=11.0))
    assert core.state is State.REPOSITION
    core.step(dataclasses.replace(off, t_s=11.1))
    assert core.state is State.STAGING


def test_a_soft_landing_under_the_torque_threshold_ends_flight_once_the_leg_is_compressed_and_still() -> None:
    soft = pose(0.14, 95.0, speed=0.0, tau=(0.0, 0.9))  # landed on a box: load torque 0.9 Nm < 1 Nm
    thesis = core_in(State.FLIGHT)
    thesis.step(soft)
    assert thesis.state is State.FLIGHT  # the thesis rule waits for torque
    robot = robot_with(triggers={"settled_touchdown": SettledTouchdown(True, 0.16)})
    core = core_in(State.FLIGHT, robot)
    core.step(pose(0.19, 95.0, speed=0.0))  # flying at the flight radius: still in the air
    assert core.state is State.FLIGHT
    core.step(pose(0.14, 95.0, speed=0.5, tau=(0.0, 0.9)))  # compressing, not yet still
    assert core.state is State.FLIGHT
    _, events = core.step(soft)
    assert core.state is State.TOUCHDOWN
    assert [e.detail for e in events if e.event == "transition"] == ["settled"]


# ------------------------------------------------------------------------------------- backflip
def test_backflip_turns_the_last_flight_and_final_staging_by_a_full_circle() -> None:
    robot = robot_with(control={"backflip": True})
    core = core_in(State.FLIGHT, robot, make_plan(1))
    assert core._target == leg_ik(0.17, math.radians(87.0) - 2 * math.pi, LEG)
    core.step(IMPACT)
    assert core._target == leg_ik(0.15, math.radians(ROBOT.states.final_staging_theta_deg - 360.0), LEG)
    core.step(LANDED)
    for theta in (5.0, 60.0, 100.0, 150.0, 179.0):  # theta is in [0, 180]: never within 5 deg of -260
        core.step(pose(0.14, theta))
        assert core.state is State.REPOSITION


def test_without_backflip_only_the_last_jump_is_unchanged() -> None:
    plain = core_in(State.FLIGHT, ROBOT, make_plan(2))
    flip = core_in(State.FLIGHT, robot_with(control={"backflip": True}), make_plan(2))
    assert plain._target == flip._target == leg_ik(0.17, math.radians(87.0), LEG)


# ------------------------------------------------------------------------------------- torque limit
def test_torque_limit_clips_counts_and_reports_once_per_episode() -> None:
    robot = robot_with(servos={"torque_limit_nm": 3.0})
    core = ControllerCore(robot, make_plan())
    far = [pose(0.13, TH_S + d, speed=0.5) for d in (30.0, 31.0)]
    events_seen = []
    for inp in [*far, NEAR, far[0]]:
        cmd, events = core.step(inp)
        events_seen += [e.event for e in events]
        sent = [t.kp_nm_per_rad * (t.q_des_rad - q) - t.kd_nms_per_rad * qd + t.tau_ff_nm
                for t, q, qd in ((cmd.hip, inp.hip_pos_rad, inp.hip_vel_radps),
                                 (cmd.knee, inp.knee_pos_rad, inp.knee_vel_radps))]
        pre = (cmd.tau_hip_nm, cmd.tau_knee_nm)
        assert cmd.clipped == (max(abs(x) for x in pre) > 3.0)
        for s_, p in zip(sent, pre):
            assert s_ == pytest.approx(max(-3.0, min(3.0, p)), abs=1e-12)
    assert core.state is State.STAGING
    assert core.clip_count == 3
    assert events_seen.count("torque_clip") == 2


# ------------------------------------------------------------------------------------- plans
def test_unusable_plans_are_rejected() -> None:
    core = ControllerCore(ROBOT)
    bad_v = dataclasses.replace(make_plan(), jumps=(dataclasses.replace(make_plan().jumps[0], v_mps=math.nan),))
    for plan in (bad_v, dataclasses.replace(make_plan(), jumps=()), make_plan(first_jump=-1)):
        _, events = core.step(dataclasses.replace(SLOW, plan=plan))
        assert events[0].event == "plan_rejected"
        assert core.hold_reason == "no_plan"


def test_a_new_course_plan_replaces_the_old_one_only_before_the_first_launch() -> None:
    core = ControllerCore(ROBOT, make_plan(2))
    core.step(dataclasses.replace(SLOW, plan=make_plan(3, plan_id=2, theta_s=110.0)))
    assert core.plan_id == 2 and core.n_jumps == 3
    assert core._target == leg_ik(0.14, math.radians(110.0), LEG)
    core.step(pose(0.13, 110.0))
    assert core.state is State.EXERTION
    _, events = core.step(dataclasses.replace(pose(0.17, 110.0, 1.0), plan=make_plan(2, plan_id=3)))
    assert events[0].event == "plan_ignored" and core.plan_id == 2


def test_snapshot_reports_the_machine() -> None:
    core = core_in(State.FLIGHT)
    snap = core.snapshot()
    assert snap["jump"] == 1.0 and snap["n_jumps"] == 2.0 and snap["plan_id"] == 1.0 and core.hold_reason == ""


# ------------------------------------------------------------------------------------- kinematics
angles = st.floats(-math.pi, math.pi, allow_nan=False)
speeds = st.floats(-20.0, 20.0, allow_nan=False)


@given(angles, st.floats(-2.8, -0.2), speeds, speeds)
def test_leg_sample_matches_shared_kinematics(q1: float, q2: float, qd1: float, qd2: float) -> None:
    s = leg_sample(q1, q2, qd1, qd2, l1=L1, l2=L2)
    r, theta = leg_polar(q1, q2, LEG)
    jac = leg_jacobian(q1, q2, LEG)
    assert s.r_m == pytest.approx(r, abs=1e-15)
    assert s.theta_rad == pytest.approx(theta, abs=1e-12)
    assert (s.j00, s.j01, s.j10, s.j11) == pytest.approx(tuple(jac.ravel()), abs=1e-15)
    assert s.speed_mps == pytest.approx(math.hypot(*(jac @ (qd1, qd2))), rel=1e-12, abs=1e-12)


# ------------------------------------------------------------------------------------- config
def _states_with(name: str, **fields: Any) -> RobotConfig:
    states = dataclasses.replace(ROBOT.states, **{name: dataclasses.replace(getattr(ROBOT.states, name), **fields)})
    return dataclasses.replace(ROBOT, states=states)


@pytest.mark.parametrize(("robot", "field"), [
    (_states_with("staging", r_m=None), "states.staging.r_m"),
    (_states_with("reposition", r_m=0.30), "states.reposition.r_m"),
    (_states_with("flight", theta_deg=None), "states.flight.theta_deg"),
    (robot_with(triggers={"takeoff_r_m": 0.14}), "triggers.takeoff_r_m"),
])
def test_unusable_targets_are_config_errors(robot: RobotConfig, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        ControllerCore(robot)
    assert err.value.field == field


def test_a_configured_state_angle_replaces_the_staging_angle_as_target() -> None:
    core = core_in(State.TOUCHDOWN, _states_with("touchdown", theta_deg=95.0))
    assert core._target == leg_ik(0.15, math.radians(95.0), LEG)
    core.step(LANDED)  # REPOSITION has no angle configured: the plan's staging angle
    assert core._target == leg_ik(0.14, math.radians(TH_S), LEG)


def test_a_non_finite_command_is_never_sent() -> None:
    core = ControllerCore(robot_with(masses={"exertion_mass_kg": 1e308}), make_plan())
    cmd, events = core.step(LAUNCH)  # F = m v^2 / (2 d) overflows
    assert core.state is State.EXERTION and core.hold_reason == "numeric"
    assert cmd.state == HOLD_LABEL and "hold" in [e.event for e in events]
    fields = [getattr(t, f.name) for t in (cmd.hip, cmd.knee) for f in dataclasses.fields(t)]
    assert all(math.isfinite(v) for v in fields)


# ------------------------------------------------------------------------------------- standing check, placement
def test_the_launch_waits_for_a_standing_foot_when_the_check_is_on() -> None:
    robot = robot_with(triggers={"standing_launch": StandingLaunch(True, 0.1)})
    falling = dataclasses.replace(LAUNCH, foot_vx_mps=0.2, foot_vz_mps=-0.5)  # slid off a box, leg still staged
    core = ControllerCore(robot, make_plan())
    core.step(falling)
    assert core.state is State.STAGING
    core.step(dataclasses.replace(LAUNCH, foot_vx_mps=0.01, foot_vz_mps=0.0))
    assert core.state is State.EXERTION
    for inp in (falling, LAUNCH):  # off by default; no foot velocity in the input (a thesis replay): no check
        other = ControllerCore(robot if inp is LAUNCH else ROBOT, make_plan())
        other.step(inp)
        assert other.state is State.EXERTION


def _fly(landing_dx_m: float, *, max_deg: float = 15.0,
         after_apex: bool = True) -> tuple[float, float, list[tuple[float, float]]]:
    """A ballistic hip at planner.g_mps2 with a leg that follows the commanded angle.

    The landing target is ``landing_dx_m`` beyond where the nominal flight angle would land.  Returns the foot x
    where it meets the landing height minus the target, the final offset (deg), and (hip vz, offset) per tick.
    """
    robot = robot_with(control={"placement": FlightPlacement(enabled=True, max_deg=max_deg, after_apex=after_apex)})
    from services.controller.core import FootPlacement
    g, r, th0 = robot.planner.g_mps2, 0.2, math.radians(87.0)
    x0, z0, vx, vz = 0.0, 0.3, 1.0, 2.0
    z_land = 0.1
    # nominal landing: hip z - r sin(th0) = z_land
    drop = z0 - r * math.sin(th0) - z_land
    tau = (vz + math.sqrt(vz * vz + 2 * g * drop)) / g
    target = (x0 + vx * tau + r * math.cos(th0) + landing_dx_m, z_land)
    place = FootPlacement(robot, 0.0, th0, target)
    dt = 1.0 / robot.control.rate_hz
    th = th0
    trace: list[tuple[float, float]] = []
    t = 0.0
    prev = (math.nan, math.inf)
    while True:
        t += dt
        hip = (x0 + vx * t, z0 + vz * t - 0.5 * g * t * t)
        leg = th
        foot = (hip[0] + r * math.cos(leg), hip[1] - r * math.sin(leg))
        if foot[1] <= z_land:  # the crossing between the last two ticks
            x_cross = prev[0] + (foot[0] - prev[0]) * (prev[1] - z_land) / (prev[1] - foot[1])
            return x_cross - target[0], place.offset_deg, trace
        prev = foot
        th = place.step(t, hip, foot, (r, leg))
        trace.append((vz - g * t, place.offset_deg))


@pytest.mark.parametrize("dx", [-0.04, -0.02, 0.0, 0.02, 0.04])
def test_foot_placement_lands_the_foot_on_the_planned_x(dx: float) -> None:
    miss, offset, _ = _fly(dx)
    assert abs(miss) < 0.003, (dx, miss)
    assert offset == pytest.approx(0.0, abs=0.3) if dx == 0.0 else offset * dx < 0.0  # ahead = smaller angle


def test_foot_placement_is_limited_and_waits_for_the_apex() -> None:
    miss, offset, trace = _fly(0.20, max_deg=10.0)
    assert offset == pytest.approx(-10.0, abs=1e-9) and miss < -0.1  # out of reach: the limit, no further
    assert all(off == 0.0 for vz, off in trace if vz > 0.0)  # nothing moves while the hip rises
    _, _, early = _fly(0.03, after_apex=False)
    assert any(off != 0.0 for vz, off in early if vz > 0.0)


def test_placement_off_keeps_the_flight_target() -> None:
    core = core_in(State.FLIGHT)
    target = core._target
    core.step(dataclasses.replace(TAKEOFF, t_s=0.2, hip_x_m=0.3, hip_z_m=0.3, foot_x_m=0.3, foot_z_m=0.1))
    assert core._target == target and core._placement is None


def test_a_slewed_target_ramps_from_the_entry_pose_at_the_configured_rate() -> None:
    rate = 0.5
    robot = robot_with(control={"target_slew": TargetSlew(rate > 0.0, rate)})
    core = core_in(State.TOUCHDOWN, robot)
    landed = dataclasses.replace(LANDED, t_s=1.0)
    cmd, _ = core.step(landed)  # -> REPOSITION: the ramp starts where the leg is
    assert core.state is State.REPOSITION
    goal = core._target
    assert (cmd.hip.q_des_rad, cmd.knee.q_des_rad) == (landed.hip_pos_rad, landed.knee_pos_rad)
    prev = (cmd.hip.q_des_rad, cmd.knee.q_des_rad)
    for i in range(1, 400):
        cmd, _ = core.step(dataclasses.replace(landed, t_s=1.0 + 0.01 * i))
        now = (cmd.hip.q_des_rad, cmd.knee.q_des_rad)
        assert all(abs(a - b) <= rate * 0.01 + 1e-12 for a, b in zip(now, prev, strict=True))
        prev = now
    assert prev == pytest.approx(goal)  # it arrives
    stepped = core_in(State.TOUCHDOWN)
    cmd, _ = stepped.step(landed)  # off (the thesis): the target steps
    assert (cmd.hip.q_des_rad, cmd.knee.q_des_rad) == stepped._target != (landed.hip_pos_rad, landed.knee_pos_rad)


def test_a_foot_that_stops_falling_ends_flight_when_the_descent_rule_is_on() -> None:
    robot = robot_with(triggers={"descent_touchdown": DescentTouchdown(True, 0.2)})
    flying = pose(0.19, 95.0, speed=0.0)  # at the flight radius, no load torque: the torque rule stays quiet
    core = core_in(State.FLIGHT, robot)
    for vz in (0.8, 0.0, -0.1):  # rising, the apex, a slow start of the fall: still flying
        core.step(dataclasses.replace(flying, foot_vx_mps=0.7, foot_vz_mps=vz))
        assert core.state is State.FLIGHT
    core.step(dataclasses.replace(flying, foot_vx_mps=0.7, foot_vz_mps=-0.6))
    assert core.state is State.FLIGHT
    _, events = core.step(dataclasses.replace(flying, foot_vx_mps=0.3, foot_vz_mps=0.02))  # stopped on a box top
    assert core.state is State.TOUCHDOWN
    assert [e.detail for e in events if e.event == "transition"] == ["descent"]
    off = core_in(State.FLIGHT)
    for vz in (-0.6, 0.02):
        off.step(dataclasses.replace(flying, foot_vx_mps=0.3, foot_vz_mps=vz))
    assert off.state is State.FLIGHT


def test_a_foot_that_stood_up_away_from_the_start_replans_the_first_jump_from_there() -> None:
    """In real time the leg is unpowered until armed and stands up wherever it settled (6.6 cm behind the course's
    start in `hopper run --realtime --course course0`): the first jump is replanned from the foot, not flown from
    the start it is not at (that landed 6 cm short)."""
    robot = robot_with(control={"feedback": "replan", "replan_drift": ReplanDrift(True, 0.01, 2)})
    core = ControllerCore(robot, make_plan(2))
    cmd, events = core.step(dataclasses.replace(LAUNCH, t_s=1.0, foot_x_m=-0.066, foot_z_m=0.0))
    assert cmd.state == State.STAGING.value
    assert cmd.replan is not None and cmd.replan.next_jump == 0 and cmd.replan.x_m == -0.066
    assert [e.event for e in events] == ["takeoff_drift", "replan_request"]
    answer = make_plan(2, plan_id=2)
    answer = dataclasses.replace(answer, request_id=cmd.replan.request_id,
                                 jumps=(dataclasses.replace(answer.jumps[0], x_takeoff_m=-0.066),
                                        *answer.jumps[1:]))
    _, events = core.step(dataclasses.replace(LAUNCH, t_s=1.01, foot_x_m=-0.066, foot_z_m=0.0, plan=answer))
    assert "plan_adopted" in [e.event for e in events] and core.plan_id == 2
    cmd, _ = core.step(dataclasses.replace(LAUNCH, t_s=1.02, foot_x_m=-0.066, foot_z_m=0.0))
    assert cmd.state == State.EXERTION.value and cmd.replan is None
    # at the start (within 1 cm): no replan, the course plan flies as it is
    fresh = ControllerCore(robot, make_plan(2))
    assert fresh.step(dataclasses.replace(LAUNCH, t_s=1.0, foot_x_m=0.005, foot_z_m=0.0))[0].state == "EXERTION"
