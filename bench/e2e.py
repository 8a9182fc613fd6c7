"""End-to-end benchmark of ``hopper run`` (prints figures; not a test).  Run: ``.venv/bin/python bench/e2e.py``.

1. **Lockstep wall time** of the seed course (every service in its own process, the sim in lockstep):
   wall seconds of the whole ``hopper run`` (start-up, plan, run, shutdown) and the sim seconds it covered.
   Target <= 30 s on the 2-core machine.
2. **Real time** at 500 Hz and 1 kHz (``--realtime``; bridge at ``control.rate_hz``, sim at ``sim.rate_hz``):
   the bridge's missed ticks, and the latency of each stage measured from the run's own log.  All processes
   share CLOCK_MONOTONIC: a JointState's ``stamp_ns`` is the bridge's tick start, and the recorder stamps every
   message with its monotonic receive time, so per state ``seq``:

   - ``bridge``:   tick start -> joint state received (the CAN cycle to the sim over zenoh and back, publish);
   - ``estimate``: joint state received -> foot state received (estimator hop);
   - ``command``:  foot state received -> the command answering it received (controller hop);
   - ``loop``:     tick start -> command received (the command reaches the bridge over the same router).

   p50 and p99 in ms.  Targets: loop p50 <= 0.3 ms, p99 <= 1 ms.
3. **What the bus allows**, measured in the same run right after each real-time run: a plain zenoh ping-pong
   (64 B, no codec, no Service) between this process and an echo child through a ``hopper-router``.

Every process stays on 127.0.0.1 (``hopper run`` picks a free port); each run is bounded by ``--timeout-s``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from shared import messages as m
from shared import stats
from shared import topics as t
from shared.mcap_io import read_log

HOPPER = str(Path(sys.executable).parent / "hopper")


def _hopper_run(out: Path, course: str, extra: list[str], timeout_s: float) -> tuple[int, float, str]:
    """Run ``hopper run``; (exit code, wall s, last stderr line)."""
    argv = [HOPPER, "run", "--course", course, "--out", str(out), "--no-plots", "--quiet", "--keep-going",
            "--timeout-s", str(timeout_s), *extra]
    t0 = time.monotonic()
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s + 120.0, check=False)
    wall = time.monotonic() - t0
    lines = proc.stderr.strip().splitlines()
    return proc.returncode, wall, lines[-1] if lines else ""


def _pct(values: list[float]) -> tuple[float, float]:
    """(p50, p99) of ``values``."""
    if len(values) < 2:
        return float("nan"), float("nan")
    p50, p99 = stats.percentiles(values, (0.5, 0.99))
    return p50, p99


def lockstep(course: str, timeout_s: float) -> None:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        rc, wall, err = _hopper_run(out, course, [], timeout_s)
        s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
        ticks = [(r.log_time_ns, r.msg.sim_time_ns) for r in read_log(out / "run.mcap", keys=[t.SIM_TICK.key()])
                 if r.msg is not None] if (out / "run.mcap").exists() else []
    jumps = s.get("jumps", [])
    sim_s = ticks[-1][1] * 1e-9 if ticks else float("nan")
    run_s = (ticks[-1][0] - ticks[0][0]) * 1e-9 if len(ticks) > 1 else float("nan")
    print(f"lockstep {course}: wall {wall:.1f} s (target <= 30 s) for {sim_s:.1f} s of sim time "
          f"({len(ticks)} ticks); {len(jumps)} jumps, reached goal {s.get('reached_goal')}; exit {rc} {err}")
    print(f"  ticking {run_s:.1f} s ({1e3 * run_s / max(len(ticks) - 1, 1):.2f} ms wall per tick), "
          f"start-up, planning and shutdown {wall - run_s:.1f} s")


def _latencies(log: Path) -> dict[str, list[float]]:
    """Per-stage latencies (ms) from a real-time run's log (see the module docstring)."""
    state: dict[int, tuple[int, int]] = {}  # seq -> (tick start, received)
    foot: dict[int, int] = {}
    out: dict[str, list[float]] = {"bridge": [], "estimate": [], "command": [], "loop": []}
    keys = [t.JOINT_STATE.key(), t.FOOT_STATE.key(), t.JOINT_COMMAND.key()]
    for rec in read_log(log, keys=keys):
        msg = rec.msg
        if isinstance(msg, m.JointState):
            state[msg.seq] = (msg.stamp_ns, rec.log_time_ns)
            out["bridge"].append((rec.log_time_ns - msg.stamp_ns) * 1e-6)
        elif isinstance(msg, m.FootState) and msg.seq in state:
            foot[msg.seq] = rec.log_time_ns
            out["estimate"].append((rec.log_time_ns - state[msg.seq][1]) * 1e-6)
        elif isinstance(msg, m.JointCommand) and msg.source_seq in foot:
            out["command"].append((rec.log_time_ns - foot[msg.source_seq]) * 1e-6)
            out["loop"].append((rec.log_time_ns - state[msg.source_seq][0]) * 1e-6)
    return out


def realtime(rate_hz: float, substeps: int, seconds: float, robot: str = "sim_rt") -> None:
    extra = ["--realtime", "--robot", robot, "--set", f"control.rate_hz={rate_hz}", "--set", f"sim.rate_hz={rate_hz}",
             "--set", f"sim.substeps={substeps}"]
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        rc, wall, err = _hopper_run(out, "course0", extra, seconds)
        s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
        lat = _latencies(out / "run.mcap") if (out / "run.mcap").exists() else {}
    bridge = s.get("services", {}).get("motor_bridge", {})
    print(f"real time {rate_hz:.0f} Hz ({wall:.0f} s wall, exit {rc}): bridge cycles {bridge.get('cycles', 0):.0f}, "
          f"missed ticks {bridge.get('missed_ticks', float('nan')):.0f}, {len(s.get('jumps', []))} jumps")
    for stage, values in lat.items():
        p50, p99 = _pct(values)
        print(f"  {stage:9s} p50 {p50:6.3f} ms  p99 {p99:6.3f} ms  (n {len(values)})")
    if rc not in (0, 1):
        print(f"  hopper run: {err}")


_ECHO = r"""
import sys, zenoh
from shared.zenoh_config import ZenohSettings, open_session
with open_session(ZenohSettings(connect=(sys.argv[1],)), "echo") as s:
    pong = s.declare_publisher("bench/raw/pong", congestion_control=zenoh.CongestionControl.BLOCK,
                               priority=zenoh.Priority.REAL_TIME, express=True)
    s.declare_subscriber("bench/raw/ping", zenoh.handlers.Callback(lambda smp: pong.put(smp.payload), indirect=False))
    print("ready", flush=True)
    sys.stdin.read()  # until the bench closes our stdin
"""


def plain_zenoh_rtt(n: int = 2000) -> tuple[float, float]:
    """(p50, p99) ms of a plain zenoh ping-pong through a hopper-router on a free 127.0.0.1 port."""
    import socket


    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    bindir = Path(sys.executable).parent
    router = subprocess.Popen([str(bindir / "hopper-router"), "--listen", endpoint], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    echo = None
    try:
        deadline = time.monotonic() + 20.0
        while True:  # until the router accepts (bounded)
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError("the bench router did not start") from None
                time.sleep(0.05)
        echo = subprocess.Popen([sys.executable, "-c", _ECHO, endpoint], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        assert echo.stdout is not None
        echo.stdout.readline()  # "ready"
        from bridge import raw_zenoh_rtt  # bench/bridge.py's ping-pong loop (this script's directory is on sys.path)

        p50_us, p99_us = raw_zenoh_rtt(endpoint, n)
        return p50_us * 1e-3, p99_us * 1e-3
    finally:
        if echo is not None:
            if echo.stdin is not None:
                echo.stdin.close()
            echo.wait(10.0)
        router.terminate()
        router.wait(10.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--course", default="seed_parkour", help="lockstep course (default %(default)s)")
    p.add_argument("--lockstep-timeout-s", type=float, default=240.0)
    p.add_argument("--realtime-s", type=float, default=20.0, help="wall length of each real-time run")
    p.add_argument("--skip-lockstep", action="store_true")
    p.add_argument("--robot", default="sim_rt", help="robot of the real-time runs (default %(default)s)")
    args = p.parse_args(argv)
    if not args.skip_lockstep:
        lockstep(args.course, args.lockstep_timeout_s)
    for rate_hz, substeps in ((500.0, 4), (1000.0, 2)):
        realtime(rate_hz, substeps, args.realtime_s, args.robot)
        p50, p99 = plain_zenoh_rtt()
        print(f"  plain zenoh round trip (same router setup, right after): p50 {p50:6.3f} ms  p99 {p99:6.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
