"""Replay of the real robot's runs: import to MCAP, feed the estimator core, compare with ROBOT_FACTS §11.

Flights and touchdowns come from the core's own detectors (take-off ``r >= takeoff_r_m``; touchdown =
torque contact with the plan's per-jump threshold and ``r <= touchdown_r_max_m``), not from the recorded
labels.  The labels (carried by the imported JointCommands) are only the reference: every detected event
must fall on exactly the sample where the recorded phase switched.
"""

from __future__ import annotations

import csv
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from services.estimator.import_csv import import_run
from services.estimator.replay import ReplayResult, replay
from shared import topics
from shared.config import load_robot
from shared.mcap_io import read_messages

ROBOT = load_robot()
LANDING_X_M = (0.647, 0.985, 1.739, 2.380, 3.043, 3.724, 4.231, 4.851, 5.611, 5.906, 6.718, 7.248)  # §11
FINAL_FOOT_X_M = 7.2625


def switches(log: Path, to: str, frm: str) -> list[int]:
    """Samples where the recorded phase (state label of the command computed from that sample) went frm -> to."""
    labels = [c.state for c in sorted(read_messages(log, topics.JOINT_COMMAND.key()), key=lambda c: c.source_seq)]
    return [n for n in range(1, len(labels)) if labels[n] == to and labels[n - 1] == frm]


def imported(shared_dir: Path, tmp_path: Path, run: str) -> Path:
    runs = shared_dir / "data" / "thesis_runs"
    out = tmp_path / f"{run}.mcap"
    import_run(runs / run, out, plans_path=runs / "plans.json")
    return out


@pytest.fixture
def full_run(shared_dir: Path, tmp_path: Path) -> tuple[Path, ReplayResult]:
    log = imported(shared_dir, tmp_path, "full_run")
    return log, replay(ROBOT, log)


def test_full_run_flights_touchdowns_and_landings(full_run: tuple[Path, ReplayResult]) -> None:
    log, res = full_run
    n_states = len(read_messages(log, topics.JOINT_STATE.key()))
    assert len(res.estimates) == n_states == res.counts["samples"] and res.counts["invalid"] == 0
    assert len(res.takeoffs) == 12 and len(res.touchdowns) == 12
    n_rows = n_states  # commands beyond the encoder rows come from the last second of record.csv only
    assert [e.seq for e in res.takeoffs] == [n for n in switches(log, "FLIGHT", "EXERTION") if n < n_rows]
    assert [e.seq for e in res.touchdowns] == [n for n in switches(log, "TOUCHDOWN", "FLIGHT") if n < n_rows]
    for k, (est, ref) in enumerate(zip(res.touchdowns, LANDING_X_M), start=1):
        assert abs(est.foot_x_m - ref) <= 1e-3, f"jump {k}: landing x {est.foot_x_m:.4f} m vs {ref} m"
        assert est.contact and est.r_m <= ROBOT.triggers.touchdown_r_max_m
    assert abs(res.estimates[-1].foot_x_m - FINAL_FOOT_X_M) <= 1e-3
    assert res.estimates[0].foot_x_m == pytest.approx(-0.0003, abs=1e-4)


def test_per_jump_threshold_matters_on_the_exact_0_2_m_climb(shared_dir: Path, tmp_path: Path) -> None:
    """Course 1 jump 2 climbs exactly 0.2 m and ran with 1.0 Nm; the 0.5 Nm climb threshold detects it too early."""
    log = imported(shared_dir, tmp_path, "self_middle_v7")
    logged = switches(log, "TOUCHDOWN", "FLIGHT")
    assert [e.seq for e in replay(ROBOT, log).touchdowns] == logged[:3]
    lower = dataclasses.replace(ROBOT, contact=dataclasses.replace(ROBOT.contact, climb_height_m=0.19))
    got = [e.seq for e in replay(lower, log).touchdowns]
    assert got[1] < logged[1] and got[0] == logged[0] and got[2] == logged[2]


@pytest.mark.parametrize("run", ["self_short_v2", "self_middle_v7"])
def test_short_courses_touch_down_on_the_logged_samples(shared_dir: Path, tmp_path: Path, run: str) -> None:
    log = imported(shared_dir, tmp_path, run)
    res = replay(ROBOT, log)
    n_states = len(res.estimates)
    assert [e.seq for e in res.touchdowns] == [n for n in switches(log, "TOUCHDOWN", "FLIGHT") if n < n_states]
    assert len(res.touchdowns) == len(res.takeoffs) == 3


def test_replay_cli_writes_one_row_per_sample(full_run: tuple[Path, ReplayResult], tmp_path: Path) -> None:
    log, res = full_run
    out = tmp_path / "foot.csv"
    proc = subprocess.run([sys.executable, "-m", "hopper_cli.main", "replay-estimator", str(log), "-o", str(out)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "12 touchdowns" in proc.stdout
    with out.open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["stamp_ns", "foot_x", "foot_z", "hip_z", "contact"]
    assert len(rows) - 1 == len(res.estimates)
    assert [int(r[0]) for r in rows[1:]] == [e.stamp_ns for e in res.estimates]
    last = rows[-1]
    assert abs(float(last[1]) - FINAL_FOOT_X_M) <= 1e-3 and last[4] in ("0", "1")
    assert sum(int(r[4]) for r in rows[1:]) == sum(e.contact for e in res.estimates)


def test_replay_cli_rejects_a_broken_log(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap")
    proc = subprocess.run([sys.executable, "-m", "hopper_cli.main", "replay-estimator", str(bad), "-o",
                           str(tmp_path / "o.csv")], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2 and "cannot read log" in proc.stderr and "Traceback" not in proc.stderr
