"""A scripted moteus client for the simulator: constant joint torques, one transport cycle per tick.

It stands in for the motor bridge where only the servo link matters (the watchdog test, the lockstep
benchmark): per tick it sends both servos a pure-torque position command with a watchdog and a query,
and in lockstep it then waits for the sim's ``SIM_TICK`` before the next cycle.  It first queries one
servo until the sim answers; a single-servo frame never completes a tick, so start-up retries leave the
sim clock alone.  It prints one JSON line with counts and timings when done (``--ticks 0`` runs until
SIGINT/SIGTERM/SIGKILL).

    python -m services.sim.drive --connect tcp/127.0.0.1:7447 --ticks 11000 --knee-torque 0.5
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import queue
import sys
import time

import moteus

from shared import messages as m
from shared import stats
from shared import topics as t
from shared.config import Servos
from shared.errors import HopperError
from shared.runtime import Service, setup_logging
from shared.service_cli import add_common_args, load_common, run_main

FIRST_CYCLE_TIMEOUT_S = 5.0  # the sim's subscription may take a moment to reach the router
CONNECT_RETRY_S = 0.2


def _query_resolution(servos: Servos, servo: str) -> moteus.QueryResolution:
    """The default query plus the aux encoder registers wired to ``servo``."""
    qr = moteus.QueryResolution()
    regs = {1: (moteus.Register.ENCODER_1_POSITION, moteus.Register.ENCODER_1_VELOCITY),
            2: (moteus.Register.ENCODER_2_POSITION, moteus.Register.ENCODER_2_VELOCITY)}
    qr._extra = {r: moteus.F32 for enc in (servos.pitch_encoder, servos.yaw_encoder) if enc.servo == servo
                 for r in regs[enc.aux]}
    return qr


async def _connect(transport: moteus.Transport, hip: moteus.Controller) -> None:
    """Query one servo until the sim answers: a single-servo frame never completes a lockstep tick, so the
    retries (while the sim's subscription propagates) leave the sim clock alone."""
    deadline = time.monotonic() + FIRST_CYCLE_TIMEOUT_S
    while True:
        try:
            await asyncio.wait_for(transport.cycle([hip.make_query()]), CONNECT_RETRY_S)
            return
        except TimeoutError:
            if time.monotonic() > deadline:
                raise HopperError(f"the simulated servos did not answer within {FIRST_CYCLE_TIMEOUT_S} s") from None


def _wait_tick(ticks: queue.Queue[m.SimTick], last: int, timeout_s: float) -> int:
    """Wait for the SIM_TICK after ``last`` (older ones are skipped); its tick number."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            tick = ticks.get(timeout=max(0.0, deadline - time.monotonic())).tick
        except queue.Empty:
            raise HopperError(f"no SIM_TICK after tick {last} within {timeout_s} s") from None
        if tick > last:
            return tick


async def _drive(args: argparse.Namespace, svc: Service) -> dict[str, float]:
    common = load_common(args)
    servos = common.robot.servos
    transport = moteus.PythonCan(interface="hopper_zenoh", channel=args.channel or servos.channel,
                                 zenoh_connect=common.zenoh.connect[0], sender="drive",
                                 namespace=common.zenoh.namespace)
    ctrl = {name: moteus.Controller(id=getattr(servos, name).id, transport=transport,
                                    query_resolution=_query_resolution(servos, name)) for name in ("hip", "knee")}
    torque = {"hip": args.hip_torque / servos.hip.gear_ratio * servos.hip.sign,
              "knee": args.knee_torque / servos.knee.gear_ratio * servos.knee.sign}
    ticks: queue.Queue[m.SimTick] = svc.fifo(t.SIM_TICK)
    period = 1.0 / common.robot.sim.rate_hz
    await _connect(transport, ctrl["hip"])
    cycle_s: list[float] = []
    deadline = time.monotonic()
    k = 0
    last_tick = -1
    t0 = time.monotonic()
    while (args.ticks == 0 or k < args.ticks) and not svc.stop_event.is_set():
        cmds = [c.make_position(position=math.nan, kp_scale=0.0, kd_scale=0.0, feedforward_torque=torque[n],
                                maximum_torque=servos.torque_limit_nm / getattr(servos, n).gear_ratio,
                                watchdog_timeout=servos.watchdog_timeout_s, query=True) for n, c in ctrl.items()]
        start = time.monotonic()
        try:
            await asyncio.wait_for(transport.cycle(cmds), args.timeout)
        except TimeoutError:
            raise HopperError(f"no servo reply within {args.timeout} s at cycle {k}") from None
        cycle_s.append(time.monotonic() - start)
        k += 1
        if args.time_mode == "lockstep":
            last_tick = _wait_tick(ticks, last_tick, args.timeout)
        else:
            deadline += period
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
    wall = time.monotonic() - t0
    p50_s, p99_s = stats.percentiles(cycle_s, (0.5, 0.99))
    return {"ticks": k, "wall_s": wall, "robot_s": k * period, "cycle_p50_ms": 1e3 * p50_s,
            "cycle_p99_ms": 1e3 * p99_s}


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    parser.add_argument("--ticks", type=int, default=0, help="cycles to run (0 = until stopped)")
    parser.add_argument("--hip-torque", type=float, default=0.0, help="hip joint torque, Nm")
    parser.add_argument("--knee-torque", type=float, default=0.0, help="knee joint torque, Nm")
    parser.add_argument("--time-mode", choices=["lockstep", "realtime"], default="lockstep")
    parser.add_argument("--timeout", type=float, default=1.0, help="wall seconds to wait for a reply / tick")
    parser.add_argument("--channel", default=None, help="CAN channel (default servos.channel)")


def run(args: argparse.Namespace) -> int:
    setup_logging("drive", args.log_level)
    with Service("drive", load_common(args).zenoh) as svc:
        svc.install_signal_handlers()
        result = asyncio.run(_drive(args, svc))
    print(json.dumps(result), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("python -m services.sim.drive", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
