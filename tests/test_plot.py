"""``hopper plot``: data extraction from synthetic logs, the PNGs, the CLI, and the imported real run."""

from __future__ import annotations

import dataclasses
import itertools
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from hopper_cli import plot
from shared import messages as m
from shared import topics as t
from shared.config import load_course, load_robot
from shared.landings import contact_touchdowns, label_touchdowns
from shared.mcap_io import McapLogWriter
from shared.typed_config import override

ROBOT = load_robot()
G = ROBOT.planner.g_mps2
RATE_HZ = 200.0
THETA_DEG = 65.0
SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"
KP_STAGING = (11.0, 9.0)


def _flight_start(x_c: float, z_c: float, theta_deg: float) -> tuple[float, float]:
    """ROBOT_FACTS §10a: hip 0.2 m from the contact along the launch angle, foot at (0.17 m, 93 deg) below it."""
    pm = ROBOT.planner
    th, thf = math.radians(theta_deg), math.radians(pm.flight_theta_deg)
    return (x_c + pm.takeoff_r_m * math.cos(th) - pm.flight_r_m * math.cos(thf),
            z_c + pm.takeoff_r_m * math.sin(th) - pm.flight_r_m * math.sin(thf))


def _jump(x_c: float, x_land: float, z_land: float) -> m.PlanJump:
    """A planned jump from contact ``(x_c, 0)`` to ``(x_land, z_land)`` at 65 deg, exact under G."""
    th = math.radians(THETA_DEG)
    x0, z0 = _flight_start(x_c, 0.0, THETA_DEG)
    dx, dz = x_land - x0, z_land - z0
    t_s = math.sqrt(2.0 * (dx * math.tan(th) - dz) / G)
    return m.PlanJump(t_s=t_s, v_mps=dx / (t_s * math.cos(th)), theta_deg=THETA_DEG, x_takeoff_m=x_c, z_takeoff_m=0.0,
                      x_land_m=x_land, z_land_m=z_land, surface=0, surface_height_m=z_land,
                      staging_theta_deg=180.0 - THETA_DEG)


def _plan(contacts: list[float], plan_id: int = 0, first_jump: int = 0, stamp_ns: int = 0) -> m.Plan:
    jumps = tuple(_jump(a, b, 0.0) for a, b in itertools.pairwise(contacts))
    return m.Plan(stamp_ns=stamp_ns, seq=plan_id, plan_id=plan_id, course_name="synthetic", status="optimal",
                  objective_s=sum(j.t_s for j in jumps), bound_s=0.0, gap=0.0, solve_time_s=0.1,
                  start_x_m=contacts[0], start_z_m=0.0, first_jump=first_jump, jumps=jumps, message="")


COURSE = m.CourseSpec(stamp_ns=0, seq=0, name="synthetic", start_x_m=0.0, goal_x_m=1.4, n_jumps=3, edge_margin_m=0.03,
                      clearance_margin_m=0.05, obstacles=(m.ObstacleSpec(0.7, 0.2, 0.1),),
                      restricted=(m.AreaSpec(0.3, 0.05),))
CONTACTS = [0.0, 0.45, 0.95, 1.4]
LANDING_ERRORS = [0.01, -0.02, 0.015]


@dataclass
class Synth:
    """A synthetic run: foot follows the planned arcs, each landing off by LANDING_ERRORS."""

    feet: list[m.FootState] = field(default_factory=list)
    joints: list[m.JointState] = field(default_factory=list)
    commands: list[m.JointCommand] = field(default_factory=list)
    events: list[m.ControllerEvent] = field(default_factory=list)


def _target(q: float, kp: float, kd: float, dq: float = 0.1, ff: float = 0.0) -> m.JointTarget:
    return m.JointTarget(q_des_rad=q + dq, qd_des_radps=0.0, kp_nm_per_rad=kp, kd_nms_per_rad=kd, tau_ff_nm=ff)


def _synth(plan: m.Plan) -> Synth:
    """Stance (STAGING 0.3 s, EXERTION 0.1 s), FLIGHT on the arc, TOUCHDOWN 0.1 s, REPOSITION 0.1 s per jump."""
    out = Synth()
    dt = 1.0 / RATE_HZ
    samples: list[tuple[str, float, float, int]] = []  # state, x, z, jump
    x_c, z_c = plan.start_x_m, plan.start_z_m
    for k, j in enumerate(plan.jumps):
        samples += [("STAGING", x_c, z_c, k)] * int(0.3 * RATE_HZ)
        n_ex = int(0.1 * RATE_HZ)
        x0, z0 = _flight_start(x_c, z_c, j.theta_deg)
        samples += [("EXERTION", x_c + (x0 - x_c) * i / n_ex, z_c + (z0 - z_c) * i / n_ex, k) for i in range(n_ex)]
        xs, zs = plan_arc(j)
        err = LANDING_ERRORS[k]
        n = len(xs)
        samples += [("FLIGHT", float(x) + err * i / (n - 1), float(z), k) for i, (x, z) in enumerate(zip(xs, zs))]
        x_c, z_c = j.x_land_m + err, j.z_land_m
        samples += [("TOUCHDOWN", x_c, z_c, k + 1)] * int(0.1 * RATE_HZ)
        samples += [("REPOSITION", x_c, z_c, k + 1)] * int(0.1 * RATE_HZ)
    prev = None
    for i, (state, x, z, k) in enumerate(samples):
        stamp = 10**9 + int(i * dt * 1e9)
        q_hip, q_knee = 1.2 + 0.001 * i, -2.1
        out.joints.append(m.JointState(stamp_ns=stamp, seq=i, hip_pos_rad=q_hip, hip_vel_radps=0.0, hip_tau_nm=0.5,
                                       knee_pos_rad=q_knee, knee_vel_radps=0.0, knee_tau_nm=-0.5,
                                       pitch_pos_rad=0.0, yaw_pos_rad=0.0, pitch_vel_radps=0.0, yaw_vel_radps=0.0,
                                       hip_mode=10, knee_mode=10, hip_fault=0, knee_fault=0))
        out.feet.append(m.FootState(
            stamp_ns=stamp, seq=i, valid=True, foot_x_m=x, foot_z_m=z, hip_x_m=x, hip_z_m=z + 0.2, knee_x_m=x,
            knee_z_m=z + 0.1, vx_mps=0.0, vz_mps=0.0, foot_speed_mps=0.0, r_m=0.14, theta_rad=2.0,
            contact=state != "FLIGHT", contact_source="torque", hip_pos_rad=q_hip, knee_pos_rad=q_knee,
            hip_vel_radps=0.0, knee_vel_radps=0.0, hip_tau_nm=0.5, knee_tau_nm=-0.5, yaw_pos_rad=0.0))
        if state == "STAGING":
            hip, knee = _target(q_hip, KP_STAGING[0], 0.3), _target(q_knee, KP_STAGING[1], 0.5)
        else:
            hip, knee = _target(q_hip, 0.0, 0.0, ff=2.0), _target(q_knee, 0.0, 0.0, ff=-3.0)
        out.commands.append(m.JointCommand(stamp_ns=stamp, seq=i, hip=hip, knee=knee, state=state, jump=k,
                                           source_seq=i))
        if prev is not None and state != prev:
            out.events.append(m.ControllerEvent(stamp_ns=stamp, seq=len(out.events), event="transition",
                                                from_state=prev, to_state=state, jump=k, values={}))
            if state == "TOUCHDOWN":  # not a landing: a resume from hold into the same state
                out.events.append(m.ControllerEvent(stamp_ns=stamp + 1, seq=len(out.events), event="resume",
                                                    from_state="HOLD", to_state=state, jump=k, values={}))
        prev = state
    return out


def plan_arc(j: m.PlanJump) -> tuple[np.ndarray, np.ndarray]:
    n = int(j.t_s * RATE_HZ) + 1
    ts = np.linspace(0.0, j.t_s, n)
    th = math.radians(j.theta_deg)
    x0, z0 = _flight_start(j.x_takeoff_m, j.z_takeoff_m, j.theta_deg)
    return x0 + j.v_mps * math.cos(th) * ts, z0 + j.v_mps * math.sin(th) * ts - 0.5 * G * ts**2


def write_log(path: Path, synth: Synth, plans: list[tuple[int, m.Plan]], *, course: m.CourseSpec | None = COURSE,
              feet: bool = True, commands: bool = True, events: bool = False, event_clock_ns: int = 0) -> Path:
    """Write a log; ``plans`` are (index of the sample after which the plan is logged, plan).

    ``event_clock_ns`` shifts the controller events' stamps (another clock), not their log times.
    """
    with McapLogWriter(path) as w:
        if course is not None:
            w.write_msg(t.COURSE.key(), course, log_time_ns=1)
        pending = sorted(plans, key=lambda p: p[0])
        for i, js in enumerate(synth.joints):
            while pending and pending[0][0] <= i:
                w.write_msg(t.PLAN.key(), pending.pop(0)[1], log_time_ns=js.stamp_ns)
            w.write_msg(t.JOINT_STATE.key(), js)
            if feet:
                w.write_msg(t.FOOT_STATE.key(), synth.feet[i], log_time_ns=js.stamp_ns + 1)
            if commands:
                w.write_msg(t.JOINT_COMMAND.key(), synth.commands[i], log_time_ns=js.stamp_ns + 2)
        if events:
            for e in synth.events:
                w.write_msg(t.CONTROLLER_EVENTS.key(), dataclasses.replace(e, stamp_ns=e.stamp_ns + event_clock_ns),
                            log_time_ns=e.stamp_ns + 3)
    return path


@pytest.fixture(scope="module")
def plan() -> m.Plan:
    return _plan(CONTACTS)


@pytest.fixture(scope="module")
def synth(plan: m.Plan) -> Synth:
    return _synth(plan)


@pytest.fixture(scope="module")
def full_log(tmp_path_factory: pytest.TempPathFactory, synth: Synth, plan: m.Plan) -> Path:
    return write_log(tmp_path_factory.mktemp("plot") / "run.mcap", synth, [(0, plan)])


# ----------------------------------------------------------------------------------- extraction
def test_touchdowns_and_landing_errors_from_state_labels(full_log: Path) -> None:
    run = plot.load_run(full_log, ROBOT)
    assert len(run.touchdowns) == 3
    assert len(run.planned) == 3
    ex, ez = plot.landing_errors(run)
    assert ex == pytest.approx(LANDING_ERRORS, abs=1e-9)
    assert ez == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert run.foot.source == "estimator"
    assert run.course is not None and run.course.obstacles == [pytest.approx((0.65, 0.75, 0.2))]
    assert run.course.restricted == [pytest.approx((0.25, 0.35))]


def test_commanded_torque_is_pd_on_the_matching_state(full_log: Path, synth: Synth) -> None:
    run = plot.load_run(full_log, ROBOT)
    assert run.commands is not None
    states = run.commands.states
    i_stage, i_ex = states.index("STAGING"), states.index("EXERTION")
    # STAGING: kp (q* - q) with q* = q + 0.1 and qd = qd* = 0 -> 0.1 kp; EXERTION: pure feedforward
    assert run.commands.hip_nm[i_stage] == pytest.approx(0.1 * KP_STAGING[0])
    assert run.commands.knee_nm[i_stage] == pytest.approx(0.1 * KP_STAGING[1])
    assert (run.commands.hip_nm[i_ex], run.commands.knee_nm[i_ex]) == pytest.approx((2.0, -3.0))
    assert run.commands.t_s[0] == pytest.approx(0.0)
    assert len(states) == len(synth.commands)


def test_pd_torque_uses_velocity_error() -> None:
    target = m.JointTarget(q_des_rad=1.0, qd_des_radps=2.0, kp_nm_per_rad=3.0, kd_nms_per_rad=0.5, tau_ff_nm=0.25)
    assert target.torque_nm(0.5, 1.0) == pytest.approx(0.25 + 3.0 * 0.5 + 0.5 * 1.0)


@pytest.mark.parametrize("event_clock_ns", [0, 3600 * 10**9])
def test_touchdowns_from_controller_events_without_commands(tmp_path: Path, synth: Synth, plan: m.Plan,
                                                            event_clock_ns: int) -> None:
    """Events stamped by another clock (the controller's monotonic one) are placed by their log time."""
    path = write_log(tmp_path / "ev.mcap", synth, [(0, plan)], commands=False, events=True,
                     event_clock_ns=event_clock_ns)
    run = plot.load_run(path, ROBOT)
    td_events = [e for e in synth.events if e.to_state == "TOUCHDOWN" and e.event == "transition"]
    t0 = synth.joints[0].stamp_ns
    assert [td.t_s for td in run.touchdowns] == pytest.approx([(e.stamp_ns - t0) * 1e-9 for e in td_events],
                                                              abs=1.5 / RATE_HZ)
    assert plot.landing_errors(run)[0] == pytest.approx(LANDING_ERRORS, abs=1e-9)


def test_touchdowns_from_contact_edges_without_commands(tmp_path: Path, synth: Synth, plan: m.Plan) -> None:
    path = write_log(tmp_path / "nocmd.mcap", synth, [(0, plan)], commands=False)
    run = plot.load_run(path, ROBOT)
    assert run.commands is None
    assert len(run.touchdowns) == 3
    assert plot.landing_errors(run)[0] == pytest.approx(LANDING_ERRORS, abs=0.02)


def test_replan_after_a_landing_is_the_plan_in_force(tmp_path: Path, synth: Synth, plan: m.Plan) -> None:
    first_td = next(i for i, c in enumerate(synth.commands) if c.state == "TOUCHDOWN")
    x1 = CONTACTS[1] + LANDING_ERRORS[0]
    replan = _plan([x1, 1.0, 1.4], plan_id=1, first_jump=1)
    path = write_log(tmp_path / "replan.mcap", synth, [(0, plan), (first_td + 5, replan)])
    run = plot.load_run(path, ROBOT)
    assert [pj.jump.x_land_m for pj in run.planned] == pytest.approx([0.45, 1.0, 1.4])
    assert (run.planned[1].jump.x_takeoff_m, run.n_plans) == (pytest.approx(x1), 2)


def test_arc_reaches_the_planned_landing(plan: m.Plan) -> None:
    for j in plan.jumps:
        xs, zs = plot.ballistic_arc(j, ROBOT.planner)
        assert (xs[-1], zs[-1]) == pytest.approx((j.x_land_m, j.z_land_m), abs=1e-9)
        assert (xs[0], zs[0]) == pytest.approx(_flight_start(j.x_takeoff_m, j.z_takeoff_m, j.theta_deg))
        assert zs.max() > zs[0] > j.z_takeoff_m


# ----------------------------------------------------------------------------------- figures
def _has_colour(img: np.ndarray, rgb: tuple[float, float, float], tol: float = 0.06, min_px: int = 50) -> bool:
    diff = np.abs(img[..., :3] - np.array(rgb)).max(axis=-1)
    return int((diff < tol).sum()) >= min_px


TAB_BLUE, TAB_ORANGE, OBSTACLE_GREY = (0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.55, 0.55, 0.55)


def test_plot_writes_three_readable_pngs(full_log: Path, tmp_path: Path) -> None:
    result = plot.plot_log(full_log, tmp_path / "figs", robot=ROBOT)
    assert [f.name for f in result.files] == list(plot.FIGURES)
    assert result.rms_x_m == pytest.approx(float(np.sqrt(np.mean(np.square(LANDING_ERRORS)))))
    traj = imread(result.files[0])
    assert traj.shape[1] > 1500 and traj.shape[0] > 500
    assert _has_colour(traj, TAB_BLUE) and _has_colour(traj, TAB_ORANGE) and _has_colour(traj, OBSTACLE_GREY)
    torques = imread(result.files[1])
    assert _has_colour(torques, (0.0, 0.0, 0.0))
    assert _has_colour(imread(result.files[2]), TAB_BLUE)


def test_course_file_overrides_the_log(full_log: Path, tmp_path: Path) -> None:
    course = load_course(Path(plot.__file__).resolve().parents[1] / "config" / "courses" / "seed_parkour.toml")
    run = plot.load_run(full_log, ROBOT, course)
    assert run.course is not None and run.name == "seed_parkour"
    assert (len(run.course.obstacles), len(run.course.restricted)) == (6, 4)


def test_cli_plots_and_reports(full_log: Path, tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "hopper_cli.main", "plot", str(full_log), "-o", str(tmp_path)],
                          check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "touchdowns 3, planned jumps 3, landing error x RMS 1.6 cm max 2.0 cm" in proc.stdout
    assert all((tmp_path / name).stat().st_size > 10_000 for name in plot.FIGURES)


@pytest.mark.parametrize("case", ["missing", "no_joint_data", "not_mcap"])
def test_cli_bad_input_exits_2_with_one_line(case: str, tmp_path: Path, plan: m.Plan) -> None:
    path = tmp_path / "x.mcap"
    if case == "no_joint_data":
        with McapLogWriter(path) as w:
            w.write_msg(t.PLAN.key(), plan)
    elif case == "not_mcap":
        path.write_bytes(b"definitely not an mcap file")
    proc = subprocess.run([sys.executable, "-m", "hopper_cli.main", "plot", str(path), "-o", str(tmp_path)],
                          check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert str(path) in proc.stderr


def test_joint_states_only_go_through_the_boom_kinematics(tmp_path: Path, synth: Synth, plan: m.Plan) -> None:
    """An imported real run has no FootState: foot x then follows the yaw encoder, 7.2 m per turn."""
    n = len(synth.joints)
    yaw = np.linspace(0.0, 2.0 * math.pi, n)
    joints = [_with_yaw(js, float(y)) for js, y in zip(synth.joints, yaw)]
    path = write_log(tmp_path / "joints.mcap", Synth(joints=joints, commands=synth.commands), [(0, plan)], feet=False)
    run = plot.load_run(path, ROBOT)
    assert run.foot.source == "joint kinematics"
    assert run.foot.x_m[-1] - run.foot.x_m[0] == pytest.approx(ROBOT.geometry.parkour_length_per_turn_m, abs=1e-6)
    assert abs(run.foot.z_m[0]) < 0.03  # the crouched start pose stands on the floor
    assert len(run.touchdowns) == 3 and run.commands is not None


def _with_yaw(js: m.JointState, yaw: float) -> m.JointState:
    """The thesis start pose (hip 1.44, knee -2.14 rad, pitch 0) at boom yaw ``yaw``."""
    return dataclasses.replace(js, yaw_pos_rad=yaw, pitch_pos_rad=0.0, hip_pos_rad=1.44, knee_pos_rad=-2.14)


# ----------------------------------------------------------------------------------- the real robot
def test_imported_full_run_gives_the_thesis_figure(tmp_path: Path) -> None:
    """hopper import-csv of the real full_run, then hopper plot: 12 touchdowns, RMS 4.2 cm, max 8.1 cm (§11)."""
    runs = SHARED_DIR / "data" / "thesis_runs"
    if not runs.is_dir():
        pytest.skip(f"reference data not available: {runs} is absent (clone shared/ beside the repo)")
    log = tmp_path / "full_run.mcap"
    imp = subprocess.run([sys.executable, "-m", "hopper_cli.main", "import-csv", str(runs / "full_run"), "--plans",
                          str(runs / "plans.json"), "-o", str(log)], check=False, capture_output=True, text=True,
                         timeout=120)
    assert imp.returncode == 0, imp.stderr
    course = load_course(Path(plot.__file__).resolve().parents[1] / "config" / "courses" / "seed_parkour.toml")
    result = plot.plot_log(log, tmp_path, course, ROBOT)
    assert (result.n_touchdowns, result.n_planned) == (12, 12)
    assert result.rms_x_m == pytest.approx(0.042, abs=0.001)
    assert result.max_x_m == pytest.approx(0.081, abs=0.001)
    assert all(-0.03 < e < 0.0 for e in result.errors_z_m)  # every landing on top of its planned surface
    traj = imread(result.files[0])
    assert _has_colour(traj, TAB_BLUE) and _has_colour(traj, TAB_ORANGE) and _has_colour(traj, OBSTACLE_GREY)


def test_a_robot_config_that_does_not_match_the_plan_is_flagged(full_log: Path, tmp_path: Path) -> None:
    light = override(ROBOT, "planner.g_mps2", "4.5")
    assert plot.plot_log(full_log, tmp_path, robot=ROBOT).warnings == []
    warnings = plot.plot_log(full_log, tmp_path, robot=light).warnings
    assert len(warnings) == 1 and "planned jump 1" in warnings[0] and "g = 4.5" in warnings[0]


def test_hopper_run_draws_with_its_own_robot_and_reports_a_mismatch(full_log: Path, tmp_path: Path) -> None:
    from hopper_cli.run import _plots

    course = Path(plot.__file__).resolve().parents[1] / "config" / "courses" / "seed_parkour.toml"
    said: list[str] = []
    _plots(full_log, tmp_path / "same", course, ROBOT, said.append)  # the log's plans came from ROBOT's model
    assert [s for s in said if s.startswith("figure:")] and not [s for s in said if "warning" in s]
    said.clear()
    _plots(full_log, tmp_path / "other", course, override(ROBOT, "planner.g_mps2", "4.5"), said.append)
    assert any(s.startswith("plot warning: planned jump 1") for s in said), said


def test_make_plots_takes_a_course_by_name(full_log: Path, tmp_path: Path) -> None:
    files = plot.make_plots(full_log, tmp_path / "run", course_path="seed_parkour").files
    assert [f.name for f in files] == list(plot.FIGURES) and all(f.is_file() for f in files)


def test_a_hold_inside_touchdown_is_not_a_second_landing() -> None:
    labels = ["STAGING", "EXERTION", "FLIGHT", "TOUCHDOWN", "HOLD", "TOUCHDOWN", "REPOSITION", "HOLD", "STAGING",
              "EXERTION", "FLIGHT", "HOLD", "TOUCHDOWN", "TOUCHDOWN"]
    assert label_touchdowns(labels) == [3, 12]


def test_contact_flicker_in_stance_is_not_a_landing() -> None:
    def foot(ms: int, contact: bool) -> tuple[m.FootState, int]:
        return m.FootState(stamp_ns=ms * 10**6, seq=ms, valid=True, foot_x_m=0.0, foot_z_m=0.0, hip_x_m=0.0,
                           hip_z_m=0.2, knee_x_m=0.0, knee_z_m=0.1, vx_mps=0.0, vz_mps=0.0, foot_speed_mps=0.0,
                           r_m=0.14, theta_rad=2.0, contact=contact, contact_source="torque", hip_pos_rad=0.0,
                           knee_pos_rad=0.0, hip_vel_radps=0.0, knee_vel_radps=0.0, hip_tau_nm=0.0, knee_tau_nm=0.0,
                           yaw_pos_rad=0.0), ms
    # stance with two 20 ms dropouts, a 400 ms flight, stance again
    contact = [True] * 100 + [False] * 4 + [True] * 50 + [False] * 4 + [True] * 50 + [False] * 80 + [True] * 50
    pairs = [foot(5 * i, c) for i, c in enumerate(contact)]
    landings = [(f.stamp_ns * 1e-9, ms) for f, ms in contact_touchdowns(pairs)]
    assert [round(ts, 3) for ts, _ in landings] == [5 * (100 + 4 + 50 + 4 + 50 + 80) * 1e-3]
