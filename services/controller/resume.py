"""Where a fresh controller core joins the course: never fly it again from jump 0 (issue 16).

A restarted controller gets the planner's current plan (a course plan from jump 0, or the last replan from jump k)
while the foot stands wherever the old controller left it.  :func:`decide` compares the measured foot with the
plan's take-off points (the course start for jump 0, each landing for the next jump):

- ``start``: the foot stands at the take-off of the plan's first jump: fly the plan as it is;
- ``resume``: the foot stands at the take-off of a later jump of the plan (within ``tol_m``): fly from that jump
  (its global index, so events, replans and the run's bookkeeping keep their jump numbers);
- ``refuse``: the foot is at none of them (between jumps, past the goal, no valid estimate): hold, no jump.

:func:`join` is the core's step while it joins: wait for a valid estimate, refuse (hold), offer the plan as a
plan of the course (the foot at its start, or no foot position to judge by: a rig without boom encoders flies a
course plan from its start), reject an unusable plan, or resume at a later jump.  Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from services.controller.leg import finite
from services.controller.plans import plan_usable
from shared.messages import Plan

Action = Literal["start", "resume", "refuse"]
JoinStep = Literal["wait", "refuse", "offer", "reject", "resume"]


@dataclass(frozen=True)
class Decision:
    action: Action
    next_jump: int  # the global index of the jump to fly next (-1 for refuse)
    reason: str


def decide(plan: Plan, foot_x_m: float, foot_z_m: float, tol_m: float) -> Decision:
    """Which jump of ``plan`` a foot measured at ``(foot_x_m, foot_z_m)`` takes off for next."""
    if not plan.jumps:
        return Decision("refuse", -1, f"plan {plan.plan_id} has no jumps")
    if not (math.isfinite(foot_x_m) and math.isfinite(foot_z_m)):
        return Decision("refuse", -1, "no valid foot estimate yet")
    dist = [math.hypot(foot_x_m - j.x_takeoff_m, foot_z_m - j.z_takeoff_m) for j in plan.jumps]
    i = min(range(len(dist)), key=dist.__getitem__)
    where = f"foot at x = {foot_x_m:.3f} m, z = {foot_z_m:+.3f} m"
    if dist[i] > tol_m:
        last = plan.jumps[-1]
        if math.hypot(foot_x_m - last.x_land_m, foot_z_m - last.z_land_m) <= tol_m:
            return Decision("refuse", -1, f"{where}: at the goal of plan {plan.plan_id}, nothing left to fly")
        return Decision("refuse", -1, f"{where}: {dist[i]:.3f} m from the nearest take-off point of plan "
                                      f"{plan.plan_id} (jump {plan.first_jump + i + 1}), more than {tol_m} m")
    k = plan.first_jump + i
    if i == 0:
        return Decision("start", k, f"{where}: at the take-off of plan {plan.plan_id}'s first jump {k + 1}")
    return Decision("resume", k, f"{where}: resuming plan {plan.plan_id} at jump {k + 1} of "
                                 f"{plan.first_jump + len(plan.jumps)}")


def join(plan: Plan, valid: bool, foot_x_m: float, foot_z_m: float, tol_m: float) -> tuple[JoinStep, Decision]:
    """A fresh core's step with its first ``plan`` on an estimate (``valid``, foot at ``foot_x/z_m``)."""
    if not valid:  # wait for an estimate to judge by
        return "wait", Decision("refuse", -1, "no valid estimate yet")
    d = decide(plan, foot_x_m, foot_z_m, tol_m)
    known = finite(foot_x_m, foot_z_m)
    if known and d.action == "refuse":
        return "refuse", d
    if not known or (d.action == "start" and plan.first_jump == 0):
        return "offer", d
    return ("reject" if not plan_usable(plan) else "resume"), d
