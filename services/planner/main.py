"""``hopper-planner``: the planner process.

- publishes the active plan on ``topics.PLAN`` at start-up and whenever the course changes
  (a :class:`CourseSpec` on ``topics.COURSE``, e.g. an obstacle moved);
- replans the rest of the course on every :class:`ReplanRequest` (sent by the controller after a
  landing) and publishes the result with ``first_jump`` set;
- answers the ``topics.PLAN_QUERY`` queryable: a CourseSpec payload plans that course from its start,
  a ReplanRequest payload replans the active course, no payload returns the active plan;
- plans with the boxes where the obstacle tracker sees them (``topics.OBSTACLES``, :mod:`.world`): a box moved
  beyond ``tracker.deadband_m`` is a new world revision, and the last replan request is answered again for it
  (the same ``request_id``, a higher ``world_rev``; the controller adopts it if that jump has not launched), or the
  course re-planned from its start before the first landing.  A plan made after a change says what changed.

One worker thread solves the jobs (:mod:`.jobs`); the newest course wins over queued ones. The active course keeps
its :class:`~services.planner.core.Planner` (grid tables built once), so a replan takes milliseconds and reports the
quick cell bound (status "feasible" with its gap unless that bound certifies it). With ``planner.certify_replans``
the worker then runs the full bound (``planner.bound_work_arcs``) for the newest quick replan while no other job
waits, and republishes the same jumps with the proven bound and status (a new ``plan_id``, same ``first_jump``).
"""

from __future__ import annotations

import argparse
import collections
import queue
import sys
import threading
import time
from dataclasses import replace
from typing import Any

import zenoh

from services.planner.bound import BoundCancelled
from services.planner.core import Plan as CorePlan
from services.planner.core import Planner, PlanOptions
from services.planner.jobs import Job, query_job, replan_job, run_core, same_jumps, to_message
from services.planner.world import World
from shared import messages as m
from shared import topics as t
from shared.config import Course, RobotConfig, course_from_spec
from shared.errors import ConfigError, HopperError
from shared.runtime import Service, setup_logging
from shared.service_cli import add_common_args, load_common, run_main

PLAN_ID_EPOCH_SCALE = 100_000  # plan ids per second of wall clock before the next restart could reuse one


class PlannerShell:
    """Owns the active course and plan; runs the pure core on a worker thread."""

    def __init__(self, svc: Service, robot: RobotConfig, course: Course) -> None:
        self.svc, self.robot, self.course = svc, robot, course
        self.world = World(course, robot.tracker.deadband_m)
        self.last_request: m.ReplanRequest | None = None  # re-answered when the world changes
        self.world_updates = 0
        self.active: m.Plan | None = None
        self._jobs: queue.Queue[Job] = queue.Queue()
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
        with self._lock:
            rev = self.world.reset(course, f"new course {course.name}")
            self.last_request = None
        self._jobs.put(Job(course, None, course.n_jumps, 0, world_rev=rev))

    def on_obstacles(self, view: m.ObstaclePoses) -> None:
        """A tracker view: a box moved beyond the deadband is a new world; the last request is answered again."""
        with self._lock:
            try:
                changes = self.world.update(view)
            except ConfigError as exc:
                self.svc.counters.bad(f"tracker view ignored: {exc}")
                self.svc.log.warning("tracker view ignored: %s", exc)
                return
            if not changes:
                return
            self.world_updates += 1
            course, rev, req = self.world.course, self.world.rev, self.last_request
        self.svc.log.info("world rev %d (seen at %.3f s): %s", rev, view.stamp_ns * 1e-9, "; ".join(changes))
        if req is not None:
            self._jobs.put(replan_job(course, self.active, req, world_rev=rev))
        else:
            self._jobs.put(Job(course, None, course.n_jumps, 0, world_rev=rev))

    def on_replan(self, req: m.ReplanRequest) -> None:
        key = (req.request_id, req.stamp_ns, req.next_jump)
        if key in self._seen_requests:  # the controller re-sent a request this planner already has (issue 16)
            self.duplicate_requests += 1
            return
        self._seen_requests.append(key)
        with self._lock:
            self.last_request = req
            course, rev = self.world.course, self.world.rev
        self._jobs.put(replan_job(course, self.active, req, world_rev=rev))

    def on_query(self, query: zenoh.Query) -> m.Plan | None:
        if query.payload is None:
            return self.active
        reply: queue.Queue[m.Plan] = queue.Queue(1)
        with self._lock:
            course = self.world.course
        self._jobs.put(query_job(query.payload.to_bytes(), course, self.active, reply))
        return reply.get(timeout=30.0)

    # worker -----------------------------------------------------------------------------------
    def start(self) -> None:
        self._jobs.put(Job(self.course, None, self.course.n_jumps, 0))
        threading.Thread(target=self._work, name="planner-worker", daemon=True).start()

    def _work(self) -> None:
        while not self.svc.stop_event.is_set():
            try:
                job = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            if (job.course_start and self._newer_course_queued()) or self._newer_world_queued(job):
                continue
            try:
                if job.certify is not None:
                    self._certify(job)
                else:
                    self._solve(job)
            except Exception as exc:  # a solver bug must not stop the planner answering
                self.svc.log.exception("planning job from jump %d failed", job.first_jump)
                self.svc.counters.bad(f"planning failed: {type(exc).__name__}: {exc}")

    def _newer_world_queued(self, job: Job) -> bool:
        """A queued answer to the same request for a newer world makes this one moot."""
        with self._jobs.mutex:
            return job.replan and job.reply is None and any(
                j.replan and j.request_id == job.request_id and j.world_rev > job.world_rev and j.certify is None
                for j in self._jobs.queue)

    def _newer_course_queued(self) -> bool:
        with self._jobs.mutex:
            return any(j.course_start for j in self._jobs.queue)

    def _planner_for(self, course: Course) -> Planner:
        """The active course's planner, or a new one for another course (worker thread only)."""
        if self._planner is not None and self._planner.course is course:
            return self._planner
        return Planner(course, self.robot)

    def _solve(self, job: Job) -> None:
        try:
            planner = self._planner_for(job.course)
            opts = PlanOptions(quick_bound=job.replan, bound_work=self.robot.planner.bound_work_arcs)
            result = run_core(planner, job, opts)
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

    def _certify(self, job: Job) -> None:
        """The full bound for a published quick replan, when nothing newer waits: the same jumps are
        republished with the proven bound (the controller ignores a plan for a jump it already has)."""
        quick = job.certify
        if quick is None or not self._jobs.empty() or self.active is not quick or self._planner is None:
            return
        try:
            opts = PlanOptions(bound_work=self.robot.planner.bound_work_arcs,
                               cancel=lambda: not self._jobs.empty() or self.svc.stop_event.is_set())
            result = run_core(self._planner, job, opts)
        except BoundCancelled:
            self.svc.log.info("certificate of plan %d dropped: newer work is waiting", quick.plan_id)
            return
        except HopperError as exc:
            self.svc.log.error("certifying plan %d failed: %s", quick.plan_id, exc)
            return
        if not same_jumps(result, quick) or self.active is not quick:
            return
        msg = self._message(result, job)
        self.svc.log.info("plan %d certifies plan %d: %s, bound %.6f s, gap %.2e, %.1f ms", msg.plan_id,
                          quick.plan_id, msg.status, msg.bound_s, msg.gap, 1e3 * msg.solve_time_s)
        self.active = msg
        self._pub.put(msg)

    def _message(self, result: CorePlan, job: Job) -> m.Plan:
        """The bus message of a job's core result, with the next plan id."""
        with self._lock:
            self._ids += 1
            before = job.known_rev if job.known_rev is not None else self.active.world_rev if self.active else 0
            changed = self.world.changes_between(before, job.world_rev) if job.world_rev > before else ""
            return to_message(result, self._ids, job.first_jump, time.monotonic_ns(), job.request_id,
                              backflip=self.robot.control.backflip, world_rev=job.world_rev, changed=changed)

    def info(self) -> dict[str, Any]:
        a = self.active
        return {"plans": float(self._ids % PLAN_ID_EPOCH_SCALE), "duplicate_requests": float(self.duplicate_requests),
                "world_rev": float(self.world.rev), "world_updates": float(self.world_updates),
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
        svc.subscribe(t.OBSTACLES, shell.on_obstacles)
        svc.queryable(t.PLAN_QUERY, shell.on_query)
        shell.start()
        svc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-planner", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
