"""shared/realtime.py and shared/stats.py: process setup against a fake OS, the rate keeper and the deadline
accounting on an injected clock (nothing here sleeps)."""

from __future__ import annotations

import errno
import gc
import math
import random
import statistics

import pytest

from shared import realtime
from shared.errors import ConfigError
from shared.realtime import DeadlineStats, ProcessSettings, RateKeeper, configure_process
from shared.stats import Histogram, percentile, percentiles, summarize
from shared.typed_config import build


# --------------------------------------------------------------------------------------- stats
def test_percentile_matches_numpy_linear_convention() -> None:
    xs = [5.0, 1.0, 4.0, 2.0, 3.0, 10.0]
    assert percentile(xs, 0.5) == statistics.median(xs)
    q = statistics.quantiles(xs, n=100, method="inclusive")
    assert percentiles(xs, (0.01, 0.99)) == pytest.approx([q[0], q[98]])
    assert percentile(xs, 0.0) == 1.0 and percentile(xs, 1.0) == 10.0
    assert math.isnan(percentile([], 0.5))
    with pytest.raises(ValueError, match=r"1\.5"):
        percentile(xs, 1.5)


def test_summarize() -> None:
    s = summarize([1.0, 2.0, 3.0])
    assert (s.n, s.mean, s.p50, s.max) == (3, 2.0, 2.0, 3.0)
    assert s.scaled(1e3).max == 3000.0
    assert summarize([]).n == 0 and math.isnan(summarize([]).p99)


def test_histogram_percentiles_within_3_percent_and_exact_extremes() -> None:
    rng = random.Random(7)
    xs = [int(rng.lognormvariate(12.0, 1.0)) for _ in range(20000)]  # ~160 us typical, ns
    h = Histogram()
    h.record_many(xs)
    assert h.count == len(xs) and h.max == max(xs) and h.min == min(xs)
    for q in (0.5, 0.9, 0.99):
        exact = percentile(xs, q)
        assert h.percentile(q) == pytest.approx(exact, rel=0.035)
    assert h.percentile(1.0) == max(xs) and h.percentile(0.0) == min(xs)
    small = Histogram()
    small.record_many([0, 1, 2, 3, 31])
    assert small.percentiles((0.0, 0.5, 1.0)) == [0.0, 2.0, 31.0]  # below 32 every value has its own bucket
    assert math.isnan(Histogram().percentile(0.5))


# --------------------------------------------------------------------------------------- deadlines
class FakeClock:
    """Monotonic ns that only moves when told to (or when the rate keeper sleeps)."""

    def __init__(self) -> None:
        self.now = 1_000_000_000
        self.slept: list[int] = []
        self.oversleep = 0

    def __call__(self) -> int:
        return self.now

    def sleep(self, ns: int) -> None:
        self.slept.append(ns)
        self.now += ns + self.oversleep


def test_rate_keeper_sleeps_to_each_slot_and_counts_no_miss_when_on_time() -> None:
    clk = FakeClock()
    rk = RateKeeper(500.0, clock=clk, sleep=clk.sleep)
    assert rk.wait() == 0  # anchors, returns at once
    t0 = clk.now
    for k in range(1, 11):
        clk.now += 300_000  # 0.3 ms of work
        assert rk.wait() == 0
        assert clk.now == t0 + k * 2_000_000  # woke exactly at the slot
    assert clk.slept == [1_700_000] * 10
    info = rk.stats.info()
    assert info["deadline_ticks"] == 11 and info["deadline_missed"] == 0 and info["lateness_max_ms"] == 0.0


def test_rate_keeper_counts_and_skips_missed_slots_without_bursting() -> None:
    clk = FakeClock()
    rk = RateKeeper(1000.0, clock=clk, sleep=clk.sleep)
    rk.wait()
    t0 = clk.now
    clk.now += 3_500_000  # a 3.5 ms stall: the slots at +1, +2 and +3 ms began with no tick started in them
    assert rk.wait() == 2  # this tick (due at +1 ms) starts 2.5 ms late: it missed 2 whole slots
    assert clk.slept == []  # a late tick runs at once
    assert rk.next_ns == t0 + 4_000_000  # the next slot still ahead, not the three it lost
    assert rk.wait() == 0 and clk.now == t0 + 4_000_000
    info = rk.stats.info()
    assert info["deadline_missed"] == 2 and info["deadline_ticks"] == 3
    assert info["lateness_max_ms"] == pytest.approx(2.5)


def test_rate_keeper_late_wakeup_within_its_slot_is_lateness_not_a_miss() -> None:
    clk = FakeClock()
    clk.oversleep = 400_000  # the OS wakes us 0.4 ms late every time
    rk = RateKeeper(500.0, clock=clk, sleep=clk.sleep)
    rk.wait()
    for _ in range(100):
        rk.wait()
    info = rk.stats.info()
    assert info["deadline_missed"] == 0
    assert info["lateness_p50_ms"] == pytest.approx(0.4, rel=0.04)
    assert info["lateness_p99_ms"] == pytest.approx(0.4, rel=0.04)


def test_rate_keeper_rearms_an_early_return_and_honours_stop() -> None:
    clk = FakeClock()
    naps: list[int] = []

    def short_sleep(ns: int) -> None:  # returns after half the time asked
        naps.append(ns)
        clk.now += ns // 2 + 1

    rk = RateKeeper(100.0, clock=clk, sleep=short_sleep)
    rk.wait()
    t0 = clk.now
    rk.wait()
    assert clk.now >= t0 + 10_000_000 and len(naps) > 1
    import threading
    stop = threading.Event()
    stop.set()
    rk2 = RateKeeper(1.0, stop=stop)  # a 1 s period: a set stop ends the wait at once
    rk2.wait()
    assert rk2.wait() == 0 and rk2.stats.ticks == 1


def test_rate_keeper_halves_for_a_loop_that_sleeps_its_own_way() -> None:
    clk = FakeClock()
    rk = RateKeeper(500.0, clock=clk)
    assert rk.remaining_ns() == 0 and rk.tick() == 0  # anchors
    t0 = clk.now
    clk.now += 500_000
    assert rk.remaining_ns() == 1_500_000
    clk.now = t0 + 2_000_000 + 100_000  # woke 0.1 ms after the slot
    assert rk.tick() == 0 and rk.lateness_ns == 100_000
    clk.now = t0 + 4_000_000 - 50_000  # an early start (a sleep that returned early) is on time
    assert rk.tick() == 0 and rk.lateness_ns == 0 and rk.next_ns == t0 + 6_000_000
    clk.now = t0 + 12_500_000  # due at +6 ms: 6.5 ms late, 3 slots lost
    assert rk.tick() == 3 and rk.next_ns == t0 + 14_000_000
    rk.reset()
    assert rk.remaining_ns() == 0 and rk.tick() == 0 and rk.next_ns == clk.now + 2_000_000
    assert rk.stats.missed == 3 and rk.stats.ticks == 5


def test_rate_keeper_wait_async_sleeps_on_the_event_loop_then_ticks() -> None:
    import asyncio
    clk = FakeClock()
    rk = RateKeeper(100.0, clock=clk, sleep=clk.sleep)
    naps: list[float] = []

    async def fake_asleep(s: float) -> None:
        naps.append(s)
        clk.now += round(s * 1e9)

    async def main() -> list[int]:
        return [await rk.wait_async(fake_asleep) for _ in range(3)]

    assert asyncio.run(main()) == [0, 0, 0]
    assert naps == [pytest.approx(0.009)] * 2 and clk.slept == [1_000_000] * 2  # bulk on the loop, rest blocking
    assert rk.stats.info()["lateness_max_ms"] == 0.0


def test_deadline_stats_for_an_event_driven_loop() -> None:
    ds = DeadlineStats(budget_s=0.002, prefix="answer_")
    for lat_us in (100, 150, 120, 2500, 130):
        ds.since(1_000_000, now_ns=1_000_000 + lat_us * 1000)
    info = ds.info()
    assert info["answer_deadline_ticks"] == 5 and info["answer_deadline_missed"] == 1
    assert info["answer_lateness_max_ms"] == pytest.approx(2.5)
    assert info["answer_lateness_p50_ms"] == pytest.approx(0.13, rel=0.04)
    assert ds.record(5, missed=3) == 3 and ds.missed == 4
    with pytest.raises(ValueError):
        DeadlineStats(0.0)
    # no tick yet: counts only, no NaN percentiles (a ServiceStatus carries finite values only)
    assert DeadlineStats(0.002).info() == {"deadline_ticks": 0.0, "deadline_missed": 0.0}


# --------------------------------------------------------------------------------------- process setup
class FakeSched:
    def __init__(self, refuse: set[str] | None = None, cpus: set[int] | None = None) -> None:
        self.refuse = refuse or set()
        self.cpus = cpus or {0, 1}
        self.calls: list[tuple[str, int, object]] = []

    def threads(self) -> list[int]:
        return [101, 102, 103]

    def _do(self, what: str, tid: int, arg: object) -> None:
        if what in self.refuse:
            raise PermissionError(errno.EPERM, "Operation not permitted")
        self.calls.append((what, tid, arg))

    def set_fifo(self, tid: int, priority: int) -> None:
        self._do("fifo", tid, priority)

    def set_normal(self, tid: int, nice: int) -> None:
        self._do("normal", tid, nice)

    def set_affinity(self, tid: int, cpus: set[int]) -> None:
        self._do("affinity", tid, cpus)

    def available_cpus(self) -> set[int]:
        return self.cpus


@pytest.fixture
def gc_restored() -> object:
    was = gc.isenabled()
    yield None
    if was:
        gc.enable()
    realtime._state.clear()


def test_configure_applies_fifo_affinity_and_gc_to_every_thread(gc_restored: object) -> None:
    sched = FakeSched()
    warnings: list[str] = []
    rep = configure_process("controller", ProcessSettings(policy="fifo", priority=51, cpus=(1,), gc="frozen"),
                            sched=sched, warn=warnings.append)
    assert warnings == [] and rep.refused == [] and rep.fifo and rep.threads == 3
    assert [c for c in sched.calls if c[0] == "fifo"] == [("fifo", t, 51) for t in (101, 102, 103)]
    assert [c for c in sched.calls if c[0] == "affinity"] == [("affinity", t, {1}) for t in (101, 102, 103)]
    assert not gc.isenabled()
    info = realtime.process_info()
    assert info["rt_fifo"] == 1.0 and info["rt_priority"] == 51.0 and info["gc_disabled"] == 1.0
    realtime.finish_startup()
    assert gc.get_freeze_count() > 0
    gc.unfreeze()


def test_refused_rt_gives_one_warning_line_and_goes_on(gc_restored: object) -> None:
    sched = FakeSched(refuse={"fifo", "affinity"}, cpus={0, 1})
    warnings: list[str] = []
    rep = configure_process("motor_bridge", ProcessSettings(policy="fifo", priority=53, cpus=(0,), gc="frozen"),
                            sched=sched, warn=warnings.append)
    assert len(warnings) == 1
    assert "motor_bridge" in warnings[0] and "SCHED_FIFO 53: EPERM" in warnings[0] and "cpus [0]" in warnings[0]
    assert not rep.fifo and rep.gc_disabled  # the rest still applies
    assert realtime.process_info()["rt_fifo"] == 0.0 and realtime.process_info()["rt_refused"] == 2.0


def test_normal_policy_sets_nice_and_keeps_gc(gc_restored: object) -> None:
    gc.enable()
    sched = FakeSched()
    rep = configure_process("planner", ProcessSettings(policy="normal", nice=10), sched=sched, warn=print)
    assert sched.calls == [("normal", t, 10) for t in (101, 102, 103)] and gc.isenabled() and not rep.fifo
    rep = configure_process("planner", ProcessSettings(cpus=(7,)), sched=sched, warn=lambda s: None)
    assert rep.refused == ["cpus [7]: none available (this machine has [0, 1])"]


def test_an_os_without_sched_calls_warns_once_and_keeps_the_gc_policy(gc_restored: object,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    monkeypatch.delattr(os, "sched_setscheduler")
    warnings: list[str] = []
    rep = configure_process("sim", ProcessSettings(policy="fifo", priority=53, gc="frozen"), warn=warnings.append)
    assert len(warnings) == 1 and "SCHED_FIFO: not available" in warnings[0]
    assert not rep.fifo and rep.gc_disabled and not gc.isenabled() and rep.applied == ["gc disabled"]


def test_process_settings_validation_names_the_field() -> None:
    with pytest.raises(ConfigError, match="priority"):
        build(ProcessSettings, {"policy": "fifo", "priority": 0})
    with pytest.raises(ConfigError, match="priority"):
        build(ProcessSettings, {"policy": "fifo", "priority": 100})
    with pytest.raises(ConfigError, match="nice"):
        build(ProcessSettings, {"policy": "fifo", "priority": 50, "nice": 5})
    with pytest.raises(ConfigError, match="cpus"):
        build(ProcessSettings, {"cpus": [1, 1]})
    with pytest.raises(ConfigError, match="policy"):
        build(ProcessSettings, {"policy": "rr"})
    assert build(ProcessSettings, {"policy": "fifo", "priority": 50}).priority == 50


def test_linux_sched_really_applies_fifo_to_a_thread_or_is_refused_cleanly() -> None:
    """The real OS calls on a thread of our own (as root here SCHED_FIFO works; elsewhere EPERM is reported)."""
    import os
    import threading
    result: dict[str, object] = {}
    go = threading.Event()
    done = threading.Event()

    def worker() -> None:
        result["tid"] = threading.get_native_id()
        go.set()
        done.wait(10.0)

    th = threading.Thread(target=worker)
    th.start()
    assert go.wait(10.0)
    tid = int(result["tid"])  # type: ignore[call-overload]
    try:
        try:
            realtime.LinuxSched().set_fifo(tid, 10)
        except PermissionError:
            pytest.skip("SCHED_FIFO refused here (not root / no RT budget)")
        assert os.sched_getscheduler(tid) == os.SCHED_FIFO and os.sched_getparam(tid).sched_priority == 10
        realtime.LinuxSched().set_normal(tid, 5)
        assert os.sched_getscheduler(tid) == os.SCHED_OTHER and os.getpriority(os.PRIO_PROCESS, tid) == 5
    finally:
        done.set()
        th.join(10.0)


def test_process_info_never_walks_the_frozen_heap(monkeypatch: pytest.MonkeyPatch) -> None:
    """A status query mid-run must not cost a tick: gc.get_freeze_count() walks every frozen object (5 ms in a
    service: it made every process miss the tick of the end-of-run status query), so the count is taken once, at
    finish_startup, and process_info reports that."""
    monkeypatch.setattr(realtime, "_freeze_count", [1234])

    def walk() -> int:
        raise AssertionError("process_info walked the frozen heap")

    monkeypatch.setattr(gc, "get_freeze_count", walk)
    assert realtime.process_info()["gc_frozen"] == 1234.0
