"""A changing world end to end (issue 18): ``hopper run --scenario`` (the sim moves its boxes as the file says) and
``hopper run --dynamic`` with a box moved by hand (``hopper course move``), each reaching the goal with every landing
on the surface planned at its take-off; the log holds each move and a plan that says what changed."""

from __future__ import annotations

import json
import re
import socket
import subprocess
from pathlib import Path

import pytest

from shared import messages as m
from shared import run_info
from shared import topics as t
from shared.mcap_io import read_log
from shared.scenario import load_scenario
from tests.conftest import poll_until
from tests.test_e2e import ERROR_MAX_M, HOPPER, RMS_MAX_M, _finish, _free_port, _start

pytestmark = pytest.mark.slow


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.5)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _log(out: Path) -> tuple[list[m.ObstacleMove], list[m.Plan], int]:
    moves, plans, views = [], [], 0
    for rec in read_log(out / "run.mcap"):
        if rec.key == t.OBSTACLE_MOVED.key():
            moves.append(rec.msg)
        elif rec.key == t.PLAN.key():
            plans.append(rec.msg)
        elif rec.key == t.OBSTACLES.key():
            views += 1
    return moves, plans, views


def _check_run(rc: int, stdout: str, stderr: str, out: Path) -> dict:
    assert rc == 0, f"{stdout}\n{stderr}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reached_goal"], summary["failure"]
    assert summary["rms_error_m"] <= RMS_MAX_M and summary["max_error_m"] <= ERROR_MAX_M, summary
    assert all(j["on_planned_surface"] for j in summary["jumps"]), summary["jumps"]  # the surface planned at take-off
    return summary


def test_the_mppc_like_scenario_reaches_the_goal_around_moving_boxes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc, stdout, stderr = _finish(_start("mppc_dynamic", out, "--scenario", "mppc_dynamic"))
    summary = _check_run(rc, stdout, stderr, out)
    moves, plans, views = _log(out)
    assert [(mv.box, mv.x_m) for mv in moves] == [(1, 2.3), (0, 3.0)]
    assert len(summary["obstacle_moves"]) == 2 and "after landing 3" in summary["obstacle_moves"][1]
    assert views > 100  # the tracker's stream is logged
    said = [p for p in plans if "box 0 moved 0.900 -> " in p.message]
    assert said and all(p.world_rev > 0 for p in said)  # the replan that answered the move says what changed
    # box 0 came back in the way after jump 3: a later jump lands on it or beyond it, never where it was
    assert summary["jumps"][-1]["x_measured"] == pytest.approx(3.6, abs=0.05)
    # the log says which scenario ran, and carries it
    assert run_info.run_metadata(out / "run.mcap")["scenario"] == "mppc_dynamic"
    assert run_info.scenario_from_log(out / "run.mcap") == load_scenario("mppc_dynamic")


def test_a_box_moved_by_hand_is_planned_around(tmp_path: Path) -> None:
    out = tmp_path / "run"
    port = _free_port()
    proc = _start("mppc_dynamic", out, "--dynamic", "--insecure", "--port", str(port))
    try:  # once the run's router listens; the move waits for the sim's subscriber, and the sim confirms it
        poll_until(lambda: _listening(port), timeout=60.0, interval=0.05, what="the run's router")
        mv = subprocess.run([HOPPER, "course", "move", "1", "2.3", "--connect", f"tcp/127.0.0.1:{port}",
                             "--timeout", "120", "--reason", "test hand"], check=False,
                            capture_output=True, text=True, timeout=180)
    finally:
        rc, stdout, stderr = _finish(proc)
    assert mv.returncode == 0, mv.stdout + mv.stderr
    assert "box 1 moves to x = 2.300 m" in mv.stdout
    summary = _check_run(rc, stdout, stderr, out)
    moves, plans, _ = _log(out)
    assert [(x.box, x.x_m) for x in moves] == [(1, 2.3)] and "test hand" in moves[0].reason
    assert summary["world_rev"] >= 1
    assert any(p.world_rev >= 1 for p in plans)


def test_a_box_pulled_from_under_a_landing_in_flight_is_replanned_from_the_floor(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc, stdout, stderr = _finish(_start("course1", out, "--scenario", "course1_box_pulled"))
    assert rc == 0, f"{stdout}\n{stderr}"  # not a failure: the world changed under that landing
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reached_goal"], summary["failure"]
    landed = summary["jumps"][1]
    assert not landed["on_planned_surface"] and landed["z_measured"] < 0.05  # on the floor, not the box top
    _, plans, _ = _log(out)
    answer = [p for p in plans if p.first_jump == 2 and p.request_id >= 0]
    # says what changed (the tracker's noisy median: 3 m within a few mm)
    assert answer and re.search(r"world rev 1: box 0 moved 0\.700 -> (2\.99\d|3\.00\d) m", answer[0].message), answer
