"""The planner service's jobs and their results, pure (no clock, no bus): what a job asks of the core
(:func:`run_core`), and a core result as the bus message (:func:`to_message`)."""

from __future__ import annotations

import math
import queue
from dataclasses import dataclass, replace

from services.planner.core import Plan as CorePlan
from services.planner.core import Planner, PlanOptions
from shared import messages as m
from shared.config import Course, course_from_spec
from shared.errors import DecodeError, HopperError


def wire_total(v: float) -> float:
    """A total for the wire, which forbids inf/NaN: an infeasible report's (infinite) totals go out as 0."""
    return v if math.isfinite(v) else 0.0


def to_message(p: CorePlan, plan_id: int, first_jump: int, stamp_ns: int, request_id: int = -1, *,
               backflip: bool = False, world_rev: int = 0, changed: str = "") -> m.Plan:
    """The core result as the bus message (``x/z_takeoff_m`` = the contact point each jump leaves from;
    ``request_id``: the ReplanRequest answered, -1 for a plan of the course from its start; ``world_rev``: the
    tracked world's revision planned with, ``changed``: what changed since the plan before, said in ``message``)."""
    jumps = tuple(m.PlanJump(t_s=j.t_s, v_mps=j.v_mps, theta_deg=j.theta_deg, x_takeoff_m=j.x_takeoff_m,
                             z_takeoff_m=j.z_takeoff_m, x_land_m=j.x_land_m, z_land_m=j.z_land_m,
                             surface=j.surface, surface_height_m=j.surface_height_m,
                             staging_theta_deg=j.staging_theta_deg) for j in p.jumps)
    return m.Plan(stamp_ns=stamp_ns, seq=plan_id, plan_id=plan_id, course_name=p.course_name, status=p.status,
                  objective_s=wire_total(p.objective_s), bound_s=wire_total(p.bound_s), gap=wire_total(p.gap),
                  solve_time_s=p.solve_time_s,
                  start_x_m=p.start_x_m, start_z_m=p.start_z_m, first_jump=first_jump, jumps=jumps,
                  message=f"{p.message}; world rev {world_rev}: {changed}" if changed else p.message,
                  request_id=request_id, backflip=backflip, world_rev=world_rev)


@dataclass(frozen=True)
class Job:
    course: Course
    start: tuple[float, float] | None
    n_jumps: int | None
    first_jump: int
    reply: queue.Queue[m.Plan] | None = None
    replan: bool = False
    certify: m.Plan | None = None  # the quick replan (published) whose certificate this job computes
    request_id: int = -1  # the ReplanRequest this job answers
    world_rev: int = 0  # the tracked world's revision of ``course``
    known_rev: int | None = None  # the revision the asker flies (a replan request's): what changed is said since

    @property
    def course_start(self) -> bool:
        """A published plan of a course from its start (a newer one queued makes it moot)."""
        return self.first_jump == 0 and self.reply is None


def run_core(planner: Planner, job: Job, opts: PlanOptions) -> CorePlan:
    """The pure core for a job: a replan keeps the course's jump count; past it (an earlier replan added jumps)
    the fewest jumps to the goal; a course plan uses the job's count.  A replan of a course without a jump count
    keeps the count the active plan had left, or takes the fewest when that count has no plan any more."""
    if job.replan and job.course.n_jumps is not None and job.first_jump < job.course.n_jumps:
        return planner.replan(job.start or (0.0, 0.0), job.first_jump, opts)
    n = None if job.replan and job.course.n_jumps is not None else job.n_jumps
    plan = planner.plan(job.start, replace(opts, n_jumps=n))
    if job.replan and n is not None and plan.status == "infeasible":  # a moved box (or a bad landing) needs more
        plan = planner.plan(job.start, replace(opts, n_jumps=None))  # jumps than the plan had left: the fewest
    return plan


def query_job(payload: bytes, course: Course, active: m.Plan | None, reply: queue.Queue[m.Plan]) -> Job:
    """The job a ``PLAN_QUERY`` payload asks for: a CourseSpec plans that course from its start, a ReplanRequest
    replans ``course``.  :raises HopperError: any other payload (naming it)."""
    try:
        msg = m.decode(payload)
    except DecodeError as exc:
        raise HopperError(f"bad query payload: {exc}") from None
    if isinstance(msg, m.CourseSpec):
        spec_course = course_from_spec(msg)
        return Job(spec_course, None, spec_course.n_jumps, 0, reply)
    if isinstance(msg, m.ReplanRequest):
        return replan_job(course, active, msg, reply)
    raise HopperError(f"query payload must be CourseSpec or ReplanRequest, got {type(msg).__name__}")


def replan_job(course: Course, active: m.Plan | None, req: m.ReplanRequest, reply: queue.Queue[m.Plan] | None = None,
               world_rev: int = 0) -> Job:
    """The job answering ``req``: the rest of the course (its jump count, else the active plan's) from the
    measured landing."""
    total = course.n_jumps or (active.first_jump + len(active.jumps) if active else None)
    remaining = None if total is None else max(1, total - req.next_jump)
    return Job(course, (req.x_m, req.z_m), remaining, req.next_jump, reply, replan=True, request_id=req.request_id,
               world_rev=world_rev, known_rev=req.world_rev)


def same_jumps(a: CorePlan, b: m.Plan) -> bool:
    """A certificate's jumps are the quick replan's (landings within 1 nm)."""
    return len(a.jumps) == len(b.jumps) and all(abs(x.x_land_m - y.x_land_m) <= 1e-9 for x, y in zip(a.jumps, b.jumps))
