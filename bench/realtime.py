"""Real-time scheduling on this machine: a RateKeeper loop's missed deadlines and lateness, side by side.

For each rate (default 500 Hz and 1 kHz) the same loop runs on a thread at normal priority and at SCHED_FIFO, first
on an idle machine and then beside CPU hogs (``tests/hogs.py``: one spinning process per core at normal priority).
Every row is measured in the same run, so the ratios hold even on a loaded, shared box; the absolute figures do not.

    .venv/bin/python bench/realtime.py [--rates 500 1000] [--seconds 2] [--hogs 2] [--priority 60]
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from hogs import cpu_hogs

from shared import realtime
from shared.realtime import RateKeeper


def loop(rate_hz: float, seconds: float, priority: int | None) -> dict[str, float]:
    out: dict[str, dict[str, float]] = {}

    def body() -> None:
        if priority is not None:
            realtime.LinuxSched().set_fifo(threading.get_native_id(), priority)
        rk = RateKeeper(rate_hz)
        for _ in range(round(rate_hz * seconds)):
            rk.wait()
        out["info"] = rk.stats.info()

    th = threading.Thread(target=body)
    th.start()
    th.join()
    return out["info"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0], help="loop rates (Hz)")
    p.add_argument("--seconds", type=float, default=2.0, help="length of each loop (s)")
    p.add_argument("--hogs", type=int, default=2, help="CPU hogs for the loaded rows")
    p.add_argument("--priority", type=int, default=60, help="SCHED_FIFO priority of the real-time rows")
    args = p.parse_args(argv)
    why = realtime.probe_fifo(args.priority)
    if why:
        print(f"SCHED_FIFO refused here ({why}): only the normal-priority rows are measured")
    print(f"{'rate':>6} {'load':>7} {'policy':>9} {'ticks':>6} {'missed':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7}")
    policies: list[int | None] = [None] if why else [None, args.priority]
    for load in ("idle", f"{args.hogs} hogs"):
        hogs = cpu_hogs(args.hogs, max_s=4 * args.seconds * len(args.rates) + 30.0) if load != "idle" else None
        with hogs if hogs is not None else contextlib.nullcontext():
            for rate in args.rates:
                for prio in policies:
                    i = loop(rate, args.seconds, prio)
                    print(f"{rate:6.0f} {load:>7} {'normal' if prio is None else f'FIFO {prio}':>9} "
                          f"{i['deadline_ticks']:6.0f} {i['deadline_missed']:6.0f} {i['lateness_p50_ms']:7.3f} "
                          f"{i['lateness_p99_ms']:7.3f} {i['lateness_max_ms']:7.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
