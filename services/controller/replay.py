"""``hopper replay-controller RUN.mcap``: replay a log's states through the controller core.

Every JointState of the log (or, without any, every FootState) becomes one core tick, with the log's
Plan messages delivered at their log time.  Each state row n is compared with the logged JointCommand
answering it (``source_seq`` = n): its ``state`` label against the core's state after that tick, and its
torque, evaluated at row n (``kp (q_des - q) + kd (qd_des - qd) + tau_ff``), against the core's torque
*before* the torque limit.  The thesis logged unclipped torques (ROBOT_FACTS §5), so they compare with
the core's unclipped value, while the live controller still enforces ``servos.torque_limit_nm``
(``clipped_rows`` counts the rows it would have limited).  ``hopper import-csv`` writes exactly this
layout from the real runs (record.csv row n+1 = the command computed from state row n).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.controller.core import Command, ControllerCore, Inputs, inputs_from_estimate
from services.controller.settings import add_mode_args, apply_modes
from shared import messages as m
from shared import run_info, topics
from shared.config import RobotConfig, load_robot, resolve_robot_path
from shared.errors import ConfigError, HopperError
from shared.mcap_io import read_log
from shared.recorded_runs import chain_contacts
from shared.service_cli import apply_overrides, run_main
from shared.typed_config import override

MAX_LISTED_MISMATCHES = 100


@dataclass
class ReplayReport:
    """Result of a replay: ``rows`` = state rows with a logged command to compare against (torques in Nm)."""

    rows: int = 0
    phase_mismatches: int = 0
    max_torque_error_nm: float = 0.0
    worst_row: int = -1
    clipped_rows: int = 0
    jumps: int = 0
    mismatches: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"rows": self.rows, "phase_mismatches": self.phase_mismatches,
                "max_torque_error_nm": self.max_torque_error_nm,
                "worst_row": self.worst_row, "clipped_rows": self.clipped_rows, "jumps": self.jumps,
                "mismatches": self.mismatches}


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="RUN.mcap", help="log with JointState (or FootState), Plan, "
                        "JointCommand messages, e.g. from 'hopper import-csv'")
    parser.add_argument("--robot", default=None,
                        help="robot config name or TOML path (default: the one the log carries, else thesis_leg_v2)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override a robot config field, e.g. control.feedback=off (repeatable)")
    add_mode_args(parser)
    parser.add_argument("--namespace", default=None, help="robot namespace of the log's keys")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--tolerance-nm", type=float, default=1e-6, metavar="NM",
                        help="largest torque difference that still counts as a match (default %(default)g Nm)")


def thesis_plan(course: dict[str, Any], robot: RobotConfig, plan_id: int = 1) -> m.Plan:
    """A Plan from a plans.json course (``shared.recorded_runs.load_plans``), for replays and benchmarks.

    The contact points are chained from the course's t, v and launch angles with the planner model of
    ``robot`` (ROBOT_FACTS §10a) at full precision: plans.json rounds them to 1e-6 m, which would move
    the thesis feedback's forces by up to 6e-6 Nm.
    """
    xs = chain_contacts(course["t"], course["v"], course["launch_angle_deg"], robot.planner)
    zs = course["contact_z"]
    jumps = tuple(
        m.PlanJump(t_s=course["t"][i], v_mps=course["v"][i], theta_deg=course["launch_angle_deg"][i],
                   x_takeoff_m=xs[i], z_takeoff_m=zs[i], x_land_m=xs[i + 1], z_land_m=zs[i + 1], surface=-1,
                   surface_height_m=zs[i + 1], staging_theta_deg=course["staging_theta_deg"][i])
        for i in range(course["n_jumps"]))
    return m.Plan(stamp_ns=0, seq=0, plan_id=plan_id, course_name="thesis", status="recorded",
                  objective_s=sum(course["t"]), bound_s=0.0, gap=0.0, solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0,
                  first_jump=0, jumps=jumps, message="plans.json, contacts chained from t, v, launch angle")


def inputs_from(msg: m.JointState | m.FootState, plan: m.Plan | None) -> Inputs:
    """A core tick from a logged state message (replay: age 0, time = the message stamp)."""
    if isinstance(msg, m.FootState):
        return inputs_from_estimate(msg, msg.stamp_ns * 1e-9, plan=plan)
    return Inputs(msg.stamp_ns * 1e-9, msg.hip_pos_rad, msg.knee_pos_rad, msg.hip_vel_radps, msg.knee_vel_radps,
                  msg.hip_tau_nm, msg.knee_tau_nm, msg.yaw_pos_rad, plan=plan)


def _torque_at(cmd: m.JointCommand, st: m.JointState | m.FootState) -> tuple[float, float]:
    """The torque a command gives at a measured state (Nm)."""
    return cmd.hip.torque_nm(st.hip_pos_rad, st.hip_vel_radps), cmd.knee.torque_nm(st.knee_pos_rad, st.knee_vel_radps)


@dataclass
class _Log:
    states: list[tuple[int, Any]]
    plans: list[tuple[int, m.Plan]]
    commands: dict[int, m.JointCommand]


def load(path: Path, namespace: str | None) -> _Log:
    """States (JointState, else FootState), plans and recorded commands of a log."""
    if not path.is_file():
        raise ConfigError("RUN.mcap", "no such file", str(path), source="cli")
    js_key, fs_key = topics.JOINT_STATE.key(namespace), topics.FOOT_STATE.key(namespace)
    plan_key, cmd_key = topics.PLAN.key(namespace), topics.JOINT_COMMAND.key(namespace)
    joint: list[tuple[int, Any]] = []
    foot: list[tuple[int, Any]] = []
    log = _Log([], [], {})
    try:
        records = list(read_log(path, [js_key, fs_key, plan_key, cmd_key]))
    except struct.error as exc:  # mcap's reader on a file too short to be an MCAP
        raise HopperError(f"{path}: not an MCAP file ({exc})") from None
    for rec in records:
        msg = rec.msg
        if isinstance(msg, m.JointState) and rec.key == js_key:
            joint.append((rec.log_time_ns, msg))
        elif isinstance(msg, m.FootState) and rec.key == fs_key:
            foot.append((rec.log_time_ns, msg))
        elif isinstance(msg, m.Plan) and rec.key == plan_key:
            log.plans.append((rec.log_time_ns, msg))
        elif isinstance(msg, m.JointCommand) and rec.key == cmd_key:
            log.commands[msg.source_seq] = msg
    log.states = joint or foot
    if not log.states:
        raise HopperError(f"{path}: no JointState on {js_key} and no FootState on {fs_key}")
    if not log.plans:
        raise HopperError(f"{path}: no Plan on {plan_key}")
    return log


def replay(log: _Log, robot: RobotConfig) -> ReplayReport:
    """Run every state row through a fresh core and compare with the recorded commands."""
    core = ControllerCore(robot)
    report = ReplayReport()
    plans = sorted(log.plans, key=lambda p: p[0])
    next_plan = 0
    for log_ns, st in log.states:
        plan = None
        while next_plan < len(plans) and plans[next_plan][0] <= log_ns:
            plan = plans[next_plan][1]  # several plans before one tick: the newest wins
            next_plan += 1
        cmd, _ = core.step(inputs_from(st, plan))
        report.clipped_rows += cmd.clipped
        recorded = log.commands.get(st.seq)
        if recorded is not None:
            _compare(report, cmd, st, recorded)
    report.jumps = core.k
    return report


def _compare(report: ReplayReport, cmd: Command, st: Any, recorded: m.JointCommand) -> None:
    rh, rk = _torque_at(recorded, st)
    err = max(abs(cmd.tau_hip_nm - rh), abs(cmd.tau_knee_nm - rk))
    report.rows += 1
    if not err <= report.max_torque_error_nm:  # NaN counts as the worst error
        report.max_torque_error_nm = err
        report.worst_row = st.seq
    if cmd.state != recorded.state:
        report.phase_mismatches += 1
        if len(report.mismatches) < MAX_LISTED_MISMATCHES:
            report.mismatches.append({"row": st.seq, "t_s": st.stamp_ns * 1e-9, "core": cmd.state,
                                      "logged": recorded.state})


def robot_for(args: argparse.Namespace, log: _Log) -> RobotConfig:
    """``--robot`` (else the log's own robot config, else thesis_leg_v2) with ``--set``; the backflip mode from
    ``--backflip/--no-backflip``, else from the log's plans (their ``backflip`` flag)."""
    logged = run_info.robot_from_log(args.log) if args.robot is None else None
    robot = logged or load_robot(resolve_robot_path(args.robot or "thesis_leg_v2"))
    robot = apply_overrides(robot, args.overrides)
    if args.backflip is None and any(p.backflip for _, p in log.plans) != robot.control.backflip:
        robot = override(robot, "control.backflip", "true" if any(p.backflip for _, p in log.plans) else "false")
    return apply_modes(robot, args)


def run(args: argparse.Namespace) -> int:
    """Exit 0 when every compared row matches (state label, torque within ``--tolerance-nm``), 1 otherwise."""
    if not args.tolerance_nm >= 0:
        raise ConfigError("--tolerance-nm", "must be >= 0", args.tolerance_nm, source="cli")
    log = load(args.log, args.namespace)
    robot = robot_for(args, log)
    report = replay(log, robot)
    ok = report.rows > 0 and report.phase_mismatches == 0 and report.max_torque_error_nm <= args.tolerance_nm
    if args.json:
        print(json.dumps({**report.to_json(), "match": ok, "robot": robot.name,
                          "backflip": robot.control.backflip}))
        return 0 if ok else 1
    for mm in report.mismatches:
        print(f"phase mismatch row {mm['row']} t={mm['t_s']:.4f} s: core {mm['core']}, logged {mm['logged']}")
    print(f"rows compared: {report.rows}; jumps: {report.jumps}")
    print(f"phase mismatches: {report.phase_mismatches}")
    print(f"max torque error: {report.max_torque_error_nm:.3e} Nm (row {report.worst_row})")
    print(f"rows over the torque limit (clipped live): {report.clipped_rows}")
    print(f"robot {robot.name}, backflip {'on' if robot.control.backflip else 'off'}: "
          + ("MATCH" if ok else f"MISMATCH (torque tolerance {args.tolerance_nm:g} Nm)"))
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper replay-controller", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
