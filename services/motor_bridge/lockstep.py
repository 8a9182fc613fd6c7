"""The motor bridge's waits on the sim's clock (``--time-mode lockstep``, deterministic with the simulator).

The sim advances one period per bridge cycle and publishes ``SIM_TICK``; joint states are stamped with sim time.
Each tick the bridge waits for that ``SIM_TICK`` (while the sim's liveliness token is there), then for the command
answering the state it just published (while the controller and the estimator are on the bus: a lockstep controller
holds its answer while a replan is solved, and shows its plan-wait token meanwhile), then, while disarmed, for the
operator's arm.  Every wait ends as :mod:`shared.lockstep` says: on its answer or when the peer leaves the bus
(``lockstep.stuck_s`` is the last resort).  Command age is measured in sim time.  (``realtime``: the bridge ticks
at ``control.rate_hz`` on the monotonic clock, and none of this applies.)
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any

from services.motor_bridge.core import BridgeCore, BridgeState
from shared import messages as m
from shared.config import Lockstep as LockstepSettings
from shared.errors import HopperError
from shared.lockstep import Peers, PeerWait, Verdict, WaitToken
from shared.stats import Windows

STOP_POLL_S = 0.1  # a long wait checks the stop event (and the stuck clock) this often
log = logging.getLogger("hopper.motor_bridge")


class Waker:
    """Wakes the bridge's asyncio loop on bus input: :meth:`notify` (on the loop), :meth:`wait_for` a condition."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self._event: asyncio.Event | None = None

    def start(self) -> None:
        """Bind to the running loop (before it, :meth:`notify` does nothing)."""
        self._event = asyncio.Event()

    def notify(self) -> None:
        if self._event is not None:
            self._event.set()

    async def wait_for(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``cond()`` (re-checked on every bus input); False after ``timeout_s`` wall time or on
        the stop event (checked every ``STOP_POLL_S``)."""
        assert self._event is not None
        deadline = time.monotonic() + timeout_s
        while not cond():
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.stop.is_set():
                return False
            self._event.clear()
            try:
                await asyncio.wait_for(self._event.wait(), min(remaining, STOP_POLL_S))
            except TimeoutError:
                continue
        return True


class Lockstep:
    """The sim's clock as the bridge sees it (its last ``SIM_TICK``) and the waits of a lockstep tick."""

    def __init__(self, core: BridgeCore, settings: LockstepSettings, waker: Waker, token: WaitToken,
                 timings: Windows, *, controller: str, sim: str, estimator: str = "estimator") -> None:
        self.core, self.settings, self.waker, self.token, self.timings = core, settings, waker, token, timings
        self.controller, self.sim, self.estimator = controller, sim, estimator
        self.alive = Peers()
        self.plan_waits = Peers()  # services showing their plan-wait token (topics.PLAN_WAIT)
        self.tick = -1
        self.time_ns = 0
        self.tick_wait_timeouts = 0
        self.command_wait_timeouts = 0  # answer waits ended without the answer (a peer gone, or stuck)
        self.command_waits_stuck = 0

    @property
    def sim_alive(self) -> bool:
        return self.sim in self.alive

    def info(self) -> dict[str, float]:
        return {"tick_wait_timeouts": float(self.tick_wait_timeouts),
                "command_wait_timeouts": float(self.command_wait_timeouts),
                "command_waits_stuck": float(self.command_waits_stuck),
                "controller_plan_wait": float(self.controller in self.plan_waits)}

    async def await_sim_on_bus(self, timeout_s: float) -> None:
        """Start-up: wait for the sim's liveliness token, so that no early frame advances it unseen.
        :raises HopperError: none after ``timeout_s`` (unless the bridge is stopping)."""
        if not await self.waker.wait_for(lambda: self.sim_alive, timeout_s) and not self.waker.stop.is_set():
            raise HopperError(f"no simulator {self.sim!r} on the bus after {timeout_s:.1f} s "
                              "(lockstep needs one; use --time-mode realtime for hardware)")

    def on_sim_tick(self, tick: m.SimTick) -> None:
        if tick.tick > self.tick:
            self.tick, self.time_ns = tick.tick, tick.sim_time_ns
            self.waker.notify()

    async def while_sim_alive(self, aw: Awaitable[Any]) -> Any:
        """``await aw`` while the sim is on the bus (its liveliness token) -- a lockstep sim answers every
        frame, so a wall-clock limit would only make a slow tick of a loaded box a different run.
        :raises TimeoutError: the sim's token went away (or the bridge is stopping) first."""
        task = asyncio.ensure_future(aw)
        while not (await asyncio.wait({task}, timeout=STOP_POLL_S))[0]:
            if not self.sim_alive or self.waker.stop.is_set():
                task.cancel()
                raise TimeoutError
        return task.result()

    async def await_sim(self, tick: int) -> bool:
        """Wait for the sim to publish a tick after ``tick`` (as long as it is on the bus); False (counted)
        if its liveliness token went away first."""
        t0 = time.perf_counter_ns()
        ok = await self.waker.wait_for(lambda: self.tick > tick or not self.sim_alive, math.inf)
        ok = ok and self.tick > tick
        self.timings.add("tick_wait", time.perf_counter_ns() - t0)
        self.tick_wait_timeouts += not ok
        return ok

    async def after_tick(self, tick: int, state: m.JointState | None, published_s: float) -> None:
        """The waits after the bridge's tick ``tick`` published ``state`` at ``published_s`` (monotonic s): the sim's
        next tick, then (a state out, a live controller, no fault) the controller's answer and, while disarmed, the
        arm."""
        await self.await_sim(tick)
        if state is not None and self.core.controller_alive and self.core.state is not BridgeState.FAULTED:
            await self.await_answer(state.seq, published_s)
            await self.await_arm()

    async def await_answer(self, seq: int, published_s: float | None = None) -> bool:
        """Wait for the command answering joint state ``seq`` while the controller and the estimator are on the bus
        (:class:`~shared.lockstep.PeerWait`; a controller waiting on a plan shows its plan-wait token, which stops the
        ``lockstep.stuck_s`` clock).  False (counted) when it ended without the answer."""
        t0 = time.perf_counter_ns()
        answered = self._answered(seq)
        wait = PeerWait(self.alive, (self.controller, self.estimator), self.settings.stuck_s, time.monotonic(),
                        holds=self.plan_waits, asked_s=published_s)  # a controller (re)started since never heard it
        verdict = Verdict.WAITING

        def over() -> bool:
            nonlocal verdict
            verdict = wait.verdict(answered(), time.monotonic())
            return verdict is not Verdict.WAITING

        await self.waker.wait_for(over, math.inf)
        self.timings.add("command_wait", time.perf_counter_ns() - t0)
        ok = verdict is Verdict.ANSWERED
        self.command_wait_timeouts += not ok
        if verdict is Verdict.STUCK:
            self.command_waits_stuck += 1
            log.warning("lockstep: no answer to joint state %d after %.0f s with the controller on the bus (stuck): "
                        "ticking on", seq, self.settings.stuck_s)
        return ok

    def _answered(self, seq: int) -> Callable[[], bool]:
        """Condition: the command in use answers joint state ``seq`` (or a later one), or the controller is gone."""
        return lambda: self.core.command_source_seq >= seq or not self.core.controller_alive

    async def await_arm(self) -> None:
        """While disarmed with a live controller that commands, hold the sim's clock until the operator arms (the
        plan-wait token meanwhile tells the sim this is no stall), so the first armed tick is the same sim tick
        however long the arm takes."""
        core = self.core
        if core.armed or core.command_source_seq < 0 or core.state is BridgeState.FAULTED:
            return
        with self.token:
            while not (core.armed or not core.controller_alive or self.waker.stop.is_set()):
                await self.waker.wait_for(lambda: core.armed or not core.controller_alive, STOP_POLL_S)
