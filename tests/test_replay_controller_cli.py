"""``hopper replay-controller`` takes the backflip mode from the log's Plan and exits non-zero on any mismatch."""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest
from conftest import SHARED_DIR

from hopper_cli.main import main as hopper
from services.estimator.import_csv import import_run
from shared import messages as m
from shared import topics as t
from shared.mcap_io import read_messages


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not SHARED_DIR.is_dir():
        pytest.skip(f"reference data not available: {SHARED_DIR}")
    runs = SHARED_DIR / "data" / "thesis_runs"
    out = tmp_path_factory.mktemp("replay") / "full_run.mcap"
    import_run(runs / "full_run", out, plans_path=runs / "plans.json")
    return out


def test_the_imported_plan_carries_the_backflip(full_run: Path) -> None:
    plans = read_messages(full_run, t.PLAN.key())
    assert plans and all(p.backflip for p in plans)


def test_replay_takes_the_backflip_from_the_plan_and_matches(full_run: Path, capsys: pytest.CaptureFixture[str]
                                                             ) -> None:
    assert hopper(["replay-controller", str(full_run)]) == 0
    out = capsys.readouterr().out
    assert "phase mismatches: 0" in out and "backflip on: MATCH" in out


def test_replay_mismatch_exits_1(full_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert hopper(["replay-controller", str(full_run), "--no-backflip"]) == 1
    out = capsys.readouterr().out
    assert "MISMATCH" in out and "phase mismatches: 0" not in out
    assert hopper(["replay-controller", str(full_run), "--no-backflip", "--json"]) == 1
    assert '"match": false' in capsys.readouterr().out


def test_a_plan_without_the_flag_decodes_as_no_backflip() -> None:
    plan = m.Plan(stamp_ns=1, seq=0, plan_id=1, course_name="c", status="optimal", objective_s=1.0, bound_s=1.0,
                  gap=0.0, solve_time_s=0.1, start_x_m=0.0, start_z_m=0.0, first_jump=0, jumps=(), message="",
                  backflip=True)
    wire = msgpack.unpackb(m.encode(plan))
    del wire["backflip"]  # a log written before the field existed
    assert m.decode(msgpack.packb(wire), m.Plan).backflip is False
    assert m.decode(m.encode(plan), m.Plan).backflip is True
