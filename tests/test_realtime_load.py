"""Real time under load: a SCHED_FIFO loop keeps its deadlines beside CPU hogs at normal priority on every core.

Asserts the thread's policy and its missed-deadline count (behaviour), never wall-clock speed.  The same loop at
normal priority is measured beside the same hogs and printed for the report, not asserted (on a quiet machine it may
keep a 10 ms deadline too).  The hogs are bounded (they exit by themselves) and stopped by the test.  Skipped, with
the reason, where the OS refuses SCHED_FIFO.
"""

from __future__ import annotations

import os
import threading

import pytest
from hogs import cpu_hogs

from shared import realtime
from shared.realtime import RateKeeper

# 100 Hz: a 10 ms slot.  This 2-vCPU VM stalls even a SCHED_FIFO thread now and then (1-7.3 ms measured with a load
# average of 11-17 from other jobs, partly host steal): at 500 Hz one run in five missed a slot that way, hogs or
# not (bench/realtime.py shows the 500 Hz / 1 kHz figures).  A normal-priority loop beside the hogs stalls 4-43 ms.
RATE_HZ = 100.0
TICKS = 200  # 2 s
RT_PRIORITY = 60  # above the services' (52-54), so a hopper stack running beside this test does not preempt it


def _loop(priority: int | None, out: dict[str, object]) -> None:
    """A rate-kept loop on this thread (SCHED_FIFO at ``priority``, or normal when None)."""
    try:
        if priority is not None:
            realtime.LinuxSched().set_fifo(threading.get_native_id(), priority)
        rk = RateKeeper(RATE_HZ)
        acc = 0
        for _ in range(TICKS):
            rk.wait()
            acc += sum(range(200))  # a little work per tick (~10 us)
        out["info"] = rk.stats.info()
        out["policy"] = os.sched_getscheduler(0)
    except BaseException as exc:  # reported to the test thread
        out["error"] = exc


def _run(priority: int | None) -> dict[str, float]:
    out: dict[str, object] = {}
    th = threading.Thread(target=_loop, args=(priority, out), name="rt-loop")
    th.start()
    th.join(60.0)
    assert not th.is_alive(), "the loop did not finish"
    if "error" in out:
        raise out["error"]  # type: ignore[misc]
    if priority is not None:
        assert out["policy"] == os.SCHED_FIFO
    info = out["info"]
    assert isinstance(info, dict)
    return info


def test_hogs_spin_bounded_and_stop() -> None:
    with cpu_hogs(2, max_s=20.0) as hogs:
        assert len(hogs) == 2 and all(h.popen.poll() is None for h in hogs)
        assert all(os.sched_getscheduler(h.popen.pid) == os.SCHED_OTHER for h in hogs)
        pids = [h.popen.pid for h in hogs]
    assert all(h.popen.poll() is not None for h in hogs), pids
    with cpu_hogs(1, max_s=0.2) as hogs:  # the bound: it ends by itself
        assert hogs[0].popen.wait(20.0) == 0


def test_a_fifo_loop_keeps_its_deadlines_beside_two_cpu_hogs() -> None:
    why = realtime.probe_fifo(RT_PRIORITY)
    if why:
        pytest.skip(f"SCHED_FIFO refused here ({why}): the real-time-under-load case needs root or an RT budget")
    with cpu_hogs(2, max_s=60.0) as hogs:
        before = [h.cpu_time_s() for h in hogs]
        rt = _run(RT_PRIORITY)
        normal = _run(None)  # for the report only: a normal-priority loop's figures beside the same hogs
        spent = [h.cpu_time_s() - b for h, b in zip(hogs, before)]
    print(f"\nbeside 2 hogs, {TICKS} ticks at {RATE_HZ:.0f} Hz: FIFO {RT_PRIORITY}: "
          f"missed {rt['deadline_missed']:.0f}, lateness p50 {rt['lateness_p50_ms']:.3f} ms "
          f"p99 {rt['lateness_p99_ms']:.3f} ms max "
          f"{rt['lateness_max_ms']:.3f} ms; normal: missed {normal['deadline_missed']:.0f}, p99 "
          f"{normal['lateness_p99_ms']:.3f} ms max {normal['lateness_max_ms']:.3f} ms; hog CPU s {spent}")
    assert all(s > 0.0 for s in spent), f"the hogs did not run: {spent}"  # the load was there
    assert rt["deadline_ticks"] == TICKS
    assert rt["deadline_missed"] == 0, rt
