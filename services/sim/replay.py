"""Open-loop replay of a recorded run's torque commands through the simulator core (offline, no bus).

The recorded joint torques (``record.csv`` ``*_tau_des``) go to the simulated servos as moteus pure-torque
commands (position mode, kp = kd scale 0, feedforward torque, maximum torque = the driver's clip),
zero-order held over their control period: row n is applied from t_n to t_n+1 (ROBOT_FACTS §5;
row 0 is not a real command and is skipped).  The rig starts in the pose of the chosen encoder-log row.

Replaying a feedback controller open loop is only meaningful while the motion is dominated by the
commands: a STAGING crouch is balanced only by the controller's feedback, and its small torque
mismatches integrate.  So by default each jump is replayed from the row where its EXERTION begins (the
launch and the flight are what the replay checks); ``--from-start`` replays from the run's first row.
A flight ends at the first contact of any part of the leg (a leg folded by the open-loop flight torques
may land on its knee).

``python -m services.sim.replay --run full_run --jump 1`` prints the simulated and the logged flight.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from moteus.protocol import Mode, Register

from services.sim.core import SimCore
from services.sim.model import pose_from_encoders
from shared.config import Course, RobotConfig, load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.errors import ConfigError
from shared.recorded_runs import EncoderLog, MotorRecord, ThesisRun, load_run, thesis_runs_dir
from shared.service_cli import apply_overrides, run_main

MIN_FLIGHT_S = 0.1  # contact gaps shorter than this are bounces, not flights


@dataclass(frozen=True)
class Trace:
    """Ground truth sampled once per tick (s, m, bool, rad); ``contact`` is any leg contact (a folded leg may
    land on its knee or hip)."""

    t_s: np.ndarray
    hip_z_m: np.ndarray
    foot_x_m: np.ndarray
    foot_z_m: np.ndarray
    contact: np.ndarray
    hip_rad: np.ndarray
    knee_rad: np.ndarray


def command_writes(servo_torque_nm: float, max_torque_nm: float, timeout_s: float, *, position_rev: float = math.nan,
                  velocity_rps: float = 0.0, kp_scale: float = 0.0, kd_scale: float = 0.0) -> dict[int, float]:
    """Registers of a moteus position-mode command (servo side), as ``parse_registers`` would return them: pure
    torque by default, the servo's own PD with targets and ``kp_scale`` / ``kd_scale`` (``servos.pd_in = "servo"``)."""
    return {int(Register.MODE): int(Mode.POSITION), int(Register.COMMAND_POSITION): position_rev,
            int(Register.COMMAND_VELOCITY): velocity_rps, int(Register.COMMAND_FEEDFORWARD_TORQUE): servo_torque_nm,
            int(Register.COMMAND_KP_SCALE): kp_scale, int(Register.COMMAND_KD_SCALE): kd_scale,
            int(Register.COMMAND_POSITION_MAX_TORQUE): max_torque_nm, int(Register.COMMAND_TIMEOUT): timeout_s}


def phase_starts(log: EncoderLog, phase: str) -> list[int]:
    """Rows where ``phase`` begins."""
    return [i for i, p in enumerate(log.phase) if p == phase and (i == 0 or log.phase[i - 1] != phase)]


def logged_flights(log: EncoderLog) -> list[tuple[float, float]]:
    """(start, end) of every FLIGHT phase in the log (s): first FLIGHT row to the first row after it."""
    out = []
    for i in phase_starts(log, "FLIGHT"):
        j = i
        while j < len(log.phase) and log.phase[j] == "FLIGHT":
            j += 1
        if j < len(log.phase):
            out.append((float(log.time[i]), float(log.time[j])))
    return out


def flights(trace: Trace, min_s: float = MIN_FLIGHT_S) -> list[tuple[float, float]]:
    """(lift-off, touchdown) of every contact gap longer than ``min_s`` in a trace (s)."""
    c = trace.contact
    out = []
    for i in np.flatnonzero(c[:-1] & ~c[1:]) + 1:
        later = np.flatnonzero(c[i:])
        if len(later) == 0:
            break
        j = i + int(later[0])
        if trace.t_s[j] - trace.t_s[i] >= min_s:
            out.append((float(trace.t_s[i]), float(trace.t_s[j])))
    return out


def _commands(core: SimCore, record: MotorRecord, row: int) -> None:
    robot = core.robot
    limit = robot.servos.torque_limit_nm
    for servo, tau in ((robot.servos.hip, record.hip_tau_des[row]), (robot.servos.knee, record.knee_tau_des[row])):
        units = core.joints[servo.id].units
        core.write_registers(servo.id, command_writes(units.sign * float(tau) / units.gear_ratio,
                                                     limit / units.gear_ratio, robot.servos.watchdog_timeout_s))


def replay_torques(robot: RobotConfig, course: Course | None, run: ThesisRun, start_row: int,
                   duration_s: float) -> Trace:
    """Replay ``run``'s torque commands open loop from encoder-log row ``start_row`` for ``duration_s``.

    :raises ConfigError: the run lacks its encoder log or record, or the row is out of range.
    """
    log, record = run.encoder, run.record
    if log is None or record is None:
        raise ConfigError("--run", "needs both the encoder CSV and record.csv", run.name)
    if not 0 <= start_row < len(log.time):
        raise ConfigError("--row", f"must be within 0..{len(log.time) - 1}", start_row)
    pose = pose_from_encoders(robot, float(log.pitch_pos[start_row]), float(log.yaw_pos[start_row]),
                              float(log.hip[start_row]), float(log.knee[start_row]))
    core = SimCore(robot, course, pose)
    t0 = float(log.time[start_row])
    row = max(start_row, 1) - 1
    samples = []
    for _ in range(round(duration_s / (core.period_ns * 1e-9))):
        now = t0 + core.time_s
        while row + 1 < len(record.t) and record.t[row + 1] <= now + 1e-9:
            row += 1
            _commands(core, record, row)
        core.step()
        tr = core.truth()
        samples.append((t0 + tr.sim_time_ns * 1e-9, tr.hip_z_m, tr.foot_x_m, tr.foot_z_m, core.rig_contact(),
                        float(core.data.qpos[2]), float(core.data.qpos[3])))
    t, hip_z, foot_x, foot_z, contact, hip, knee = (np.array(c) for c in zip(*samples))
    return Trace(t, hip_z, foot_x, foot_z, contact.astype(bool), hip, knee)


@dataclass(frozen=True)
class JumpReplay:
    """One jump replayed: the logged FLIGHT phase and the simulated contact gap (s)."""

    jump: int
    logged_s: float
    simulated_s: float
    liftoff_s: float

    @property
    def error(self) -> float:
        """Relative error of the simulated flight duration."""
        return self.simulated_s / self.logged_s - 1.0


def replay_jump(robot: RobotConfig, course: Course | None, run: ThesisRun, jump: int, *, from_start: bool = False,
                window_s: float = 1.5) -> JumpReplay:
    """Replay jump ``jump`` (1-based) from the row where its EXERTION begins -- or, with ``from_start``, the
    whole run from its first row -- and compare the jump's flight with the logged FLIGHT phase."""
    assert run.encoder is not None
    starts = phase_starts(run.encoder, "EXERTION")
    logged = logged_flights(run.encoder)
    if not 1 <= jump <= min(len(starts), len(logged)):
        raise ConfigError("--jump", f"must be within 1..{min(len(starts), len(logged))}", jump)
    row = 0 if from_start else starts[jump - 1]
    t_start, t_end = logged[jump - 1]
    trace = replay_torques(robot, course, run, row, t_start - float(run.encoder.time[row]) + window_s)
    sim = flights(trace)[jump - 1 if from_start else 0:]
    lift, land = sim[0] if sim else (math.nan, math.nan)
    return JumpReplay(jump, t_end - t_start, land - lift, lift)


# ------------------------------------------------------------------------------------------- CLI
def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="thesis_leg_v2", help="robot config name or TOML path")
    parser.add_argument("--course", default="seed_parkour", help="course the run was recorded on")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides")
    parser.add_argument("--run", default="full_run", help="run folder name under thesis_runs (or a path)")
    parser.add_argument("--jump", type=int, default=0, help="jump to replay (1-based; 0 = every jump)")
    parser.add_argument("--from-start", action="store_true",
                        help="replay from the run's first row instead of each jump's EXERTION start")


def run(args: argparse.Namespace) -> int:
    robot = apply_overrides(load_robot(resolve_robot_path(args.robot)), args.overrides)
    course = load_course(resolve_course_path(args.course))
    run_dir = Path(args.run)
    if not run_dir.is_dir():
        base = thesis_runs_dir()
        if base is None:
            raise ConfigError("--run", "the thesis runs folder (../shared beside the repo) is absent", args.run)
        run_dir = base / args.run
    thesis_run = load_run(run_dir)
    assert thesis_run.encoder is not None
    n = len(logged_flights(thesis_run.encoder))
    for jump in [args.jump] if args.jump else range(1, n + 1):
        r = replay_jump(robot, course, thesis_run, jump, from_start=args.from_start)
        print(f"jump {r.jump:2d}: logged flight {r.logged_s:.3f} s, simulated {r.simulated_s:.3f} s "
              f"({100 * r.error:+.1f} %)")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("python -m services.sim.replay", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
