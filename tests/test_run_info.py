"""Runs that describe themselves: MCAP metadata and attachments (shared/run_info.py), and the tools that use them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from matplotlib.image import imread
from test_plot import CONTACTS, _plan, _synth, write_log

from hopper_cli import plot
from services.recorder.main import main as recorder_main
from shared import run_info
from shared.config import load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.mcap_io import McapLogWriter, read_log, read_metadata, repair
from shared.service_cli import apply_overrides

SIM_TUNED = load_robot(resolve_robot_path("sim_tuned"))
COURSE0 = load_course(resolve_course_path("course0"))


def _describe(tmp_path: Path, overrides: list[str] | None = None) -> Path:
    robot = apply_overrides(SIM_TUNED, overrides or [])
    desc = run_info.describe(robot, COURSE0, robot_file="config/robots/sim_tuned.toml",
                             course_file="config/courses/course0.toml", overrides=overrides or [], mode="sim lockstep")
    path = tmp_path / "run_info.json"
    run_info.write_description(desc, path)
    return path


def _described_copy(src: Path, dst: Path, desc: Path) -> Path:
    """``src``'s messages in a new log that starts with the run description (as the recorder writes it)."""
    with McapLogWriter(dst) as w:
        run_info.apply_description(w, desc)
        for r in read_log(src, decode=False):
            w.write(r.key, r.payload, r.log_time_ns, r.publish_time_ns, r.sequence)
    return dst


def test_the_log_carries_robot_course_overrides_versions(tmp_path: Path) -> None:
    desc = _describe(tmp_path, ["control.rate_hz=250"])
    log = tmp_path / "run.mcap"
    with McapLogWriter(log) as w:
        run_info.apply_description(w, desc)
    meta = read_metadata(log)
    run = meta[run_info.RUN_META]
    assert run["robot"] == "sim_tuned" and run["course"] == "course0" and run["mode"] == "sim lockstep"
    assert json.loads(run["overrides"]) == ["control.rate_hz=250"]
    assert run["code_version"] and run["code_version"] != "" and run["started_utc"].endswith("+00:00")
    versions = meta[run_info.VERSIONS_META]
    assert versions["moteus"][0].isdigit() and versions["python"][0] == "3"
    robot = run_info.robot_from_log(log)
    assert robot is not None and robot.control.rate_hz == 250.0  # the effective config, overrides applied
    assert robot == apply_overrides(SIM_TUNED, ["control.rate_hz=250"])
    assert run_info.course_from_log(log) == COURSE0


def test_logs_without_a_description_still_load(tmp_path: Path) -> None:
    log = tmp_path / "old.mcap"
    with McapLogWriter(log):
        pass
    assert read_metadata(log) == {} and run_info.robot_from_log(log) is None and run_info.course_from_log(log) is None


def test_repair_keeps_the_description(tmp_path: Path) -> None:
    log = tmp_path / "cut.mcap"
    w = McapLogWriter(log)
    run_info.apply_description(w, _describe(tmp_path))
    w.write("hopper/x", b"\x80", 1, 1)
    w.flush()
    cut = log.read_bytes()  # as a SIGKILLed recorder leaves it: no summary, no footer
    w.close()
    log.write_bytes(cut)
    fixed = tmp_path / "fixed.mcap"
    assert repair(log, fixed) == 1
    assert run_info.robot_from_log(fixed) == SIM_TUNED and run_info.course_from_log(fixed) == COURSE0


def test_recorder_rejects_a_bad_description_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bad.json").write_text("{}")
    rc = recorder_main(["-o", str(tmp_path / "r.mcap"), "--describe", str(tmp_path / "bad.json"),
                        "--connect", "tcp/127.0.0.1:1"])
    err = capsys.readouterr().err
    assert rc == 2 and "--describe" in err and "Traceback" not in err
    assert not (tmp_path / "r.mcap").exists()


def test_plot_with_no_options_draws_what_the_run_drew(tmp_path: Path) -> None:
    """``hopper plot run.mcap`` takes robot (its planner g) and course from the log: the same figure as the one
    ``hopper run`` drew with them."""
    plan = _plan(CONTACTS)
    plain = write_log(tmp_path / "plain.mcap", _synth(plan), [(0, plan)])
    (tmp_path / "run").mkdir()
    log = _described_copy(plain, tmp_path / "run" / "run.mcap", _describe(tmp_path))
    as_run = plot.make_plots(log, tmp_path / "as_run", course_path="course0", robot=SIM_TUNED)
    default = plot.plot_log(log, tmp_path / "default")
    assert not any("carries no robot config" in w for w in default.warnings)
    for a, b in zip(as_run.files, default.files, strict=True):
        assert (imread(a) == imread(b)).all(), a.name
    assert default.n_planned == as_run.n_planned > 0
    assert plot.load_run(log, SIM_TUNED, run_info.course_from_log(log)).name == "course0"


def _scene_ids(path: Path) -> list[str]:
    from mcap.reader import make_reader

    ids = []
    with path.open("rb") as f:
        for _s, _c, msg in make_reader(f).iter_messages(topics=["hopper/viz/scene"]):
            ids.append("course" if b"course" in msg.data else "leg" if b"leg" in msg.data else "?")
    return ids


def test_foxglove_export_draws_the_logged_course_and_the_leg_from_joint_states(tmp_path: Path) -> None:
    """A log with joint states only (an imported real run) and its description: the scene shows the course (from
    the log's metadata) and the leg (by the rig's kinematics)."""
    from hopper_cli.main import main as hopper
    from services.sim.model import default_start_pose, encoders_from_pose
    from shared import messages as m
    from shared import topics as t

    pose = default_start_pose(SIM_TUNED)
    pitch, yaw = encoders_from_pose(SIM_TUNED, pose.yaw_rad, pose.pitch_rad)
    log = tmp_path / "run.mcap"
    with McapLogWriter(log) as w:
        run_info.apply_description(w, _describe(tmp_path))
        for i in range(50):
            js = m.JointState(stamp_ns=i * 2_000_000, seq=i, hip_pos_rad=pose.hip_rad, hip_vel_radps=0.0,
                              hip_tau_nm=0.0, knee_pos_rad=pose.knee_rad, knee_vel_radps=0.0, knee_tau_nm=0.0,
                              pitch_pos_rad=pitch, yaw_pos_rad=yaw + 0.001 * i, pitch_vel_radps=0.0,
                              yaw_vel_radps=0.0, hip_mode=10, knee_mode=10, hip_fault=0, knee_fault=0)
            w.write_msg(t.JOINT_STATE.key(), js)
    out = tmp_path / "fox.mcap"
    assert hopper(["export", str(log), "--foxglove", "-o", str(out), "--scene-rate", "100"]) == 0
    ids = _scene_ids(out)
    assert ids[0] == "course" and ids.count("course") == 1
    assert ids.count("leg") >= 5  # 50 states over 0.1 s at 100 Hz
