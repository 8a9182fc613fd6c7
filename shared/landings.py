"""Landing detection, in one place: which controller event is a landing, which plan each jump was launched on, and
the two fallbacks for logs without controller events (the commands' state labels, the estimator's contact edges).

A landing is the controller's ``transition`` into TOUCHDOWN; its stamp is the stamp of the estimate the landing was
seen in.  A jump is judged against the plan the controller adopted when it launched (its ``plan_adopted`` event may
come before the plan itself: the plan is then looked up once it arrives); a log without adoption events judges it
against the last plan with jumps seen before the launch.

Users: ``hopper run``'s live monitor and the run summary feed a :class:`JumpBook` message by message; the plots
take :func:`landings` of a log's events (or the fallbacks, :func:`label_touchdowns`, :func:`contact_touchdowns`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

from shared import messages as m
from shared.messages import ControllerEventName as Ev
from shared.messages import ControllerState as State

MIN_AIRBORNE_S = 0.1  # contact lost for less than this is stance flicker, not a flight
CYCLE = tuple(State)  # the state labels of the jump cycle (a hold's label is none of them)
T = TypeVar("T")


def is_touchdown(ev: m.ControllerEvent) -> bool:
    """The event is a landing: the transition into TOUCHDOWN (``jump`` = the jump that landed, 1-based)."""
    return ev.event == Ev.TRANSITION and ev.to_state == State.TOUCHDOWN


def landings(items: Iterable[T], event: Callable[[T], m.ControllerEvent]) -> list[T]:
    """The items that are landings, in order (``event`` gives an item's controller event)."""
    return [item for item in items if is_touchdown(event(item))]


def label_touchdowns(states: Sequence[str]) -> list[int]:
    """Indices of the command state labels where FLIGHT turns into TOUCHDOWN; labels outside the jump cycle (a
    hold) are skipped, so a hold inside TOUCHDOWN is no second landing."""
    out, last = [], ""
    for i, s in enumerate(states):
        if s not in CYCLE:
            continue
        if s == State.TOUCHDOWN and last == State.FLIGHT:
            out.append(i)
        last = s
    return out


def contact_touchdowns(pairs: Sequence[tuple[m.FootState, T]]) -> list[tuple[m.FootState, T]]:
    """The estimates (with what rides along) where contact comes back after at least ``MIN_AIRBORNE_S`` without it
    (stance flicker is no landing); ``pairs`` in stamp order."""
    out: list[tuple[m.FootState, T]] = []
    lift_ns: int | None = None
    for f, extra in pairs:
        if not f.contact:
            lift_ns = f.stamp_ns if lift_ns is None else lift_ns
            continue
        if lift_ns is not None and f.stamp_ns - lift_ns >= MIN_AIRBORNE_S * 1e9:
            out.append((f, extra))
        lift_ns = None
    return out


@dataclass(frozen=True)
class Landing:
    """Jump index ``k`` (0-based) landed at ``stamp_ns``; ``flight_time_s`` from its lift-off (NaN if not seen)."""

    k: int
    stamp_ns: int
    flight_time_s: float


@dataclass
class JumpBook:
    """The jumps of a run as the controller flew them, fed with every Plan and ControllerEvent in order."""

    plans: dict[int, m.Plan] = field(default_factory=dict)  # every plan seen, by id
    adopted_id: int = -1  # the plan the controller flies (its last plan_adopted event)
    n_jumps: int | None = None  # the adopted plan's jump count (a replan can add or drop jumps)
    current: m.Plan | None = None  # the last plan with jumps: the plan of a log without adoption events
    launched: dict[int, int] = field(default_factory=dict)  # jump index -> id of the plan it was launched on
    liftoff_ns: dict[int, int] = field(default_factory=dict)  # jump index -> stamp of its FLIGHT entry

    def on_plan(self, plan: m.Plan) -> list[int]:
        """A plan seen; the jumps that were launched on it before it came."""
        self.plans[plan.plan_id] = plan
        if self.current is None or (plan.status != "infeasible" and plan.jumps):
            self.current = plan
        return [k for k, pid in self.launched.items() if pid == plan.plan_id]

    def on_event(self, ev: m.ControllerEvent) -> Landing | None:
        """A controller event; the landing when it is one."""
        if ev.event == Ev.PLAN_ADOPTED:
            self.adopted_id = round(ev.values.get("plan_id", -1.0))
            if "n_jumps" in ev.values:
                self.n_jumps = round(ev.values["n_jumps"])
        elif ev.event == Ev.TRANSITION and ev.to_state == State.EXERTION:
            pid = self.adopted_id if self.adopted_id >= 0 else self.current.plan_id if self.current else -1
            self.launched[ev.jump] = pid
        elif ev.event == Ev.TRANSITION and ev.to_state == State.FLIGHT:
            self.liftoff_ns[ev.jump - 1] = ev.stamp_ns
        elif is_touchdown(ev):
            k = ev.jump - 1
            lift = self.liftoff_ns.get(k)
            return Landing(k, ev.stamp_ns, (ev.stamp_ns - lift) * 1e-9 if lift is not None else math.nan)
        return None

    def plan_of(self, k: int) -> m.Plan | None:
        """The plan jump index ``k`` was launched on, once seen."""
        return self.plans.get(self.launched.get(k, -1))

    def planned(self, k: int) -> m.PlanJump | None:
        """The planned jump ``k`` of the plan it was launched on (None: not launched, or that plan not seen)."""
        plan = self.plan_of(k)
        if plan is None or not 0 <= k - plan.first_jump < len(plan.jumps):
            return None
        return plan.jumps[k - plan.first_jump]
