"""``hopper import-csv RUN_DIR [--plans plans.json [--course ID]] [--robot R] -o run.mcap``.

Converts a recorded thesis run (../shared/data/thesis_runs, formats in its README) into an MCAP log with
the project's own messages on the project's topics, as if the motor bridge had recorded them:

- one :class:`~shared.messages.JointState` per encoder-CSV row on ``JOINT_STATE``: ``seq`` = row index,
  ``stamp_ns`` = round(time * 1e9); joint positions/velocities and boom angles from the encoder CSV, the
  measured torques from the same row of record.csv; modes 10 (position mode, as in torque-only operation
  of moteus), faults 0;
- one :class:`~shared.messages.JointCommand` per record.csv row n+1 on ``JOINT_COMMAND``: the row's
  commanded torque as ``tau_ff_nm`` (kp = kd = 0, q/qd targets 0), computed from state row n, so
  ``source_seq = seq = n``, ``stamp_ns`` = row n+1's time, ``state`` = the phase label of row n and
  ``jump`` = the number of FLIGHT entries up to row n.  Row 0's torque is not a real command and is
  skipped;
- with ``--plans``: one :class:`~shared.messages.Plan` on ``PLAN`` (status ``recorded``; ``message`` names
  the run and says ``backflip`` when plans.json lists the run in ``backflip_runs``) and one
  :class:`~shared.messages.CourseSpec` on ``COURSE`` with the obstacles of plans.json (plans.json holds no
  margins or restricted areas: they are 0 / empty).  ``--course`` picks the plans.json course id;
  without it the course whose ``runs`` list names the run folder is used.

A run with only the encoder CSV (the nahaufnahmen runs) imports too: its states carry NaN torques, there are
no commands, and the CSV's phase column becomes :class:`~shared.messages.ControllerEvent` ``transition``
events on ``CONTROLLER_EVENTS`` (``jump`` = FLIGHT entries so far), which ``hopper plot`` reads.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from shared import topics
from shared.config import RobotConfig, load_robot, resolve_robot_path
from shared.errors import ConfigError
from shared.mcap_io import McapLogWriter
from shared.messages import (
    ControllerEvent,
    ControllerEventName,
    ControllerState,
    CourseSpec,
    JointCommand,
    JointState,
    JointTarget,
    ObstacleSpec,
    Plan,
    PlanJump,
)
from shared.recorded_runs import EncoderLog, MotorRecord, chain_contacts, course_for_run, load_plans, load_run

MODE_POSITION = 10  # moteus Mode.POSITION: the mode the servos run in (pure torque through kp = kd = 0)
FLIGHT = ControllerState.FLIGHT.value
TRANSITION = ControllerEventName.TRANSITION.value
PLAN_STATUS = "recorded"


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="run folder with the encoder CSV and record.csv")
    parser.add_argument("--plans", default=None, help="plans.json with the planner solution behind the run")
    parser.add_argument("--course", default=None, help="plans.json course id (default: the course naming the run)")
    parser.add_argument("--robot", default="thesis_leg_v2", help="robot config name or TOML path")
    parser.add_argument("--namespace", default=None, help="robot namespace of the topics")
    parser.add_argument("-o", "--output", required=True, help="output MCAP file")


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


def joint_states(enc: EncoderLog, rec: MotorRecord | None) -> list[JointState]:
    """One JointState per encoder row; torques from the same record.csv row (NaN: a run without record.csv)."""
    n = len(enc.time)
    if rec is None:
        nan = [math.nan] * n
        return _states(enc, nan, nan)
    if len(rec.t) < n:
        raise ConfigError("record.csv", f"has {len(rec.t)} rows, fewer than the encoder CSV's {n}")
    bad = [i for i in range(n) if rec.t[i] != enc.time[i]]
    if bad:
        raise ConfigError("record.csv", f"time differs from the encoder CSV at row {bad[0]}", float(rec.t[bad[0]]))
    return _states(enc, [float(v) for v in rec.hip_tau[:n]], [float(v) for v in rec.knee_tau[:n]])


def _states(enc: EncoderLog, hip_tau: list[float], knee_tau: list[float]) -> list[JointState]:
    n = len(enc.time)
    zeros = [0.0] * n
    pitch_vel = zeros if enc.pitch_vel is None else enc.pitch_vel.tolist()
    yaw_vel = zeros if enc.yaw_vel is None else enc.yaw_vel.tolist()
    return [JointState(stamp_ns=_ns(enc.time[i]), seq=i,
                       hip_pos_rad=float(enc.hip[i]), hip_vel_radps=float(enc.hip_vel[i]),
                       hip_tau_nm=hip_tau[i], knee_pos_rad=float(enc.knee[i]),
                       knee_vel_radps=float(enc.knee_vel[i]), knee_tau_nm=knee_tau[i],
                       pitch_pos_rad=float(enc.pitch_pos[i]), yaw_pos_rad=float(enc.yaw_pos[i]),
                       pitch_vel_radps=float(pitch_vel[i]), yaw_vel_radps=float(yaw_vel[i]),
                       hip_mode=MODE_POSITION, knee_mode=MODE_POSITION, hip_fault=0, knee_fault=0)
            for i in range(n)]


def phase_events(enc: EncoderLog) -> list[ControllerEvent]:
    """The encoder CSV's phase column as controller ``transition`` events (``jump`` = FLIGHT entries so far), stamped
    with the row where the new phase first shows."""
    out: list[ControllerEvent] = []
    jump = 0
    for i in range(1, len(enc.time)):
        before, now = enc.phase[i - 1], enc.phase[i]
        if not now or now == before:
            continue
        jump += now == FLIGHT
        out.append(ControllerEvent(stamp_ns=_ns(enc.time[i]), seq=len(out), event=TRANSITION, from_state=before,
                                   to_state=now, jump=jump, values={}))
    return out


def _torque_target(tau_nm: float) -> JointTarget:
    return JointTarget(q_des_rad=0.0, qd_des_radps=0.0, kp_nm_per_rad=0.0, kd_nms_per_rad=0.0, tau_ff_nm=tau_nm)


def joint_commands(rec: MotorRecord) -> list[JointCommand]:
    """The command of record row n+1, computed from state row n, for every n."""
    out = []
    jump = 0
    for n in range(len(rec.t) - 1):
        if rec.phase[n] == FLIGHT and (n == 0 or rec.phase[n - 1] != FLIGHT):
            jump += 1
        out.append(JointCommand(stamp_ns=_ns(rec.t[n + 1]), seq=n, hip=_torque_target(float(rec.hip_tau_des[n + 1])),
                                knee=_torque_target(float(rec.knee_tau_des[n + 1])), state=rec.phase[n],
                                jump=jump, source_seq=n))
    return out


def _course_entry(plans: dict[str, Any], course_id: str | None, run: str) -> tuple[str, dict[str, Any]]:
    cid = course_id if course_id is not None else course_for_run(plans, run)
    if cid is None:
        raise ConfigError("--course", f"plans.json names no course for run {run!r}; pass --course ID")
    course = plans["courses"].get(str(cid))
    if not isinstance(course, dict):
        raise ConfigError("--course", f"no such course in plans.json (have {', '.join(plans['courses'])})", cid)
    return str(cid), course


def _floats(course: dict[str, Any], key: str, n: int) -> list[float]:
    vals = course.get(key)
    if not isinstance(vals, list) or len(vals) < n:
        raise ConfigError(f"plans.json {key}", f"needs at least {n} numbers", vals)
    try:
        out = [float(v) for v in vals]
    except (TypeError, ValueError):
        raise ConfigError(f"plans.json {key}", "must hold numbers", vals) from None
    if not all(math.isfinite(v) for v in out):
        raise ConfigError(f"plans.json {key}", "must be finite", vals)
    return out


def _surface(x: float, obstacles: list[ObstacleSpec]) -> int:
    """Index of the obstacle whose top holds ``x`` (m), -1 for the floor."""
    for i, o in enumerate(obstacles):
        if o.x_m - o.width_m / 2.0 <= x <= o.x_m + o.width_m / 2.0:
            return i
    return -1


def _obstacles(course: dict[str, Any]) -> list[ObstacleSpec]:
    try:
        return [ObstacleSpec(float(o["x"]), float(o["h"]), float(o["w"])) for o in course.get("obstacles", [])]
    except (KeyError, TypeError, ValueError):
        raise ConfigError("plans.json obstacles", "each needs numbers x, h, w", course.get("obstacles")) from None


def plan_and_course(plans: dict[str, Any], course_id: str | None, run: str,
                    robot: RobotConfig) -> tuple[Plan, CourseSpec]:
    """The run's Plan and CourseSpec from plans.json (stamp 0, seq 0)."""
    cid, c = _course_entry(plans, course_id, run)
    n = len(_floats(c, "t", 1))
    t, v, ang = _floats(c, "t", n), _floats(c, "v", n), _floats(c, "launch_angle_deg", n)
    zs, staging = _floats(c, "contact_z", n + 1), _floats(c, "staging_theta_deg", n)
    xs = chain_contacts(t, v, ang, robot.planner, _floats(c, "contact_x", 1)[0])
    obstacles = _obstacles(c)
    jumps = tuple(PlanJump(t_s=t[k], v_mps=v[k], theta_deg=ang[k], x_takeoff_m=xs[k], z_takeoff_m=zs[k],
                           x_land_m=xs[k + 1], z_land_m=zs[k + 1], surface=_surface(xs[k + 1], obstacles),
                           surface_height_m=zs[k + 1], staging_theta_deg=staging[k]) for k in range(n))
    backflip = run in c.get("backflip_runs", [])
    name = f"course{cid}"
    message = f"thesis run {run}, plans.json course {cid}, robot {robot.name}" + (", backflip" if backflip else "")
    plan = Plan(stamp_ns=0, seq=0, plan_id=0, course_name=name, status=PLAN_STATUS, objective_s=sum(t[:n]),
                bound_s=sum(t[:n]), gap=0.0, solve_time_s=0.0, start_x_m=xs[0], start_z_m=zs[0], first_jump=0,
                jumps=jumps, message=message, backflip=backflip)
    goal = float(c.get("x_goal", xs[n]))
    spec = CourseSpec(stamp_ns=0, seq=0, name=name, start_x_m=xs[0], goal_x_m=goal, n_jumps=n, edge_margin_m=0.0,
                      clearance_margin_m=0.0, obstacles=tuple(obstacles), restricted=())
    return plan, spec


def import_run(run_dir: str | Path, output: str | Path, *, plans_path: str | Path | None = None,
               course_id: str | None = None, robot: RobotConfig | None = None,
               namespace: str | None = None) -> dict[str, int]:
    """Write the MCAP; returns the number of messages per topic name."""
    run = load_run(run_dir)
    if run.encoder is None:
        raise ConfigError("RUN_DIR", "needs the encoder CSV (record.csv alone has no boom angles)", str(run_dir))
    states = joint_states(run.encoder, run.record)
    # without record.csv (the nahaufnahmen runs): no commands and no torques, the phases as controller events
    commands = joint_commands(run.record) if run.record is not None else []
    events = [] if run.record is not None else phase_events(run.encoder)
    robot = robot or load_robot()
    extra = plan_and_course(load_plans(plans_path), course_id, run.name, robot) if plans_path else None
    with McapLogWriter(output) as log:
        if extra is not None:
            log.write_msg(topics.COURSE.key(namespace), extra[1])
            log.write_msg(topics.PLAN.key(namespace), extra[0])
        state_key, cmd_key = topics.JOINT_STATE.key(namespace), topics.JOINT_COMMAND.key(namespace)
        ci = 0
        for js in states:  # interleave in time order: a command follows the state row it was computed from
            while ci < len(commands) and commands[ci].stamp_ns <= js.stamp_ns:
                log.write_msg(cmd_key, commands[ci])
                ci += 1
            log.write_msg(state_key, js)
        for cmd in commands[ci:]:
            log.write_msg(cmd_key, cmd)
        for ev in events:
            log.write_msg(topics.CONTROLLER_EVENTS.key(namespace), ev)
    counts = {topics.JOINT_STATE.name: len(states), topics.JOINT_COMMAND.name: len(commands)}
    if events:
        counts[topics.CONTROLLER_EVENTS.name] = len(events)
    if extra is not None:
        counts[topics.PLAN.name] = counts[topics.COURSE.name] = 1
    return counts


def run(args: argparse.Namespace) -> int:
    robot = load_robot(resolve_robot_path(args.robot))
    if args.course is not None and args.plans is None:
        raise ConfigError("--course", "needs --plans")
    counts = import_run(args.run_dir, args.output, plans_path=args.plans, course_id=args.course,
                        robot=robot, namespace=args.namespace)
    print(f"wrote {args.output}: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    return 0
