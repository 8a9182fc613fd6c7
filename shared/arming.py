"""Arming the motor bridge from the operator's side: send :class:`~shared.messages.ArmRequest` until the bridge
answers with a ``SafetyEvent`` (``armed``, ``arm_refused``; ``latched`` for a disarm).  Used by ``hopper arm``,
``hopper run`` and the stand-in controller's ``--arm``.
"""

from __future__ import annotations

import threading
import time

from shared import messages as m
from shared import topics
from shared.errors import HopperError
from shared.runtime import Service

RESEND_S = 0.5  # a request lost before the bridge subscribed is sent again after this long


class ArmWatch:
    """Collects the bridge's answers to arm requests (subscribe :meth:`on_event` to ``topics.BRIDGE_EVENTS``)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.answer: m.SafetyEvent | None = None

    def on_event(self, ev: m.SafetyEvent) -> None:
        if ev.kind in ("armed", "arm_refused", "latched"):
            with self._cond:
                self.answer = ev
                self._cond.notify_all()

    def clear(self) -> None:
        with self._cond:
            self.answer = None

    def wait(self, timeout_s: float) -> m.SafetyEvent | None:
        with self._cond:
            self._cond.wait_for(lambda: self.answer is not None, timeout_s)
            return self.answer


def arm_bridge(svc: Service, watch: ArmWatch, reason: str, *, timeout_s: float = 10.0, disarm: bool = False,
               controller_session: str = "", operator: str = "hopper arm") -> m.SafetyEvent:
    """Send arm (or disarm) requests until the bridge answers; its answer.

    :raises HopperError: refused, or no answer within ``timeout_s``.
    """
    pub = svc.publisher(topics.ARM)
    want = "latched" if disarm else "armed"
    deadline = time.monotonic() + timeout_s
    watch.clear()
    first_ns = time.monotonic_ns()  # every repeat carries it: the bridge honours this request once (ArmRequest)
    while time.monotonic() < deadline:
        pub.put(m.ArmRequest(stamp_ns=first_ns, seq=pub.next_seq(), operator=operator,
                             controller_session=controller_session, reason=reason, disarm=disarm))
        ev = watch.wait(min(RESEND_S, max(0.0, deadline - time.monotonic())))
        if ev is not None and ev.kind == want:
            return ev
        if ev is not None and ev.kind == "arm_refused":
            raise HopperError(f"the motor bridge refused the arm: {ev.reason}")
        watch.clear()
    raise HopperError(f"no answer from the motor bridge within {timeout_s:g} s (is it running?)")
