"""Flight foot placement (``control.placement``): the flight leg angle that lands the foot on the plan."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from services.controller.leg import finite, toward
from shared.config import RobotConfig


class FootPlacement:
    """Flight foot placement of one flight (``control.placement``): pure, fed one estimate per tick.

    The hip flies a parabola at ``planner.g_mps2`` (the boom's effective gravity).  Each tick fits that arc to
    the hip positions of the last ``window_s`` (least squares, curvature fixed), predicts for each
    flight leg angle within +-``max_deg`` of the nominal where the foot meets the landing height, and
    slews the commanded angle at <= ``rate_degps`` towards the one that meets it at the landing x.
    The fit starts once the leg is within ``settle_deg`` of its flight angle (its swing from the
    staging angle pushes the hip off the arc); with ``after_apex`` the leg only moves once the hip
    falls (a foot swung back while rising can catch the edge it took off from).  The foot's offset from the hip
    is the measured one, moved from the measured leg angle to the candidate at the measured radius (a soft
    flight PD leaves the leg off its target radius).  Frozen ``freeze_s`` before the predicted
    touchdown.  Known limit: a leg that sags a steady few degrees behind its target lands that much off.
    """

    GRID_STEP_DEG = 0.25

    def __init__(self, robot: RobotConfig, t0_s: float, theta_rad: float, landing: tuple[float, float]) -> None:
        c = robot.control.placement
        self._g = robot.planner.g_mps2
        self._window_s, self._start_s, self._freeze_s = c.window_s, c.start_s, c.freeze_s
        self._rate = math.radians(c.rate_degps)
        self._t0, self._last_t = t0_s, t0_s
        self._x_land, self._z_land = landing
        self.nominal_rad = theta_rad
        self.theta_rad = theta_rad
        self.frozen = False
        self._settle_rad = math.radians(c.settle_deg)
        self._settled = False
        self._after_apex = c.after_apex
        n = round(c.max_deg / self.GRID_STEP_DEG)
        self._grid = theta_rad + np.radians(np.arange(-n, n + 1) * self.GRID_STEP_DEG)
        self._grid_cos = np.cos(self._grid)
        self._grid_sin = np.sin(self._grid)
        self._samples: deque[tuple[float, float, float]] = deque()  # (t s, hip x m, hip z m) in the fit window

    @property
    def offset_deg(self) -> float:
        """The commanded angle minus the nominal one (deg)."""
        return math.degrees(self.theta_rad - self.nominal_rad)

    def _hip_arc(self) -> tuple[float, float, float, float] | None:
        """(x, z, vx, vz) of the hip at the newest sample from the fitted arc, or None with < 3 samples.

        Least-squares lines in tau = t - t_newest through x and through z + g tau^2 / 2 (= z0 + vz tau on the arc).
        """
        if len(self._samples) < 3:
            return None
        t, x, z = np.array(self._samples).T
        tau = t - t[-1]
        zc = z + 0.5 * self._g * tau * tau
        dt = tau - tau.mean()
        den = float(dt @ dt)
        if den <= 0.0:
            return None
        vx, vz = float(dt @ x) / den, float(dt @ zc) / den
        x0, z0 = float(x.mean()) - vx * float(tau.mean()), float(zc.mean()) - vz * float(tau.mean())
        return x0, z0, vx, vz

    def step(self, t_s: float, hip: tuple[float, float], foot: tuple[float, float], leg: tuple[float, float]) -> float:
        """Feed one estimate (parkour-frame hip and foot, m; measured polar leg r m, theta rad); returns the
        commanded flight angle (rad)."""
        dt, self._last_t = t_s - self._last_t, t_s
        if not finite(*hip, *foot):
            return self.theta_rad
        samples = self._samples
        samples.append((t_s, hip[0], hip[1]))
        while samples[0][0] < t_s - self._window_s:
            samples.popleft()
        if self.frozen or t_s - self._t0 < self._start_s:
            return self.theta_rad
        if not self._settled:  # the leg still swings into its flight posture: the hip is not on its arc yet
            self._settled = abs(leg[1] - self.theta_rad) <= self._settle_rad
            if not self._settled:
                while len(samples) > 1:
                    samples.popleft()
                return self.theta_rad
        arc = self._hip_arc()
        if arc is None:
            return self.theta_rad
        x0, z0, vx, vz = arc
        if vz > 0.0 and self._after_apex:  # rising: the foot may still pass the edge it took off from
            return self.theta_rad
        th = self.theta_rad
        r_now, th_now = leg
        rel_x = foot[0] - hip[0] - r_now * math.cos(th_now)  # the measured offset less the measured leg's
        rel_z = foot[1] - hip[1] + r_now * math.sin(th_now)
        height = z0 + rel_z - r_now * self._grid_sin - self._z_land  # foot over the landing height, per angle (m)
        disc = vz * vz + 2.0 * self._g * height
        ok = disc >= 0.0
        if not ok.any():
            return self.theta_rad
        tau = (vz + np.sqrt(np.where(ok, disc, 0.0))) / self._g  # time to reach it (s)
        miss = np.where(ok & (tau > 0.0), x0 + vx * tau + rel_x + r_now * self._grid_cos - self._x_land, np.inf)
        i_now = int(np.argmin(np.abs(self._grid - th)))
        if not ok[i_now]:  # this arc does not reach the landing height (yet): nothing to aim at
            return self.theta_rad
        if vz < 0.0 and tau[i_now] < self._freeze_s:
            self.frozen = True
            return self.theta_rad
        best = float(self._grid[int(np.argmin(np.abs(miss)))])
        self.theta_rad = toward(th, best, self._rate * max(dt, 0.0))
        return self.theta_rad


