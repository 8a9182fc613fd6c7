"""``hopper-controller``: the controller service, a thin shell around :class:`ControllerCore`.

Bus work only: FootState in (``control.trigger`` = ``estimate``: one tick per new estimate, run in the
subscriber's thread; ``rate``: a ``control.rate_hz`` timer on the latest estimate), Plan and StopRequest in,
JointCommand (``source_seq`` = the estimate's seq), ControllerEvent and ReplanRequest out, and the
``CONTROLLER_STATE_QUERY`` queryable (one ``event="state"`` snapshot reply, then the last events as
further replies: query with ``ConsolidationMode.NONE`` to get them all).

Nothing is published before the first estimate.  When estimates stop, a hold command (the core's safe
posture) goes out every ``control.input_staleness_s``.  A plan is fetched from the planner's
``PLAN_QUERY`` at start-up (retried each second until one arrives on either path).

``--time-mode lockstep`` (with the lockstep sim and bridge, as ``hopper run`` starts them): every new estimate is
ticked in the controller's own thread, and the sim's clock is the only clock.  Before the tick after a replan
request (and the first tick, before the first plan) the controller waits up to ``control.lockstep_plan_wait_s``
(wall) for the plan that answers it, so the plan takes effect at the same sim time however long the planner
takes, and a run is repeatable.  There are no wall-clock stale re-ticks: the bridge measures command age in sim
time.  Never use it with real servos (``realtime``, the default, keeps the wall-clock watchdog).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import sys
import threading
import time
import uuid

import zenoh

from services.controller.core import HOLD_LABEL, Command, ControllerCore, Event, inputs_from_estimate
from services.controller.settings import add_mode_args, apply_modes
from shared import messages as m
from shared import topics
from shared.config import RobotConfig
from shared.runtime import Service, setup_logging
from shared.service_cli import add_common_args, load_common, run_main
from shared.typed_config import override
from shared.zenoh_config import ZenohSettings

RECENT_EVENTS = 32
REPLAN_RESEND_S = 1.0  # lockstep: a replan request without an answer is sent again after this long (wall s)
PLAN_RETRY_S = 1.0
PLAN_QUERY_TIMEOUT_S = 0.5
MIN_WAIT_NS = 1_000_000  # the stale watchdog never spins faster than 1 kHz
TIME_MODES = ("realtime", "lockstep")
STOP_POLL_S = 0.1  # lockstep waits check the stop event this often
FIRST_PLAN = -1  # the lockstep wait key of the first plan (replan request ids count from 0)


class _Inbox:
    """The latest FootState and its receive time (monotonic ns); ``poke`` wakes the loop early."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._msg: m.FootState | None = None
        self._rx_ns = 0
        self._poked = False

    def put(self, msg: m.FootState) -> None:
        with self._cond:
            self._msg, self._rx_ns = msg, time.monotonic_ns()

    def poke(self) -> None:
        with self._cond:
            self._poked = True
            self._cond.notify_all()

    def latest(self) -> tuple[m.FootState | None, int]:
        """(message, receive time ns)."""
        with self._cond:
            return self._msg, self._rx_ns

    def wait_poke(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a poke; True if poked."""
        with self._cond:
            poked = self._cond.wait_for(lambda: self._poked, timeout)
            self._poked = False
            return poked


def _finite_values(values: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in values.items() if math.isfinite(v)}


class ControllerService:
    """The controller process: owns the session, the timing and the core.  Use as a context manager."""

    def __init__(self, robot: RobotConfig, settings: ZenohSettings, time_mode: str = "realtime") -> None:
        if time_mode not in TIME_MODES:
            raise ValueError(f"time_mode must be one of {TIME_MODES}, got {time_mode!r}")
        self.robot = robot
        self.core = ControllerCore(robot)
        self.svc = Service("controller", settings, info=self._info)
        self._inbox = _Inbox()
        self.lockstep = time_mode == "lockstep"
        self._on_arrival = robot.control.trigger == "estimate" and not self.lockstep
        self._tick_lock = threading.Lock()
        self._last_tick_ns = 0
        self._plans: collections.deque[m.Plan] = collections.deque()
        self._plans_cond = threading.Condition()
        self._waited_for: int | None = None  # lockstep: the last request id (or FIRST_PLAN) waited for
        self._wait_token: zenoh.LivelinessToken | None = None  # lockstep: shown while the loop waits on a plan
        self.plan_waits = 0
        self.plan_wait_timeouts = 0
        self._stop_requested = threading.Event()
        self._recent: collections.deque[m.ControllerEvent] = collections.deque(maxlen=RECENT_EVENTS)
        self._commands = 0
        self._last_seq = -1
        self._last_label = HOLD_LABEL
        self._fetcher: threading.Thread | None = None
        self._last_request: m.ReplanRequest | None = None  # re-sent while its answer does not come (lockstep)
        self.replan_resends = 0
        self.session_id = uuid.uuid4().hex  # this process's identity in its commands: the bridge's arm holds for it

    # lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> ControllerService:
        svc = self.svc.__enter__()
        try:
            self._cmd_pub = svc.publisher(topics.JOINT_COMMAND)
            self._ev_pub = svc.publisher(topics.CONTROLLER_EVENTS)
            self._replan_pub = svc.publisher(topics.REPLAN_REQUEST)
            svc.subscribe(topics.FOOT_STATE, self._on_estimate)
            svc.subscribe(topics.PLAN, self._on_plan)
            svc.subscribe(topics.STOP, self._on_stop)
            svc.queryable(topics.CONTROLLER_STATE_QUERY, self._on_state_query)
        except BaseException:
            svc.close()
            raise
        if self.lockstep:  # the first tick waits for the first plan
            self._show_wait()
        self._fetcher = threading.Thread(target=self._fetch_plan, name="controller-plan-fetch", daemon=True)
        self._fetcher.start()
        return self

    def _show_wait(self) -> None:
        """Lockstep: show the plan-wait token, so the bridge and the sim wait for this controller's answer."""
        if self._wait_token is None:
            self._wait_token = self.svc.declare_token(topics.PLAN_WAIT)

    def _end_wait(self) -> None:
        if self._wait_token is not None:
            self._wait_token.undeclare()
            self._wait_token = None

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

    def _on_plan(self, plan: m.Plan) -> None:
        with self._plans_cond:
            self._plans.append(plan)
            self._plans_cond.notify_all()

    def _on_stop(self, req: m.StopRequest) -> None:
        self.svc.log.warning("stop requested: %s", req.reason)
        self._stop_requested.set()
        self._inbox.poke()

    def _fetch_plan(self) -> None:
        """Ask the planner for its current plan until the core has one (start-up path)."""
        while self.core.plan_id < 0 and not self._plans and not self.svc.stop_event.is_set():
            try:
                for plan in self.svc.query(topics.PLAN_QUERY, PLAN_QUERY_TIMEOUT_S):
                    assert isinstance(plan, m.Plan)
                    self._on_plan(plan)
            except zenoh.ZError as exc:  # session closing under us
                self.svc.log.debug("plan query failed: %s", exc)
                return
            self.svc.stop_event.wait(PLAN_RETRY_S)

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
            self.await_plan()
            self.tick(msg, 0.0)

    def await_plan(self) -> bool:
        """Lockstep: if the core waits on a replan (or has no plan yet) and this wait has not been made, wait up to
        ``control.lockstep_plan_wait_s`` for the plan that answers it and queue it first.  False on a timeout."""
        want = self.core.pending_request
        key = FIRST_PLAN if want is None and self.core.plan_id < 0 else want
        if key is None or key == self._waited_for:
            self._end_wait()
            return True
        try:
            return self._wait_plan(key)
        finally:
            self._end_wait()

    def _wait_plan(self, key: int) -> bool:
        def answer() -> m.Plan | None:  # what the core would adopt: any plan first, then the reply
            for p in self._plans:
                if key in (FIRST_PLAN, p.request_id):  # a restart joins any plan (controller/resume.py)
                    return p
            return None

        self._waited_for = key
        self.plan_waits += 1
        deadline = time.monotonic() + self.robot.control.lockstep_plan_wait_s
        resend_at = time.monotonic() + REPLAN_RESEND_S
        with self._plans_cond:
            found = answer()
            while found is None and not self.svc.stop_event.is_set() and time.monotonic() < deadline:
                self._plans_cond.wait(min(STOP_POLL_S, max(0.0, deadline - time.monotonic())))
                found = answer()
                if found is None and time.monotonic() >= resend_at:  # lost while the planner was down: ask again
                    resend_at = time.monotonic() + REPLAN_RESEND_S
                    self._resend(key)
            if found is not None:
                self._plans.remove(found)
                self._plans.appendleft(found)
                return True
        if not self.svc.stop_event.is_set():
            self.plan_wait_timeouts += 1
            what = "the first plan" if key == FIRST_PLAN else f"the answer to replan request {key}"
            self.svc.log.warning("lockstep: no %s after %.1f s; ticking on without it", what,
                                 self.robot.control.lockstep_plan_wait_s)
        return False

    def _resend(self, key: int) -> None:
        """Publish the replan request ``key`` again (the same request id: its answer is still the one awaited)."""
        req = self._last_request
        if req is not None and req.request_id == key:
            self.replan_resends += 1
            self.svc.log.warning("no answer to replan request %d yet: sending it again", key)
            self._replan_pub.put(dataclasses.replace(req, seq=self._replan_pub.next_seq()))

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
            return self._tick(fs, age_s)

    def _tick(self, fs: m.FootState, age_s: float) -> Command:
        self._last_tick_ns = time.monotonic_ns()
        # outputs live on the estimate's clock (sim time in lockstep): the stamp of the state answered,
        # advanced by its age only for a stale re-tick; so a replay of the same inputs gives the same outputs
        now = fs.stamp_ns + (round(age_s * 1e9) if fs.seq == self._last_seq else 0)
        self._last_seq = fs.seq
        with self._plans_cond:
            plan = self._plans.popleft() if self._plans else None
        inp = inputs_from_estimate(fs, now * 1e-9, age_s=age_s, stop=self._stop_requested.is_set(), plan=plan)
        cmd, events = self.core.step(inp)
        if self.lockstep and cmd.replan is not None:  # the next tick waits for the answer: say so first
            self._show_wait()
        self._cmd_pub.put(m.JointCommand(stamp_ns=now, seq=self._cmd_pub.next_seq(), hip=cmd.hip, knee=cmd.knee,
                                         state=cmd.state, jump=cmd.jump, source_seq=fs.seq, session=self.session_id))
        self._commands += 1
        for ev in events:
            self._publish_event(ev, now)
        if cmd.replan is not None:
            r = cmd.replan
            self._last_request = m.ReplanRequest(stamp_ns=now, seq=self._replan_pub.next_seq(),
                                                 request_id=r.request_id, x_m=r.x_m, z_m=r.z_m,
                                                 next_jump=r.next_jump)
            self._replan_pub.put(self._last_request)
        self._last_label = cmd.state
        return cmd

    def _publish_event(self, ev: Event, now_ns: int) -> None:
        msg = m.ControllerEvent(stamp_ns=now_ns, seq=self._ev_pub.next_seq(), event=ev.event,
                                from_state=ev.from_state, to_state=ev.to_state, jump=ev.jump,
                                values=_finite_values(ev.values), detail=ev.detail)
        self._ev_pub.put(msg)
        self._recent.append(msg)
        if ev.event != "transition":
            self.svc.log.info("%s %s -> %s (jump %d) %s %s", ev.event, ev.from_state, ev.to_state, ev.jump,
                              ev.detail, {k: round(v, 4) for k, v in msg.values.items()})

    # queries ---------------------------------------------------------------------------------
    def state_reply(self) -> m.ControllerEvent:
        """The snapshot: ``from_state`` = the machine's state, ``to_state`` = the last command's label."""
        with self._tick_lock:
            core = self.core
            values = {**core.snapshot(), "commands": float(self._commands), "plan_waits": float(self.plan_waits),
                      "replan_resends": float(self.replan_resends),
                      "plan_wait_timeouts": float(self.plan_wait_timeouts)}
            return m.ControllerEvent(stamp_ns=time.monotonic_ns(), seq=0, event="state",
                                     from_state=core.state.value, to_state=self._last_label, jump=core.k,
                                     values=values, detail=core.hold_reason)

    def _on_state_query(self, query: zenoh.Query) -> m.Message:
        """The recent events (one reply each), then the snapshot."""
        for ev in list(self._recent):
            query.reply(query.key_expr, m.encode(ev), encoding="application/msgpack")
        return self.state_reply()

    def _info(self) -> dict[str, float]:
        return self.state_reply().values


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    add_mode_args(parser)
    parser.add_argument("--trigger", choices=["estimate", "rate"], default=None,
                        help="tick on every new estimate or at control.rate_hz (default: control.trigger)")
    parser.add_argument("--rate-hz", type=float, default=None, help="control rate (default: control.rate_hz)")
    parser.add_argument("--time-mode", choices=TIME_MODES, default="realtime",
                        help="realtime (default: wall-clock stale watchdog) or lockstep (with the lockstep sim: "
                             "wait for each replan's answer, so runs repeat exactly)")


def robot_from_args(args: argparse.Namespace) -> tuple[RobotConfig, ZenohSettings]:
    """Robot config (TOML, ``--set``, then the controller flags) and zenoh settings."""
    common = load_common(args)
    robot = apply_modes(common.robot, args)
    if args.trigger is not None:
        robot = override(robot, "control.trigger", f'"{args.trigger}"')
    if args.rate_hz is not None:
        robot = override(robot, "control.rate_hz", repr(args.rate_hz))
    return robot, common.zenoh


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
