"""Lockstep plumbing the service shells share: the ``--time-mode`` flag, the peers that show a liveliness token,
and the plan-wait token a loop shows while it holds the sim's clock.

In lockstep the sim advances one period per bridge cycle, and the bridge, the controller and the sim wait for one
another (``hopper run`` starts them so; results then do not depend on load).  ``realtime`` runs on the monotonic
clock.  Which waits each loop makes is its shell's business; the vocabulary is here.
"""

from __future__ import annotations

import argparse
import time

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

    def update(self, name: str, present: bool) -> None:
        (self.names.add if present else self.names.discard)(name)
        self.changed_s = time.monotonic()

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def __bool__(self) -> bool:
        return bool(self.names)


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
