"""Real-time process setup, a rate keeper and deadline accounting for the control loops.

Modelled on openpilot's ``common/realtime.py`` (``config_realtime_process``: SCHED_FIFO priority, core affinity,
garbage collector off; ``Ratekeeper``: sleep to the next frame, report lag) and on ros2_control's update loop
(``next_iteration_time += period``; an overrun skips the slots it lost instead of bursting to catch up).

Process setup (:func:`configure_process`), applied once at start-up by the service shell (``shared.service_cli``)
from the robot file's ``[realtime.<service>]`` table, to every thread the process has (Linux scheduling policy,
nice and affinity are per thread; threads started later, such as zenoh's, inherit them)::

    report = configure_process("controller", ProcessSettings(policy="fifo", priority=53, gc="frozen"))
    ...                      # imports, session, model loading
    finish_startup()         # gc.freeze(): the start-up heap is never scanned again

Where the OS refuses (not root, no RT budget: EPERM) it prints ONE warning line and goes on.

A periodic loop::

    rate = RateKeeper(500.0, stop=svc.stop_event)  # svc.track(rate) puts its figures into the ServiceStatus info
    while not svc.stop_event.is_set():
        rate.wait()                        # sleeps to the next slot; counts the slots it missed
        tick()

(an asyncio loop awaits ``rate.wait_async()``; a loop that sleeps its own way calls ``rate.remaining_ns()`` and then
``rate.tick()``).

An event-driven loop (one tick per incoming message; its deadline is a latency budget)::

    stats = DeadlineStats(budget_s=0.002)  # svc.track(stats)
    def on_state(msg):
        rx_ns = time.monotonic_ns()
        answer(msg)
        stats.record(time.monotonic_ns() - rx_ns)   # missed when over the budget

``stats.info()`` gives ``deadline_ticks``, ``deadline_missed``, ``lateness_p50_ms``, ``lateness_p99_ms`` and
``lateness_max_ms`` (the names ``hopper run``'s end-of-run report reads).  The cores take an injected clock and
sleep, so they are tested without sleeping.
"""

from __future__ import annotations

import errno
import gc
import os
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal, Protocol

from shared.errors import ConfigError
from shared.stats import Histogram

__all__ = ["CpuLatencyHold", "DeadlineStats", "ProcessSettings", "RateKeeper", "SetupReport", "configure_process",
           "finish_startup", "hold_cpu_latency", "hold_for_process", "probe_fifo", "process_info"]

# --------------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class ProcessSettings:
    """How one service process is scheduled (one ``[realtime.<service>]`` table of the robot file)."""

    # "fifo": SCHED_FIFO at ``priority`` (runs before every normal process whenever it has work);
    # "normal": the default time-sharing scheduler at ``nice``
    policy: Literal["fifo", "normal"] = "normal"
    priority: int = field(default=0, metadata={"min": 0, "max": 99})  # SCHED_FIFO priority 1..99, higher first
    nice: int = field(default=0, metadata={"min": -20, "max": 19})    # normal policy: nice, higher = yields more
    cpus: tuple[int, ...] = ()                                        # CPU affinity (CPU ids); () = any CPU
    # "frozen": garbage collector disabled at start-up and its heap frozen once up (no GC pause in a loop);
    # "enabled": Python's default (for the planner and recorder, which make cyclic garbage)
    gc: Literal["frozen", "enabled"] = "enabled"

    def validate(self) -> None:
        if self.policy == "fifo" and not 1 <= self.priority <= 99:
            raise ConfigError("priority", "a fifo process needs a priority in 1..99", self.priority)
        if self.policy == "normal" and self.priority != 0:
            raise ConfigError("priority", "only a fifo process has a priority (use nice for a normal one)",
                              self.priority)
        if self.policy == "fifo" and self.nice != 0:
            raise ConfigError("nice", "a fifo process has no nice value (use priority)", self.nice)
        if any(c < 0 for c in self.cpus) or len(set(self.cpus)) != len(self.cpus):
            raise ConfigError("cpus", "must be distinct CPU ids >= 0", list(self.cpus))


# --------------------------------------------------------------------------------------- the OS
class SchedOS(Protocol):
    """The scheduling calls :func:`configure_process` makes (``LinuxSched``, or a fake in tests)."""

    def threads(self) -> list[int]: ...
    def set_fifo(self, tid: int, priority: int) -> None: ...
    def set_normal(self, tid: int, nice: int) -> None: ...
    def set_affinity(self, tid: int, cpus: set[int]) -> None: ...
    def available_cpus(self) -> set[int]: ...


class LinuxSched:
    """The real calls (``os.sched_*`` / ``os.setpriority`` on each thread id of this process)."""

    def threads(self) -> list[int]:
        try:
            return sorted(int(t) for t in os.listdir("/proc/self/task"))
        except OSError:
            return [0]  # no /proc: the calling thread only

    def set_fifo(self, tid: int, priority: int) -> None:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))

    def set_normal(self, tid: int, nice: int) -> None:
        if os.sched_getscheduler(tid) != os.SCHED_OTHER:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, tid, nice)  # Linux: PRIO_PROCESS with a thread id sets that thread

    def set_affinity(self, tid: int, cpus: set[int]) -> None:
        os.sched_setaffinity(tid, cpus)

    def available_cpus(self) -> set[int]:
        return set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))


@dataclass
class SetupReport:
    """What :func:`configure_process` applied and what the OS refused."""

    service: str
    settings: ProcessSettings
    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)
    threads: int = 0
    gc_disabled: bool = False
    skipped: str = ""  # why nothing was applied (settings disabled), "" otherwise

    @property
    def fifo(self) -> bool:
        return self.settings.policy == "fifo" and not any(r.startswith("SCHED_FIFO") for r in self.refused)

    def warning(self) -> str:
        """The one warning line for what was refused ("" if nothing was)."""
        if not self.refused:
            return ""
        return (f"{self.service}: warning: real-time setup refused ({'; '.join(self.refused)}); "
                f"running with the OS defaults for it (needs root or an RT budget: ulimit -r, "
                f"/proc/sys/kernel/sched_rt_runtime_us)")


_state: dict[str, SetupReport] = {}  # this process's report (one process = one service)
_freeze_count = [0]  # objects frozen by finish_startup (gc.get_freeze_count() is O(heap), too slow for a status)


def _why(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno or 0, "error")
    return f"{name} {exc.strerror}" if exc.strerror else name


def configure_process(service: str, settings: ProcessSettings, sched: SchedOS | None = None,
                      warn: Callable[[str], None] | None = None) -> SetupReport:
    """Apply ``settings`` to every thread of this process; warn in ONE line about what the OS refused; never raise
    for a refusal.  The garbage collector is disabled now (policy ``frozen``); :func:`finish_startup` freezes it."""
    report = SetupReport(service, settings)
    if sched is None and not hasattr(os, "sched_setscheduler"):  # not Linux: only the gc policy applies
        report.refused.append(f"{'SCHED_FIFO' if settings.policy == 'fifo' else 'scheduling'}: "
                              f"not available on {sys.platform}")
    else:
        _schedule(report, sched or LinuxSched())
    if settings.gc == "frozen":
        gc.disable()
        report.gc_disabled = True
        report.applied.append("gc disabled")
    line = report.warning()
    if line:
        (warn or _stderr)(line)
    _state["report"] = report
    return report


def _schedule(report: SetupReport, osapi: SchedOS) -> None:
    """Affinity and policy for every thread of this process, into ``report``."""
    settings = report.settings
    tids = osapi.threads()
    report.threads = len(tids)

    def each(what: str, fn: Callable[[int], None]) -> None:
        errors = []
        for tid in tids:
            try:
                fn(tid)
            except ProcessLookupError:
                continue  # the thread ended meanwhile
            except OSError as exc:
                errors.append(exc)
        if errors:
            report.refused.append(f"{what}: {_why(errors[0])}")
        else:
            report.applied.append(what)

    if settings.cpus:
        cpus = set(settings.cpus) & osapi.available_cpus()
        if cpus:
            each(f"cpus {sorted(cpus)}", lambda tid: osapi.set_affinity(tid, cpus))
        else:
            report.refused.append(f"cpus {list(settings.cpus)}: none available (this machine has "
                                  f"{sorted(osapi.available_cpus())})")
    if settings.policy == "fifo":
        each(f"SCHED_FIFO {settings.priority}", lambda tid: osapi.set_fifo(tid, settings.priority))
    else:
        each(f"nice {settings.nice}", lambda tid: osapi.set_normal(tid, settings.nice))


def skip_process_setup(service: str, why: str) -> SetupReport:
    """Record that this process keeps the OS defaults (``realtime.enabled = false``, lockstep)."""
    report = SetupReport(service, ProcessSettings(), skipped=why)
    _state["report"] = report
    return report


# --------------------------------------------------------------------------------------- wake-up latency
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"  # the kernel's PM QoS request for every CPU's wake-up latency (µs, s32)


class CpuLatencyHold:
    """One open PM QoS request (``/dev/cpu_dma_latency``): while the file is open the kernel keeps every CPU in idle
    states that wake within ``latency_us`` (0: the polling idle loop, no halt); closing it ends the request.  This is
    what ``cyclictest`` does by default.  On this 2-vCPU VM a halted vCPU took 0.1-1 ms and more to wake for a
    message: a zenoh round trip through the router was p50 828 / p99 5677 us, and 185 / 471 us with the request held
    (bench/transport.py, same minute); the lockstep course 1 took 22 s of wall time, and 12.6 s held."""

    def __init__(self, latency_us: int, fd: int | None, refused: str) -> None:
        self.latency_us, self._fd, self.refused = latency_us, fd, refused

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CpuLatencyHold:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def hold_cpu_latency(latency_us: int, who: str, path: str = CPU_LATENCY_DEVICE,
                     warn: Callable[[str], None] | None = None) -> CpuLatencyHold:
    """Ask that no CPU sleeps deeper than ``latency_us`` (µs) to wake, until the hold is closed or this process ends;
    ``latency_us`` < 0 asks nothing.  A refusal (not root, no such device) is ONE warning line, never an error."""
    if latency_us < 0:
        return CpuLatencyHold(latency_us, None, "")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        hold = CpuLatencyHold(latency_us, None, f"{path}: {_why(exc)}")
    else:
        try:
            os.write(fd, latency_us.to_bytes(4, sys.byteorder, signed=True))  # the kernel reads a native s32
        except OSError as exc:
            os.close(fd)
            hold = CpuLatencyHold(latency_us, None, f"{path}: {_why(exc)}")
        else:
            return CpuLatencyHold(latency_us, fd, "")
    (warn or _stderr)(f"{who}: warning: CPU wake-up latency request ({latency_us} us) refused ({hold.refused}); "
                      "idle CPUs may take a millisecond or more to wake for a message (needs root)")
    return hold


def hold_for_process(latency_us: int, who: str, path: str = CPU_LATENCY_DEVICE,
                     warn: Callable[[str], None] | None = None) -> CpuLatencyHold:
    """:func:`hold_cpu_latency` for the rest of this process's life (shown in :func:`process_info`)."""
    hold = hold_cpu_latency(latency_us, who, path, warn)
    old = _latency.get("hold")
    _latency["hold"] = hold
    if old is not None:
        old.close()
    return hold


_latency: dict[str, CpuLatencyHold] = {}


def probe_fifo(priority: int = 1) -> str:
    """Whether this process may use SCHED_FIFO at ``priority``: "" if so, else the OS's reason (tried on a
    throw-away thread, so nothing here changes)."""
    if not hasattr(os, "sched_setscheduler"):
        return "no SCHED_FIFO on this OS"
    out: list[str] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError as exc:
            out.append(_why(exc))

    th = threading.Thread(target=attempt, name="rt-probe")
    th.start()
    th.join()
    return out[0] if out else ""


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def finish_startup() -> None:
    """Once the process is up: with the ``frozen`` gc policy, collect once and freeze the start-up heap (later
    explicit collections skip it).  No-op otherwise; idempotent."""
    report = _state.get("report")
    if report is not None and report.gc_disabled and not _state.get("frozen"):
        gc.collect()
        gc.freeze()
        _state["frozen"] = report
        _freeze_count[0] = gc.get_freeze_count()  # O(frozen objects): ~5 ms, so counted once, here


def process_info() -> dict[str, float]:
    """This process's scheduling for its ServiceStatus info: ``rt_fifo`` (1 = SCHED_FIFO in force),
    ``rt_priority``, ``rt_refused`` (refusals at start-up), ``cpu_latency_us`` (the CPU wake-up latency this process
    holds, -1 none), ``gc_disabled``, ``gc_pending`` (objects allocated and not freed since the last collection: a
    leak shows as growth), ``gc_frozen`` (objects frozen after start-up)."""
    report = _state.get("report")
    hold = _latency.get("hold")
    out = {"gc_disabled": float(not gc.isenabled()), "gc_pending": float(gc.get_count()[0]),
           "cpu_latency_us": float(hold.latency_us if hold is not None and hold.held else -1),
           "gc_frozen": float(_freeze_count[0])}  # gc.get_freeze_count() walks the heap: 5 ms
    if report is not None:
        out.update(rt_fifo=float(report.fifo), rt_priority=float(report.settings.priority if report.fifo else 0),
                   rt_refused=float(len(report.refused)))
    return out


# --------------------------------------------------------------------------------------- deadlines
class DeadlineStats:
    """Deadline accounting of one loop: every tick's latency (ns) against its budget.

    ``record(latency_ns)`` counts the tick, adds the latency to a streaming histogram (p50/p99, exact max) and
    counts a missed deadline when the latency exceeds ``budget_s`` (or ``missed`` ticks if given).  Thread-safe:
    one loop records, a status query reads :meth:`info`."""

    def __init__(self, budget_s: float, prefix: str = "") -> None:
        if not budget_s > 0.0:
            raise ValueError(f"budget_s must be > 0, got {budget_s!r}")
        self.budget_ns = round(budget_s * 1e9)
        self.prefix = prefix
        self.hist = Histogram()
        self.missed = 0

    @property
    def ticks(self) -> int:
        return self.hist.count

    def record(self, latency_ns: int, missed: int | None = None) -> int:
        """Account one tick; returns the deadlines it missed (0 or more)."""
        n = (1 if latency_ns > self.budget_ns else 0) if missed is None else missed
        self.hist.record(latency_ns)
        self.missed += n
        return n

    def since(self, t_ref_ns: int, now_ns: int | None = None) -> int:
        """Account a tick that answered an event received at ``t_ref_ns`` (monotonic ns; ``now_ns`` default now)."""
        return self.record((time.monotonic_ns() if now_ns is None else now_ns) - t_ref_ns)

    def info(self) -> dict[str, float]:
        """Ticks and missed deadlines; the lateness percentiles (ms) once there is a tick (status values are finite:
        no NaN on the wire)."""
        s = self.hist.summary()
        p = self.prefix
        out = {f"{p}deadline_ticks": float(s.n), f"{p}deadline_missed": float(self.missed)}
        if s.n:
            out.update({f"{p}lateness_p50_ms": s.p50 * 1e-6, f"{p}lateness_p99_ms": s.p99 * 1e-6,
                        f"{p}lateness_max_ms": s.max * 1e-6})
        return out


def _sleep_ns(ns: int) -> None:
    time.sleep(ns * 1e-9)


class RateKeeper:
    """Keeps a loop at ``rate_hz``: :meth:`wait` sleeps to the next slot ``t0 + k / rate_hz``.

    The lateness of each wake-up (actual start minus its slot) goes to :attr:`stats`.  A tick that starts a whole
    period or more after its slot has missed that slot: the missed slots are counted and skipped (the next slot is
    the next one still ahead), never made up in a burst.  The first :meth:`wait` anchors the schedule and returns at
    once.  ``clock`` (monotonic ns) and ``sleep`` (ns) are injectable; ``sleep`` may return early (it is re-armed)
    and, when ``stop`` is given, waits on it instead (a set stop event ends :meth:`wait` at once).

    A loop that sleeps its own way (asyncio, a condition) uses the two halves::

        await asyncio.sleep(rate.remaining_ns() * 1e-9)   # or: await rate.wait_async()
        missed = rate.tick()                              # account this tick's start
    """

    def __init__(self, rate_hz: float, clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[int], None] = _sleep_ns, stop: threading.Event | None = None,
                 prefix: str = "") -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.period_ns = round(1e9 / rate_hz)
        self.stats = DeadlineStats(self.period_ns * 1e-9, prefix)
        self._clock = clock
        self._sleep = sleep
        self._stop = stop
        self._next_ns: int | None = None
        self.frame = 0
        self.lateness_ns = 0   # of the last tick's start

    @property
    def next_ns(self) -> int | None:
        """The slot the next tick is due at (None before the first)."""
        return self._next_ns

    def remaining_ns(self, now_ns: int | None = None) -> int:
        """Time to the next slot (<= 0: due or late; 0 before the first tick)."""
        if self._next_ns is None:
            return 0
        return self._next_ns - (self._clock() if now_ns is None else now_ns)

    def tick(self, now_ns: int | None = None) -> int:
        """Account the start of a tick at ``now_ns`` (default the clock); returns the slots it missed."""
        now = self._clock() if now_ns is None else now_ns
        if self._next_ns is None:
            self._next_ns = now + self.period_ns
            self.frame += 1
            self.lateness_ns = 0
            self.stats.record(0)
            return 0
        due = self._next_ns
        late = max(0, now - due)  # an early start (a sleep that returned early) counts as on time
        missed = late // self.period_ns
        self.stats.record(late, missed)
        self.lateness_ns = late
        self._next_ns = due + (missed + 1) * self.period_ns
        self.frame += 1
        return missed

    def wait(self) -> int:
        """Sleep to the next slot, then :meth:`tick`; returns the slots missed before this tick (0 on time)."""
        rem = self.remaining_ns()
        while rem > 0:
            if self._stop is not None:
                if self._stop.wait(rem * 1e-9):
                    return 0
            else:
                self._sleep(rem)
            rem = self.remaining_ns()
        return self.tick()

    async def wait_async(self, asleep: Callable[[float], Awaitable[None]] | None = None) -> int:
        """:meth:`wait` for an asyncio loop: ``asleep`` (default ``asyncio.sleep``) for the bulk, then a short blocking
        sleep (asyncio's timer resolution is about 1 ms)."""
        import asyncio
        rem = self.remaining_ns()
        if rem > 1_500_000:
            await (asleep or asyncio.sleep)((rem - 1_000_000) * 1e-9)
        return self.wait()

    def reset(self) -> None:
        """Re-anchor at the next tick (after a deliberate pause, e.g. a lockstep plan wait)."""
        self._next_ns = None


def merged_info(parts: Iterable[Callable[[], dict[str, float]]]) -> dict[str, float]:
    """The union of several info callbacks (later ones win on a shared key)."""
    out: dict[str, float] = {}
    for fn in parts:
        out.update(fn())
    return out
