"""``hopper run``'s end-of-run report (missed ticks, safe-state events, loop p50/p99 on the last line and in
summary.json) and its liveliness watch (only the services it started can fail the run)."""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from typing import Any

from hopper_cli.run import Monitor
from hopper_cli.run_summary import LoopTiming, RunSummary, final_line, loop_timings, summarize
from shared import messages as m
from shared import topics as t
from shared.mcap_io import LogRecord
from shared.realtime import DeadlineStats
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings


def _safety(kind: str, seq: int) -> LogRecord:
    ev = m.SafetyEvent(stamp_ns=seq, seq=seq, source="motor_bridge", kind=kind, reason="r", safe_state="damping",
                       hip_mode=10, knee_mode=10)
    return LogRecord(key=t.BRIDGE_EVENTS.key(), log_time_ns=seq, publish_time_ns=seq, sequence=seq,
                     payload=m.encode(ev), msg=ev)


def test_the_summary_counts_safe_state_events_from_the_log() -> None:
    recs = [_safety(k, i) for i, k in enumerate(["ready", "safe_state", "recovered", "safe_state", "shutdown"])]
    s = summarize(recs)
    assert s.safe_state_events == 2
    assert s.safety_events == {"ready": 1, "safe_state": 2, "recovered": 1, "shutdown": 1}


def _deadline_info(missed_lat_us: list[int], budget_s: float = 0.002, prefix: str = "") -> dict[str, float]:
    ds = DeadlineStats(budget_s, prefix)
    for us in missed_lat_us:
        ds.record(us * 1000)
    return ds.info()


def test_loop_timings_read_every_loop_of_every_service() -> None:
    statuses = {
        "motor_bridge": {**_deadline_info([100, 200, 3000]), "safe_entries": 0.0},
        "controller": {**_deadline_info([50, 60], prefix="answer_"), "clip_count": 0.0},
        "sim": {"missed_ticks": 4.0, "cycles": 900.0},  # an older counter without percentiles
        "planner": {"rt_fifo": 0.0},
    }
    loops = loop_timings(statuses)
    by = {(lt.service, lt.loop): lt for lt in loops}
    assert set(by) == {("motor_bridge", "loop"), ("controller", "answer"), ("sim", "tick")}
    assert by[("motor_bridge", "loop")].ticks == 3 and by[("motor_bridge", "loop")].missed == 1
    assert by[("controller", "answer")].missed == 0 and by[("controller", "answer")].p50_ms > 0.0
    assert by[("sim", "tick")].missed == 4 and math.isnan(by[("sim", "tick")].p99_ms)
    s = RunSummary()
    s.add_statuses(statuses, started=["router", "motor_bridge", "controller", "sim", "planner", "estimator"])
    assert s.missed_ticks == 5 and s.no_status == ["estimator", "router"]
    assert s.loop_p99_ms == max(lt.p99_ms for lt in loops if math.isfinite(lt.p99_ms))
    assert s.loop_p99_of == "motor_bridge/loop" and "(motor_bridge/loop)" in s.realtime_words()
    assert s.loop_p50_ms == by[("motor_bridge", "loop")].p50_ms  # both figures from that one loop
    lines = s.timing_lines()
    assert any(line.startswith("loop motor_bridge/loop: 3 ticks, 1 missed, lateness p50") for line in lines)
    assert lines[-1].startswith("no status at the end from: estimator, router")
    data = json.loads(json.dumps(s.to_json()))
    assert data["missed_ticks"] == 5 and data["loops"][0]["service"] == "controller" and "services" in data


def _clean_summary() -> RunSummary:
    s = RunSummary(reached_goal=True, rms_error_m=0.012, max_error_m=0.02)
    s.add_statuses({"motor_bridge": _deadline_info([100, 120, 900])}, started=["motor_bridge"])
    return s


def test_a_clean_run_says_zero_on_its_last_line() -> None:
    line, failed = final_line(_clean_summary(), 40.0, "out/summary.json", "out/run.mcap")
    assert not failed
    assert line.startswith("reached goal: True; landing error RMS 1.2 cm, max 2.0 cm; 0 safe-state events, "
                           "0 missed ticks, loop p50")
    assert "NOT CLEAN" not in line


def test_a_run_with_a_missed_tick_or_a_safe_state_event_says_so_on_its_last_line() -> None:
    s = _clean_summary()
    s.add_statuses({"motor_bridge": _deadline_info([100, 5000])}, started=["motor_bridge"])
    line, failed = final_line(s, 40.0, "summary.json", "run.mcap")
    assert not failed and line.startswith("NOT CLEAN (0 safe-state events, 1 missed ticks): reached goal: True")
    s = _clean_summary()
    s.safe_state_events = 3
    line, _ = final_line(s, 40.0, "summary.json", "run.mcap")
    assert line.startswith("NOT CLEAN (3 safe-state events, 0 missed ticks)")
    s.failure = "timed out after 180 s in state ?, jump 0/12"
    line, failed = final_line(s, 181.0, "summary.json", "run.mcap")
    assert failed and line.startswith("hopper run: FAILED: timed out") and "3 safe-state events, 0 missed ticks" in line


def test_a_run_without_deadline_figures_does_not_claim_zero_missed_ticks() -> None:
    s = RunSummary(reached_goal=True, rms_error_m=0.01, max_error_m=0.01)
    s.add_statuses({}, started=["motor_bridge"])
    line, _ = final_line(s, 1.0, "s.json", "r.mcap")
    assert "missed ticks not reported" in line and "0 missed ticks" not in line
    assert s.timing_lines() == ["no status at the end from: motor_bridge (their figures are not in this report)"]
    assert LoopTiming("a", "b", 1, 0).missed == 0


# --------------------------------------------------------------------------------------- watch only what you started
def test_only_a_started_service_going_away_fails_the_run() -> None:
    mon = Monitor(n_jumps=3, watched={"controller", "sim"})
    mon.on_alive("foxglove", True)
    mon.on_alive("foxglove", False)
    mon.on_alive("replay", False)
    assert not mon.finished.is_set() and mon.failure == ""
    mon.on_alive("controller", False)
    assert mon.finished.is_set() and "controller" in mon.failure


def test_viewers_come_and_go_on_the_bus_without_failing_the_run(router: ZenohSettings,
                                                                wait_until: Callable[..., Any]) -> None:
    """Real liveliness tokens: a viewer's token coming and going changes nothing; a started service's does."""
    mon = Monitor(n_jumps=3, watched={"controller"})
    seen: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_alive(name: str, alive: bool) -> None:
        with lock:
            seen.append((name, alive))
        mon.on_alive(name, alive)

    with Service("controller", router) as controller, Service("run", router) as run_svc:
        run_svc.watch_alive(on_alive)
        wait_until(lambda: ("controller", True) in seen, timeout=10.0, what="the controller's token")
        for viewer in ("foxglove", "replay"):
            with Service(viewer, router):
                wait_until(lambda v=viewer: (v, True) in seen, timeout=10.0, what=f"{viewer}'s token")
            wait_until(lambda v=viewer: (v, False) in seen, timeout=10.0, what=f"{viewer}'s token gone")
        assert mon.failure == "" and not mon.finished.is_set()
        controller.close()
        wait_until(lambda: ("controller", False) in seen, timeout=10.0, what="the controller's token gone")
    assert mon.finished.is_set() and mon.failure == "service controller died (its liveliness token is gone)"


def test_statuses_are_collected_from_the_started_services_only(router: ZenohSettings) -> None:
    from hopper_cli.run import _collect_statuses

    with Service("run", router) as run_svc, Service("estimator", router) as est, Service("foxglove", router):
        est.track(DeadlineStats(0.002))
        got = _collect_statuses(run_svc, {"estimator", "controller"}, timeouts_s=(1.0, 1.0))
    assert set(got) == {"estimator"}  # the viewer is not reported; the silent controller is simply missing
    assert got["estimator"]["deadline_ticks"] == 0.0
