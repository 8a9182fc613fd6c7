"""``hopper-motor-bridge``: controller commands to two moteus servos over python-can CAN-FD, joint states back.

One long-lived asyncio loop owns the moteus transport (:mod:`.transport`: chosen by ``servos.interface`` /
``servos.channel`` or moteus' own transport flags; ``hopper_zenoh`` for the simulator).  Each tick is one
``transport.cycle`` carrying, for both servos, the library's command (:mod:`.moteus_io`, ``watchdog_timeout`` on
every position command) and the query; every call is bounded by ``servos.call_timeout_s`` (in lockstep it lasts
while the sim is on the bus: a late reply there must not cost a tick).  Decisions are made by
:class:`~services.motor_bridge.core.BridgeCore`; ``--time-mode lockstep`` (default) waits as :mod:`.lockstep` says,
``realtime`` ticks at ``control.rate_hz``.  Start-up stops both servos (clearing faults) until both report STOPPED
without fault, then publishes a ``ready`` event; shutdown stops them and publishes ``shutdown``.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
import sys
import time
from collections.abc import Callable
from typing import Any

import zenoh

from services.motor_bridge import moteus_io
from services.motor_bridge import servo_transport as st
from services.motor_bridge.cli import build_parser, check_args
from services.motor_bridge.core import SERVO_NAMES, STOP, BridgeCore, EncoderSource, Event, make_encoder_source
from services.motor_bridge.lockstep import Lockstep, Waker
from shared import messages as m
from shared import topics
from shared.config import RobotConfig
from shared.errors import HopperError
from shared.kinematics import RigKinematics
from shared.lockstep import WaitToken, check_time_mode
from shared.plan_query import fetch_plan
from shared.realtime import RateKeeper
from shared.runtime import Service, setup_logging
from shared.service_cli import load_common, run_main
from shared.stats import Windows
from shared.zenoh_config import ZenohSettings

SERVICE = "motor_bridge"
STOP_ALL = dict.fromkeys(SERVO_NAMES, STOP)
ALIVE_QUERY_TIMEOUT_S = 1.0  # bound of the start-up liveliness query (it returns as soon as the router answered)
TIMING_WINDOW = 4096  # durations kept per phase for the status percentiles
log = logging.getLogger(f"hopper.{SERVICE}")


class BridgeService:
    """The bridge process: zenoh service, moteus transport and the tick loop around a :class:`BridgeCore`."""

    def __init__(self, robot: RobotConfig, zenoh: ZenohSettings, encoders: EncoderSource, *,
                 time_mode: str = "lockstep", controller: str = "controller", sim: str = "sim",
                 startup_timeout_s: float = 10.0, transport_args: argparse.Namespace | None = None,
                 link_factory: Callable[[Windows], st.ServoTransport] | None = None) -> None:
        self.lockstep = check_time_mode(time_mode)
        self.robot, self.servos, self.zenoh, self.encoders = robot, robot.servos, zenoh, encoders
        self.startup_timeout_s = startup_timeout_s
        self.transport_args = transport_args  # moteus transport flags (services/motor_bridge/transport.py)
        self.open_link = link_factory or functools.partial(  # the servos (opened in run) given the timings
            moteus_io.open_link, self.servos, encoders, zenoh, transport_args)
        self.period_ns = round(1e9 / (robot.sim.rate_hz if self.lockstep else robot.control.rate_hz))
        self.core = BridgeCore(self.servos, encoders, self.period_ns, robot.safety,
                               RigKinematics.from_config(robot.geometry))
        self.svc = Service(SERVICE, zenoh, info=self._info)
        self.missed_ticks = 0
        # wall time per phase of a tick: the CAN cycle, and in lockstep the waits for SIM_TICK and the command
        self.timings = Windows(("cycle", "tick_wait", "command_wait"), TIMING_WINDOW)
        self.waker = Waker(self.svc.stop_event)
        self.ls = Lockstep(self.core, robot.lockstep, self.waker, WaitToken(self.svc), self.timings,
                           controller=controller, sim=sim)
        self._loop: asyncio.AbstractEventLoop | None = None
        self.link: st.ServoTransport | None = None
        self._bound = self.ls.while_sim_alive if self.lockstep else (  # how long a cycle may take
            lambda aw: asyncio.wait_for(aw, self.servos.call_timeout_s))

    def __enter__(self) -> BridgeService:
        try:
            self.svc.__enter__()
        except zenoh.ZError as exc:
            raise HopperError(f"cannot join the bus at {', '.join(self.zenoh.connect)}: {exc}") from None
        self._state_pub = self.svc.publisher(topics.JOINT_STATE)
        self._event_pub = self.svc.publisher(topics.BRIDGE_EVENTS)
        return self

    def __exit__(self, *exc: object) -> None:
        self.svc.close()

    def _info(self) -> dict[str, float]:
        return {**self.core.info(), "missed_ticks": float(self.missed_ticks), "lockstep": float(self.lockstep),
                "rate_hz": 1e9 / self.period_ns, **self.ls.info(),
                **(self.link.info() if self.link else {"cycles": 0.0}), **self.timings.info()}

    # ------------------------------------------------------------------------------ bus -> loop
    def _post(self, fn: Callable[..., object], *args: Any) -> None:
        """Run ``fn(*args)`` on the event loop (called from zenoh threads), then wake the loop's waits."""
        def call() -> None:
            fn(*args)
            self.waker.notify()
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(call)

    def _on_arm(self, req: m.ArmRequest) -> None:
        self._publish(self.core.on_arm(req), self._now_ns())

    def _on_alive(self, name: str, alive: bool) -> None:
        self.ls.alive.update(name, alive)
        if name == self.ls.controller and alive != self.core.controller_alive:
            log.info("controller %r %s", name, "is alive" if alive else "liveliness token gone")
            self.core.on_controller_alive(alive)

    # ------------------------------------------------------------------------------ servos
    async def _cycle(self, commands: st.Commands) -> st.Replies | None:
        """One transport cycle for both servos; None if either did not answer in time."""
        assert self.link is not None
        return await self.link.cycle(commands, self._bound)

    def _publish(self, ev: Event, stamp_ns: int) -> None:
        level = logging.INFO if ev.kind in ("ready", "shutdown", "recovered", "armed") else logging.WARNING
        log.log(level, "%s: %s", ev.kind, ev.reason)
        self._event_pub.put(self.core.event_message(ev, stamp_ns, self._event_pub.next_seq(), SERVICE))

    def _now_ns(self) -> int:
        return self.ls.time_ns if self.lockstep else time.monotonic_ns()

    async def _startup(self) -> bool:
        """Stop both servos until they report STOPPED without fault; False if asked to stop meanwhile.  In lockstep
        the sim must be on the bus first, and a stop cycle counts only once its ``SIM_TICK`` arrived too."""
        assert self.link is not None
        deadline = time.monotonic() + self.startup_timeout_s
        for name in self.svc.alive(ALIVE_QUERY_TIMEOUT_S):  # a controller up before us is seen at the first tick
            self._on_alive(name, True)
        if self.lockstep:
            await self.ls.await_sim_on_bus(self.startup_timeout_s)
        problem = "no reply"
        while not self.svc.stop_event.is_set():
            tick = self.ls.tick
            replies = await self._cycle(STOP_ALL)
            if replies is not None and (not self.lockstep or await self.ls.await_sim(tick)):
                problem = self.core.on_startup_replies(replies)
                if not problem:
                    return True
                await asyncio.sleep(self.period_ns * 1e-9)
            if time.monotonic() > deadline:
                raise HopperError(f"servos {self.link.ids} not ready after {self.startup_timeout_s:.1f} s: {problem}")
        return False

    async def _tick(self, now_ns: int) -> m.JointState | None:
        assert self.link is not None
        state, events = await st.tick(self.core, self.link, self._bound, now_ns)
        if state is not None:
            self._state_pub.put(state)
        for ev in events:
            self._publish(ev, now_ns)
        return state

    async def _run_lockstep(self) -> None:
        while not self.svc.stop_event.is_set():
            tick = self.ls.tick
            state = await self._tick(self.ls.time_ns)
            await self.ls.after_tick(tick, state, time.monotonic())

    async def _run_realtime(self) -> None:
        """One tick per slot of ``control.rate_hz`` (shared.realtime.RateKeeper: missed slots are counted and
        skipped, never made up in a burst)."""
        rate = RateKeeper(1e9 / self.period_ns, stop=self.svc.stop_event)
        self.svc.track(rate)
        while not self.svc.stop_event.is_set():
            self.missed_ticks += rate.wait()
            await asyncio.sleep(0)  # run the bus callbacks (commands) that queued up while it slept
            await self._tick(time.monotonic_ns())

    async def run(self) -> None:
        """Start-up, the tick loop until SIGINT/SIGTERM, then stop both servos."""
        self._loop = asyncio.get_running_loop()
        self.waker.start()
        self.svc.subscribe(topics.JOINT_COMMAND, lambda msg: self._post(self.core.on_command, msg))
        self.svc.subscribe(topics.ARM, lambda msg: self._post(self._on_arm, msg))
        self.svc.subscribe(topics.PLAN, lambda msg: self._post(self.core.on_plan, msg))
        # a bridge (re)started after the planner published asks for the current plan once, so the guard's plan
        # check holds from the first jump on
        await asyncio.to_thread(fetch_plan, self.svc, lambda msg: self._post(self.core.on_plan, msg))
        self.svc.watch_alive(lambda name, alive: self._post(self._on_alive, name, alive))
        if self.lockstep:
            self.svc.subscribe(topics.SIM_TICK, lambda msg: self._post(self.ls.on_sim_tick, msg))
            self.svc.watch_tokens(topics.PLAN_WAIT, lambda name, on: self._post(self.ls.plan_waits.update, name, on))
        self.link = link = self.open_link(self.timings)
        self.svc.add_drop_source(link.dropped_bad)
        try:
            if not await self._startup():
                return
            self._publish(Event("ready", f"servos {link.ids} stopped without fault; "
                                         f"{'lockstep' if self.lockstep else 'realtime'} at "
                                         f"{1e9 / self.period_ns:.1f} Hz"), self._now_ns())
            await (self._run_lockstep() if self.lockstep else self._run_realtime())
        finally:
            stopped = await self._cycle(STOP_ALL) is not None
            self._publish(Event("shutdown", "servos stopped" if stopped else "stop sent, no reply"), self._now_ns())
            link.close()
            self._loop = None


def run(args: argparse.Namespace) -> int:
    setup_logging(SERVICE, args.log_level)
    common = load_common(args)
    encoders = make_encoder_source(args.encoders, common.robot.servos)
    check_args(args)
    with BridgeService(common.robot, common.zenoh, encoders, time_mode=args.time_mode, controller=args.controller,
                       sim=args.sim, startup_timeout_s=args.startup_timeout, transport_args=args) as bridge:
        bridge.svc.install_signal_handlers()
        asyncio.run(bridge.run())
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-motor-bridge", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
