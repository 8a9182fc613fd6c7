"""``hopper-motor-bridge``: controller commands to two moteus servos over python-can CAN-FD, joint states back.

One long-lived asyncio loop owns the moteus transport (:mod:`services.motor_bridge.transport`: chosen by
``servos.interface`` / ``servos.channel`` or moteus' own transport flags -- fdcanusb, pi3hat, any python-can
interface; ``hopper_zenoh`` for the simulator).  Each tick
is one ``transport.cycle`` carrying, for both servos, the command built by the library
(``make_position`` / ``make_stop``, with ``watchdog_timeout`` on every position command) and the
query; every call is bounded by ``servos.call_timeout_s`` (in lockstep it lasts while the sim is on the bus: a
late reply there must not cost a tick).  Decisions are made by
:class:`~services.motor_bridge.core.BridgeCore`.

Time modes (``--time-mode``):

- ``lockstep`` (default, deterministic with the simulator): the sim advances one period per cycle and
  publishes ``SIM_TICK``; joint states are stamped with sim time, the bridge waits for that tick (while the sim's
  liveliness token is there) and for the command answering the state it just published (``servos.lockstep_wait_s``,
  or up to ``servos.lockstep_answer_wait_s`` while the controller shows its plan-wait token: a lockstep
  controller holds its answer while a replan is solved), and command age is measured in sim time.
- ``realtime``: the bridge ticks at ``control.rate_hz`` on the monotonic clock; ages are wall time.

Start-up stops both servos (clearing faults) until both report STOPPED without fault, then publishes a
``ready`` event; shutdown stops them and publishes ``shutdown``.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import math
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

import can
import moteus
import zenoh
from moteus.protocol import Mode

from services.motor_bridge import transport as moteus_transport
from services.motor_bridge.core import (
    SERVO_NAMES,
    STOP,
    BridgeCore,
    BridgeState,
    EncoderSource,
    Event,
    ServoCommand,
    ServoReply,
    make_encoder_source,
)
from shared import messages as m
from shared import stats, topics
from shared.config import RobotConfig, Servos
from shared.errors import ConfigError, HopperError
from shared.kinematics import RigKinematics
from shared.realtime import RateKeeper
from shared.runtime import Service, setup_logging
from shared.service_cli import add_common_args, load_common, run_main
from shared.zenoh_config import ZenohSettings

SERVICE = "motor_bridge"
TIME_MODES = ("lockstep", "realtime")
STOP_POLL_S = 0.1  # a long wait checks the stop event this often
STOP_ALL = dict.fromkeys(SERVO_NAMES, STOP)
ALIVE_QUERY_TIMEOUT_S = 1.0  # bound of the start-up liveliness query (it returns as soon as the router answered)
TIMING_WINDOW = 4096  # durations kept per phase for the status percentiles
log = logging.getLogger(f"hopper.{SERVICE}")




def make_controllers(servos: Servos, encoders: EncoderSource, transport: moteus.Transport
                     ) -> dict[str, moteus.Controller]:
    """One ``moteus.Controller`` per servo; the query includes the encoder source's extra registers."""
    out = {}
    for name in SERVO_NAMES:
        qr = moteus.QueryResolution()
        # moteus' documented way to query registers QueryResolution has no field for (an instance attribute:
        # the class default stays empty)
        qr._extra = encoders.query_registers(name)
        out[name] = moteus.Controller(id=getattr(servos, name).id, query_resolution=qr, transport=transport)
    return out


class BridgeService:
    """The bridge process: zenoh service, moteus transport and the tick loop around a :class:`BridgeCore`."""

    def __init__(self, robot: RobotConfig, zenoh: ZenohSettings, encoders: EncoderSource, *,
                 time_mode: str = "lockstep", controller: str = "controller", sim: str = "sim",
                 startup_timeout_s: float = 10.0, transport_args: argparse.Namespace | None = None) -> None:
        if time_mode not in TIME_MODES:
            raise ConfigError("--time-mode", f"must be one of {list(TIME_MODES)}", time_mode, source="cli")
        self.robot = robot
        self.servos = robot.servos
        self.zenoh = zenoh
        self.encoders = encoders
        self.lockstep = time_mode == "lockstep"
        self.controller_name = controller
        self.sim_name = sim
        self.startup_timeout_s = startup_timeout_s
        self.transport_args = transport_args  # moteus transport flags (services/motor_bridge/transport.py)
        rate_hz = robot.sim.rate_hz if self.lockstep else robot.control.rate_hz
        self.period_ns = round(1e9 / rate_hz)
        self.core = BridgeCore(self.servos, encoders, self.period_ns, robot.safety,
                               RigKinematics.from_config(robot.geometry))
        self.svc = Service(SERVICE, zenoh, info=self._info)
        self.ids = {name: getattr(self.servos, name).id for name in SERVO_NAMES}
        self.missed_ticks = 0
        self.tick_wait_timeouts = 0
        self.command_wait_timeouts = 0
        self._alive: set[str] = set()
        self._plan_waits: set[str] = set()  # services showing their plan-wait token (topics.PLAN_WAIT)
        self.cycles = 0
        # wall time per phase of a tick: the CAN cycle, and in lockstep the waits for SIM_TICK and the command
        self._timings: dict[str, collections.deque[int]] = {
            name: collections.deque(maxlen=TIMING_WINDOW) for name in ("cycle", "tick_wait", "command_wait")}
        self._sim_tick = -1
        self._sim_time_ns = 0
        self._modes = dict.fromkeys(SERVO_NAMES, -1)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None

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
        out = self.core.info()
        out.update(missed_ticks=float(self.missed_ticks), tick_wait_timeouts=float(self.tick_wait_timeouts),
                   command_wait_timeouts=float(self.command_wait_timeouts),
                   cycles=float(self.cycles), lockstep=float(self.lockstep), rate_hz=1e9 / self.period_ns,
                   controller_plan_wait=float(self.controller_name in self._plan_waits))
        for bus in self._can_buses():  # bad frames its CAN bus dropped (hopper_zenoh)
            out["can_dropped_bad"] = out.get("can_dropped_bad", 0.0) + bus.dropped_bad
            out["can_dropped_rx"] = out.get("can_dropped_rx", 0.0) + getattr(bus, "dropped_rx", 0)
        for phase, samples in self._timings.items():
            window = list(samples)
            for name, v in zip(("p50", "p99", "max"), stats.percentiles(window, (0.5, 0.99, 1.0))) if window else ():
                out[f"{phase}_{name}_us"] = v * 1e-3
        return out

    def _can_buses(self) -> list[Any]:
        """The python-can buses under the moteus transport that count dropped frames (shared/can_zenoh.py)."""
        transport = getattr(self, "transport", None)
        inner = getattr(transport, "_transport", transport)  # PythonCan wraps a Transport; a plain one is itself
        devices = getattr(inner, "_devices", [])
        buses = [getattr(d, "_can", None) for d in devices] + list(devices)  # python-can buses, cycle devices
        return [b for b in buses if hasattr(b, "dropped_bad")]

    # ------------------------------------------------------------------------------ bus -> loop
    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        """Run ``fn(*args)`` on the event loop (called from zenoh threads)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(fn, *args)

    def _on_command(self, cmd: m.JointCommand) -> None:
        self.core.on_command(cmd)
        self._notify()

    def _on_arm(self, req: m.ArmRequest) -> None:
        self._publish(self.core.on_arm(req), self._now_ns())
        self._notify()

    def _on_sim_tick(self, tick: m.SimTick) -> None:
        if tick.tick > self._sim_tick:
            self._sim_tick, self._sim_time_ns = tick.tick, tick.sim_time_ns
            self._notify()

    def _on_alive(self, name: str, alive: bool) -> None:
        if alive:
            self._alive.add(name)
        else:
            self._alive.discard(name)
        if name == self.controller_name and alive != self.core.controller_alive:
            log.info("controller %r %s", name, "is alive" if alive else "liveliness token gone")
            self.core.on_controller_alive(alive)
        self._notify()

    def _on_plan_wait(self, name: str, present: bool) -> None:
        (self._plan_waits.add if present else self._plan_waits.discard)(name)
        self._notify()

    def _notify(self) -> None:
        if self._wake is not None:
            self._wake.set()

    async def _wait_for(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``cond()`` (re-checked on every bus input); False after ``timeout_s`` wall time or on
        the stop event (checked every ``STOP_POLL_S``)."""
        assert self._wake is not None
        deadline = time.monotonic() + timeout_s
        while not cond():
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.svc.stop_event.is_set():
                return False
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), min(remaining, STOP_POLL_S))
            except TimeoutError:
                continue
        return True

    # ------------------------------------------------------------------------------ servos
    def _frame(self, controller: moteus.Controller, cmd: ServoCommand) -> Any:
        if cmd.stop:
            return controller.make_stop(query=True)
        return controller.make_position(position=cmd.position_rev, velocity=cmd.velocity_rps,
                                        feedforward_torque=cmd.torque_nm, kp_scale=cmd.kp_scale,
                                        kd_scale=cmd.kd_scale, maximum_torque=cmd.max_torque_nm,
                                        watchdog_timeout=self.servos.watchdog_timeout_s, query=True)

    async def _cycle(self, commands: dict[str, ServoCommand]) -> dict[str, ServoReply] | None:
        """One transport cycle for both servos; None if either did not answer within the call timeout."""
        t0 = time.perf_counter_ns()
        frames = [self._frame(self.controllers[name], commands[name]) for name in SERVO_NAMES]
        try:
            cycle = self.transport.cycle(frames)
            results = await (self._while_sim_alive(cycle) if self.lockstep else asyncio.wait_for(
                cycle, self.servos.call_timeout_s))
        except TimeoutError:
            return None
        except (can.CanError, OSError, RuntimeError) as exc:  # RuntimeError: moteus' fdcanusb/serial errors
            log.warning("CAN cycle failed: %s", exc)
            return None
        self.cycles += 1
        self._timings["cycle"].append(time.perf_counter_ns() - t0)
        by_id = {r.id: r.values for r in results}
        if any(self.ids[name] not in by_id for name in SERVO_NAMES):
            return None
        return {name: ServoReply.from_values(by_id[self.ids[name]]) for name in SERVO_NAMES}

    def _publish(self, ev: Event, stamp_ns: int) -> None:
        level = logging.INFO if ev.kind in ("ready", "shutdown", "recovered", "armed") else logging.WARNING
        log.log(level, "%s: %s", ev.kind, ev.reason)
        self._event_pub.put(m.SafetyEvent(stamp_ns=stamp_ns, seq=self._event_pub.next_seq(), source=SERVICE,
                                          kind=ev.kind, reason=ev.reason, safe_state=self.servos.safe_mode,
                                          hip_mode=self._modes["hip"], knee_mode=self._modes["knee"]))

    def _now_ns(self) -> int:
        return self._sim_time_ns if self.lockstep else time.monotonic_ns()

    async def _while_sim_alive(self, aw: Awaitable[Any]) -> Any:
        """Lockstep: ``await aw`` while the sim is on the bus (its liveliness token) -- a lockstep sim answers every
        frame, so a wall-clock limit would only make a slow tick of a loaded box a different run.
        :raises TimeoutError: the sim's token went away (or the bridge is stopping) first."""
        task = asyncio.ensure_future(aw)
        while not (await asyncio.wait({task}, timeout=STOP_POLL_S))[0]:
            if self.sim_name not in self._alive or self.svc.stop_event.is_set():
                task.cancel()
                raise TimeoutError
        return task.result()

    async def _await_sim(self, tick: int) -> bool:
        """Lockstep: wait for the sim to publish a tick after ``tick`` (as long as it is on the bus); False (counted)
        if its liveliness token went away first."""
        if not self.lockstep:
            return True
        t0 = time.perf_counter_ns()
        ok = await self._wait_for(lambda: self._sim_tick > tick or self.sim_name not in self._alive, math.inf)
        ok = ok and self._sim_tick > tick
        self._timings["tick_wait"].append(time.perf_counter_ns() - t0)
        self.tick_wait_timeouts += not ok
        return ok

    async def _startup(self) -> bool:
        """Stop both servos until they report STOPPED without fault; False if asked to stop meanwhile.

        In lockstep the sim must be on the bus first (its liveliness token), so that no early frame
        advances it unseen, and a stop cycle counts only once its ``SIM_TICK`` arrived too.
        """
        deadline = time.monotonic() + self.startup_timeout_s
        for name in self.svc.alive(ALIVE_QUERY_TIMEOUT_S):  # a controller up before us is seen at the first tick
            self._on_alive(name, True)
        if (self.lockstep and not await self._wait_for(lambda: self.sim_name in self._alive, self.startup_timeout_s)
                and not self.svc.stop_event.is_set()):
            raise HopperError(f"no simulator {self.sim_name!r} on the bus after {self.startup_timeout_s:.1f} s "
                              "(lockstep needs one; use --time-mode realtime for hardware)")
        problem = "no reply"
        while not self.svc.stop_event.is_set():
            tick = self._sim_tick
            replies = await self._cycle(STOP_ALL)
            if replies is not None and await self._await_sim(tick):
                self._modes = {name: r.mode for name, r in replies.items()}
                bad = [f"{name} mode {r.mode} fault {r.fault}" for name, r in replies.items()
                       if r.mode != Mode.STOPPED or r.fault != 0]
                if not bad:
                    return True
                problem = ", ".join(bad)
                await asyncio.sleep(self.period_ns * 1e-9)
            if time.monotonic() > deadline:
                raise HopperError(f"servos {self.ids} not ready after {self.startup_timeout_s:.1f} s: {problem}")
        return False

    async def _tick(self, now_ns: int) -> m.JointState | None:
        commands, events = self.core.step(now_ns)
        replies = await self._cycle(commands)
        state, more = self.core.on_replies(replies, now_ns)
        if state is not None:
            self._modes = {"hip": state.hip_mode, "knee": state.knee_mode}
            self._state_pub.put(state)
        for ev in events + more:
            self._publish(ev, now_ns)
        return state

    async def _run_lockstep(self) -> None:
        while not self.svc.stop_event.is_set():
            tick = self._sim_tick
            state = await self._tick(self._sim_time_ns)
            await self._await_sim(tick)
            if state is not None and self.core.controller_alive and self.core.state is not BridgeState.FAULTED:
                t0 = time.perf_counter_ns()
                ok = await self._await_answer(state.seq)
                self._timings["command_wait"].append(time.perf_counter_ns() - t0)
                self.command_wait_timeouts += not ok
                await self._await_arm()

    async def _await_arm(self) -> None:
        """Lockstep: while disarmed with a live controller that commands, hold the sim's clock until the operator
        arms (the plan-wait token meanwhile tells the sim this is no stall), so the first armed tick is the same
        sim tick however long the arm takes."""
        core = self.core
        if core.armed or core.command_source_seq < 0 or core.state is BridgeState.FAULTED:
            return
        token = self.svc.declare_token(topics.PLAN_WAIT)
        try:
            while not (core.armed or not core.controller_alive or self.svc.stop_event.is_set()):
                await self._wait_for(lambda: core.armed or not core.controller_alive, STOP_POLL_S)
        finally:
            token.undeclare()

    async def _await_answer(self, seq: int) -> bool:
        """Lockstep: wait ``servos.lockstep_wait_s`` for the command answering joint state ``seq``; while the
        controller shows its plan-wait token, keep waiting (at most ``servos.lockstep_answer_wait_s``), and once the
        token goes, ``lockstep_wait_s`` more for the answer it then sends.  False on a timeout."""
        answered = self._answered(seq)
        ok = await self._wait_for(answered, self.servos.lockstep_wait_s)
        deadline = time.monotonic() + self.servos.lockstep_answer_wait_s
        while not ok and self.controller_name in self._plan_waits and time.monotonic() < deadline:
            await self._wait_for(lambda: answered() or self.controller_name not in self._plan_waits,
                                 deadline - time.monotonic())
            ok = await self._wait_for(answered, self.servos.lockstep_wait_s)
        return ok

    def _answered(self, seq: int) -> Callable[[], bool]:
        """Condition: the command in use answers joint state ``seq`` (or a later one), or the controller is gone."""
        return lambda: self.core.command_source_seq >= seq or not self.core.controller_alive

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
        self._wake = asyncio.Event()
        self.svc.subscribe(topics.JOINT_COMMAND, lambda msg: self._post(self._on_command, msg))
        self.svc.subscribe(topics.ARM, lambda msg: self._post(self._on_arm, msg))
        self.svc.subscribe(topics.PLAN, lambda msg: self._post(self.core.on_plan, msg))
        self.svc.watch_alive(lambda name, alive: self._post(self._on_alive, name, alive))
        if self.lockstep:
            self.svc.subscribe(topics.SIM_TICK, lambda msg: self._post(self._on_sim_tick, msg))
            self.svc.watch_tokens(topics.PLAN_WAIT, lambda name, present: self._post(self._on_plan_wait, name, present))
        self.transport = moteus_transport.make_transport(self.servos, self.zenoh, self.transport_args)
        self.svc.add_drop_source(lambda: sum(b.dropped_bad for b in self._can_buses()))
        try:
            self.controllers = make_controllers(self.servos, self.encoders, self.transport)
            if not await self._startup():
                return
            self._publish(Event("ready", f"servos {self.ids} stopped without fault; "
                                         f"{'lockstep' if self.lockstep else 'realtime'} at "
                                         f"{1e9 / self.period_ns:.1f} Hz"), self._now_ns())
            await (self._run_lockstep() if self.lockstep else self._run_realtime())
        finally:
            stopped = await self._cycle(STOP_ALL) is not None
            self._publish(Event("shutdown", "servos stopped" if stopped else "stop sent, no reply"), self._now_ns())
            self.transport.close()
            self._loop = None


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    parser.add_argument("--time-mode", choices=TIME_MODES, default="lockstep",
                        help="lockstep with the simulator's SIM_TICK (default) or realtime at control.rate_hz")
    parser.add_argument("--encoders", default="aux", metavar="SPEC",
                        help="boom encoder source: aux (moteus aux encoders per config, default), none, "
                             "or package.module:factory")
    parser.add_argument("--controller", default="controller", metavar="NAME",
                        help="service whose liveliness token must be present (default %(default)s)")
    parser.add_argument("--sim", default="sim", metavar="NAME",
                        help="lockstep: the simulator service that must be on the bus first (default %(default)s)")
    parser.add_argument("--startup-timeout", type=float, default=10.0, metavar="S",
                        help="give up if the servos do not answer and clear faults within S seconds (default 10)")
    moteus_transport.add_args(parser)


def run(args: argparse.Namespace) -> int:
    setup_logging(SERVICE, args.log_level)
    common = load_common(args)
    encoders = make_encoder_source(args.encoders, common.robot.servos)
    if not args.startup_timeout > 0:
        raise ConfigError("--startup-timeout", "must be > 0", args.startup_timeout, source="cli")
    with BridgeService(common.robot, common.zenoh, encoders, time_mode=args.time_mode, controller=args.controller,
                       sim=args.sim, startup_timeout_s=args.startup_timeout, transport_args=args) as bridge:
        bridge.svc.install_signal_handlers()
        asyncio.run(bridge.run())
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-motor-bridge", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
