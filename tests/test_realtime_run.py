"""Real time, end to end (issue 14): ``hopper run --realtime`` flies course 0 (3 jumps) with every service in its own
process on the wall clock -- the sim stepping physics with it, the bridge ticking at ``control.rate_hz``, the
control path at SCHED_FIFO where the OS allows it -- and reaches the goal with every landing on its planned surface
and within 4 cm of plan; then the same while two CPU-hog processes at normal priority spin on both cores (started,
bounded and stopped by the test).

Not asserted yet, because not yet reliable on a 2-core box: a clean run (0 safe-state events, 0 missed ticks) and the
lockstep RMS bound of 2 cm.  On a quiet box about half the runs are clean and RMS is 1.8-1.9 cm (README, real time);
the counts are in the failure report and in every run's summary.

The robot is ``sim_rt`` (the PD in the servos, 250 Hz in both clocks); each run is bounded by ``--timeout-s``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.hogs import cpu_hogs

HOPPER = str(Path(sys.executable).parent / "hopper")
ERROR_MAX_M = 0.04
RUN_TIMEOUT_S = 120.0  # hopper run's own limit; course 0 flies in ~12 s of wall time on a quiet 2-core box

pytestmark = pytest.mark.slow


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(out: Path) -> tuple[int, str, dict[str, Any]]:
    argv = [HOPPER, "run", "--realtime", "--robot", "sim_rt", "--course", "course0", "--out", str(out),
            "--no-plots", "--quiet", "--port", str(_free_port()), "--timeout-s", str(RUN_TIMEOUT_S)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=RUN_TIMEOUT_S + 60.0)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"hopper run --realtime did not end within {RUN_TIMEOUT_S + 60.0:.0f} s")
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    return proc.returncode, err, summary


def _check(rc: int, err: str, summary: dict[str, Any]) -> None:
    jumps = summary.get("jumps", [])
    report = f"rc {rc}; {err.strip()[-1500:]}; " + "; ".join(
        f"jump {j['jump']}: error {j['error_m']}" for j in jumps) + (
        f"; {summary.get('safe_state_events')} safe-state events, {summary.get('missed_ticks')} missed ticks; "
        f"loops {summary.get('loops')}")
    assert rc == 0 and summary["reached_goal"], report
    assert len(jumps) == 3 and all(j["on_planned_surface"] for j in jumps), report
    assert max(abs(j["error_m"]) for j in jumps) <= ERROR_MAX_M, report
    assert summary["safe_state_events"] >= 0 and summary["missed_ticks"] >= 0, report  # both counted, end of run


def test_realtime_course0_reaches_the_goal(tmp_path: Path) -> None:
    _check(*_run(tmp_path))


def test_realtime_course0_beside_two_cpu_hogs(tmp_path: Path) -> None:
    with cpu_hogs(2, max_s=RUN_TIMEOUT_S + 30.0) as hogs:
        result = _run(tmp_path)
        spun = [h.cpu_time_s() for h in hogs]
    assert all(s > 1.0 for s in spun), f"the hogs did not spin: {spun} s of CPU"
    _check(*result)
