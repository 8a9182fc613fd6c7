"""Golden replays of the real robot (ROBOT_FACTS §6-§9): the core reproduces every logged phase and command.

Data: ``../shared/data/thesis_runs`` beside the repo (skipped with a reason when absent).  The plans come
from ``plans.json`` (:func:`services.controller.replay.thesis_plan`: contact points chained at full
precision); thesis feedback, 130 Hz, the robot config's gains, m = 1.12 kg, backflip as plans.json says.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from pathlib import Path
from typing import Any

import pytest

from services.controller import replay
from services.controller.core import ControllerCore, Inputs
from shared import messages as m
from shared import topics
from shared.config import RobotConfig, load_robot
from shared.mcap_io import McapLogWriter
from shared.recorded_runs import ThesisRun, course_for_run, load_plans, load_run

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
RUNS_DIR = SHARED / "data" / "thesis_runs"
GOLDEN = {"full_run": (2857, 12), "self_short_v2": (779, 3), "self_middle_v7": (779, 3)}
TOL_NM = 1e-6

pytestmark = pytest.mark.skipif(not (RUNS_DIR / "plans.json").is_file(),
                                reason=f"thesis reference data absent: {RUNS_DIR} (clone shared/ beside the repo)")


def golden_setup(run_name: str, backflip: bool | None = None) -> tuple[ThesisRun, m.Plan, RobotConfig]:
    plans = load_plans(RUNS_DIR / "plans.json")
    course = plans["courses"][course_for_run(plans, run_name)]
    robot = load_robot()
    flip = run_name in course["backflip_runs"] if backflip is None else backflip
    robot = dataclasses.replace(robot, control=dataclasses.replace(robot.control, feedback="thesis", backflip=flip,
                                                                   rate_hz=130.0))
    return load_run(RUNS_DIR / run_name), replay.thesis_plan(course, robot), robot


def replay_csv(run: ThesisRun, plan: m.Plan, robot: RobotConfig) -> tuple[list[str], list[tuple[float, float]], int]:
    """Feed every encoder row (with record.csv's measured torques) to the core: (phases, torques, jumps)."""
    enc, rec = run.encoder, run.record
    assert enc is not None and rec is not None
    core = ControllerCore(robot, plan)
    phases, taus = [], []
    for i in range(len(enc.time)):
        cmd, _ = core.step(Inputs(float(enc.time[i]), float(enc.hip[i]), float(enc.knee[i]), float(enc.hip_vel[i]),
                                  float(enc.knee_vel[i]), float(rec.hip_tau[i]), float(rec.knee_tau[i]),
                                  float(enc.yaw_pos[i])))
        phases.append(cmd.state)
        taus.append((cmd.tau_hip_nm, cmd.tau_knee_nm))
    return phases, taus, core.k


@pytest.mark.parametrize("run_name", sorted(GOLDEN))
def test_core_reproduces_every_phase_and_command(run_name: str) -> None:
    run, plan, robot = golden_setup(run_name)
    assert run.encoder is not None and run.record is not None
    phases, taus, jumps = replay_csv(run, plan, robot)
    mismatches = [(i, p, q) for i, (p, q) in enumerate(zip(phases, run.encoder.phase)) if p != q]
    assert mismatches == []
    assert len(phases) == len(run.encoder.phase)
    # record.csv row n+1 holds the command computed from state row n (README); every row both files have counts
    rows = len(run.encoder.time) - 1
    errors = [max(abs(taus[n][0] - run.record.hip_tau_des[n + 1]), abs(taus[n][1] - run.record.knee_tau_des[n + 1]))
              for n in range(rows)]
    expected_rows, expected_jumps = GOLDEN[run_name]
    assert rows == expected_rows
    assert max(errors) <= TOL_NM, f"worst row {errors.index(max(errors))}: {max(errors):.3e} Nm"
    assert jumps == expected_jumps


def test_full_run_needs_its_backflip() -> None:
    """Without the backflip the last flight target differs: the replay must notice."""
    run, plan, robot = golden_setup("full_run", backflip=False)
    assert run.encoder is not None
    phases, _, _ = replay_csv(run, plan, robot)
    assert sum(p != q for p, q in zip(phases, run.encoder.phase)) > 0


def test_logged_commands_exceed_the_limit_the_live_controller_enforces() -> None:
    """The rig logged unclipped torques (12.6 Nm at the backflip); the core reports them pre-clip and clips."""
    run, plan, robot = golden_setup("full_run")
    enc, rec = run.encoder, run.record
    assert enc is not None and rec is not None
    core = ControllerCore(robot, plan)
    limit = robot.servos.torque_limit_nm
    clipped = 0
    for i in range(len(enc.time)):
        cmd, _ = core.step(Inputs(float(enc.time[i]), float(enc.hip[i]), float(enc.knee[i]),
                                       float(enc.hip_vel[i]), float(enc.knee_vel[i]), float(rec.hip_tau[i]),
                                       float(rec.knee_tau[i]), float(enc.yaw_pos[i])))
        if cmd.clipped:
            clipped += 1
            sent_h = cmd.hip.kp_nm_per_rad * (cmd.hip.q_des_rad - enc.hip[i]) - cmd.hip.kd_nms_per_rad * enc.hip_vel[i]
            assert abs(sent_h + cmd.hip.tau_ff_nm) <= limit + 1e-9
            assert max(abs(cmd.tau_hip_nm), abs(cmd.tau_knee_nm)) > limit
    assert clipped > 0
    assert core.clip_count == clipped


# ------------------------------------------------------------------------------------- MCAP replay
def write_import_mcap(path: Path, run: ThesisRun, plan: m.Plan) -> None:
    """An MCAP in the layout of 'hopper import-csv': one JointState per encoder row, one JointCommand per
    record row n+1 (computed from state row n: source_seq n, state = row n's phase label), the Plan."""
    enc, rec = run.encoder, run.record
    assert enc is not None and rec is not None

    def target(tau: float) -> m.JointTarget:
        return m.JointTarget(q_des_rad=0.0, qd_des_radps=0.0, kp_nm_per_rad=0.0, kd_nms_per_rad=0.0, tau_ff_nm=tau)

    with McapLogWriter(path) as w:
        w.write_msg(topics.PLAN.key(), plan)
        for i in range(len(enc.time)):
            w.write_msg(topics.JOINT_STATE.key(), m.JointState(
                stamp_ns=round(float(enc.time[i]) * 1e9), seq=i, hip_pos_rad=float(enc.hip[i]),
                hip_vel_radps=float(enc.hip_vel[i]), hip_tau_nm=float(rec.hip_tau[i]), knee_pos_rad=float(enc.knee[i]),
                knee_vel_radps=float(enc.knee_vel[i]), knee_tau_nm=float(rec.knee_tau[i]),
                pitch_pos_rad=float(enc.pitch_pos[i]), yaw_pos_rad=float(enc.yaw_pos[i]), pitch_vel_radps=0.0,
                yaw_vel_radps=0.0, hip_mode=10, knee_mode=10, hip_fault=0, knee_fault=0))
        for n in range(len(rec.t) - 1):
            w.write_msg(topics.JOINT_COMMAND.key(), m.JointCommand(
                stamp_ns=round(float(rec.t[n + 1]) * 1e9), seq=n, hip=target(float(rec.hip_tau_des[n + 1])),
                knee=target(float(rec.knee_tau_des[n + 1])), state=rec.phase[n], jump=0, source_seq=n))


def replay_json(argv: list[str], capsys: pytest.CaptureFixture[str], code: int = 0) -> dict[str, Any]:
    assert replay.main(argv) == code  # 0: every row matches, 1: any mismatch (issue 17)
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # one JSON object
    return dict(json.loads(out))


@pytest.mark.parametrize("run_name", ["full_run", "self_middle_v7"])
def test_replay_cli_on_an_import_layout_mcap(run_name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run, plan, robot = golden_setup(run_name)
    assert run.encoder is not None
    log = tmp_path / f"{run_name}.mcap"
    write_import_mcap(log, run, plan)
    out = replay_json([str(log), "--json"] + (["--backflip"] if robot.control.backflip else []), capsys)
    assert out["phase_mismatches"] == 0 and out["mismatches"] == []
    assert out["max_torque_error_nm"] <= TOL_NM
    # every encoder row has its command (record.csv runs 1 s longer; the extra pair matches too)
    assert out["rows"] == len(run.encoder.time)
    assert out["jumps"] == GOLDEN[run_name][1]
    assert out["clipped_rows"] == (2 if run_name == "full_run" else 0)  # the 12.6 Nm backflip start


def test_replay_reports_each_mismatch(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Replayed without its backflip, full_run goes wrong exactly from the last flight on."""
    run, plan, _ = golden_setup("full_run")
    assert run.encoder is not None
    phases = run.encoder.phase
    last_flight = max(i for i in range(1, len(phases)) if phases[i] == "FLIGHT" != phases[i - 1])
    log = tmp_path / "full_run.mcap"
    write_import_mcap(log, run, plan)
    out = replay_json([str(log), "--json", "--no-backflip"], capsys, code=1)
    assert out["phase_mismatches"] > 0 and out["max_torque_error_nm"] > 1.0
    assert min(mm["row"] for mm in out["mismatches"]) > last_flight
    assert out["worst_row"] >= last_flight
    assert replay.main([str(log), "--no-backflip"]) == 1  # a mismatch is a failure (issue 17)
    text = capsys.readouterr().out
    assert text.count("phase mismatch row") == min(out["phase_mismatches"], replay.MAX_LISTED_MISMATCHES)


def test_replay_of_hopper_import_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The MCAP the estimator's 'hopper import-csv' writes from the real run replays with 0 phase mismatches."""
    from hopper_cli import main as cli

    try:
        importlib.import_module(cli.COMMANDS["import-csv"][0])
    except ModuleNotFoundError:
        pytest.skip("hopper import-csv is not in this tree")
    log = tmp_path / "full_run.mcap"
    assert cli.main(["import-csv", str(RUNS_DIR / "full_run"), "--plans", str(RUNS_DIR / "plans.json"),
                     "-o", str(log)]) == 0
    capsys.readouterr()
    out = replay_json([str(log), "--json", "--backflip"], capsys)
    assert out["rows"] == 2858 and out["jumps"] == 12
    assert out["phase_mismatches"] == 0
    # the importer chains the contact points at full precision (shared.recorded_runs.chain_contacts)
    assert out["max_torque_error_nm"] <= 1e-6
