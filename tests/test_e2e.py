"""End to end: ``hopper run`` with every service in its own process, in lockstep with the sim (issue 7).

- each course (the seed parkour, course 0, course 1) reaches the goal with every landing on the planned
  surface, landing errors against the plan RMS <= 2 cm and max <= 4 cm, and a log that holds every topic
  the stack publishes with no sequence gaps;
- a run whose controller is killed mid-run, or whose motor bridge cannot start, ends with a clear message,
  a non-zero exit and a readable log, within a bounded time.

Each test runs the real console scripts on a free 127.0.0.1 port (``hopper run`` starts its own router).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from shared import messages as m
from shared import topics as t
from shared.mcap_io import read_log, read_messages

HOPPER = str(Path(sys.executable).parent / "hopper")
RMS_MAX_M = 0.02
ERROR_MAX_M = 0.04
RUN_TIMEOUT_S = 240.0  # hopper run's own wall-clock limit (the seed course takes ~80 s alone); the test waits longer
# what every lockstep sim run publishes (replan requests only with control.feedback = "replan")
PUBLISHED = (t.JOINT_STATE, t.JOINT_COMMAND, t.FOOT_STATE, t.SIM_TICK, t.SIM_TRUTH, t.BRIDGE_EVENTS,
             t.CONTROLLER_EVENTS, t.PLAN)

# (a lockstep run waits for the planner's answers as long as the planner is on the bus, shared/lockstep.py: the
# flight never depends on the planner's wall time; the seed course's first plan took 31.6 s beside another test)
pytestmark = pytest.mark.slow


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(course: str, out: Path, *extra: str) -> subprocess.Popen[str]:
    argv = [HOPPER, "run", "--course", course, "--out", str(out), "--no-plots", "--quiet",
            "--port", str(_free_port()), "--timeout-s", str(RUN_TIMEOUT_S), *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                            start_new_session=True)


def _finish(proc: subprocess.Popen[str], timeout_s: float = RUN_TIMEOUT_S + 60.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"hopper run did not end within {timeout_s:.0f} s:\n{out}\n{err}")
    return proc.returncode, out, err


def _keys(log: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for rec in read_log(log):
        counts[rec.key] = counts.get(rec.key, 0) + 1
    return counts


def _summary(out: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return data


# lockstep runs repeat exactly (test_lockstep_runs_repeat_exactly), so these bounds are met in every run or none
COURSES = [pytest.param("seed_parkour", 12, id="course2_seed_parkour"),
           pytest.param("course0", 3, id="course0"),
           pytest.param("course1", 3, id="course1")]


@pytest.mark.parametrize(("course", "n_jumps"), COURSES)
def test_course_reaches_goal_on_plan(tmp_path: Path, course: str, n_jumps: int) -> None:
    rc, _, err = _finish(_start(course, tmp_path))
    summary = _summary(tmp_path)
    jumps = summary["jumps"]
    report = f"rc {rc}; {err.strip()}; " + "; ".join(
        f"jump {j['jump']}: x {j['x_measured']} (planned {j['x_planned']}), z {j['z_measured']}" for j in jumps)
    assert rc == 0, report
    assert summary["reached_goal"], report
    assert len(jumps) == n_jumps, report
    assert all(j["on_planned_surface"] for j in jumps), report
    errors = [j["error_m"] for j in jumps]
    assert math.sqrt(sum(e * e for e in errors) / len(errors)) <= RMS_MAX_M, report
    assert max(abs(e) for e in errors) <= ERROR_MAX_M, report
    assert summary["sequence_gaps"] == {}, summary["sequence_gaps"]
    keys = _keys(tmp_path / "run.mcap")
    missing = [tp.name for tp in PUBLISHED if tp.key() not in keys]
    assert not missing, f"topics missing from the log: {missing}"


@pytest.mark.serial  # beside a third test (pytest -n 2, loaded box) the two runs landed 4e-7 m apart at jump 3 (open)
def test_lockstep_runs_repeat_exactly(tmp_path: Path) -> None:
    """Two lockstep runs of one course, side by side (so each runs at another wall-clock pace), give the same
    landings and the same joint commands bit for bit: the planner's wall time does not leak into sim time."""
    procs = [_start("course1", tmp_path / name) for name in ("a", "b")]
    results = [_finish(p) for p in procs]
    assert [rc for rc, _, _ in results] == [0, 0], [err for _, _, err in results]
    landings = [[(j["x_measured"], j["z_measured"], j["flight_time_s"]) for j in _summary(tmp_path / name)["jumps"]]
                for name in ("a", "b")]
    assert landings[0] == landings[1] and len(landings[0]) == 3
    logs = [tmp_path / name / "run.mcap" for name in ("a", "b")]
    last_touchdown_ns = max(ev.stamp_ns for ev in read_messages(logs[0], t.CONTROLLER_EVENTS.key())
                            if ev.event == "transition" and ev.to_state == "TOUCHDOWN")
    # up to the final landing: each run is stopped at its own pace after the goal
    commands = [[r.msg for r in read_log(log, keys=[t.JOINT_COMMAND.key()]) if r.msg.stamp_ns <= last_touchdown_ns]
                for log in logs]
    # each controller process has its own session id (the bridge's arm holds for it, issue 16): one per run, and
    # apart from it the commands are the same bit for bit
    sessions = [{c.session for c in cmds} for cmds in commands]
    assert all(len(s) == 1 and "" not in s for s in sessions) and sessions[0] != sessions[1], sessions
    streams = [[m.encode(dataclasses.replace(c, session="")) for c in cmds] for cmds in commands]
    assert len(streams[0]) > 1000 and streams[0] == streams[1]  # ~1700 commands at 250 Hz


def test_killed_controller_ends_the_run(tmp_path: Path, wait_until: Callable[..., Any]) -> None:
    proc = _start("course0", tmp_path, "--keep-going")
    pids = wait_until(lambda: (tmp_path / "pids.json").exists() and json.loads((tmp_path / "pids.json").read_text()),
                      timeout=90.0, what="the stack to come up (pids.json)")
    wait_until(lambda: (tmp_path / "run.mcap").stat().st_size > 100_000, timeout=60.0, what="the run to be logging")
    os.kill(pids["controller"], signal.SIGKILL)
    rc, _, err = _finish(proc, timeout_s=90.0)
    assert rc != 0
    line = err.strip().splitlines()[-1]
    assert "FAILED" in line and "controller" in line, err
    assert "Traceback" not in err
    summary = _summary(tmp_path)
    assert "controller" in summary["failure"]
    keys = _keys(tmp_path / "run.mcap")  # readable to the end
    assert keys.get(t.JOINT_STATE.key(), 0) > 0 and keys.get(t.JOINT_COMMAND.key(), 0) > 0


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with contextlib.suppress(OSError):  # a zombie not yet reaped by its parent counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1].startswith("Z")
    return True


def test_sigterm_to_hopper_run_stops_every_service_it_started(tmp_path: Path, wait_until: Callable[..., Any]) -> None:
    """A SIGTERM (a supervisor, a CI timeout, ``kill``) ends the run as Ctrl-C does: the e-stop, one FAILED line, a
    summary, and not one of its services left running (before, they ran on without it)."""
    proc = _start("course1", tmp_path)
    pids = wait_until(lambda: (tmp_path / "pids.json").exists() and json.loads((tmp_path / "pids.json").read_text()),
                      timeout=90.0, what="the stack to come up (pids.json)")
    proc.send_signal(signal.SIGTERM)
    rc, _, err = _finish(proc, timeout_s=60.0)
    assert rc == 1, err
    assert "interrupted (Ctrl-C or SIGTERM)" in err.strip().splitlines()[-1] and "Traceback" not in err, err
    assert set(pids) >= {"router", "recorder", "sim", "planner", "estimator", "controller", "motor_bridge"}
    left = wait_until(lambda: all(_gone(p) for p in pids.values()) or None, timeout=10.0,
                      what=f"every service of the run gone: {pids}")
    assert left
    assert "interrupted" in _summary(tmp_path)["failure"]
    assert _keys(tmp_path / "run.mcap").get(t.JOINT_STATE.key(), 0) > 0  # the log is complete and readable


def test_service_failing_at_startup_ends_the_run(tmp_path: Path) -> None:
    rc, _, err = _finish(_start("course0", tmp_path, "--set", "servos.interface=no_such_interface"), timeout_s=120.0)
    assert rc in (1, 2)  # 2: it died before its liveliness token was seen; 1: right after
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("hopper run")]
    assert lines and "motor_bridge" in lines[-1] and "exited" in lines[-1], err
    assert "Traceback" not in err
    keys = _keys(tmp_path / "run.mcap")  # the recorder was stopped cleanly: a complete, readable log
    assert keys.get(t.SIM_TRUTH.key(), 0) >= 1, keys


def test_run_log_is_complete_and_gapless_when_it_fails(tmp_path: Path) -> None:
    """Even a run that does not reach the goal (keep going past missed landings) logs every topic, no gaps."""
    rc, _, err = _finish(_start("course0", tmp_path, "--keep-going", "--timeout-s", "60"))
    summary = _summary(tmp_path)
    assert summary["jumps"], err
    assert summary["sequence_gaps"] == {}, summary["sequence_gaps"]
    keys = _keys(tmp_path / "run.mcap")
    assert not [tp.name for tp in PUBLISHED if tp.key() not in keys], sorted(keys)
    first = next(r.msg for r in read_log(tmp_path / "run.mcap", keys=[t.PLAN.key()]))
    assert isinstance(first, m.Plan) and first.status in ("optimal", "feasible")
    assert rc == (1 if summary["failure"] else 0)


# ---------------------------------------------------------------------------------------- the launch model
def test_launch_table_inverts_each_identified_row_and_interpolates_angles() -> None:
    from services.controller.core import LaunchTable

    table = LaunchTable((65.0, 75.0), (15.0, 35.0, 55.0), ((0.8, 1.4, 1.7), (0.9, 1.3, 1.6)))
    assert table.force_for(1.4, 65.0) == pytest.approx(35.0)
    assert table.force_for(1.55, 65.0) == pytest.approx(45.0)
    assert table.force_for(1.3, 75.0) == pytest.approx(35.0)
    f65, f75 = 15.0 + 20.0 * 0.55 / 0.6, 35.0 + 20.0 * 0.05 / 0.3  # each row inverted at 1.35 m/s
    assert table.force_for(1.35, 70.0) == pytest.approx(0.5 * (f65 + f75))  # halfway between the angles
    assert table.force_for(3.0, 65.0) == 55.0 and table.force_for(0.1, 80.0) == 15.0  # held at the ends


def test_launch_table_per_landing_height_interpolates_the_forces() -> None:
    """With tables for other landing heights, the force is each table's inverse interpolated at the jump's
    height difference, held beyond the outermost heights; dz 0 is the base table."""
    from services.controller.core import LaunchTable

    base = ((1.0, 2.0),)
    table = LaunchTable((65.0,), (20.0, 40.0), base, (-0.2, 0.2), (((1.2, 2.2),), ((0.9, 1.9),)))
    assert table.force_for(1.5, 65.0) == pytest.approx(30.0)  # the base table
    assert table.force_for(1.5, 65.0, 0.2) == pytest.approx(32.0)  # a climb: its table needs more force
    assert table.force_for(1.5, 65.0, -0.2) == pytest.approx(26.0)
    assert table.force_for(1.5, 65.0, 0.1) == pytest.approx(31.0)
    assert table.force_for(1.5, 65.0, 0.5) == pytest.approx(32.0)  # held beyond
    assert LaunchTable((65.0,), (20.0, 40.0), base).force_for(1.5, 65.0, 0.2) == pytest.approx(30.0)


def test_launch_table_config_is_checked() -> None:
    from shared.config import load_robot, resolve_robot_path
    from shared.errors import ConfigError
    from shared.typed_config import override

    robot = load_robot(resolve_robot_path("sim_tuned"))
    assert robot.control.launch_model == "table"
    forces = list(robot.control.launch_table.force_n)
    forces[0], forces[1] = forces[1], forces[0]  # same length, no longer ascending
    with pytest.raises(ConfigError, match="ascending"):
        override(robot, "control.launch_table.force_n", str(forces))
    with pytest.raises(ConfigError, match="rows"):
        override(robot, "control.launch_table.theta_deg", "[65.0, 70.0]")
    table = robot.control.launch_table
    flat = [list(row) for row in table.v_mps]
    one = dataclasses.replace(robot, control=dataclasses.replace(
        robot.control, launch_table=dataclasses.replace(table, dz_m=(0.2,), v_dz_mps=(table.v_mps,))))
    with pytest.raises(ConfigError, match="one table per"):
        override(one, "control.launch_table.dz_m", "[0.2, 0.35]")
    with pytest.raises(ConfigError, match="leave out 0") as ei:
        override(one, "control.launch_table.dz_m", "[0.0]")
    assert ei.value.field.endswith("launch_table.dz_m")
    with pytest.raises(ConfigError, match="rows"):
        override(one, "control.launch_table.v_dz_mps", str([flat[:2]]))
