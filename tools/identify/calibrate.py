"""Identify the boom model of the simulator from the recorded thesis runs.

In the real runs the hip decelerates at only ~4.5 m/s^2 in flight (ROBOT_FACTS §4): the boom is
counterbalanced.  Two numbers of ``[sim]`` describe that, and both are identified here:

* ``boom_inertia_kgm2`` -- the boom's inertia about the pitch axis, and
* ``counterbalance_nm`` -- the lifting moment on the boom at level (it scales with cos(pitch) like a
  counterweight but adds no inertia; only ``boom_mass * g * boom_com - counterbalance``, the boom's net
  moment, matters, so ``boom_com_m`` is an assumption, not an identified value).

Flights alone fix only their ratio: a parabola fitted to the hip height of every FLIGHT phase gives the
measured deceleration, and for any counterbalance the inertia is the root (brentq) at which a simulated
free flight of the MuJoCo rig decelerates the same.  The launches fix the rest: the counterbalance is
chosen (bounded scalar minimisation) so that replaying the recorded torque commands of the jumps open
loop (:mod:`services.sim.replay`, from each EXERTION start to the logged touchdown) reproduces the logged
hip height best (RMS).  The statics of quiet STAGING samples give a third, independent estimate of the
counterbalance, reported for comparison (joint friction makes it only good to ~10 %).

Two more values come from the motor logs (``record.csv``) alone, without the simulator:

* ``servo_stall_torque_nm`` / ``servo_no_load_speed_rps`` -- the servos' torque-speed line (servo side).
  A driving sample whose measured torque stays below the torque commanded one row earlier (ROBOT_FACTS §5:
  the measured torque trails the command by a row) is *saturated*: it lies on the motor's envelope.  The line
  is the least-squares fit to the saturated samples faster than ``ENVELOPE_MIN_RPS``, constrained to lie on or
  above every torque a servo actually delivered at its speed (an envelope cannot be below a measured torque).
* the *lift-off radius* -- the leg length at the last sample before the foot rises (foot height from the
  encoders and the leg kinematics).  The thesis' 130 Hz loop with its one-row command delay keeps pushing
  after its 0.20 m trigger, so the real stroke ends later; it is reported (median over the launches) as the
  reference for ``triggers.takeoff_r_m`` of a faster loop.  Not written: the trigger is a controller value.

Run ``python -m tools.identify.calibrate`` for the report (about 10 s), ``--write`` to put the values into
the robot TOML.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cvxpy as cp
import mujoco
import numpy as np
from moteus.protocol import Mode, Register
from scipy.optimize import brentq, minimize_scalar

from services.sim.core import HIP, KNEE, PITCH, SimCore
from services.sim.model import Pose, pitch_for_foot_height, pose_from_encoders, yaw_for_foot_x
from services.sim.replay import logged_flights, phase_starts, replay_torques
from shared.config import Course, RobotConfig, load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.errors import ConfigError, HopperError
from shared.kinematics import LegGeometry, RigKinematics, leg_fk, leg_ik, leg_polar
from shared.recorded_runs import EncoderLog, ThesisRun, load_run, thesis_runs_dir
from shared.service_cli import apply_overrides, run_main

FLIGHT_RUNS = ("full_run", "nahaufnahmen", "nahaufnahmen_2", "self_short_v2", "self_middle_v7")
TRIM_ROWS = 2  # samples dropped at each end of a flight (lift-off and impact transients)
MIN_FLIGHT_ROWS = 20
STATIC_SPEED_RADPS = 0.05  # a STAGING sample is quiet when both joints move slower than this
STATIC_SETTLE_ROWS = 10  # ...and STAGING began at least this many rows earlier
FREE_FLIGHT_CLEARANCE_M = 0.05  # simulated free flight: foot this high above the floor at the start
FREE_FLIGHT_MAX_S = 2.0
INERTIA_MAX_KGM2 = 10.0
COUNTERBALANCE_SPAN_NM = 8.0  # the counterbalance search interval ends this far below its feasible maximum
COUNTERBALANCE_MARGIN_NM = 0.05  # ...and starts this far below it (the inertia floor itself is degenerate)
COUNTERBALANCE_XTOL_NM = 0.05
COUNTERBALANCE_MAX_NM = 1000.0
REPLAY_JUMPS = tuple(range(1, 12))  # full_run's jumps without the backflip (jump 12)
MOTOR_RUNS = ("full_run", "self_short_v2", "self_middle_v7", "prelim_one_hurdle_wide_2023.08.07_18.39.54",
              "prelim_one_hurdle_wide_2023.08.07_18.47.31", "prelim_one_hurdle_wide_2023.08.07_18.50.51")
ENVELOPE_MIN_COMMAND_NM = 1.0  # servo side: smaller commands never reach the envelope
ENVELOPE_SAT_MARGIN_NM = 0.25  # servo side: measured this far below the command = saturated
ENVELOPE_MIN_SPEED_RPS = 0.3  # the delivered-torque constraints start here (servo side)
ENVELOPE_MIN_RPS = 3.0  # the fit uses saturated samples faster than this (servo side; knee ~9.4 rad/s)
LIFTOFF_RISE_M = 0.01  # the foot has left the ground once it is this far above its height at EXERTION start
LIFTOFF_MAX_ROWS = 40


# ------------------------------------------------------------------------------------------- data
def hip_height(robot: RobotConfig, pitch_pos: np.ndarray) -> np.ndarray:
    """Hip height above the floor from the logged pitch encoder (ROBOT_FACTS §3), m."""
    g = robot.geometry
    return g.pitch_axis_height_m - g.boom_to_hip_m * np.sin(math.radians(g.pitch_zero_deg) - pitch_pos)


def fit_parabola(t: np.ndarray, z: np.ndarray) -> tuple[float, float]:
    """Least-squares parabola through (t, z): (acceleration m/s^2, velocity at t[0] m/s)."""
    c = np.polyfit(t - t[0], z, 2)
    return float(2.0 * c[0]), float(c[1])


@dataclass(frozen=True)
class FlightFit:
    """One logged FLIGHT phase: its start (s), the hip's vertical acceleration and launch velocity."""

    run: str
    t_s: float
    accel_mps2: float
    v0_mps: float


def flight_fits(robot: RobotConfig, runs: Sequence[ThesisRun]) -> list[FlightFit]:
    """A parabola fit to the hip height of every FLIGHT phase with enough samples."""
    out = []
    for run in runs:
        log = run.encoder
        if log is None:
            continue
        z = hip_height(robot, log.pitch_pos)
        rows = [i for i, p in enumerate(log.phase) if p == "FLIGHT"]
        for seg in np.split(np.array(rows), np.flatnonzero(np.diff(rows) > 1) + 1):
            if len(seg) < MIN_FLIGHT_ROWS + 2 * TRIM_ROWS:
                continue
            sel = seg[TRIM_ROWS:-TRIM_ROWS]
            accel, v0 = fit_parabola(log.time[sel], z[sel])
            out.append(FlightFit(run.name, float(log.time[seg[0]]), accel, v0))
    return out


# ------------------------------------------------------------------------------------------- motor envelope
@dataclass(frozen=True)
class TorqueSpeedLine:
    """The servos' torque-speed line, servo side: ``stall * (1 - speed / no_load)``."""

    stall_torque_nm: float
    no_load_speed_rps: float
    fitted: int  # saturated samples in the fit
    constraints: int  # delivered-torque samples it stays above
    rms_nm: float

    def torque_nm(self, speed_rps: np.ndarray | float) -> np.ndarray | float:
        return self.stall_torque_nm * (1.0 - np.abs(speed_rps) / self.no_load_speed_rps)


def driving_samples(robot: RobotConfig, runs: Sequence[ThesisRun]) -> tuple[np.ndarray, np.ndarray]:
    """Servo-side (speed rev/s, measured torque Nm, torque commanded a row earlier Nm) of every sample of both
    joints whose command drives the motion (command and speed of one sign, command >= ENVELOPE_MIN_COMMAND_NM);
    returned as (saturated, unsaturated) arrays of shape (n, 3)."""
    rows = []
    for run in runs:
        rec = run.record
        if rec is None:
            continue
        for servo, vel, tau, cmd in ((robot.servos.hip, rec.hip_vel, rec.hip_tau, rec.hip_tau_des),
                                     (robot.servos.knee, rec.knee_vel, rec.knee_tau, rec.knee_tau_des)):
            g = servo.gear_ratio
            v, t, c = vel[2:] * g / (2.0 * math.pi), tau[2:] / g, cmd[1:-1] / g  # row 0's command is not real
            drive = (np.sign(c) == np.sign(v)) & (np.abs(c) >= ENVELOPE_MIN_COMMAND_NM) & (np.sign(t) == np.sign(c))
            rows.append(np.column_stack([np.abs(v), np.abs(t), np.abs(c)])[drive])
    a = np.concatenate(rows) if rows else np.zeros((0, 3))
    sat = a[:, 1] < a[:, 2] - ENVELOPE_SAT_MARGIN_NM
    return a[sat], a[~sat]


def fit_torque_speed(saturated: np.ndarray, delivered: np.ndarray) -> TorqueSpeedLine:
    """The torque-speed line through the saturated (speed, torque) samples faster than ENVELOPE_MIN_RPS, on or
    above every delivered sample faster than ENVELOPE_MIN_SPEED_RPS (least squares under linear constraints).

    :raises HopperError: too few saturated samples, or no line with a positive stall torque and speed.
    """
    fit = saturated[saturated[:, 0] > ENVELOPE_MIN_RPS]
    above = delivered[delivered[:, 0] > ENVELOPE_MIN_SPEED_RPS]
    if len(fit) < 5:
        raise HopperError(f"only {len(fit)} saturated samples faster than {ENVELOPE_MIN_RPS} rev/s: no envelope fit")
    stall, slope = cp.Variable(), cp.Variable()
    problem = cp.Problem(cp.Minimize(cp.sum_squares(stall + slope * fit[:, 0] - fit[:, 1])),
                         [stall + slope * above[:, 0] >= above[:, 1], slope <= 0.0])
    problem.solve(solver=cp.CLARABEL)
    if problem.status != cp.OPTIMAL or stall.value is None or slope.value is None or float(slope.value) >= 0.0:
        raise HopperError(f"the torque-speed fit failed ({problem.status})")
    s0, k = float(stall.value), float(slope.value)
    rms = float(np.sqrt(np.mean((s0 + k * fit[:, 0] - fit[:, 1]) ** 2)))
    return TorqueSpeedLine(s0, -s0 / k, len(fit), len(above), rms)


def liftoff_radii(robot: RobotConfig, runs: Sequence[ThesisRun]) -> list[float]:
    """The leg length (m) at the last sample before the foot rises ``LIFTOFF_RISE_M`` above its height at the
    start of EXERTION, for every launch of ``runs`` (encoder logs)."""
    kin = RigKinematics.from_config(robot.geometry)
    leg = kin.leg
    out = []
    for run in runs:
        log = run.encoder
        if log is None:
            continue

        def foot_z(i: int, log: EncoderLog = log) -> float:
            return kin.cylinder_pose(float(log.pitch_pos[i]), float(log.yaw_pos[i]), float(log.hip[i]),
                                     float(log.knee[i])).foot_z_m
        for row in phase_starts(log, "EXERTION"):
            z0 = foot_z(row)
            for i in range(row + 1, min(row + LIFTOFF_MAX_ROWS, len(log.time))):
                if foot_z(i) > z0 + LIFTOFF_RISE_M:
                    out.append(leg_polar(float(log.hip[i - 1]), float(log.knee[i - 1]), leg)[0])
                    break
    return out


# ------------------------------------------------------------------------------------------- statics
def _quiet_staging_rows(run: ThesisRun) -> list[int]:
    log, rec = run.encoder, run.record
    assert log is not None and rec is not None
    n = min(len(log.time), len(rec.t))
    out = []
    for i in range(STATIC_SETTLE_ROWS, n):
        if all(p == "STAGING" for p in log.phase[i - STATIC_SETTLE_ROWS:i + 1]) and \
                abs(rec.hip_vel[i]) < STATIC_SPEED_RADPS and abs(rec.knee_vel[i]) < STATIC_SPEED_RADPS:
            out.append(i)
    return out


def static_counterbalance(robot: RobotConfig, runs: Sequence[ThesisRun]) -> tuple[float, int]:
    """The lifting moment (Nm at level) that balances the rig in quiet STAGING; (median, samples).

    Per sample, in the MuJoCo model without counterbalance: the foot force F (vertical and tangential) that
    makes the hip and knee balance the measured torques, then ``cb cos p = tau_contact_pitch - bias_pitch``.
    """
    core = SimCore(dataclasses.replace(robot, sim=dataclasses.replace(robot.sim, counterbalance_nm=0.0)))
    m, d = core.model, core.data
    site = m.site("foot").id
    jac = np.zeros((3, m.nv))
    values = []
    for run in runs:
        if run.encoder is None or run.record is None:
            continue
        log, rec = run.encoder, run.record
        for i in _quiet_staging_rows(run):
            pose = pose_from_encoders(robot, log.pitch_pos[i], log.yaw_pos[i], rec.hip_pos[i], rec.knee_pos[i])
            d.qpos[:] = pose.qpos
            d.qvel[:] = 0.0
            mujoco.mj_forward(m, d)
            mujoco.mj_jacSite(m, d, jac, None, site)
            frame = d.xmat[m.body("boom").id].reshape(3, 3)
            dirs = (np.array([0.0, 0.0, 1.0]), frame[:, 0])  # vertical, tangential (travel)
            a = np.array([[jac[:, k] @ u for u in dirs] for k in (HIP, KNEE)])
            tau = np.array([rec.hip_tau[i], rec.knee_tau[i]])
            force = np.linalg.solve(a, d.qfrc_bias[[HIP, KNEE]] - tau)
            contact_pitch = jac[:, PITCH] @ (force[0] * dirs[0] + force[1] * dirs[1])
            values.append((contact_pitch - d.qfrc_bias[PITCH]) / math.cos(pose.pitch_rad))
    if not values:
        raise HopperError("no quiet STAGING samples with torques (runs need record.csv)")
    return float(np.median(values)), len(values)


# ------------------------------------------------------------------------------------------- dynamics
def _hold(core: SimCore, q: dict[int, float]) -> None:
    """Servo position mode holding joint angles ``q`` (servo id -> rad)."""
    for sid, q_rad in q.items():
        core.write_registers(sid, {int(Register.MODE): int(Mode.POSITION),
                                   int(Register.COMMAND_POSITION): core.joints[sid].units.servo_rev(q_rad),
                                   int(Register.COMMAND_TIMEOUT): math.nan})


def free_flight_pose(robot: RobotConfig, v0_mps: float) -> tuple[Pose, dict[int, float]]:
    """The flight posture (``states.flight`` r, theta) with the foot just above the floor and the hip
    rising at ``v0_mps``; also the joint targets that hold it (servo id -> rad)."""
    leg = LegGeometry.from_config(robot.geometry)
    fl = robot.states.flight
    assert fl.r_m is not None and fl.theta_deg is not None
    hip, knee = leg_ik(fl.r_m, math.radians(fl.theta_deg), leg)
    a, b = leg_fk(hip, knee, leg)
    pitch = pitch_for_foot_height(a, FREE_FLIGHT_CLEARANCE_M, robot)
    pitch_rate = -v0_mps / (robot.geometry.boom_to_hip_m * math.cos(pitch))
    pose = Pose(yaw_for_foot_x(pitch, a, b, 0.0, robot), pitch, hip, knee, pitch_vel_radps=pitch_rate)
    return pose, {robot.servos.hip.id: hip, robot.servos.knee.id: knee}


def simulated_deceleration(robot: RobotConfig, v0_mps: float) -> float:
    """Hip vertical acceleration (m/s^2) of a simulated free flight launched at ``v0_mps``, fitted as in the data."""
    pose, targets = free_flight_pose(robot, v0_mps)
    core = SimCore(robot, None, pose)
    _hold(core, targets)
    t, z = [], []
    while core.time_s < FREE_FLIGHT_MAX_S:
        core.step()
        tr = core.truth()
        if tr.contact:
            break
        t.append(core.time_s)
        z.append(tr.hip_z_m)
    return fit_parabola(np.array(t), np.array(z))[0]


def identify_boom_inertia(robot: RobotConfig, target_mps2: float, v0_mps: float) -> float:
    """The ``sim.boom_inertia_kgm2`` at which the simulated flight decelerates at ``target_mps2`` (< 0)."""
    floor = robot.masses.boom_mass_kg * robot.sim.boom_com_m ** 2

    def err(inertia: float) -> float:
        r = dataclasses.replace(robot, sim=dataclasses.replace(robot.sim, boom_inertia_kgm2=inertia))
        return simulated_deceleration(r, v0_mps) - target_mps2

    lo, hi = floor * 1.001 + 1e-6, INERTIA_MAX_KGM2
    if err(lo) * err(hi) > 0:
        raise HopperError(f"no boom inertia in [{lo:.3g}, {hi:.3g}] kg m^2 gives {target_mps2:.2f} m/s^2 "
                          "(check sim.counterbalance_nm)")
    return float(brentq(err, lo, hi, xtol=1e-4))


# ------------------------------------------------------------------------------------------- launches
def with_boom(robot: RobotConfig, counterbalance_nm: float, inertia_kgm2: float | None = None) -> RobotConfig:
    """``robot`` with other boom values."""
    sim = dataclasses.replace(robot.sim, counterbalance_nm=counterbalance_nm)
    if inertia_kgm2 is not None:
        sim = dataclasses.replace(sim, boom_inertia_kgm2=inertia_kgm2)
    return dataclasses.replace(robot, sim=sim)


def replay_hip_error(robot: RobotConfig, course: Course | None, run: ThesisRun, jumps: Sequence[int]) -> float:
    """RMS difference (m) between replayed and logged hip height, from each jump's EXERTION start to its
    logged touchdown, over ``jumps`` (1-based)."""
    log = run.encoder
    assert log is not None
    z_log = hip_height(robot, log.pitch_pos)
    starts, landings = phase_starts(log, "EXERTION"), logged_flights(log)
    sq: list[np.ndarray] = []
    for jump in jumps:
        row = starts[jump - 1]
        trace = replay_torques(robot, course, run, row, landings[jump - 1][1] - float(log.time[row]))
        sq.append((trace.hip_z_m - np.interp(trace.t_s, log.time, z_log)) ** 2)
    return float(np.sqrt(np.mean(np.concatenate(sq))))


def max_counterbalance(robot: RobotConfig, target_mps2: float, v0_mps: float) -> float:
    """The largest counterbalance (Nm) for which some boom inertia still gives ``target_mps2``."""
    floor = robot.masses.boom_mass_kg * robot.sim.boom_com_m ** 2 * 1.001 + 1e-6

    def err(cb: float) -> float:
        return simulated_deceleration(with_boom(robot, cb, floor), v0_mps) - target_mps2

    hi = COUNTERBALANCE_SPAN_NM
    while err(hi) < 0.0:
        hi *= 2.0
        if hi > COUNTERBALANCE_MAX_NM:
            raise HopperError(f"no counterbalance up to {COUNTERBALANCE_MAX_NM} Nm slows the flight to "
                              f"{target_mps2:.2f} m/s^2")
    if err(0.0) > 0.0:
        raise HopperError(f"the flights decelerate faster ({target_mps2:.2f} m/s^2) than the unbalanced boom")
    return float(brentq(err, 0.0, hi, xtol=1e-3))


# ------------------------------------------------------------------------------------------- all
@dataclass(frozen=True)
class Calibration:
    counterbalance_nm: float
    boom_inertia_kgm2: float
    replay_hip_rms_m: float
    static_counterbalance_nm: float
    static_samples: int
    measured_accel_mps2: float
    measured_accel_sd: float
    flights: int
    launch_v0_mps: float
    simulated_accel_mps2: float

    def robot(self, robot: RobotConfig) -> RobotConfig:
        """``robot`` with the identified values."""
        return with_boom(robot, self.counterbalance_nm, self.boom_inertia_kgm2)


def calibrate(robot: RobotConfig, runs: Sequence[ThesisRun], fit_run: ThesisRun, course: Course | None,
              jumps: Sequence[int]) -> Calibration:
    """Flight deceleration from ``runs``; counterbalance from replaying ``jumps`` of ``fit_run`` on ``course``."""
    fits = flight_fits(robot, runs)
    if not fits:
        raise HopperError("no FLIGHT phases to fit in the given runs")
    target = float(np.mean([f.accel_mps2 for f in fits]))
    v0 = float(np.mean([f.v0_mps for f in fits]))
    static_cb, n_static = static_counterbalance(robot, runs)

    def inertia(cb: float) -> float:
        return identify_boom_inertia(with_boom(robot, cb), target, v0)

    def objective(cb: float) -> float:
        return replay_hip_error(with_boom(robot, cb, inertia(cb)), course, fit_run, jumps)

    hi = max_counterbalance(robot, target, v0) - COUNTERBALANCE_MARGIN_NM
    best = minimize_scalar(objective, bounds=(max(0.0, hi - COUNTERBALANCE_SPAN_NM), hi), method="bounded",
                           options={"xatol": COUNTERBALANCE_XTOL_NM})
    cb = float(best.x)
    ib = inertia(cb)
    accel = np.array([f.accel_mps2 for f in fits])
    return Calibration(cb, ib, float(best.fun), static_cb, n_static, target, float(accel.std()), len(fits), v0,
                       simulated_deceleration(with_boom(robot, cb, ib), v0))


def write_values(path: Path, values: dict[str, float]) -> None:
    """Replace identified ``[sim]`` values (key -> value) in a robot TOML, keeping its layout and comments."""
    text = path.read_text()
    for key, value in values.items():
        def sub(mt: re.Match[str], value: float = value) -> str:
            number = f"{value:.4g}"
            return mt.group(1) + number + " " * max(1, len(mt.group(2)) + len(mt.group(3)) - len(number))

        text, n = re.subn(rf"^({key}\s*=\s*)([-+0-9.eE]+)([ \t]*)", sub, text, count=1, flags=re.M)
        if n != 1:
            raise ConfigError(key, "not found in the robot file", source=str(path))
    path.write_text(text)


def load_runs(names: Sequence[str]) -> list[ThesisRun]:
    base = thesis_runs_dir()
    if base is None:
        raise ConfigError("--runs", "the thesis runs folder (../shared beside the repo) is absent")
    return [load_run(base / name) for name in names]


# ------------------------------------------------------------------------------------------- CLI
def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="thesis_leg_v2", help="robot config name or TOML path")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides")
    parser.add_argument("--runs", default=",".join(FLIGHT_RUNS), help="thesis runs whose flights and statics count")
    parser.add_argument("--motor-runs", default=",".join(MOTOR_RUNS),
                        help="thesis runs whose motor records give the torque-speed line")
    parser.add_argument("--fit-run", default="full_run", help="thesis run whose launches are replayed")
    parser.add_argument("--course", default="seed_parkour", help="the course --fit-run was recorded on")
    parser.add_argument("--write", action="store_true", help="write the identified values into the robot TOML")


def run(args: argparse.Namespace) -> int:
    path = resolve_robot_path(args.robot)
    robot = apply_overrides(load_robot(path), args.overrides)
    line = fit_torque_speed(*driving_samples(robot, load_runs([r for r in args.motor_runs.split(",") if r])))
    print(f"servo_stall_torque_nm = {line.stall_torque_nm:.4g}   # torque-speed line: {line.fitted} saturated "
          f"samples, RMS {line.rms_nm:.2f} Nm, above {line.constraints} delivered torques")
    print(f"servo_no_load_speed_rps = {line.no_load_speed_rps:.4g}")
    robot = dataclasses.replace(robot, sim=dataclasses.replace(robot.sim, servo_stall_torque_nm=line.stall_torque_nm,
                                                               servo_no_load_speed_rps=line.no_load_speed_rps))
    runs = load_runs([r for r in args.runs.split(",") if r])
    radii = liftoff_radii(robot, runs)
    if radii:
        q = np.percentile(radii, [10, 50, 90])
        print(f"lift-off radius of {len(radii)} real launches: median {q[1]:.3f} m (10-90 % {q[0]:.3f}-{q[2]:.3f}); "
              f"the thesis trigger is {robot.triggers.takeoff_r_m} m")
    (fit_run,) = load_runs([args.fit_run])
    cal = calibrate(robot, runs, fit_run, load_course(resolve_course_path(args.course)), REPLAY_JUMPS)
    net = robot.sim.gravity_mps2 * robot.masses.boom_mass_kg * robot.sim.boom_com_m - cal.counterbalance_nm
    print(f"measured hip deceleration in flight: {-cal.measured_accel_mps2:.3f} m/s^2 "
          f"(sd {cal.measured_accel_sd:.3f}, {cal.flights} flights; mean launch {cal.launch_v0_mps:.2f} m/s)")
    print(f"boom_inertia_kgm2 = {cal.boom_inertia_kgm2:.4g}   # simulated deceleration "
          f"{-cal.simulated_accel_mps2:.3f} m/s^2")
    print(f"counterbalance_nm = {cal.counterbalance_nm:.4g}   # replayed hip height RMS "
          f"{1000 * cal.replay_hip_rms_m:.1f} mm over jumps {REPLAY_JUMPS[0]}-{REPLAY_JUMPS[-1]} of {fit_run.name}")
    print(f"  boom net moment at level {net:+.2f} Nm (boom_com_m = {robot.sim.boom_com_m} assumed); statics of "
          f"{cal.static_samples} quiet STAGING samples say counterbalance {cal.static_counterbalance_nm:.2f} Nm")
    if args.write:
        write_values(path, {"servo_stall_torque_nm": line.stall_torque_nm,
                            "servo_no_load_speed_rps": line.no_load_speed_rps,
                            "boom_inertia_kgm2": cal.boom_inertia_kgm2, "counterbalance_nm": cal.counterbalance_nm})
        print(f"written to {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("python -m tools.identify.calibrate", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    raise SystemExit(main())
