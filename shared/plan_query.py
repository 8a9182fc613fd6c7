"""The start-up plan query that the estimator and the controller share: ask the planner's ``PLAN_QUERY`` for its
current plan (no planner: no reply, no wait beyond the timeout)."""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

from shared import messages as m
from shared import topics
from shared.runtime import Service

PLAN_QUERY_TIMEOUT_S = 0.5
PLAN_RETRY_S = 1.0


def fetch_plan(svc: Service, on_plan: Callable[[m.Plan], None], timeout_s: float = PLAN_QUERY_TIMEOUT_S) -> None:
    """Ask once; each plan that answers goes to ``on_plan``."""
    for plan in svc.query(topics.PLAN_QUERY, timeout_s):
        assert isinstance(plan, m.Plan)
        on_plan(plan)


def fetch_plan_until(svc: Service, on_plan: Callable[[m.Plan], None], have_plan: Callable[[], bool],
                     retry_s: float = PLAN_RETRY_S) -> threading.Thread:
    """A daemon thread that asks every ``retry_s`` until ``have_plan()`` (a plan came on either path) or the
    service stops; join it before closing the session."""

    def loop() -> None:
        while not have_plan() and not svc.stop_event.is_set():
            try:
                fetch_plan(svc, on_plan)
            except zenoh.ZError as exc:  # session closing under us
                svc.log.debug("plan query failed: %s", exc)
                return
            svc.stop_event.wait(retry_s)

    thread = threading.Thread(target=loop, name=f"{svc.name}-plan-fetch", daemon=True)
    thread.start()
    return thread
