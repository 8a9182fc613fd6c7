"""``hopper-controller``: the controller service, a thin shell around :class:`ControllerCore`.

FootState in (``control.trigger`` = ``estimate``: one tick per new estimate, in the subscriber's thread; ``rate``: a
``control.rate_hz`` timer on the latest estimate), Plan and StopRequest in, JointCommand (``source_seq`` = the
estimate's seq), ControllerEvent and ReplanRequest out (:mod:`.wire`), and the ``CONTROLLER_STATE_QUERY`` queryable
(the last events, then an ``event="state"`` snapshot: query with ``ConsolidationMode.NONE``).  Nothing goes out
before the first estimate; when estimates stop, a hold command goes out every ``control.input_staleness_s``.  The
plan is asked of the planner's ``PLAN_QUERY`` at start-up until one arrives.  ``--time-mode lockstep`` (as
``hopper run`` starts it): each new estimate ticks in the controller's thread on the sim's clock, after the wait
for any plan it asked for (:mod:`.inbox`); never with real servos (``realtime``, the default, keeps the wall-clock
watchdog).
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time
import uuid

import zenoh

from services.controller import wire
from services.controller.core import HOLD_LABEL, Command, ControllerCore, Event, inputs_from_estimate
from services.controller.inbox import EstimateInbox, PlanInbox
from services.controller.settings import build_parser, robot_from_args
from shared import messages as m
from shared import topics
from shared.config import RobotConfig
from shared.lockstep import WaitToken, check_time_mode
from shared.plan_query import fetch_plan_until
from shared.runtime import Service, setup_logging
from shared.service_cli import run_main
from shared.zenoh_config import ZenohSettings

RECENT_EVENTS = 32
MIN_WAIT_NS = 1_000_000  # the stale watchdog never spins faster than 1 kHz
STOP_POLL_S = 0.1  # lockstep waits check the stop event this often


class ControllerService:
    """The controller process: owns the session, the timing and the core.  Use as a context manager."""

    def __init__(self, robot: RobotConfig, settings: ZenohSettings, time_mode: str = "realtime") -> None:
        self.lockstep = check_time_mode(time_mode)
        self.robot = robot
        self.core = ControllerCore(robot)
        # its liveliness token once it subscribes: a lockstep bridge that sees it counts on it hearing the next estimate
        self.svc = Service("controller", settings, info=self._info, announce=False)
        self._inbox = EstimateInbox()
        self._on_arrival = robot.control.trigger == "estimate" and not self.lockstep
        self._tick_lock = threading.Lock()
        self._last_tick_ns = 0
        # lockstep: the plan-wait token is shown while the loop waits on a plan
        self.plans = PlanInbox(self.svc.stop_event, robot.lockstep, self.svc.log, WaitToken(self.svc))
        self._stop_requested = threading.Event()
        self._recent: collections.deque[m.ControllerEvent] = collections.deque(maxlen=RECENT_EVENTS)
        self._commands = 0
        self._last_seq = -1
        self._last_label = HOLD_LABEL
        self._fetcher: threading.Thread | None = None
        self.session_id = uuid.uuid4().hex  # this process's identity in its commands: the bridge's arm holds for it

    # lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> ControllerService:
        svc = self.svc.__enter__()
        try:
            self._cmd_pub = svc.publisher(topics.JOINT_COMMAND)
            self._ev_pub = svc.publisher(topics.CONTROLLER_EVENTS)
            self.plans.requests = svc.publisher(topics.REPLAN_REQUEST)
            svc.subscribe(topics.FOOT_STATE, self._on_estimate)
            svc.subscribe(topics.PLAN, self.plans.put)
            svc.watch_alive(self.plans.alive.update)  # a lockstep plan wait ends when the planner leaves the bus
            svc.announce()
            svc.subscribe(topics.STOP, self._on_stop)
            svc.queryable(topics.CONTROLLER_STATE_QUERY, self._on_state_query)
        except BaseException:
            svc.close()
            raise
        if self.lockstep:  # the first tick waits for the first plan: the bridge and the sim wait for its answer
            self.plans.token.show()
        self._fetcher = fetch_plan_until(self.svc, self.plans.put, lambda: self.core.plan_id >= 0 or bool(self.plans))
        return self

    def __exit__(self, *exc: object) -> None:
        self.svc.stop_event.set()
        if self._fetcher is not None:
            self._fetcher.join(timeout=2.0)
        self.svc.close()

    def _on_estimate(self, fs: m.FootState) -> None:
        self._inbox.put(fs)
        if self._on_arrival:  # trigger "estimate": tick right here, in the subscriber's thread
            self.tick(fs, 0.0)
        elif self.lockstep:
            self._inbox.poke()

    def _on_stop(self, req: m.StopRequest) -> None:
        self.svc.log.warning("stop requested: %s", req.reason)
        self._stop_requested.set()
        self._inbox.poke()

    # loop ------------------------------------------------------------------------------------
    def run(self) -> None:
        """Tick until the stop event (SIGINT/SIGTERM) fires."""
        if self.lockstep:
            self._run_lockstep()
        elif self.robot.control.trigger == "estimate":
            self._run_on_estimates()
        else:
            self._run_at_rate()

    def _run_lockstep(self) -> None:
        """Tick each new estimate here (and once more on a stop request), after any plan wait."""
        while not self.svc.stop_event.is_set():
            if not self._inbox.wait_poke(STOP_POLL_S):
                continue
            msg, _ = self._inbox.latest()
            if msg is None or (msg.seq == self._last_seq and not self._stop_requested.is_set()):
                continue
            self.plans.await_answer(self.core.pending_request, self.core.plan_id >= 0)
            self.tick(msg, 0.0)

    def _run_on_estimates(self) -> None:
        """Estimates tick on arrival; this loop only re-ticks the last one when it went stale (or on stop)."""
        stale_ns = round(self.robot.control.input_staleness_s * 1e9)
        wait_ns = stale_ns
        while not self.svc.stop_event.is_set():
            poked = self._inbox.wait_poke(wait_ns * 1e-9)
            msg, rx_ns = self._inbox.latest()
            now = time.monotonic_ns()
            if msg is not None and (poked or now - self._last_tick_ns >= stale_ns):
                self.tick(msg, (now - rx_ns) * 1e-9)
                now = time.monotonic_ns()
            wait_ns = max(MIN_WAIT_NS, self._last_tick_ns + stale_ns - now)

    def _run_at_rate(self) -> None:
        period = 1.0 / self.robot.control.rate_hz
        next_t = time.monotonic()
        while not self.svc.stop_event.is_set():
            msg, rx_ns = self._inbox.latest()
            if msg is not None:
                self.tick(msg, (time.monotonic_ns() - rx_ns) * 1e-9)
            next_t += period
            now = time.monotonic()
            if next_t < now - period:  # fell behind by more than a period: skip, do not burst
                next_t = now
            self.svc.stop_event.wait(max(0.0, next_t - now))

    def tick(self, fs: m.FootState, age_s: float) -> Command:
        """One core step on estimate ``fs`` (``age_s`` since it arrived); publishes everything it yields."""
        with self._tick_lock:
            return self._step(fs, age_s)

    def _step(self, fs: m.FootState, age_s: float) -> Command:
        self._last_tick_ns = time.monotonic_ns()
        # outputs live on the estimate's clock (sim time in lockstep): the stamp of the state answered,
        # advanced by its age only for a stale re-tick; so a replay of the same inputs gives the same outputs
        now = fs.stamp_ns + (round(age_s * 1e9) if fs.seq == self._last_seq else 0)
        self._last_seq = fs.seq
        plan = self.plans.pop()
        inp = inputs_from_estimate(fs, now * 1e-9, age_s=age_s, stop=self._stop_requested.is_set(), plan=plan)
        cmd, events = self.core.step(inp)
        if self.lockstep and cmd.replan is not None:  # the next tick waits for the answer: say so first
            self.plans.token.show()
        self._cmd_pub.put(wire.command_message(cmd, now, self._cmd_pub.next_seq(), fs.seq, self.session_id))
        self._commands += 1
        for ev in events:
            self._publish_event(ev, now)
        if cmd.replan is not None:
            ask = cmd.replan
            self.plans.request(lambda seq: wire.replan_message(ask, now, seq))
        self._last_label = cmd.state
        return cmd

    def _publish_event(self, ev: Event, now_ns: int) -> None:
        msg = wire.event_message(ev, now_ns, self._ev_pub.next_seq())
        self._ev_pub.put(msg)
        self._recent.append(msg)
        if ev.event != "transition":
            self.svc.log.info("%s %s -> %s (jump %d) %s %s", ev.event, ev.from_state, ev.to_state, ev.jump,
                              ev.detail, {k: round(v, 4) for k, v in msg.values.items()})

    # queries ---------------------------------------------------------------------------------
    def state_reply(self) -> m.ControllerEvent:
        """The snapshot (:func:`.wire.state_message`) with the shell's counts."""
        with self._tick_lock:
            return wire.state_message(self.core, time.monotonic_ns(), self._last_label, {
                "commands": float(self._commands), "plan_waits": float(self.plans.waits),
                "replan_resends": float(self.plans.resends), "plan_wait_timeouts": float(self.plans.wait_timeouts)})

    def _on_state_query(self, query: zenoh.Query) -> m.Message:
        """The recent events (one reply each), then the snapshot."""
        for ev in list(self._recent):
            query.reply(query.key_expr, m.encode(ev), encoding="application/msgpack")
        return self.state_reply()

    def _info(self) -> dict[str, float]:
        return self.state_reply().values


def run(args: argparse.Namespace) -> int:
    robot, settings = robot_from_args(args)
    setup_logging("controller", args.log_level)
    with ControllerService(robot, settings, time_mode=args.time_mode) as service:
        service.svc.install_signal_handlers()
        service.svc.log.info("running: %s, trigger=%s rate=%.0f Hz feedback=%s backflip=%s", args.time_mode,
                             robot.control.trigger, robot.control.rate_hz, robot.control.feedback,
                             robot.control.backflip)
        service.run()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-controller", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
