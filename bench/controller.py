"""Controller benchmark (prints figures; not a test).  Run: ``.venv/bin/python bench/controller.py``.

1. Per-tick cost of :meth:`ControllerCore.step` (one estimate -> one command + events), median and p99 in
   µs, over the recorded full_run states with its plan (thesis feedback, backflip), or over a synthetic
   jump cycle when ../shared is absent; repeated.  Target <= 30 µs.
2. The shell's per-tick extra work without the network: building and encoding the JointCommand.
3. End-to-end latency FootState -> JointCommand through zenoh: a ``hopper-router`` and a
   ``hopper-controller`` (trigger ``estimate``) subprocess on a free 127.0.0.1 port; this process
   publishes FootStates at a fixed rate and measures the time until the command with that
   ``source_seq`` comes back (two router hops, decode, core, encode).

Everything stays on 127.0.0.1; every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import queue
import sys
import time

from hopper_cli.procs import ProcessGroup, wait_router
from services.controller.core import ControllerCore, Inputs
from services.controller.replay import thesis_plan
from shared import messages as m
from shared import stats, topics
from shared.config import RobotConfig, load_robot
from shared.kinematics import LegGeometry, leg_ik
from shared.recorded_runs import course_for_run, load_plans, load_run, thesis_runs_dir
from shared.runtime import Service, wait_alive
from shared.zenoh_config import ZenohSettings, free_loopback_port


def percentiles(samples: list[float]) -> tuple[float, float]:
    """(median, p99)."""
    p50, p99 = stats.percentiles(samples, (0.5, 0.99))
    return p50, p99


def _synthetic(robot: RobotConfig) -> tuple[m.Plan, list[Inputs]]:
    """A plan of 3 jumps and a still-pose stream that walks the whole cycle three times."""
    leg = LegGeometry.from_config(robot.geometry)
    course = {"t": [0.4] * 3, "v": [2.0] * 3, "launch_angle_deg": [65.0] * 3, "contact_z": [0.0] * 4,
              "staging_theta_deg": [115.0] * 3, "n_jumps": 3}
    poses = [(0.145, 115.0, 0.0)] * 40 + [(0.13, 115.0, 0.0)] + [(0.17, 115.0, 0.0)] * 10 + [(0.205, 115.0, 0.0)] \
        + [(0.178, 87.0, 0.0)] * 60 + [(0.16, 95.0, 5.0)] + [(0.145, 105.0, 0.0)] * 20 + [(0.14, 110.0, 0.0)] * 20
    out = []
    for r, th, tau in poses * 3 + [(0.14, 100.0, 0.0)] * 200:
        q1, q2 = leg_ik(r, math.radians(th), leg)
        out.append(Inputs(0.0, q1, q2, 0.01, -0.01, 0.0, tau, 0.0))
    return thesis_plan(course, robot), out


def samples(robot: RobotConfig) -> tuple[str, RobotConfig, m.Plan, list[Inputs]]:
    runs = thesis_runs_dir()
    if runs is None:
        plan, data = _synthetic(robot)
        return "synthetic", robot, plan, data
    plans = load_plans(runs / "plans.json")
    course = plans["courses"][course_for_run(plans, "full_run")]
    robot = dataclasses.replace(robot, control=dataclasses.replace(robot.control, feedback="thesis", backflip=True))
    run = load_run(runs / "full_run")
    enc, rec = run.encoder, run.record
    assert enc is not None and rec is not None
    data = [Inputs(float(enc.time[i]), float(enc.hip[i]), float(enc.knee[i]), float(enc.hip_vel[i]),
                   float(enc.knee_vel[i]), float(rec.hip_tau[i]), float(rec.knee_tau[i]), float(enc.yaw_pos[i]))
            for i in range(len(enc.time))]
    return "full_run", robot, thesis_plan(course, robot), data


def bench_core(repeats: int) -> None:
    name, robot, plan, data = samples(load_robot())
    cost_us: list[float] = []
    encode_us: list[float] = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        core = ControllerCore(robot, plan)
        step = core.step
        for inp in data:
            t0 = clock()
            step(inp)
            cost_us.append((clock() - t0) / 1e3)
    core = ControllerCore(robot, plan)
    for seq, inp in enumerate(data):
        cmd, _ = core.step(inp)
        t0 = clock()
        m.encode(m.JointCommand(stamp_ns=time.monotonic_ns(), seq=seq, hip=cmd.hip, knee=cmd.knee, state=cmd.state,
                                jump=cmd.jump, source_seq=seq))
        encode_us.append((clock() - t0) / 1e3)
    med, p99 = percentiles(cost_us)
    print(f"core step ({name}, {len(cost_us)} ticks): median {med:.1f} us, p99 {p99:.1f} us, "
          f"max {max(cost_us):.0f} us (target <= 30 us)")
    med, p99 = percentiles(encode_us)
    print(f"shell: build + encode JointCommand ({len(encode_us)}): median {med:.1f} us, p99 {p99:.1f} us")


def _foot(seq: int, q1: float, q2: float) -> m.FootState:
    return m.FootState(time.monotonic_ns(), seq, True, 0.0, 0.0, 0.0, 0.15, 0.0, 0.1, 0.0, 0.0, 0.0, 0.145, 2.0,
                       False, "torque", q1, q2, 0.0, 0.0, 0.0, 0.0, 0.0)


def bench_latency(count: int, rate_hz: float) -> None:
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with ProcessGroup() as pg:
        pg.start("router", ["--listen", endpoint])
        wait_router(port, pg)
        with Service("bench", ZenohSettings.client(port)) as client:
            pg.start("controller", ["--connect", endpoint, "--log-level", "WARNING",
                                    "--trigger", "estimate", "--rate-hz", str(rate_hz)])
            if wait_alive(client.session, {"controller"}, timeout=30.0):
                raise RuntimeError("hopper-controller did not come up")
            sent: dict[int, int] = {}
            got: queue.Queue[tuple[int, int]] = queue.Queue()
            client.subscribe(topics.JOINT_COMMAND, lambda c: got.put((c.source_seq, time.monotonic_ns())))
            pub = client.publisher(topics.FOOT_STATE)
            plan_pub = client.publisher(topics.PLAN)
            deadline = time.monotonic() + 10.0
            while not (pub.has_subscribers() and plan_pub.has_subscribers()) and time.monotonic() < deadline:
                time.sleep(0.01)  # poll interval of a bounded condition wait
            robot = load_robot()
            plan, _ = _synthetic(robot)
            plan_pub.put(plan)
            q1, q2 = leg_ik(0.145, math.radians(115.0), LegGeometry.from_config(robot.geometry))
            period = 1.0 / rate_hz
            lat_us: list[float] = []
            warmup = 100
            t_next = time.monotonic()
            for i in range(count + warmup):
                sent[i] = time.monotonic_ns()
                pub.put(_foot(i, q1, q2))
                try:
                    seq, rx = got.get(timeout=1.0)
                except queue.Empty:
                    continue
                if i >= warmup and seq in sent:
                    lat_us.append((rx - sent[seq]) / 1e3)
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))  # pacing of the sender, not synchronisation
            med, p99 = percentiles(lat_us)
            print(f"end-to-end FootState -> JointCommand via router ({len(lat_us)}/{count} at {rate_hz:.0f} Hz): "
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
