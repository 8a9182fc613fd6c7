"""``hopper import-csv``: thesis CSV runs -> MCAP with the project's messages, aligned as the README says."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest

from services.estimator.import_csv import import_run
from shared import topics
from shared.mcap_io import read_messages
from shared.messages import CourseSpec, JointCommand, JointState, Plan
from shared.recorded_runs import load_plans, load_run

ENC_HEADER = "time,phase,pitch_pos,yaw_pos,Hip,Knee,pitch_vel,yaw_vel,Hip_vel,Knee_vel"
REC_HEADER = ("t,Hip_pos_msr,Hip_vel_msr,Hip_tau_msr,Knee_pos_msr,Knee_vel_msr,Knee_tau_msr,Hip_pos_des,Hip_vel_des,"
              "Hip_tau_des,Knee_pos_des,Knee_vel_des,Knee_tau_des,phase::i,base_height_msr::i,base_height_est::i")
PHASES = ["STAGING", "EXERTION", "FLIGHT", "FLIGHT", "TOUCHDOWN", "REPOSITION", "STAGING", "FLIGHT"]


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hopper_cli.main", *args], capture_output=True, text=True,
                          timeout=60, check=False)


@pytest.fixture
def tiny_run(tmp_path: Path) -> Path:
    """A synthetic 8-row run in the thesis formats (record.csv one row longer, last phase empty)."""
    d = tmp_path / "tiny"
    d.mkdir()
    enc = [ENC_HEADER]
    rec = [REC_HEADER]
    for i, ph in enumerate([*PHASES, ""]):
        t = i * 0.0077
        if i < len(PHASES):
            enc.append(f"{t!r},{ph},{0.001 * i},{0.01 * i},{1.4 + 0.01 * i},{-2.1},0,0,{0.5 * i},{-0.5 * i}")
        rec.append(f"{t!r},{1.4 + 0.01 * i},{0.5 * i},{0.1 * i},-2.1,{-0.5 * i},{-0.2 * i},0,0,{10.0 + i},0,0,"
                   f"{-20.0 - i},{ph},6.9e-310,6.9e-310")
    (d / "tiny.csv").write_text("\n".join(enc) + "\n")
    (d / "record.csv").write_text("\n".join(rec) + "\n")
    return d


def test_states_and_commands_follow_the_readme_alignment(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "tiny.mcap"
    counts = import_run(tiny_run, out)
    states = read_messages(out, topics.JOINT_STATE.key())
    cmds = read_messages(out, topics.JOINT_COMMAND.key())
    assert counts == {"joint_state": 8, "joint_command": 8}
    assert [s.seq for s in states] == list(range(8))
    s3 = states[3]
    assert isinstance(s3, JointState)
    assert s3.stamp_ns == round(3 * 0.0077 * 1e9)
    assert (s3.pitch_pos_rad, s3.yaw_pos_rad, s3.hip_pos_rad, s3.hip_vel_radps) == pytest.approx(
        (0.003, 0.03, 1.43, 1.5))
    assert (s3.hip_tau_nm, s3.knee_tau_nm) == pytest.approx((0.3, -0.6))  # measured torque of the same row
    assert (s3.hip_mode, s3.knee_mode, s3.hip_fault, s3.knee_fault) == (10, 10, 0, 0)
    # command n: record row n+1's torque, computed from state n, in state n's phase; jump = FLIGHT entries so far
    assert [c.source_seq for c in cmds] == list(range(8))
    c2 = cmds[2]
    assert isinstance(c2, JointCommand)
    assert c2.stamp_ns == round(3 * 0.0077 * 1e9) and c2.state == "FLIGHT" and c2.jump == 1
    assert (c2.hip.tau_ff_nm, c2.knee.tau_ff_nm) == (13.0, -23.0)
    assert (c2.hip.kp_nm_per_rad, c2.hip.kd_nms_per_rad, c2.knee.kp_nm_per_rad, c2.knee.kd_nms_per_rad) == (0, 0, 0, 0)
    assert [c.jump for c in cmds] == [0, 0, 1, 1, 1, 1, 1, 2]
    assert cmds[-1].state == "FLIGHT" and cmds[-1].stamp_ns == round(8 * 0.0077 * 1e9)


def test_full_run_import_with_plan(shared_dir: Path, tmp_path: Path) -> None:
    runs = shared_dir / "data" / "thesis_runs"
    out = tmp_path / "full_run.mcap"
    counts = import_run(runs / "full_run", out, plans_path=runs / "plans.json")
    run = load_run(runs / "full_run")
    assert run.encoder is not None and run.record is not None
    n_enc, n_rec = len(run.encoder.time), len(run.record.t)
    assert counts == {"joint_state": n_enc, "joint_command": n_rec - 1, "plan": 1, "course": 1}
    states = read_messages(out, topics.JOINT_STATE.key())
    assert len(states) == n_enc == 2858
    i = 1000
    assert states[i].hip_pos_rad == run.encoder.hip[i] and states[i].knee_tau_nm == run.record.knee_tau[i]
    assert states[i].stamp_ns == round(run.encoder.time[i] * 1e9)
    cmds = {c.source_seq: c for c in read_messages(out, topics.JOINT_COMMAND.key())}
    first_exertion = run.encoder.phase.index("EXERTION")
    c = cmds[first_exertion]  # ROBOT_FACTS §8: the first exertion torque of jump 1 is (0.000, 8.322) Nm
    assert c.state == "EXERTION" and c.jump == 0
    assert (c.hip.tau_ff_nm, c.knee.tau_ff_nm) == pytest.approx((0.0, 8.322), abs=5e-4)
    assert max(c.jump for c in cmds.values()) == 12
    (plan,) = read_messages(out, topics.PLAN.key())
    (course,) = read_messages(out, topics.COURSE.key())
    assert isinstance(plan, Plan) and isinstance(course, CourseSpec)
    src = load_plans(runs / "plans.json")["courses"]["2"]
    assert plan.status == "recorded" and "backflip" in plan.message and len(plan.jumps) == 12
    assert [j.v_mps for j in plan.jumps] == src["v"]
    assert [j.theta_deg for j in plan.jumps] == [float(a) for a in src["launch_angle_deg"]]
    # contacts are chained from t, v, angle at full precision; plans.json rounds them to 1e-6 m
    assert [j.x_land_m for j in plan.jumps] == pytest.approx(src["contact_x"][1:], abs=2e-6)
    assert [j.staging_theta_deg for j in plan.jumps] == src["staging_theta_deg"][:12]
    assert plan.objective_s == pytest.approx(5.6516627, abs=1e-6)
    assert [j.surface for j in plan.jumps] == [-1, 0, -1, 2, -1, -1, 3, 4, -1, 5, -1, -1]
    assert [(o.x_m, o.height_m, o.width_m) for o in course.obstacles] == [
        (float(o["x"]), o["h"], o["w"]) for o in src["obstacles"]]
    assert course.goal_x_m == 7.2 and course.n_jumps == 12


def test_course_found_by_run_name_or_given(shared_dir: Path, tmp_path: Path) -> None:
    runs = shared_dir / "data" / "thesis_runs"
    out = tmp_path / "short.mcap"
    import_run(runs / "self_short_v2", out, plans_path=runs / "plans.json", course_id="0")
    (plan,) = read_messages(out, topics.PLAN.key())
    assert plan.course_name == "course0" and "backflip" not in plan.message
    assert [j.z_land_m for j in plan.jumps] == [0.0, 0.0, 0.0]


def test_cli_writes_and_reports(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli.mcap"
    res = cli("import-csv", str(tiny_run), "-o", str(out))
    assert res.returncode == 0, res.stderr
    assert "8 joint_state" in res.stdout
    assert len(read_messages(out, topics.JOINT_STATE.key())) == 8


@pytest.mark.parametrize(("extra", "needle"), [
    (["--course", "2"], "--course: needs --plans"),
    (["--plans", "missing.json"], "cannot read plans"),
    (["--robot", "no_such_robot"], "no_such_robot"),
])
def test_cli_errors_exit_2_with_one_line(tiny_run: Path, tmp_path: Path, extra: list[str], needle: str) -> None:
    res = cli("import-csv", str(tiny_run), "-o", str(tmp_path / "x.mcap"), *extra)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in res.stderr


def test_cli_rejects_a_bad_run_dir_and_unknown_course(tiny_run: Path, tmp_path: Path) -> None:
    res = cli("import-csv", str(tmp_path / "nope"), "-o", str(tmp_path / "x.mcap"))
    assert res.returncode == 2 and "not a directory" in res.stderr
    plans = tmp_path / "plans.json"
    plans.write_text('{"courses": {"0": {"runs": []}}}')
    res = cli("import-csv", str(tiny_run), "--plans", str(plans), "-o", str(tmp_path / "x.mcap"))
    assert res.returncode == 2 and "names no course" in res.stderr
    res = cli("import-csv", str(tiny_run), "--plans", str(plans), "--course", "7", "-o", str(tmp_path / "x.mcap"))
    assert res.returncode == 2 and "no such course" in res.stderr


def test_torques_are_not_clipped(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "t.mcap"
    import_run(tiny_run, out)
    rows = list(csv.DictReader((tiny_run / "record.csv").open()))
    cmds = read_messages(out, topics.JOINT_COMMAND.key())
    assert [c.knee.tau_ff_nm for c in cmds] == [float(r["Knee_tau_des"]) for r in rows[1:]]
    assert all(math.isfinite(c.hip.tau_ff_nm) for c in cmds)


def test_encoder_only_run_imports_with_phases_as_events(tiny_run: Path, tmp_path: Path) -> None:
    """The nahaufnahmen runs have only the encoder CSV: states with NaN torques, the phases as transitions."""
    (tiny_run / "record.csv").unlink()
    out = tmp_path / "enc_only.mcap"
    counts = import_run(tiny_run, out)
    assert counts[topics.JOINT_STATE.name] == len(PHASES) and counts[topics.JOINT_COMMAND.name] == 0
    states = read_messages(out, topics.JOINT_STATE.key())
    assert all(math.isnan(s.hip_tau_nm) and math.isnan(s.knee_tau_nm) for s in states)
    assert [s.hip_pos_rad for s in states] == pytest.approx([1.4 + 0.01 * i for i in range(len(PHASES))])
    events = read_messages(out, topics.CONTROLLER_EVENTS.key())
    changes = [(PHASES[i - 1], PHASES[i]) for i in range(1, len(PHASES)) if PHASES[i] != PHASES[i - 1]]
    assert [(e.from_state, e.to_state) for e in events] == changes
    assert counts[topics.CONTROLLER_EVENTS.name] == len(changes)
    flights = [e.jump for e in events if e.to_state == "FLIGHT"]
    assert flights == list(range(1, len(flights) + 1))


def test_nahaufnahmen_imports_and_plots(shared_dir: Path, tmp_path: Path) -> None:
    runs = shared_dir / "data" / "thesis_runs"
    out = tmp_path / "nah.mcap"
    counts = import_run(runs / "nahaufnahmen", out, plans_path=runs / "plans.json")
    assert counts[topics.JOINT_STATE.name] > 2000 and counts[topics.PLAN.name] == 1
    touchdowns = [e for e in read_messages(out, topics.CONTROLLER_EVENTS.key()) if e.to_state == "TOUCHDOWN"]
    assert len(touchdowns) == 12
