"""Stalls beside a real-time test: could the machine run a 4 ms loop on time, and did the real-time class?

    with host_stalls(min_ms=4.0, max_s=200.0) as probe:
        ...                     # the real-time run under test
    probe.stalls                # [(start monotonic s, length ms), ...]: the host stopped (>= min_ms)
    probe.rt_stalls             # a FIFO 99 task stopped while the deadline one ran (fair server; the other CPU)
    probe.steal_pct             # the hypervisor's steal time over the probe, % of all CPU time

Two probe processes sleep 0.5 ms in a loop and record every wake-up that came ``min_ms`` or more after the previous:

- a SCHED_DEADLINE task (0.2 ms of runtime every 1 ms): nothing in the machine runs before it, so its gaps are the
  host's -- a virtual CPU descheduled by the hypervisor (steal), or the kernel.  Nothing a process inside the machine
  does can keep a loop's deadline through those;
- a SCHED_FIFO 99 task, above every thread of the stack: its gaps that the deadline task did not see are times the
  kernel stopped the whole real-time class.  Linux (6.12 on) guards normal tasks with a "fair server", a deadline
  entity that takes up to 50 ms a second from the real-time classes on a CPU whose normal tasks they starve.
  Measured here (2026-12-20, two SCHED_FIFO 50 spinners beside two normal hogs): the FIFO 99 probe stalled 50-54 ms
  once a second, the deadline probe not at all.  Those stalls are the stack's own doing (real-time threads that keep
  a CPU busy), not the host's.

The two probes may sit on different CPUs, and steal is per virtual CPU: a FIFO stall the deadline probe did not see
can still be the host's on the other CPU; the fair server's stalls are told apart by their length (>= 40 ms; the
host's measured here were 4-23 ms).  Where the kernel refuses SCHED_DEADLINE both probes run FIFO 99 (then
nothing tells the two apart: every stall counts as the host's, ``policy`` says so).  Bounded: each probe ends by
itself after ``max_s``.
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field

_PROBE = r"""
import ctypes, json, os, platform, signal, struct, sys, time
min_ns, max_s, want = int(float(sys.argv[1]) * 1e6), float(sys.argv[2]), sys.argv[3]
policy = "normal"
if want == "deadline":
    try:  # SCHED_DEADLINE: sched_setattr(2), struct sched_attr v0 (48 bytes)
        nr = {"x86_64": 314, "aarch64": 274}[platform.machine()]
        libc = ctypes.CDLL(None, use_errno=True)
        attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQ", 48, 6, 0, 0, 0, 200_000, 1_000_000, 1_000_000))
        if libc.syscall(nr, 0, attr, 0) == 0:
            policy = "deadline"
    except (KeyError, OSError, AttributeError):
        pass
if policy == "normal":
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
        policy = "fifo"
    except OSError:
        pass
def steal():
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    return v[7], sum(v)
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
s0, t0 = steal()
sys.stdout.write("ready\n"); sys.stdout.flush()
gaps = []
end = time.monotonic() + max_s
prev = time.monotonic_ns()
while not stop and prev * 1e-9 < end:
    time.sleep(0.0005)
    now = time.monotonic_ns()
    if now - prev >= min_ns and len(gaps) < 10000:
        gaps.append((prev * 1e-9, (now - prev) * 1e-6))
    prev = now
s1, t1 = steal()
out = {"policy": policy, "stalls": gaps, "steal_pct": 100.0 * (s1 - s0) / max(t1 - t0, 1)}
sys.stdout.write(json.dumps(out) + "\n")
"""

Stall = tuple[float, float]
FAIR_SERVER_MIN_MS = 40.0


@dataclass
class HostProbe:
    policy: str = ""  # the host probe's: "deadline", "fifo" (SCHED_DEADLINE refused) or "normal" (both refused)
    stalls: list[Stall] = field(default_factory=list)
    rt_stalls: list[Stall] = field(default_factory=list)
    steal_pct: float = 0.0

    @property
    def fair_server_stalls(self) -> list[Stall]:
        """The real-time class's stalls as long as the fair server's 50 ms slice (>= 40 ms; the host's were 4-23 ms)."""
        return [st for st in self.rt_stalls if st[1] >= FAIR_SERVER_MIN_MS]

    def describe(self) -> str:
        def worst(xs: list[Stall]) -> float:
            return max((ms for _, ms in xs), default=0.0)
        return (f"the host stalled a {self.policy} probe {len(self.stalls)} times (longest {worst(self.stalls):.1f} "
                f"ms; steal {self.steal_pct:.1f} % of CPU time); a FIFO 99 probe stalled {len(self.rt_stalls)} times "
                f"besides (longest {worst(self.rt_stalls):.1f} ms; {len(self.fair_server_stalls)} of >= 40 ms: the "
                f"kernel's fair server, after real-time threads kept a CPU busy; shorter ones may be the host on the "
                f"other CPU)")


def _overlaps(a: Stall, others: list[Stall]) -> bool:
    a0, a1 = a[0], a[0] + a[1] * 1e-3
    return any(b0 < a1 and a0 < b0 + bms * 1e-3 for b0, bms in others)


def _start(min_ms: float, max_s: float, policy: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", _PROBE, str(min_ms), str(max_s), policy], stdout=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    if proc.stdout.readline().strip() != "ready":
        proc.kill()
        raise RuntimeError("a host probe did not start")
    return proc


def _finish(proc: subprocess.Popen[str]) -> dict[str, object]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


@contextlib.contextmanager
def host_stalls(min_ms: float, max_s: float) -> Iterator[HostProbe]:
    probe = HostProbe()
    procs = [_start(min_ms, max_s, "deadline")]
    try:
        procs.append(_start(min_ms, max_s, "fifo"))
        yield probe
    finally:
        host, rt = (_finish(p) for p in procs) if len(procs) == 2 else (_finish(procs[0]), {})
        probe.policy = str(host.get("policy", ""))
        probe.steal_pct = float(host.get("steal_pct", 0.0))  # type: ignore[arg-type]
        probe.stalls = [(float(a), float(b)) for a, b in host.get("stalls", [])]  # type: ignore[union-attr]
        if probe.policy == "deadline":
            fifo = [(float(a), float(b)) for a, b in rt.get("stalls", [])]  # type: ignore[union-attr]
            probe.rt_stalls = [s for s in fifo if not _overlaps(s, probe.stalls)]
