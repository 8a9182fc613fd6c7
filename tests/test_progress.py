"""hopper run's progress line: planning, then jumps done / N with sim time and state; plain lines when piped."""

from __future__ import annotations

import io
from dataclasses import dataclass

import pytest

from hopper_cli.progress import RunProgress, landed


@dataclass
class FakeMonitor:
    n_jumps: int = 3
    state: str = "STAGING"
    jump: int = 0
    foot: FakeFoot | None = None
    _adopted_id: int = -1


@dataclass
class FakeFoot:  # the two FootState fields the progress line reads
    stamp_ns: int
    foot_x_m: float


def test_landed_counts_a_jump_in_flight_as_not_done() -> None:
    assert landed("STAGING", 0) == 0 and landed("FLIGHT", 1) == 0 and landed("TOUCHDOWN", 1) == 1
    assert landed("EXERTION", 2) == 2


def test_bar_shows_planning_then_jumps_sim_time_and_state() -> None:
    mon = FakeMonitor()
    stream = io.StringIO()
    prog = RunProgress(mon, enabled=True, lockstep=True, stream=stream)
    prog.start()
    try:
        prog.refresh()
        assert "planning" in stream.getvalue()
        mon._adopted_id, mon.state, mon.jump = 1, "TOUCHDOWN", 2
        mon.foot = FakeFoot(12_300_000_000, 0.95)
        prog.refresh()
    finally:
        prog.close()
    last = stream.getvalue().replace("\r", "\n").strip().splitlines()[-1]
    assert "jumps: 2/3" in last and "sim t 12.3 s" in last and "state TOUCHDOWN" in last and "x 0.95 m" in last


def test_disabled_progress_prints_plain_lines(capsys: pytest.CaptureFixture[str]) -> None:
    prog = RunProgress(FakeMonitor(), enabled=False, lockstep=True).start()
    prog.say("jump 1/3: touchdown")
    prog.refresh()
    prog.close()
    captured = capsys.readouterr()
    assert captured.out == "jump 1/3: touchdown\n" and captured.err == ""
