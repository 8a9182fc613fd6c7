"""A live progress line for ``hopper run`` (tqdm on stderr): planning time, then jumps done of N, sim time, the
controller's state and an ETA.  Only on a terminal: piped or ``--quiet`` output stays the plain lines.

The bar is refreshed from a daemon thread (every :data:`REFRESH_S`) reading the run monitor; the run's own lines
go through :meth:`RunProgress.say` so they print above the bar instead of through it.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO

from tqdm import tqdm

REFRESH_S = 0.25


def landed(state: str, jump: int) -> int:
    """Jumps landed so far from the controller's state and jump counter (it counts a jump on entering FLIGHT)."""
    return max(0, jump - 1) if state == "FLIGHT" else jump


class RunProgress:
    """``enabled`` False (not a terminal, or quiet): :meth:`say` prints plainly and no bar is drawn."""

    def __init__(self, monitor: Any, *, enabled: bool, lockstep: bool, stream: TextIO | None = None) -> None:
        self.mon = monitor
        self.enabled = enabled
        self.lockstep = lockstep
        self.stream = stream or sys.stderr
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._bar: tqdm[Any] | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def start(self) -> RunProgress:
        if self.enabled:
            self._bar = tqdm(total=0, desc="planning", unit="jump", file=self.stream, dynamic_ncols=True,
                             bar_format="{desc}{n_fmt}/{total_fmt} |{bar}|{postfix} [{elapsed}<{remaining}]")
            self._thread = threading.Thread(target=self._loop, name="progress", daemon=True)
            self._thread.start()
        return self

    def say(self, line: str) -> None:
        with self._lock:
            if self._bar is not None:
                self._bar.write(line, file=sys.stdout)
            else:
                print(line, flush=True)

    def postfix(self) -> str:
        mon = self.mon
        foot = mon.foot
        parts = [f"state {mon.state}"]
        if foot is not None and self.lockstep:
            parts.append(f"sim t {foot.stamp_ns * 1e-9:.1f} s")
        if foot is not None:
            parts.append(f"x {foot.foot_x_m:.2f} m")
        return ", ".join(parts)

    def refresh(self) -> None:
        bar = self._bar
        if bar is None:
            return
        mon = self.mon
        with self._lock:
            planned = getattr(mon, "_adopted_id", -1) >= 0  # a plan has come
            bar.set_description("jumps" if planned else f"planning ({time.monotonic() - self._t0:.0f} s)",
                                refresh=False)
            if mon.n_jumps and bar.total != mon.n_jumps:
                bar.total = mon.n_jumps
            bar.n = min(landed(mon.state, mon.jump), mon.n_jumps or 0)
            bar.set_postfix_str(self.postfix(), refresh=False)
            bar.refresh()

    def _loop(self) -> None:
        while not self._stop.wait(REFRESH_S):
            self.refresh()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        with self._lock:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
