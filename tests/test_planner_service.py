"""The live planner process on a loopback router: the start-up plan, a quick replan after a landing
request, and the certificate for it republished with the same jumps (``planner.certify_replans``)."""

from __future__ import annotations

import queue
import time

from services.planner.core import Planner
from shared import messages as m
from shared import topics
from shared.config import course_to_spec, load_course, load_robot, resolve_course_path
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings
from tests.conftest import poll_until

TIMEOUT_S = 120.0


def _next_plan(q: queue.Queue[m.Plan], pred, timeout: float = TIMEOUT_S) -> m.Plan:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        try:
            p = q.get(timeout=left)
        except queue.Empty:
            break
        if pred(p):
            return p
    raise AssertionError("no matching plan before the timeout")


def test_replan_is_published_quick_then_certified(spawn, router_process):
    course_path = resolve_course_path("seed_parkour")
    proc = spawn("hopper-planner", "--connect", router_process, "--course", str(course_path),
                 "--log-level", "INFO")
    port = int(router_process.rsplit(":", 1)[1])
    with Service("test_node", ZenohSettings.client(port)) as svc:
        plans: queue.Queue[m.Plan] = svc.fifo(topics.PLAN)
        poll_until(lambda: "planner" in svc.alive(), timeout=60.0, what="planner liveliness")
        first = svc.publisher(topics.REPLAN_REQUEST)
        # the start-up plan (the full bound: certified within the budget)
        start = _next_plan(plans, lambda p: p.first_jump == 0)
        assert start.status == "optimal" and len(start.jumps) == 12
        land = start.jumps[2]
        req = m.ReplanRequest(stamp_ns=time.monotonic_ns(), seq=1, request_id=7, x_m=land.x_land_m + 0.05,
                              z_m=land.z_land_m, next_jump=3)
        first.put(req)
        quick = _next_plan(plans, lambda p: p.first_jump == 3)
        assert quick.status == "feasible" and quick.gap > 1e-4  # the quick cell bound, published at once
        cert = _next_plan(plans, lambda p: p.first_jump == 3 and p.plan_id > quick.plan_id)
        assert cert.status == "optimal" and cert.gap <= 1e-4
        assert [j.x_land_m for j in cert.jumps] == [j.x_land_m for j in quick.jumps]
        ref = Planner(load_course(course_path), load_robot()).replan((req.x_m, req.z_m), 3)
        assert cert.objective_s == ref.objective_s
    assert proc.poll() is None, proc.stderr()[-2000:]


def test_worker_survives_a_failing_solve(router, monkeypatch):
    """A bug in the core (any exception) is logged and counted; the next job is still planned."""
    from services.planner import main as pm

    course = load_course(resolve_course_path("course0"))
    with Service("planner", router) as svc:
        shell = pm.PlannerShell(svc, load_robot(), course)
        real = shell._solve
        calls = {"n": 0}

        def flaky(job):
            calls["n"] += 1
            if calls["n"] == 1:
                raise ValueError("need at least one array to concatenate")
            real(job)

        monkeypatch.setattr(shell, "_solve", flaky)
        shell.start()  # the start-up plan fails ...
        poll_until(lambda: svc.counters.dropped_bad == 1, timeout=30.0, what="the failed job counted")
        assert "ValueError" in svc.counters.last_error
        shell.on_course(course_to_spec(course))  # ... a new course still plans
        poll_until(lambda: shell.active is not None, timeout=60.0, what="a plan after the failed job")
        assert shell.active.status == "optimal"
