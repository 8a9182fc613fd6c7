"""CPU hogs for real-time-under-load tests: processes that spin at normal priority, bounded in time.

    with cpu_hogs(2, max_s=30.0) as hogs:   # one per core (pinned round-robin), SCHED_OTHER at nice 0
        ...                                  # the loop under test
    # stopped here (SIGTERM, then SIGKILL); each also exits by itself after max_s whatever happens

Each hog resets its scheduling to SCHED_OTHER / nice 0 first, so a hog started from a real-time thread does not
inherit its priority, and reports ``ready`` only once it spins: the context is entered with every hog running.
"""

from __future__ import annotations

import contextlib
import os
import select
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass

_SPIN = r"""
import os, sys, time
cpu, max_s = int(sys.argv[1]), float(sys.argv[2])
try:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.setpriority(os.PRIO_PROCESS, 0, 0)
except OSError:
    pass
if cpu >= 0:
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError:
        pass
end = time.monotonic() + max_s
sys.stdout.write("ready\n"); sys.stdout.flush()
n = 0
while time.monotonic() < end:
    n += 1
"""


@dataclass
class Hog:
    popen: subprocess.Popen[bytes]
    cpu: int

    def cpu_time_s(self) -> float:
        """CPU time the hog has used so far (user + system, from /proc; 0 if gone)."""
        try:
            with open(f"/proc/{self.popen.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            p.terminate()
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            p.wait(5.0)
    if p.stdout is not None:
        p.stdout.close()


@contextlib.contextmanager
def cpu_hogs(n: int = 2, max_s: float = 30.0, pin: bool = True, ready_timeout_s: float = 30.0) -> Iterator[list[Hog]]:
    """Start ``n`` spinning processes at normal priority (pinned round-robin to this process's CPUs if ``pin``);
    each exits by itself after ``max_s`` seconds; all are stopped when the context exits."""
    if n < 0 or not max_s > 0.0:
        raise ValueError(f"need n >= 0 and max_s > 0, got n={n}, max_s={max_s}")
    cpus = sorted(os.sched_getaffinity(0)) if pin and hasattr(os, "sched_getaffinity") else []
    hogs: list[Hog] = []
    try:
        for i in range(n):
            cpu = cpus[i % len(cpus)] if cpus else -1
            p = subprocess.Popen([sys.executable, "-c", _SPIN, str(cpu), str(max_s)], stdout=subprocess.PIPE,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
            hogs.append(Hog(p, cpu))
        for h in hogs:  # a condition wait: each hog says it spins
            assert h.popen.stdout is not None
            ready, _, _ = select.select([h.popen.stdout], [], [], ready_timeout_s)
            if not ready or h.popen.stdout.readline().strip() != b"ready":
                raise RuntimeError(f"CPU hog {h.popen.pid} did not start within {ready_timeout_s} s")
        yield hogs
    finally:
        for h in hogs:
            _stop(h.popen)
