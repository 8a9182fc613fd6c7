"""The hold check of every tick, and two optional conditions of the STAGING and REPOSITION triggers (off in the
thesis)."""

from __future__ import annotations

import math

from services.controller.leg import finite
from shared.config import AlignTimeout, StandingLaunch


def hold_reason(values: tuple[float, ...], *, stopped: bool, valid: bool, age_s: float, staleness_s: float,
                has_plan: bool) -> str:
    """Why this tick holds the safe posture ('' when it runs): a latched stop, an invalid or non-finite sample
    (``values``: the joint values and boom yaw), a stale one (a NaN age counts as stale), no plan yet."""
    if stopped:
        return "stop"
    if not valid or not finite(*values):
        return "invalid"
    if not age_s <= staleness_s:
        return "stale"
    return "" if has_plan else "no_plan"


def standing(cfg: StandingLaunch, foot_vx_mps: float, foot_vz_mps: float) -> bool:
    """The foot is still in the parkour frame (``triggers.standing_launch``; True when off or unknown)."""
    if not cfg.enabled or not finite(foot_vx_mps, foot_vz_mps):
        return True
    return math.hypot(foot_vx_mps, foot_vz_mps) < cfg.foot_speed_max_mps


class AlignTimer:
    """REPOSITION -> STAGING after a settled leg (``triggers.align_timeout``); :meth:`reset` when the leg moves."""

    def __init__(self, cfg: AlignTimeout) -> None:
        self._cfg = cfg
        self._since: float | None = None  # first tick of the current settled stretch (s)

    def reset(self) -> None:
        self._since = None

    def expired(self, t_s: float) -> bool:
        """The leg has been settled for the timeout (call only while it is settled)."""
        if not self._cfg.enabled:
            return False
        if self._since is None:
            self._since = t_s
        return t_s - self._since >= self._cfg.timeout_s
