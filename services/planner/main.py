"""``hopper-planner``: the planner process.

- publishes the active plan on ``topics.PLAN`` at start-up and whenever the course changes
  (a :class:`CourseSpec` on ``topics.COURSE``, e.g. an obstacle moved);
- replans the rest of the course on every :class:`ReplanRequest` (sent by the controller after a
  landing) and publishes the result with ``first_jump`` set;
- answers the ``topics.PLAN_QUERY`` queryable: a CourseSpec payload plans that course from its start,
  a ReplanRequest payload replans the active course, no payload returns the active plan.

Solving happens on one worker thread; the newest course always wins over queued ones. One
:class:`~services.planner.core.Planner` is kept for the active course (its grid tables are built once), so a
replan after a landing takes milliseconds; replans report the planner's quick cell bound (status "feasible"
with its gap unless that bound certifies them). With ``planner.certify_replans`` the worker then runs the full
bound (``planner.bound_work_arcs``) for the newest quick replan while no other job waits, and republishes the same
jumps with the proven bound and status (a new ``plan_id``, same ``first_jump``).
"""

from __future__ import annotations

import argparse
import collections
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import zenoh

from services.planner.bound import BoundCancelled
from services.planner.core import Plan as CorePlan
from services.planner.core import Planner, PlanOptions
from shared import messages as m
from shared import topics as t
from shared.config import Course, RobotConfig, course_from_spec
from shared.errors import ConfigError, DecodeError, HopperError
from shared.runtime import Service, setup_logging
from shared.service_cli import add_common_args, load_common, run_main


def _wire(v: float) -> float:
    """A total for the wire, which forbids inf/NaN: an infeasible report's (infinite) totals go out as 0."""
    return v if math.isfinite(v) else 0.0


PLAN_ID_EPOCH_SCALE = 100_000  # plan ids per second of wall clock before the next restart could reuse one

def to_message(p: CorePlan, plan_id: int, first_jump: int, stamp_ns: int, request_id: int = -1, *,
               backflip: bool = False) -> m.Plan:
    """The core result as the bus message (``x/z_takeoff_m`` = the contact point each jump leaves from;
    ``request_id``: the ReplanRequest answered, -1 for a plan of the course from its start)."""
    jumps = tuple(m.PlanJump(t_s=j.t_s, v_mps=j.v_mps, theta_deg=j.theta_deg, x_takeoff_m=j.x_takeoff_m,
                             z_takeoff_m=j.z_takeoff_m, x_land_m=j.x_land_m, z_land_m=j.z_land_m,
                             surface=j.surface, surface_height_m=j.surface_height_m,
                             staging_theta_deg=j.staging_theta_deg) for j in p.jumps)
    return m.Plan(stamp_ns=stamp_ns, seq=plan_id, plan_id=plan_id, course_name=p.course_name, status=p.status,
                  objective_s=_wire(p.objective_s), bound_s=_wire(p.bound_s), gap=_wire(p.gap),
                  solve_time_s=p.solve_time_s,
                  start_x_m=p.start_x_m, start_z_m=p.start_z_m, first_jump=first_jump, jumps=jumps,
                  message=p.message, request_id=request_id, backflip=backflip)


@dataclass(frozen=True)
class _Job:
    course: Course
    start: tuple[float, float] | None
    n_jumps: int | None
    first_jump: int
    reply: queue.Queue[m.Plan] | None = None
    replan: bool = False
    certify: m.Plan | None = None  # the quick replan (published) whose certificate this job computes
    request_id: int = -1  # the ReplanRequest this job answers


def _run_core(planner: Planner, job: _Job, opts: PlanOptions) -> CorePlan:
    """The pure core for a job: a replan keeps the course's jump count; past it (an earlier replan added jumps)
    the fewest jumps to the goal; a course plan uses the job's count."""
    if job.replan and job.course.n_jumps is not None and job.first_jump < job.course.n_jumps:
        return planner.replan(job.start or (0.0, 0.0), job.first_jump, opts)
    n = None if job.replan and job.course.n_jumps is not None else job.n_jumps
    return planner.plan(job.start, replace(opts, n_jumps=n))


class PlannerShell:
    """Owns the active course and plan; runs the pure core on a worker thread."""

    def __init__(self, svc: Service, robot: RobotConfig, course: Course) -> None:
        self.svc, self.robot, self.course = svc, robot, course
        self.active: m.Plan | None = None
        self._jobs: queue.Queue[_Job] = queue.Queue()
        self._pub = svc.publisher(t.PLAN)
        # plan ids count from an epoch of the wall clock (s x 1e5), so they stay unique across planner restarts
        # (a restarted planner's plan 1 was taken for the old plan 1); exact as a float up to 2^53
        self._ids = int(time.time()) * PLAN_ID_EPOCH_SCALE
        self._lock = threading.Lock()
        self._planner: Planner | None = None
        self._seen_requests: collections.deque[tuple[int, int, int]] = collections.deque(maxlen=64)
        self.duplicate_requests = 0

    # inputs -----------------------------------------------------------------------------------
    def on_course(self, spec: m.CourseSpec) -> None:
        try:
            course = course_from_spec(spec)
        except ConfigError as exc:
            self.svc.counters.bad(f"course rejected: {exc}")
            self.svc.log.warning("course rejected: %s", exc)
            return
        self.svc.log.info("new course %s", course.name)
        self._jobs.put(_Job(course, None, course.n_jumps, 0))

    def on_replan(self, req: m.ReplanRequest) -> None:
        key = (req.request_id, req.stamp_ns, req.next_jump)
        if key in self._seen_requests:  # the controller re-sent a request this planner already has (issue 16)
            self.duplicate_requests += 1
            return
        self._seen_requests.append(key)
        self._jobs.put(self._replan_job(req))

    def _replan_job(self, req: m.ReplanRequest, reply: queue.Queue[m.Plan] | None = None) -> _Job:
        total = self.course.n_jumps or (self.active.first_jump + len(self.active.jumps) if self.active else None)
        remaining = None if total is None else max(1, total - req.next_jump)
        return _Job(self.course, (req.x_m, req.z_m), remaining, req.next_jump, reply, replan=True,
                    request_id=req.request_id)

    def on_query(self, query: zenoh.Query) -> m.Plan | None:
        if query.payload is None:
            return self.active
        try:
            msg = m.decode(query.payload.to_bytes())
        except DecodeError as exc:
            raise HopperError(f"bad query payload: {exc}") from None
        reply: queue.Queue[m.Plan] = queue.Queue(1)
        if isinstance(msg, m.CourseSpec):
            course = course_from_spec(msg)
            job = _Job(course, None, course.n_jumps, 0, reply)
        elif isinstance(msg, m.ReplanRequest):
            job = self._replan_job(msg, reply)
        else:
            raise HopperError(f"query payload must be CourseSpec or ReplanRequest, got {type(msg).__name__}")
        self._jobs.put(job)
        return reply.get(timeout=30.0)

    # worker -----------------------------------------------------------------------------------
    def start(self) -> None:
        self._jobs.put(_Job(self.course, None, self.course.n_jumps, 0))
        threading.Thread(target=self._work, name="planner-worker", daemon=True).start()

    def _work(self) -> None:
        while not self.svc.stop_event.is_set():
            try:
                job = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            if job.reply is None and job.first_jump == 0 and self._newer_course_queued():
                continue
            try:
                if job.certify is not None:
                    self._certify(job)
                else:
                    self._solve(job)
            except Exception as exc:  # a solver bug must not stop the planner answering
                self.svc.log.exception("planning job from jump %d failed", job.first_jump)
                self.svc.counters.bad(f"planning failed: {type(exc).__name__}: {exc}")

    def _newer_course_queued(self) -> bool:
        with self._jobs.mutex:
            return any(j.first_jump == 0 and j.reply is None for j in self._jobs.queue)

    def _planner_for(self, course: Course) -> Planner:
        """The active course's planner, or a new one for another course (worker thread only)."""
        if self._planner is not None and self._planner.course is course:
            return self._planner
        return Planner(course, self.robot)

    def _solve(self, job: _Job) -> None:
        try:
            planner = self._planner_for(job.course)
            opts = PlanOptions(quick_bound=job.replan, bound_work=self.robot.planner.bound_work_arcs)
            result = _run_core(planner, job, opts)
        except HopperError as exc:
            self.svc.log.error("planning failed: %s", exc)
            self.svc.counters.bad(str(exc))
            return
        msg = self._message(result, job)
        self.svc.log.info("plan %d: %s, %d jumps from jump %d, objective %.6f s, gap %.2e, %.1f ms",
                          msg.plan_id, msg.status, len(msg.jumps), job.first_jump, msg.objective_s, msg.gap,
                          1e3 * msg.solve_time_s)
        if job.reply is not None:
            job.reply.put(msg)
            return
        if msg.status != "infeasible":
            self.course = job.course
            self.active = msg
        self._pub.put(msg)
        if msg.status != "infeasible" and planner is not self._planner:
            self._planner = planner
            planner.prepare_replanning()
        if job.replan and msg.status == "feasible" and self.robot.planner.certify_replans:
            self._jobs.put(replace(job, certify=msg))

    def _certify(self, job: _Job) -> None:
        """The full bound for a published quick replan, when nothing newer waits: the same jumps are
        republished with the proven bound (the controller ignores a plan for a jump it already has)."""
        quick = job.certify
        if quick is None or not self._jobs.empty() or self.active is not quick or self._planner is None:
            return
        try:
            opts = PlanOptions(bound_work=self.robot.planner.bound_work_arcs,
                               cancel=lambda: not self._jobs.empty() or self.svc.stop_event.is_set())
            result = _run_core(self._planner, job, opts)
        except BoundCancelled:
            self.svc.log.info("certificate of plan %d dropped: newer work is waiting", quick.plan_id)
            return
        except HopperError as exc:
            self.svc.log.error("certifying plan %d failed: %s", quick.plan_id, exc)
            return
        same = len(result.jumps) == len(quick.jumps) and all(
            abs(a.x_land_m - b.x_land_m) <= 1e-9 for a, b in zip(result.jumps, quick.jumps))
        if not same or self.active is not quick:
            return
        msg = self._message(result, job)
        self.svc.log.info("plan %d certifies plan %d: %s, bound %.6f s, gap %.2e, %.1f ms", msg.plan_id,
                          quick.plan_id, msg.status, msg.bound_s, msg.gap, 1e3 * msg.solve_time_s)
        self.active = msg
        self._pub.put(msg)

    def _message(self, result: CorePlan, job: _Job) -> m.Plan:
        """The bus message of a job's core result, with the next plan id."""
        with self._lock:
            self._ids += 1
            return to_message(result, self._ids, job.first_jump, time.monotonic_ns(), job.request_id,
                              backflip=self.robot.control.backflip)

    def info(self) -> dict[str, Any]:
        a = self.active
        return {"plans": float(self._ids % PLAN_ID_EPOCH_SCALE), "duplicate_requests": float(self.duplicate_requests),
                "objective_s": a.objective_s if a else float("nan"),
                "gap": a.gap if a else float("nan")}


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser, course=True)


def run(args: argparse.Namespace) -> int:
    common = load_common(args)
    assert common.course is not None
    setup_logging("planner", args.log_level)
    shell: PlannerShell | None = None
    with Service("planner", common.zenoh, info=lambda: shell.info() if shell else {}) as svc:
        svc.install_signal_handlers()
        shell = PlannerShell(svc, common.robot, common.course)
        svc.subscribe(t.COURSE, shell.on_course)
        svc.subscribe(t.REPLAN_REQUEST, shell.on_replan)
        svc.queryable(t.PLAN_QUERY, shell.on_query)
        shell.start()
        svc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-planner", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
