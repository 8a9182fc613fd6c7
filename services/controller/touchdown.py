"""FLIGHT -> TOUCHDOWN: which rule sees the landing.

``torque`` is the thesis rule (ROBOT_FACTS §7): any measured joint torque above the jump's contact threshold
with the leg compressed to ``triggers.touchdown_r_max_m``.  Two optional rules see soft landings the torque
misses: ``settled`` (``triggers.settled_touchdown``: a compressed leg with a still foot) and ``descent``
(``triggers.descent_touchdown``: the estimator's foot fell fast and stopped falling, after the hip's apex).

The descent rule counts a fall only once the hip has passed the apex of its flight (``APEX_DROP_M`` below the
highest hip of this flight): right after a slow lift-off the leg's swing from the launch angle to the flight angle
moves the foot down faster than the hip rises, and that fall stopping read as a landing 13 ms into the flight
(real time, course 1: "landed" 25 cm short).
"""

from __future__ import annotations

import math
from enum import Enum

from services.controller.leg import LegSample
from shared.config import Triggers

APEX_DROP_M = 0.005  # the hip this far below its highest point of the flight: past the apex


class Rule(Enum):
    TORQUE = "torque"
    SETTLED = "settled"
    DESCENT = "descent"


class TouchdownRules:
    """The touchdown rules of one robot; :meth:`start` at each lift-off, :meth:`check` every FLIGHT tick."""

    def __init__(self, triggers: Triggers) -> None:
        self._tr = triggers
        self._fell = False  # this flight's foot has fallen faster than the descent rule's speed
        self._hip_top = -math.inf  # the highest hip of this flight (m)

    def start(self) -> None:
        self._fell = False
        self._hip_top = -math.inf

    def check(self, leg: LegSample, hip_tau_nm: float, knee_tau_nm: float, foot_vz_mps: float,
              threshold_nm: float, *, hip_z_m: float = math.nan) -> Rule | None:
        """The rule that sees a landing on this tick (the torque rule first), or None.  ``hip_z_m`` (the estimated
        hip height) gates the descent rule to after the apex; NaN: not gated."""
        tr = self._tr
        past_apex = True
        if math.isfinite(hip_z_m):
            self._hip_top = max(self._hip_top, hip_z_m)
            past_apex = hip_z_m < self._hip_top - APEX_DROP_M
        arrested = self._descent_arrested(foot_vz_mps, past_apex)  # every tick: it tracks the fall
        if (abs(hip_tau_nm) > threshold_nm or abs(knee_tau_nm) > threshold_nm) and leg.r_m <= tr.touchdown_r_max_m:
            return Rule.TORQUE
        st = tr.settled_touchdown
        if st.enabled and leg.r_m <= st.r_m and leg.speed_mps < tr.landed_speed_max_mps:
            return Rule.SETTLED
        return Rule.DESCENT if arrested else None

    def _descent_arrested(self, foot_vz_mps: float, past_apex: bool) -> bool:
        d = self._tr.descent_touchdown
        if not d.enabled or not math.isfinite(foot_vz_mps):
            return False
        if foot_vz_mps < -d.speed_mps and past_apex:
            self._fell = True
        return self._fell and foot_vz_mps >= 0.0
