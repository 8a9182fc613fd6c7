"""What the controller shell holds between bus callbacks and its loop: the latest estimate (:class:`EstimateInbox`)
and its side of the plan exchange (:class:`PlanInbox`: the plans not yet handed to the core, the replan requests
sent, and the lockstep wait for a request's answer).

In lockstep, before the tick after a replan request (and the first tick, before the first plan) the controller
waits for the plan that answers it while the planner is on the bus (:class:`shared.lockstep.PeerWait`; the request is
sent again every ``lockstep.replan_resend_s``), showing its plan-wait token meanwhile, so the plan takes effect at the
same sim time however long the planner takes, and a run is repeatable.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Callable

from shared import messages as m
from shared.config import Lockstep
from shared.lockstep import Peers, PeerWait, Verdict, WaitToken
from shared.runtime import Publisher

FIRST_PLAN = -1  # the lockstep wait key of the first plan (replan request ids count from 0)
STOP_POLL_S = 0.1  # lockstep waits check the stop event (and the planner's token) this often
PLANNER = "planner"  # the peer a plan wait waits on


class EstimateInbox:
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


class PlanInbox:
    """Plans in arrival order, for the core's next tick (:meth:`wait_for` puts the awaited one first), and the
    replan requests out (:meth:`request`, on ``requests`` once the session is open)."""

    def __init__(self, stop: threading.Event, settings: Lockstep, log: logging.Logger, token: WaitToken) -> None:
        self._stop, self._settings, self._log, self.token = stop, settings, log, token
        self.alive = Peers()  # the services on the bus (the shell feeds it from its liveliness watch)
        self.requests: Publisher[m.ReplanRequest] | None = None
        self.last_request: m.ReplanRequest | None = None  # re-sent while its answer does not come (lockstep)
        self.resends = 0
        self._plans: collections.deque[m.Plan] = collections.deque()
        self._cond = threading.Condition()
        self.waited_for: int | None = None  # the last request id (or FIRST_PLAN) waited for
        self.waits = 0
        self.wait_timeouts = 0

    def put(self, plan: m.Plan) -> None:
        with self._cond:
            self._plans.append(plan)
            self._cond.notify_all()

    def pop(self) -> m.Plan | None:
        with self._cond:
            return self._plans.popleft() if self._plans else None

    def __bool__(self) -> bool:
        return bool(self._plans)

    def request(self, make: Callable[[int], m.ReplanRequest]) -> None:
        """Publish the request ``make(seq)`` and remember it."""
        assert self.requests is not None
        self.last_request = make(self.requests.next_seq())
        self.requests.put(self.last_request)

    def _resend(self, key: int) -> None:
        """Publish the replan request ``key`` again (the same request id: its answer is still the one awaited)."""
        req = self.last_request
        if req is not None and req.request_id == key and self.requests is not None:
            self.resends += 1
            self._log.warning("no answer to replan request %d yet: sending it again", key)
            self.requests.put(dataclasses.replace(req, seq=self.requests.next_seq()))

    def await_answer(self, pending_request: int | None, has_plan: bool) -> bool:
        """Lockstep, before a tick: if the core waits on replan request ``pending_request`` (or has no plan yet) and
        this wait has not been made, wait for the plan that answers it; the plan-wait token ends either way.
        False on a timeout."""
        key = FIRST_PLAN if pending_request is None and not has_plan else pending_request
        try:
            return True if key is None or key == self.waited_for else self.wait_for(key)
        finally:
            self.token.end()

    def wait_for(self, key: int) -> bool:
        """Wait for the plan answering replan request ``key`` (FIRST_PLAN: any plan) while the planner is on the bus,
        and queue it first; while it does not come, send the request again every ``lockstep.replan_resend_s``.  False
        when the wait ended without it (the planner left the bus, or ``lockstep.stuck_s``)."""

        def answer() -> m.Plan | None:  # what the core would adopt: any plan first, then the reply
            for p in self._plans:
                if key in (FIRST_PLAN, p.request_id):  # a restart joins any plan (controller/resume.py)
                    return p
            return None

        self.waited_for = key
        self.waits += 1
        t0 = time.monotonic()
        wait = PeerWait(self.alive, (PLANNER,), self._settings.stuck_s, t0)
        resend_at = t0 + self._settings.replan_resend_s
        with self._cond:
            found = answer()
            verdict = wait.verdict(found is not None, t0)
            while verdict is Verdict.WAITING and not self._stop.is_set():
                self._cond.wait(STOP_POLL_S)
                found = answer()
                verdict = wait.verdict(found is not None, time.monotonic())
                if found is None and time.monotonic() >= resend_at:  # lost while the planner was down: ask again
                    resend_at = time.monotonic() + self._settings.replan_resend_s
                    self._resend(key)
            if found is not None:
                self._plans.remove(found)
                self._plans.appendleft(found)
                return True
        if not self._stop.is_set():
            self.wait_timeouts += 1
            what = "the first plan" if key == FIRST_PLAN else f"the answer to replan request {key}"
            why = ("the planner left the bus" if verdict is Verdict.PEER_GONE else
                   f"stuck for {self._settings.stuck_s:.0f} s with the planner on the bus")
            self._log.warning("lockstep: no %s (%s); ticking on without it", what, why)
        return False
