"""Simulator cost: MuJoCo step, servo frames, and 22 s of robot time in lockstep (prints figures).

    .venv/bin/python bench/sim.py            # in-process figures
    .venv/bin/python bench/sim.py --bus      # plus hopper-router + hopper-sim + the drive client over zenoh

The ``--bus`` figure is the sim's share of the lockstep loop: a client that only cycles the two servos and
waits for ``SIM_TICK`` (no estimator, controller or bridge logic).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import moteus
import mujoco

from services.sim.core import SimCore
from shared.config import RobotConfig, load_course, load_robot
from shared.zenoh_config import free_loopback_port

ROBOT_TIME_S = 22.0
BIN = Path(sys.executable).parent


def _per_call_us(fn: Callable[[], object], n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def _frames(robot: RobotConfig) -> list[tuple[int, bytes]]:
    qr = moteus.QueryResolution()
    qr._extra = dict.fromkeys((moteus.Register.ENCODER_1_POSITION, moteus.Register.ENCODER_1_VELOCITY,
                               moteus.Register.ENCODER_2_POSITION, moteus.Register.ENCODER_2_VELOCITY), moteus.F32)
    out = []
    for servo, q in ((robot.servos.hip, qr), (robot.servos.knee, None)):
        ctrl = moteus.Controller(id=servo.id, transport=object(), **({"query_resolution": q} if q else {}))
        cmd = ctrl.make_position(position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=0.2,
                                 maximum_torque=5.0, watchdog_timeout=0.1, query=True)
        out.append((cmd.destination | 0x8000, bytes(cmd.data)))
    return out


def in_process() -> None:
    robot, course = load_robot(), load_course()
    core = SimCore(robot, course)
    n = 5000
    mj = _per_call_us(lambda: mujoco.mj_step(core.model, core.data), n)
    core = SimCore(robot, course)
    tick = _per_call_us(core.step, n // 2)
    frames = _frames(robot)
    core = SimCore(robot, course)
    frame = _per_call_us(lambda: core.handle_frame(*frames[0]), n // 2)
    core = SimCore(robot, course)
    ticks = round(ROBOT_TIME_S * robot.sim.rate_hz)
    t0 = time.perf_counter()
    for _ in range(ticks):
        for arb, data in frames:
            core.handle_frame(arb, data)
        core.step()
    wall = time.perf_counter() - t0
    print(f"mj_step (dt {core.model.opt.timestep * 1e3:.2f} ms, course with {len(course.obstacles)} boxes): "
          f"{mj:.1f} us")
    print(f"SimCore.step ({robot.sim.substeps} substeps + servo PD per substep): {tick:.1f} us per tick")
    print(f"handle_frame (moteus parse_registers + WriteCombiner reply): {frame:.1f} us per frame")
    print(f"{ROBOT_TIME_S:.0f} s of robot time in-process ({ticks} ticks, 2 frames each): {wall:.2f} s wall")




def over_bus() -> None:
    robot = load_robot()
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    quiet = ["--log-level", "WARNING"]
    router = subprocess.Popen([str(BIN / "hopper-router"), "--listen", endpoint, *quiet])
    sim = subprocess.Popen([str(BIN / "hopper-sim"), "--connect", endpoint, *quiet])
    try:
        ticks = round(ROBOT_TIME_S * robot.sim.rate_hz)
        out = subprocess.run([sys.executable, "-m", "services.sim.drive", "--connect", endpoint, "--ticks", str(ticks),
                              "--knee-torque", "0.3", "--timeout", "10", *quiet],
                             capture_output=True, text=True, check=True)
        res = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{ROBOT_TIME_S:.0f} s of robot time in lockstep over zenoh (router + sim + drive client): "
              f"{res['wall_s']:.2f} s wall; cycle p50 {res['cycle_p50_ms']:.2f} ms, p99 {res['cycle_p99_ms']:.2f} ms")
    finally:
        for proc in (sim, router):
            proc.terminate()
            proc.wait(10)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bus", action="store_true", help="also run the lockstep loop over zenoh (subprocesses)")
    args = p.parse_args()
    in_process()
    if args.bus:
        over_bus()


if __name__ == "__main__":
    main()
