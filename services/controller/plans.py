"""Plan adoption and replan requests: which plan the core runs, and when it asks for a new one.

A plan from jump 0 is adopted when the core has none, and a course plan (``request_id`` -1) also while it has
not launched yet; later a plan is adopted only when it answers the pending replan request (``first_jump`` = the
requested jump, and its ``request_id`` unless that is -1) before ``control.replan_timeout_s``; then it replaces
the jumps from there on.  A plan for a newer world (``world_rev`` above the adopted plan's: a box moved) that
answers the request already answered is adopted too, while that jump has not launched: the planner re-answers the
last landing when the tracker sees a box move.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import Enum

from services.controller.leg import finite
from shared.config import RobotConfig
from shared.messages import Plan

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class Jump:
    """One planned jump, in the units the tick path uses (parkour frame, m; angles deg and rad)."""

    v_mps: float
    theta_s_deg: float
    theta_s_rad: float
    theta_f_rad: float
    x_land_m: float
    dz_m: float
    contact_threshold_nm: float
    z_land_m: float
    x_takeoff_m: float
    z_takeoff_m: float


@dataclass(frozen=True, slots=True)
class ReplanAsk:
    """A replan the core wants: the rest of the course from the measured foot position (m)."""

    request_id: int
    x_m: float
    z_m: float
    next_jump: int
    world_rev: int = 0  # the world revision of the plan flown (the planner says what changed since)


@dataclass(frozen=True, slots=True)
class PendingReplan:
    """The replan request the launch waits on: its id, the jump it replans from and its deadline (s)."""

    request_id: int
    jump: int
    deadline_s: float


class Offer(Enum):
    """What :meth:`PlanBook.offer` did with a plan."""

    ADOPTED = "plan_adopted"
    IGNORED = "plan_ignored"
    REJECTED = "plan_rejected"


def plan_usable(plan: Plan) -> bool:
    return plan.first_jump >= 0 and bool(plan.jumps) and all(
        finite(j.v_mps, j.staging_theta_deg, j.x_land_m, j.z_land_m, j.z_takeoff_m) and j.v_mps > 0.0
        for j in plan.jumps)


class PlanBook:
    """The jumps the core runs, the plan they came from and the replan requests (pure; the core asks it)."""

    def __init__(self, robot: RobotConfig, flight_theta_deg: float) -> None:
        self.robot = robot
        self._theta_f_rad = math.radians(flight_theta_deg)
        self.jumps: list[Jump] = []
        self.plan_id = -1
        self.world_rev = 0  # the tracked world's revision of the adopted plan
        self._answered = -1  # the request id the adopted plan answers (-1: a course plan)
        self.final_theta_s_deg = robot.states.final_staging_theta_deg
        self.pending: PendingReplan | None = None
        self._next_request = 0
        self._drift_asks: dict[int, int] = {}  # jump -> replans asked because the foot drifted before the launch

    def theta_s_deg(self, k: int) -> float:
        """Staging angle (deg) before jump ``k`` (the final staging angle after the last jump)."""
        return self.jumps[k].theta_s_deg if k < len(self.jumps) else self.final_theta_s_deg

    def offer(self, plan: Plan, *, k: int, may_restart: bool, launching: bool = False) -> Offer:
        """Adopt ``plan`` if it is usable and either fresh (``may_restart``: the core has not launched yet), the
        answer to the pending request for jump ``k``, or the answer to the answered request for jump ``k`` in a newer
        world while jump ``k`` is not ``launching``."""
        if not plan_usable(plan):
            return Offer.REJECTED
        fresh = plan.first_jump == 0 and (  # a replan's answer (or its certified copy) never restarts the course
            self.plan_id < 0 or (plan.request_id < 0 and may_restart))
        p = self.pending
        answers = (p is not None and plan.first_jump == p.jump == k
                   and plan.request_id in (-1, p.request_id))  # -1: a planner that does not say
        rewritten = (p is None and not launching and plan.world_rev > self.world_rev and self.plan_id >= 0
                     and plan.request_id == self._answered and plan.first_jump == k
                     and (k > 0 or plan.request_id >= 0))  # before any landing: a course plan, ``fresh`` above
        if not (fresh or answers or rewritten):
            return Offer.IGNORED
        self.jumps = self._build(plan, self.jumps if (answers or rewritten) else [])
        self.plan_id = plan.plan_id
        self.world_rev = plan.world_rev
        self._answered = plan.request_id
        self.pending = None
        return Offer.ADOPTED

    def resume(self, plan: Plan) -> None:
        """Adopt a fresh core's first plan as it stands (the caller judged it usable and the jump to fly): the jumps
        before its first one are flown and never read again."""
        built = self._build(plan, [])
        self.jumps = [built[0]] * plan.first_jump + built
        self.plan_id = plan.plan_id
        self.world_rev = plan.world_rev
        self._answered = plan.request_id

    def _build(self, plan: Plan, keep: list[Jump]) -> list[Jump]:
        c = self.robot.contact
        jumps = keep[: plan.first_jump]
        for pj in plan.jumps:
            dz = pj.z_land_m - pj.z_takeoff_m
            thr = c.climb_threshold_nm if dz > c.climb_height_m else c.threshold_nm
            theta_s = pj.staging_theta_deg
            jumps.append(Jump(pj.v_mps, theta_s, math.radians(theta_s), self._theta_f_rad, pj.x_land_m, dz, thr,
                              pj.z_land_m, pj.x_takeoff_m, pj.z_takeoff_m))
        self.final_theta_s_deg = self.robot.states.final_staging_theta_deg
        if self.robot.control.backflip:  # the last flight and the final staging turn a full circle
            jumps[-1] = dataclasses.replace(jumps[-1], theta_f_rad=jumps[-1].theta_f_rad - TWO_PI)
            self.final_theta_s_deg -= 360.0
        return jumps

    def timed_out(self, t_s: float) -> PendingReplan | None:
        """The pending request, dropped, once its deadline has passed at ``t_s``; else None."""
        p = self.pending
        if p is None or not t_s > p.deadline_s:
            return None
        self.pending = None
        return p

    def ask(self, k: int, t_s: float, x_m: float, z_m: float, drift: bool = False) -> ReplanAsk | None:
        """A request for the rest of the course from the foot at (``x_m``, ``z_m``) before jump ``k``, now pending
        (None before the first jump unless the foot ``drift``-ed off its take-off point -- it stood up away from the
        course's start --, after the last jump, or without a usable foot position)."""
        if not (k > 0 or (drift and k == 0)) or not k < len(self.jumps) or not finite(x_m, z_m):
            return None
        rid = self._next_request
        self._next_request += 1
        self.pending = PendingReplan(rid, k, t_s + self.robot.control.replan_timeout_s)
        return ReplanAsk(rid, x_m, z_m, k, self.world_rev)

    def drift_m(self, k: int, x_m: float, z_m: float) -> float | None:
        """The foot's distance (m) from jump ``k``'s take-off point when it is beyond ``control.replan_drift`` and
        that jump may still ask again (the ask is counted); else None."""
        d = self.robot.control.replan_drift
        if not d.enabled or not 0 <= k < len(self.jumps) or not finite(x_m, z_m):
            return None
        j = self.jumps[k]
        drift = math.hypot(x_m - j.x_takeoff_m, z_m - j.z_takeoff_m)
        if not drift > d.distance_m or self._drift_asks.get(k, 0) >= d.max_per_jump:
            return None
        self._drift_asks[k] = self._drift_asks.get(k, 0) + 1
        return drift
