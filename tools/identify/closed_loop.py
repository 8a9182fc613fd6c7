"""In-process closed loop (dev tool, no zenoh): sim core + bridge core + estimator core + controller core
+ planner core, ticked exactly like ``hopper run`` in lockstep.  Prints the landing errors per jump.

    .venv/bin/python -m tools.identify.closed_loop --course course0 [--robot sim_rt] [--set control.feedback=replan]

Lockstep order per tick (as the multi-process stack): the bridge builds the servo commands from the
last command and the last measured state, the sim applies them and answers with the state at t_k, the
sim advances one period, the estimator and the controller answer the state, the bridge takes the command.
A replan is solved synchronously and handed to the controller on the next tick (the multi-process
planner answers within the controller's ``control.replan_timeout_s`` of sim time only if it is fast
enough; this tool ignores that).  The numbers that count come from ``hopper run``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from services.controller.core import Command, ControllerCore, inputs_from_estimate
from services.estimator.core import EstimatorCore
from services.motor_bridge.core import SERVO_NAMES, BridgeCore, ServoCommand, ServoReply, make_encoder_source
from services.planner.core import PlanOptions
from services.planner.core import plan as solve_plan
from services.planner.core import replan as solve_replan
from services.planner.jobs import to_message
from services.planner.jump import JumpModel, flight
from services.sim.core import SimCore
from services.sim.replay import command_writes
from services.sim.servos import register_values
from shared import messages as m
from shared.config import (
    SIM_ROBOT_NAME,
    Course,
    LaunchTableConfig,
    RobotConfig,
    load_course,
    load_robot,
    resolve_course_path,
    resolve_robot_path,
)
from shared.errors import HopperError
from shared.kinematics import RigKinematics
from shared.messages import ControllerEventName as Ev
from shared.messages import ControllerState as State
from shared.service_cli import apply_overrides
from shared.typed_config import override


@dataclass
class Landing:
    """One touchdown: jump number (1-based), planned and measured x/z (m), flight time (s)."""

    jump: int
    x_planned: float
    z_planned: float
    x: float
    z: float
    flight_s: float

    @property
    def error_m(self) -> float:
        return self.x - self.x_planned


@dataclass
class LoopResult:
    landings: list[Landing] = field(default_factory=list)
    final_state: str = ""
    final_jump: int = 0
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    replans: int = 0
    torque_clips: int = 0
    replan_failures: list[str] = field(default_factory=list)
    latch: str = ""  # why the bridge latched its safe state (its divergence guard), "" if it never did
    transitions: list[tuple[float, str, int, dict[str, float]]] = field(default_factory=list)

    @property
    def rms_m(self) -> float:
        e = [x.error_m for x in self.landings]
        return math.sqrt(sum(v * v for v in e) / len(e)) if e else math.nan

    @property
    def max_m(self) -> float:
        return max((abs(x.error_m) for x in self.landings), default=math.nan)


def _to_sim(sim: SimCore, robot: RobotConfig, commands: dict[str, ServoCommand]) -> dict[str, ServoReply]:
    """Apply the bridge's servo commands to the sim; the replies at the current sim time."""
    replies = {}
    for name in SERVO_NAMES:
        servo = getattr(robot.servos, name)
        cmd = commands[name]
        if not cmd.stop:
            sim.write_registers(servo.id, command_writes(cmd.torque_nm, cmd.max_torque_nm,
                                                         robot.servos.watchdog_timeout_s, position_rev=cmd.position_rev,
                                                         velocity_rps=cmd.velocity_rps, kp_scale=cmd.kp_scale,
                                                         kd_scale=cmd.kd_scale))
        values = register_values(sim.servos[servo.id], sim.readout(servo.id))
        replies[name] = ServoReply.from_values(values)
    return replies


def run_loop(robot: RobotConfig, course: Course, max_sim_s: float = 60.0, plan: m.Plan | None = None,
             on_tick: Callable[[m.FootState, Command], None] | None = None) -> LoopResult:
    """Run the course closed loop until the goal (final STAGING), a stall, or ``max_sim_s`` of sim time.

    :param plan: the plan to run (default: the planner core's plan of the course).
    :param on_tick: called with every estimate and the command answering it.
    """
    t0 = time.perf_counter()
    sim = SimCore(robot, course)
    bridge = BridgeCore(robot.servos, make_encoder_source("aux", robot.servos), sim.period_ns, robot.safety,
                        RigKinematics.from_config(robot.geometry))  # the guard as in the bridge service
    bridge.on_controller_alive(True)
    bridge.on_arm(m.ArmRequest(stamp_ns=0, seq=0, operator="bench", controller_session="",
                                reason="in-process loop"))  # the bridge moves only when armed (issue 16)
    est = EstimatorCore(robot)
    first = plan or to_message(solve_plan(course, robot, options=PlanOptions(n_jumps=course.n_jumps)), 1, 0, 0)
    est.set_plan(first)
    ctrl = ControllerCore(robot, first)
    plan = first
    res = LoopResult()
    pending: m.Plan | None = None
    planned: dict[int, tuple[float, float]] = {}
    launch: dict[int, float] = {}
    fs: m.FootState | None = None
    n_total = first.first_jump + len(first.jumps)
    for _ in range(round(max_sim_s * robot.sim.rate_hz)):
        commands, _ev = bridge.step(sim.time_ns)
        js, _ev2 = bridge.on_replies(_to_sim(sim, robot, commands), sim.time_ns)
        sim.step()
        if bridge.counters.latches and not res.latch:  # as hopper run, the run fails there
            res.latch = f"{sim.time_s:.3f} s: {bridge.latch_reason}"
            break
        if js is None:
            continue
        fs = est.step(js)
        inp = inputs_from_estimate(fs, fs.stamp_ns * 1e-9, plan=pending)
        pending = None
        cmd, events = ctrl.step(inp)
        if on_tick is not None:
            on_tick(fs, cmd)
        for ev in events:
            if ev.event == Ev.PLAN_ADOPTED and ev.values.get("first_jump", 0) > 0:
                res.replans += 1
            if ev.event != Ev.TRANSITION:
                continue
            res.transitions.append((inp.t_s, ev.to_state, ev.jump, ev.values))
            if ev.to_state == State.EXERTION:
                pj = plan.jumps[ev.jump - plan.first_jump]
                planned[ev.jump] = (pj.x_land_m, pj.z_land_m)
            elif ev.to_state == State.FLIGHT:
                launch[ev.jump - 1] = inp.t_s
            elif ev.to_state == State.TOUCHDOWN:
                xp, zp = planned[ev.jump - 1]
                res.landings.append(Landing(ev.jump, xp, zp, fs.foot_x_m, fs.foot_z_m, inp.t_s - launch[ev.jump - 1]))
        if cmd.replan is not None:
            try:
                rp = solve_replan(course, robot, (cmd.replan.x_m, cmd.replan.z_m), cmd.replan.next_jump)
            except (HopperError, ValueError) as exc:  # the planner service answers nothing then: the old plan stays
                res.replan_failures.append(f"jump {cmd.replan.next_jump + 1}: {type(exc).__name__}: {exc}")
                rp = None
            if rp is not None and rp.status != "infeasible":
                pending = to_message(rp, plan.plan_id + 1, cmd.replan.next_jump, fs.stamp_ns,
                                     cmd.replan.request_id)
                est.set_plan(pending)
                plan = pending
                n_total = plan.first_jump + len(plan.jumps)
        bridge.on_command(m.JointCommand(stamp_ns=fs.stamp_ns, seq=fs.seq, hip=cmd.hip, knee=cmd.knee,
                                         state=cmd.state, jump=cmd.jump, source_seq=fs.seq))
        if ctrl.k >= n_total and ctrl.state is State.STAGING:
            break
    res.final_state, res.final_jump = ctrl.state.value, ctrl.k
    res.torque_clips = ctrl.clip_count
    res.sim_time_s = sim.time_s
    res.wall_s = time.perf_counter() - t0
    return res


def _single_jump_plan(theta_deg: float) -> m.Plan:
    """A one-jump plan on flat ground at launch angle ``theta_deg`` (its landing is never used)."""
    pj = m.PlanJump(t_s=0.5, v_mps=1.0, theta_deg=theta_deg, x_takeoff_m=0.0, z_takeoff_m=0.0, x_land_m=1.0,
                    z_land_m=0.0, surface=0, surface_height_m=0.0, staging_theta_deg=180.0 - theta_deg)
    return m.Plan(stamp_ns=0, seq=1, plan_id=1, course_name="flat", status="optimal", objective_s=0.5, bound_s=0.5,
                  gap=0.0, solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0, first_jump=0, jumps=(pj,), message="")


def _forced_launch(robot: RobotConfig, course: Course, theta_deg: float,
                   force_n: float) -> tuple[RobotConfig, Course]:
    """The rig started crouched at the staging angle of a ``theta_deg`` launch, whose every launch uses exactly
    ``force_n`` (a one-row table that maps any speed to it), and the course without obstacles."""
    rig = override(robot, "sim.start_theta_deg", str(180.0 - theta_deg))
    table = LaunchTableConfig(theta_deg=(theta_deg,), force_n=(force_n, force_n + 1e-9), v_mps=((0.0, 100.0),))
    rig = replace(rig, control=replace(rig.control, launch_model="table", launch_table=table))
    return rig, replace(course, obstacles=[], restricted=[])


def launch_speed(robot: RobotConfig, course: Course, theta_deg: float, force_n: float) -> tuple[float, float]:
    """One flat-ground launch at ``theta_deg`` with exertion force ``force_n``: (effective launch speed in m/s,
    touchdown foot x in m).

    The effective speed is the one for which the planner's ballistic model (planner.* of ``robot``) lands
    where the estimator saw the touchdown: it folds the launch-angle error into the speed.
    """
    res = run_loop(*_forced_launch(robot, course, theta_deg, force_n), 3.0, plan=_single_jump_plan(theta_deg))
    if not res.landings:
        return math.nan, math.nan
    x = res.landings[0].x
    _, v = flight(JumpModel.from_config(robot.planner), 0.0, 0.0, x, 0.0, theta=math.radians(theta_deg))
    return float(v), x


def identify_launch(robot: RobotConfig, course: Course, thetas: list[float], forces: list[float]) -> None:
    """Print the launch table (TOML) of single launches over ``thetas`` x ``forces``."""
    rows = []
    for th in thetas:
        row = [launch_speed(robot, course, th, f) for f in forces]
        print(f"# theta {th:g} deg: " + ", ".join(f"F {f:g} N -> v {v:.4f} (x {x:.3f})" for f, (v, x) in
                                                  zip(forces, row, strict=True)))
        rows.append([round(v, 4) for v, _ in row])
    print(f"[control.launch_table]\ntheta_deg = {thetas}\nforce_n = {forces}\nv_mps = {rows}")


def launch_height_corrections(robot: RobotConfig, course: Course, theta_deg: float, force_n: float,
                              heights: list[float]) -> list[float]:
    """One flat launch (flight placement off): per landing height h (m above the take-off) the change of the
    effective launch speed (m/s) from h = 0, i.e. v(h) - v(0), where v(h) is the planner-model speed whose foot meets
    height h where the measured flight's foot does.  The hip flies ballistically: a parabola at planner.g_mps2 is
    fitted to the estimated hip in FLIGHT, and the foot keeps its offset from the hip at touchdown, so heights
    below the floor are extrapolated.  NaN for a height the foot never reaches."""
    import numpy as np

    rig, flat = _forced_launch(robot, course, theta_deg, force_n)
    rig = replace(rig, control=replace(rig.control, placement=replace(rig.control.placement, enabled=False)))
    ticks: list[tuple[float, str, float, float, float, float]] = []
    run_loop(rig, flat, 3.0, plan=_single_jump_plan(theta_deg),
             on_tick=lambda fs, c: ticks.append((fs.stamp_ns * 1e-9, c.state, fs.foot_x_m, fs.foot_z_m,
                                                 fs.hip_x_m, fs.hip_z_m)))
    states = [t[1] for t in ticks]
    if State.FLIGHT not in states or State.TOUCHDOWN not in states:
        return [math.nan] * len(heights)
    i0, i1 = states.index(State.FLIGHT), states.index(State.TOUCHDOWN)
    fl = ticks[i0 + FIT_SKIP_TICKS:i1]
    if len(fl) < 10:
        return [math.nan] * len(heights)
    g = robot.planner.g_mps2
    t = np.array([f[0] for f in fl]) - fl[0][0]
    vz, z0 = np.polyfit(t, np.array([f[5] for f in fl]) + 0.5 * g * t**2, 1)
    vx, x0 = np.polyfit(t, np.array([f[4] for f in fl]), 1)
    td = ticks[i1]
    off_x, off_z = td[2] - td[4], td[3] - td[5]
    jm = JumpModel.from_config(robot.planner)

    def model_speed(h: float) -> float:
        disc = vz * vz + 2.0 * g * (z0 + off_z - h)
        if disc < 0.0:
            return math.nan
        x = x0 + off_x + vx * (vz + math.sqrt(disc)) / g
        return float(flight(jm, 0.0, 0.0, x, h, theta=math.radians(theta_deg))[1])

    base = model_speed(0.0)
    return [model_speed(h) - base for h in heights]


def identify_heights(robot: RobotConfig, course: Course, thetas: list[float], forces: list[float],
                     heights: list[float]) -> None:
    """Print ``launch_table.dz_m`` and ``launch_table.v_dz_mps`` (TOML): the robot's base table (it must have
    ``thetas`` and ``forces``) plus each launch's correction for each height.  A height a launch never reaches
    takes the correction of the nearest force that reaches it (those forces are too weak for that landing); a height
    no launch at an angle reaches keeps the next lower height's corrections (``heights`` ascending)."""
    c = robot.control.launch_table
    if list(c.theta_deg) != thetas or list(c.force_n) != forces:
        raise HopperError("--thetas/--forces must be the robot's control.launch_table.theta_deg/force_n")
    dv = [[launch_height_corrections(robot, course, th, f, heights) for f in forces] for th in thetas]
    tables = []
    held = [[0.0] * len(forces) for _ in thetas]  # the corrections of the next lower height (0 at dz = 0)
    for k, h in enumerate(heights):
        rows = []
        for i, th in enumerate(thetas):
            col = [dv[i][j][k] for j in range(len(forces))]
            ok = [j for j, d in enumerate(col) if math.isfinite(d)]
            if ok:
                filled = [col[j] if math.isfinite(col[j]) else col[min(ok, key=lambda o, j=j: abs(o - j))]
                          for j in range(len(forces))]
            else:  # no launch at this angle reaches h: hold the lower height's corrections
                filled = held[i] if h > 0.0 else [0.0] * len(forces)
            if h > 0.0:
                held[i] = filled
            rows.append([round(v + d, 4) for v, d in zip(c.v_mps[i], filled, strict=True)])
            print(f"# dz {h:+.2f} m, theta {th:g} deg: dv " + ", ".join(f"{d:+.4f}" for d in col), flush=True)
        tables.append(rows)
    print(f"dz_m = {heights}\nv_dz_mps = {tables}")


FIT_SKIP_TICKS = 5  # the first FLIGHT ticks still carry the push's velocity estimate


def build_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--course", default="seed_parkour")
    p.add_argument("--robot", default=SIM_ROBOT_NAME)
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="FIELD=VALUE")
    p.add_argument("--max-sim-s", type=float, default=60.0)
    p.add_argument("--transitions", action="store_true", help="print every transition")
    p.add_argument("--identify-launch", action="store_true",
                   help="identify control.launch_table from single flat launches instead of running the course")
    p.add_argument("--identify-heights", type=float, nargs="+", default=None, metavar="DZ",
                   help="identify control.launch_table.dz_m/v_dz_mps for these landing heights (m, not 0) from "
                        "single flat launches over --thetas x --forces (the robot's launch table grid)")
    p.add_argument("--thetas", type=float, nargs="+", default=[65.0, 75.0, 85.0], help="launch angles (deg)")
    p.add_argument("--forces", type=float, nargs="+", default=[10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0],
                   help="exertion forces (N)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    build_parser(p)
    args = p.parse_args(argv)
    robot = apply_overrides(load_robot(resolve_robot_path(args.robot)), args.overrides)
    course = load_course(resolve_course_path(args.course))
    if args.identify_launch:
        identify_launch(robot, course, args.thetas, args.forces)
        return 0
    if args.identify_heights:
        identify_heights(robot, course, args.thetas, args.forces, args.identify_heights)
        return 0
    res = run_loop(robot, course, args.max_sim_s)
    if args.transitions:
        for t_s, to, k, vals in res.transitions:
            print(f"  {t_s:8.3f} s -> {to:10s} k={k} " + " ".join(f"{a}={b:.4g}" for a, b in vals.items()))
    for ln in res.landings:
        print(f"jump {ln.jump:2d}: planned x {ln.x_planned:.3f} z {ln.z_planned:.2f}; landed x {ln.x:.3f} "
              f"z {ln.z:+.3f}; error {100 * ln.error_m:+5.1f} cm; flight {ln.flight_s:.3f} s")
    print(f"{course.name}: {len(res.landings)} landings, RMS {100 * res.rms_m:.2f} cm, max {100 * res.max_m:.2f} cm; "
          f"final {res.final_state} k={res.final_jump}; replans {res.replans}; clipped ticks {res.torque_clips}; "
          f"sim {res.sim_time_s:.1f} s, "
          f"wall {res.wall_s:.1f} s")
    for why in res.replan_failures:
        print(f"replan failed: {why[:200]}")
    if res.latch:
        print(f"the bridge latched its safe state at {res.latch}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
