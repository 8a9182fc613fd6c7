"""Host stalls beside a real-time test: was the machine itself able to run a 4 ms loop on time?

    with host_stalls(min_ms=4.0, max_s=200.0) as probe:
        ...                                   # the real-time run under test
    probe.stalls                              # [(start monotonic s, length ms), ...] of every stall >= min_ms
    probe.steal_pct                           # the hypervisor's steal time over the probe, % of all CPU time

A process at SCHED_FIFO 99 (the highest priority; no process of the stack runs above it) sleeps 0.5 ms in a loop and
records every wake-up that came ``min_ms`` or more after the previous one.  Such a gap means the host did not run
it: a virtual CPU descheduled by the hypervisor (steal), or the kernel.  Nothing a process inside the machine does
can keep a loop's deadline through that, so a real-time test can tell "the stack missed a tick" from "the machine
stopped".  Bounded: the probe ends by itself after ``max_s``.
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
import json, os, signal, sys, time
min_ns, max_s = int(float(sys.argv[1]) * 1e6), float(sys.argv[2])
fifo = True
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
except OSError:
    fifo = False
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
sys.stdout.write(json.dumps({"fifo": fifo, "stalls": gaps, "steal_pct": 100.0 * (s1 - s0) / max(t1 - t0, 1)}) + "\n")
"""


@dataclass
class HostProbe:
    fifo: bool = False
    stalls: list[tuple[float, float]] = field(default_factory=list)
    steal_pct: float = 0.0

    def describe(self) -> str:
        worst = max((ms for _, ms in self.stalls), default=0.0)
        return (f"the host stalled a SCHED_FIFO 99 probe {len(self.stalls)} times (longest {worst:.1f} ms; steal "
                f"{self.steal_pct:.1f} % of CPU time)")


@contextlib.contextmanager
def host_stalls(min_ms: float, max_s: float) -> Iterator[HostProbe]:
    probe = HostProbe()
    proc = subprocess.Popen([sys.executable, "-c", _PROBE, str(min_ms), str(max_s)], stdout=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the host probe did not start")
        yield probe
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        if lines:
            data = json.loads(lines[-1])
            probe.fifo, probe.steal_pct = bool(data["fifo"]), float(data["steal_pct"])
            probe.stalls = [(float(a), float(b)) for a, b in data["stalls"]]
