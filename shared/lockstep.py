"""The lockstep protocol the service shells share: the ``--time-mode`` flag, the peers that show a liveliness token,
the plan-wait token a loop shows while it holds the sim's clock, and the rule that ends every wait (:class:`PeerWait`).

In lockstep the sim advances one period per bridge cycle, and the bridge, the controller and the sim wait for one
another (``hopper run`` starts them so; results then do not depend on load).  ``realtime`` runs on the monotonic
clock.  The waits, one rule for all of them (settings: the robot file's ``[lockstep]`` table):

=====================  ===========================================  ==============================================
who waits              for                                          ends early when
=====================  ===========================================  ==============================================
motor bridge           the sim's next ``SIM_TICK``                  the sim's token goes
motor bridge           the command answering its joint state        the controller's or the estimator's token goes
controller             the plan answering its replan request        the planner's token goes
sim                    the bridge's next frame                      the bridge's token goes (servos under command)
=====================  ===========================================  ==============================================

A killed process's token goes at once (its TCP link closes); a hung one's after its zenoh lease.  No wait ends on a
guess of how long an answer takes.  The one wall-clock limit is the last resort ``lockstep.stuck_s`` for a peer that
is on the bus but never answers (a lost message, a bug): it does not run while a peer shows its plan-wait token (it
waits on a plan, which is no stall), and a stuck wait is counted and logged.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Iterable
from enum import Enum

import zenoh

from shared import topics
from shared.errors import ConfigError
from shared.runtime import Service

LOCKSTEP, REALTIME = "lockstep", "realtime"
TIME_MODES = (LOCKSTEP, REALTIME)


def add_time_mode_arg(parser: argparse.ArgumentParser, default: str, help: str) -> None:
    """``--time-mode {lockstep,realtime}`` with the service's default and its own help line."""
    parser.add_argument("--time-mode", choices=TIME_MODES, default=default, help=help)


def check_time_mode(time_mode: str) -> bool:
    """True for lockstep; a clear error for anything but the two modes."""
    if time_mode not in TIME_MODES:
        raise ConfigError("--time-mode", f"must be one of {list(TIME_MODES)}", time_mode, source="cli")
    return time_mode == LOCKSTEP


class Peers:
    """The services showing a token of one kind (``hopper/alive/*`` or ``topics.PLAN_WAIT``), fed by
    ``Service.watch_alive`` / ``watch_tokens``; ``changed_s`` is the monotonic time of the last change."""

    def __init__(self) -> None:
        self.names: set[str] = set()
        self.changed_s = 0.0
        self.since_s: dict[str, float] = {}  # name -> monotonic s its token (last) appeared

    def update(self, name: str, present: bool) -> None:
        now = time.monotonic()
        if present and name not in self.names:
            self.since_s[name] = now
        (self.names.add if present else self.names.discard)(name)
        self.changed_s = now

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def __bool__(self) -> bool:
        return bool(self.names)


class Verdict(Enum):
    """How a lockstep wait stands."""

    WAITING = "waiting"
    ANSWERED = "answered"
    PEER_GONE = "peer gone"  # a peer it waits on left the bus (its liveliness token went)
    STUCK = "stuck"  # lockstep.stuck_s without progress while every peer is on the bus (the last resort)


class PeerWait:
    """One lockstep wait, begun at ``start_s`` (monotonic s): it ends on its answer, when a peer of ``needed`` that was
    on the bus is gone from ``alive``, or after ``stuck_s`` without progress, which a change of ``holds`` (the plan-wait
    tokens) counts as, and which does not run while any of them is shown.  A peer never seen does not end the wait
    (it may still be starting); only ``stuck_s`` does.  Pure: the caller passes the clock."""

    def __init__(self, alive: Peers, needed: Iterable[str], stuck_s: float, start_s: float, *,
                 holds: Peers | None = None, asked_s: float | None = None) -> None:
        """``asked_s``: when what is awaited went out (monotonic s); a peer whose token appeared only after it never
        saw it, and ends the wait as one gone (None: the asker sends it again itself)."""
        self.alive, self.needed, self.stuck_s, self.start_s, self.holds = alive, tuple(needed), stuck_s, start_s, holds
        self.asked_s = asked_s
        self._seen = {n for n in self.needed if n in alive}

    def verdict(self, answered: bool, now_s: float) -> Verdict:
        if answered:
            return Verdict.ANSWERED
        self._seen |= {n for n in self.needed if n in self.alive}
        if any(n not in self.alive for n in self._seen):
            return Verdict.PEER_GONE
        if self.asked_s is not None and any(self.alive.since_s.get(n, -math.inf) > self.asked_s for n in self._seen):
            return Verdict.PEER_GONE  # (re)joined after the question went out: it cannot answer it
        if self.holds is not None and self.holds:
            return Verdict.WAITING
        since = max(self.start_s, self.holds.changed_s if self.holds is not None else 0.0)
        return Verdict.STUCK if now_s - since >= self.stuck_s else Verdict.WAITING


class WaitToken:
    """The plan-wait token (``topics.PLAN_WAIT``) of one service: while shown, the sim does not count the pause
    as a stall and the bridge keeps waiting for the answer.  ``show`` and ``end`` may be called repeatedly."""

    def __init__(self, svc: Service, topic: topics.Topic = topics.PLAN_WAIT) -> None:
        self._svc, self._topic = svc, topic
        self._token: zenoh.LivelinessToken | None = None

    @property
    def shown(self) -> bool:
        return self._token is not None

    def show(self) -> None:
        if self._token is None:
            self._token = self._svc.declare_token(self._topic)

    def end(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def __enter__(self) -> WaitToken:
        self.show()
        return self

    def __exit__(self, *exc: object) -> None:
        self.end()
