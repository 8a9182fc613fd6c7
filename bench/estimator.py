"""Estimator benchmark (prints figures; not a test).  Run: ``.venv/bin/python bench/estimator.py``.

1. Per-sample cost of :meth:`EstimatorCore.step` (one JointState -> one FootState), median and p99 in µs,
   over the recorded full_run samples (or a synthetic stream when ../shared is absent), repeated.
2. End-to-end latency input -> estimate through zenoh: a ``hopper-router`` and a ``hopper-estimator``
   subprocess on a free 127.0.0.1 port; this process publishes JointStates stamped with CLOCK_MONOTONIC at
   a fixed rate and measures ``receive time - stamp`` of the FootState that comes back (the estimator
   keeps the input's stamp).  The figure includes two router hops (bench -> router -> estimator ->
   router -> bench), decode, the core, encode.

Everything stays on 127.0.0.1; every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time

from hopper_cli.procs import ProcessGroup, wait_router
from services.estimator.core import EstimatorCore
from shared import messages as m
from shared import stats, topics
from shared.config import load_robot
from shared.recorded_runs import load_run, thesis_runs_dir
from shared.runtime import Service, wait_alive
from shared.zenoh_config import ZenohSettings, free_loopback_port

DT_NS = 7_692_308




def percentiles(samples: list[float]) -> tuple[float, float]:
    """(median, p99)."""
    p50, p99 = stats.percentiles(samples, (0.5, 0.99))
    return p50, p99


def samples() -> tuple[str, list[m.JointState]]:
    """The full_run joint states (as import-csv writes them), or a synthetic hop-like stream."""
    runs = thesis_runs_dir()
    if runs is not None:
        run = load_run(runs / "full_run")
        enc, rec = run.encoder, run.record
        assert enc is not None and rec is not None
        return "full_run", [
            m.JointState(round(enc.time[i] * 1e9), i, float(enc.hip[i]), float(enc.hip_vel[i]), float(rec.hip_tau[i]),
                         float(enc.knee[i]), float(enc.knee_vel[i]), float(rec.knee_tau[i]), float(enc.pitch_pos[i]),
                         float(enc.yaw_pos[i]), 0.0, 0.0, 10, 10, 0, 0) for i in range(len(enc.time))]
    out = []
    for i in range(3000):
        t = i * DT_NS * 1e-9
        out.append(m.JointState(i * DT_NS, i, 1.4 + 0.3 * math.sin(3 * t), 0.9 * math.cos(3 * t), 2.0,
                                -2.1 + 0.2 * math.sin(5 * t), math.cos(5 * t), -1.0, 0.1 * math.sin(2 * t), 0.3 * t,
                                0.0, 0.0, 10, 10, 0, 0))
    return "synthetic", out


def bench_core(repeats: int) -> None:
    robot = load_robot()
    name, data = samples()
    cost_us: list[float] = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        core = EstimatorCore(robot)
        step = core.step
        for js in data:
            t0 = clock()
            step(js)
            cost_us.append((clock() - t0) / 1e3)
    med, p99 = percentiles(cost_us)
    print(f"core step ({name}, {len(cost_us)} samples): median {med:.1f} us, p99 {p99:.1f} us, "
          f"max {max(cost_us):.0f} us (target <= 20 us)")


def bench_latency(count: int, rate_hz: float) -> None:
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with ProcessGroup() as pg:
        pg.start("router", ["--listen", endpoint])
        wait_router(port, pg)
        with Service("bench", ZenohSettings.client(port)) as client:
            pg.start("estimator", ["--connect", endpoint, "--log-level", "WARNING"])
            if wait_alive(client.session, {"estimator"}, timeout=30.0):
                raise RuntimeError("hopper-estimator did not come up")
            got: queue.Queue[int] = queue.Queue()
            client.subscribe(topics.FOOT_STATE, lambda e: got.put(time.monotonic_ns() - e.stamp_ns))
            pub = client.session.declare_publisher(topics.JOINT_STATE.key(), encoding="application/msgpack")
            deadline = time.monotonic() + 10.0
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)  # poll interval of a bounded condition wait
            period = 1.0 / rate_hz
            lat_us: list[float] = []
            warmup = 100
            t_next = time.monotonic()
            for i in range(count + warmup):
                js = m.JointState(time.monotonic_ns(), i, 1.4, 0.0, 2.0, -2.1, 0.0, -1.0, 0.0, 0.001 * i,
                                  0.0, 0.0, 10, 10, 0, 0)
                pub.put(m.encode(js))
                try:
                    lat = got.get(timeout=1.0)
                except queue.Empty:
                    continue
                if i >= warmup:
                    lat_us.append(lat / 1e3)
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))  # pacing of the sender, not synchronisation
            med, p99 = percentiles(lat_us)
            print(f"end-to-end JointState -> FootState via router ({len(lat_us)}/{count} at {rate_hz:.0f} Hz): "
                  f"median {med:.0f} us, p99 {p99:.0f} us")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="passes over the samples for the core cost")
    ap.add_argument("--count", type=int, default=2000, help="messages for the latency figure")
    ap.add_argument("--rate", type=float, default=500.0, help="send rate (Hz) for the latency figure")
    ap.add_argument("--skip-latency", action="store_true")
    args = ap.parse_args()
    bench_core(args.repeats)
    if not args.skip_latency:
        bench_latency(args.count, args.rate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
