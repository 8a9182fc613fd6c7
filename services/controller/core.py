"""The controller's pure core: the thesis' extended state machine with energy-based exertion.

No I/O, no clock, no globals: :meth:`ControllerCore.step` takes one :class:`Inputs` (the joint values
of one estimate, plus what the shell knows about freshness, stop requests and new plans) and returns
one :class:`Command` and a list of :class:`Event`.  Every gain, target, threshold and limit comes from
the robot config (``states.*``, ``triggers.*``, ``contact.*``, ``control.*``, ``masses.exertion_mass_kg``,
``servos.torque_limit_nm``).  ROBOT_FACTS §6-§9 give the semantics reproduced here:

- The polar leg state (r, theta) and the foot speed ``|J q_dot|`` are computed here, from the raw
  joint values of each tick (plain floats; J from the *measured* angles every tick), so a replay of
  the recorded joint values reproduces the rig's commands exactly.  The estimator's foot x/z is only
  used by the ``replan`` feedback mode.
- Targets are set on entry to a state; the jump index k goes up on entry to FLIGHT; the touchdown
  target uses the raised k; speed thresholds are strict (``<``), radius/angle windows inclusive.
- Contact = any ``abs(measured joint torque) > threshold``; the threshold of a jump is the climb
  threshold when it climbs more than ``contact.climb_height_m`` (strictly: the thesis' planner floats
  put its exact 0.2 m climbs a hair below 0.2 m, which the recorded phases confirm).
- Exertion: force ``F = m v^2 / (2 d)`` (or, with ``control.launch_model = "table"``, from an identified
  launch table, see :class:`LaunchTable`; or, with ``"map"``, the force whose identified launch lands on the
  planned landing from the measured contact, see :class:`LaunchMap`) frozen on entry along the leg,
  ``tau = J(q)^T F`` every tick.

Events (``Event.event``): ``transition`` (values: r, theta, foot speed, measured torques; on entry to
EXERTION also v_des, v_real, force, stroke; on entry to TOUCHDOWN the threshold, which rule saw the landing
(``settled``, ``arrested``: 1.0 when not the torque rule) and, with flight placement, ``placement_deg``),
``hold``/``resume`` (safe posture on and off, values name the reason), ``stop``, ``torque_clip`` (first tick
of each clipping episode), ``plan_adopted``, ``plan_ignored``, ``plan_rejected``, ``replan_request``,
``replan_timeout``, ``takeoff_drift`` (the foot slid off the plan's take-off point before the launch; a
replan request follows).  An event's ``jump`` is k after it (the FLIGHT entry already counts the jump it
starts), like the command's.

Torques are in Nm, angles in rad unless a name says ``_deg``, lengths in m, speeds in m/s, times in s.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from services.controller import resume
from shared.config import RobotConfig, StateGains
from shared.errors import ConfigError
from shared.kinematics import LegGeometry, leg_ik
from shared.messages import FootState, JointTarget, Plan

NAN = float("nan")
TWO_PI = 2.0 * math.pi


class State(Enum):
    """Controller states (ROBOT_FACTS §6; the poster's "absorption" is TOUCHDOWN)."""

    STAGING = "STAGING"
    EXERTION = "EXERTION"
    FLIGHT = "FLIGHT"
    TOUCHDOWN = "TOUCHDOWN"
    REPOSITION = "REPOSITION"


HOLD_LABEL = "HOLD"


@dataclass(frozen=True, slots=True)
class Inputs:
    """One tick of input.

    :param t_s: time of this tick in s (monotonic or log time); only used for the replan deadline.
    :param hip_pos_rad: joint angles (joint side), velocities (rad/s), measured torques (Nm), boom yaw (rad).
    :param foot_x_m: the estimator's foot x/z in the parkour frame (m), used by the ``replan`` mode.
    :param hip_x_m: the estimator's hip x/z in the parkour frame (m), used by the flight foot placement.
    :param foot_vx_mps: the estimator's foot velocity in the parkour frame (m/s), used by the launch's
        standing check (``triggers.launch_foot_speed_max_mps``).
    :param valid: False when the estimator marked the sample invalid.
    :param age_s: age of the sample when this tick runs, measured by the shell (s).
    :param stop: a stop request arrived (latched by the core).
    :param plan: a Plan that arrived since the last tick, or None.
    """

    t_s: float
    hip_pos_rad: float
    knee_pos_rad: float
    hip_vel_radps: float
    knee_vel_radps: float
    hip_tau_nm: float
    knee_tau_nm: float
    yaw_pos_rad: float
    foot_x_m: float = NAN
    foot_z_m: float = NAN
    hip_x_m: float = NAN
    hip_z_m: float = NAN
    foot_vx_mps: float = NAN
    foot_vz_mps: float = NAN
    valid: bool = True
    age_s: float = 0.0
    stop: bool = False
    plan: Plan | None = None


def inputs_from_estimate(fs: FootState, t_s: float, *, age_s: float = 0.0, stop: bool = False,
                         plan: Plan | None = None) -> Inputs:
    """The core's tick input from one estimator output ``fs``, at time ``t_s`` (s)."""
    return Inputs(t_s, fs.hip_pos_rad, fs.knee_pos_rad, fs.hip_vel_radps, fs.knee_vel_radps, fs.hip_tau_nm,
                  fs.knee_tau_nm, fs.yaw_pos_rad, foot_x_m=fs.foot_x_m, foot_z_m=fs.foot_z_m, hip_x_m=fs.hip_x_m,
                  hip_z_m=fs.hip_z_m, foot_vx_mps=fs.vx_mps, foot_vz_mps=fs.vz_mps, valid=fs.valid, age_s=age_s,
                  stop=stop, plan=plan)


@dataclass(frozen=True, slots=True)
class ReplanAsk:
    """A replan the core wants: the rest of the course from the measured foot position (m)."""

    request_id: int
    x_m: float
    z_m: float
    next_jump: int


@dataclass(frozen=True, slots=True)
class Command:
    """Per-joint PD target + feedforward, and the torque it gives at the measured state.

    ``tau_*_nm`` is the resulting torque before the limit (NaN when the measurement is unusable);
    the targets are already limited (``clipped`` says whether that changed anything).
    """

    hip: JointTarget
    knee: JointTarget
    state: str
    jump: int
    tau_hip_nm: float
    tau_knee_nm: float
    clipped: bool
    replan: ReplanAsk | None = None


@dataclass(frozen=True, slots=True)
class Event:
    """A transition or notable happening, with the values that triggered it."""

    event: str
    from_state: str
    to_state: str
    jump: int
    values: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class LegSample:
    """Polar leg state of one tick: r (m), theta (rad), foot speed (m/s), Jacobian d(a, b)/d(q1, q2)."""

    r_m: float
    theta_rad: float
    speed_mps: float
    j00: float
    j01: float
    j10: float
    j11: float


def leg_sample(q1: float, q2: float, qd1: float, qd2: float, *, l1: float, l2: float) -> LegSample:
    """r, theta = arccos(-b/r), |J q_dot| and J from joint angles (rad), velocities (rad/s), links (m)."""
    s1, c1 = math.sin(q1), math.cos(q1)
    q12 = q1 + q2
    s12, c12 = math.sin(q12), math.cos(q12)
    a = l1 * c1 + l2 * c12
    b = l1 * s1 + l2 * s12
    r = math.sqrt(a * a + b * b)
    j01 = -l2 * s12
    j00 = -l1 * s1 + j01
    j11 = l2 * c12
    j10 = l1 * c1 + j11
    va = j00 * qd1 + j01 * qd2
    vb = j10 * qd1 + j11 * qd2
    cos_t = -b / r
    theta = math.acos(1.0 if cos_t > 1.0 else -1.0 if cos_t < -1.0 else cos_t)
    return LegSample(r, theta, math.sqrt(va * va + vb * vb), j00, j01, j10, j11)


@dataclass(frozen=True, slots=True)
class _Jump:
    """One planned jump, in the units the tick path uses."""

    v_mps: float
    theta_s_deg: float
    theta_s_rad: float
    theta_f_rad: float
    x_land_m: float
    dz_m: float
    contact_threshold_nm: float
    z_land_m: float
    x_takeoff_m: float  # the plan's take-off point (parkour frame, m)
    z_takeoff_m: float


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """Piecewise-linear y(x) through ascending ``xs``, held constant beyond the ends."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect.bisect_right(xs, x) - 1
    w = (x - xs[i]) / (xs[i + 1] - xs[i])
    return ys[i] + w * (ys[i + 1] - ys[i])


@dataclass(frozen=True, slots=True)
class LaunchTable:
    """Identified launch model (``control.launch_model = "table"``): exertion force (N) for a desired
    launch speed (m/s) at a planned launch angle (deg), by inverting each angle's speed(force) row and
    interpolating linearly between the angles (held constant outside the table).  With tables for other landing
    heights (``dz_m``, ``v_dz_mps``; the base table is the one for dz = 0) the forces of the tables are
    interpolated at the jump's height difference (held outside)."""

    theta_deg: tuple[float, ...]
    force_n: tuple[float, ...]
    v_mps: tuple[tuple[float, ...], ...]
    dz_m: tuple[float, ...] = ()
    v_dz_mps: tuple[tuple[tuple[float, ...], ...], ...] = ()

    @classmethod
    def from_config(cls, robot: RobotConfig) -> LaunchTable:
        c = robot.control
        return cls(c.launch_table_theta_deg, c.launch_table_force_n, c.launch_table_v_mps, c.launch_table_dz_m,
                   c.launch_table_v_dz_mps)

    def _force(self, v_mps: float, launch_deg: float, table: tuple[tuple[float, ...], ...]) -> float:
        per_angle = tuple(_interp(v_mps, row, self.force_n) for row in table)
        if len(per_angle) == 1:
            return per_angle[0]
        return _interp(launch_deg, self.theta_deg, per_angle)

    def force_for(self, v_mps: float, launch_deg: float, dz_m: float = 0.0) -> float:
        """Force (N) that launches at ``v_mps`` at ``launch_deg`` (180 deg - staging angle) onto a landing
        ``dz_m`` above the take-off."""
        if not self.dz_m:
            return self._force(v_mps, launch_deg, self.v_mps)
        heights = sorted([(0.0, self.v_mps), *zip(self.dz_m, self.v_dz_mps, strict=True)])
        return _interp(dz_m, tuple(h for h, _ in heights),
                       tuple(self._force(v_mps, launch_deg, table) for _, table in heights))


class LaunchMap:
    """Identified launch map (``control.launch_model = "map"``): for a staged leg angle and an exertion force,
    the launch of the planner's ballistic model (speed, angle) that fits the measured flight.

    The planner's model (``planner.*``): from a contact point, the foot starts at contact + r·(cos θ, sin θ)
    − r_f·(cos θ_f, sin θ_f) with velocity v·(cos θ, sin θ) and falls at g. Bilinear in (angle, force), held at
    the grid's edges. The inversions search a fine grid built once here, so a plan adoption (every jump's staging
    angle) and a launch (one force) cost argmins on the tick, not a rebuilt grid.
    """

    FINE = 201

    def __init__(self, robot: RobotConfig) -> None:
        c, pm = robot.control, robot.planner
        self.theta_deg = np.array(c.launch_map_theta_deg)
        self.force_n = np.array(c.launch_map_force_n)
        self.v_mps = np.array(c.launch_map_v_mps)
        self.angle_deg = np.array(c.launch_map_angle_deg)
        thf = math.radians(pm.flight_theta_deg)
        self.g, self.r = pm.g_mps2, pm.takeoff_r_m
        self.foot_dx, self.foot_dz = pm.flight_r_m * math.cos(thf), pm.flight_r_m * math.sin(thf)
        self._fine_theta = np.linspace(self.theta_deg[0], self.theta_deg[-1], self.FINE)
        self._fine_force = np.linspace(self.force_n[0], self.force_n[-1], 4 * self.FINE)  # the launch's search
        grid_force = np.linspace(self.force_n[0], self.force_n[-1], self.FINE)
        self._fine_v, self._fine_angle = self.predict(self._fine_theta[:, None], grid_force[None, :])

    def predict(self, theta_deg: np.ndarray | float, force_n: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(speed m/s, angle deg) of the launch staged at ``theta_deg`` with ``force_n`` (broadcast)."""
        th = np.clip(theta_deg, self.theta_deg[0], self.theta_deg[-1])
        f = np.clip(force_n, self.force_n[0], self.force_n[-1])
        i = np.clip(np.searchsorted(self.theta_deg, th, side="right") - 1, 0, self.theta_deg.size - 2)
        j = np.clip(np.searchsorted(self.force_n, f, side="right") - 1, 0, self.force_n.size - 2)
        wi = (th - self.theta_deg[i]) / (self.theta_deg[i + 1] - self.theta_deg[i])
        wj = (f - self.force_n[j]) / (self.force_n[j + 1] - self.force_n[j])

        def bil(tab: np.ndarray) -> np.ndarray:
            return ((1 - wi) * (1 - wj) * tab[i, j] + wi * (1 - wj) * tab[i + 1, j]
                    + (1 - wi) * wj * tab[i, j + 1] + wi * wj * tab[i + 1, j + 1])
        return bil(self.v_mps), bil(self.angle_deg)

    def landing_x(self, v: np.ndarray, angle_deg: np.ndarray, contact: tuple[float, float],
                  z_land: float) -> np.ndarray:
        """Foot landing x (m) at height ``z_land`` of the model's arc from ``contact`` (NaN: never that high)."""
        a = np.radians(angle_deg)
        x0 = contact[0] + self.r * np.cos(a) - self.foot_dx
        z0 = contact[1] + self.r * np.sin(a) - self.foot_dz
        vz = v * np.sin(a)
        disc = vz * vz + 2.0 * self.g * (z0 - z_land)
        with np.errstate(invalid="ignore"):
            t = (vz + np.sqrt(disc)) / self.g
        return np.where(disc >= 0.0, x0 + v * np.cos(a) * t, np.nan)

    def staging_for(self, v_mps: float, launch_deg: float) -> float:
        """The staged leg angle (deg) whose launch, at the force giving ``v_mps``, leaves at ``launch_deg``."""
        v, ang = self._fine_v, self._fine_angle
        rows = np.arange(self._fine_theta.size)
        # per staged angle: the force whose speed is closest to v_mps, and the launch angle it gives
        col = np.argmin(np.abs(v - v_mps), axis=1)
        err = np.abs(ang[rows, col] - launch_deg) + 10.0 * np.abs(v[rows, col] - v_mps)
        return float(self._fine_theta[int(np.argmin(err))])

    def force_for_landing(self, theta_deg: float, contact: tuple[float, float], target: tuple[float, float]) -> float:
        """The force (N) whose predicted arc from ``contact`` lands nearest ``target = (x, z)`` at the staged
        angle ``theta_deg`` (the lowest such force; the strongest if the target is out of reach)."""
        f = self._fine_force
        v, ang = self.predict(theta_deg, f)
        x = self.landing_x(v, ang, contact, target[1])
        miss = np.where(np.isfinite(x), np.abs(x - target[0]), np.inf)
        k = int(np.argmin(miss))
        if 0 < k < f.size - 1 and np.isfinite(x[k - 1]) and np.isfinite(x[k + 1]):
            lo, hi = (k - 1, k) if (x[k] - target[0]) * (x[k - 1] - target[0]) <= 0 else (k, k + 1)
            dx = x[hi] - x[lo]
            if dx != 0.0:
                return float(f[lo] + (target[0] - x[lo]) / dx * (f[hi] - f[lo]))
        return float(f[k])


class FootPlacement:
    """Flight foot placement of one flight (``control.flight_placement``): pure, fed one estimate per tick.

    The hip flies a parabola at ``planner.g_mps2`` (the boom's effective gravity).  Each tick fits that arc to
    the hip positions of the last ``placement_window_s`` (least squares, curvature fixed), predicts for each
    flight leg angle within +-``placement_max_deg`` of the nominal where the foot meets the landing height, and
    slews the commanded angle at <= ``placement_rate_degps`` towards the one that meets it at the landing x.
    The fit starts once the leg is within ``placement_settle_deg`` of its flight angle (its swing from the
    staging angle pushes the hip off the arc); with ``placement_after_apex`` the leg only moves once the hip
    falls (a foot swung back while rising can catch the edge it took off from).  The foot's offset from the hip
    is the measured one, moved from the measured leg angle to the candidate at the measured radius (a soft
    flight PD leaves the leg off its target radius).  Frozen ``placement_freeze_s`` before the predicted
    touchdown.  Known limit: a leg that sags a steady few degrees behind its target lands that much off.
    """

    GRID_STEP_DEG = 0.25

    def __init__(self, robot: RobotConfig, t0_s: float, theta_rad: float, landing: tuple[float, float]) -> None:
        c = robot.control
        self._g = robot.planner.g_mps2
        self._window_s, self._start_s, self._freeze_s = c.placement_window_s, c.placement_start_s, c.placement_freeze_s
        self._rate = math.radians(c.placement_rate_degps)
        self._t0, self._last_t = t0_s, t0_s
        self._x_land, self._z_land = landing
        self.nominal_rad = theta_rad
        self.theta_rad = theta_rad
        self.frozen = False
        self._settle_rad = math.radians(c.placement_settle_deg)
        self._settled = False
        self._after_apex = c.placement_after_apex
        n = round(c.placement_max_deg / self.GRID_STEP_DEG)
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
        if not _finite(*hip, *foot):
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
        self.theta_rad = _toward(th, best, self._rate * max(dt, 0.0))
        return self.theta_rad


def _checked_targets(robot: RobotConfig, leg: LegGeometry) -> tuple[dict[State, float], float]:
    """Target radius of every PD state (m) and the flight angle (deg); ConfigError when unusable."""
    lo, hi = abs(leg.l1_m - leg.l2_m), leg.l1_m + leg.l2_m
    radius = {}
    for st in (State.STAGING, State.FLIGHT, State.TOUCHDOWN, State.REPOSITION):
        r = getattr(robot.states, st.name.lower()).r_m
        if r is None or not lo < r < hi:
            raise ConfigError(f"states.{st.name.lower()}.r_m", f"needs a target radius in ({lo:g}, {hi:g}) m", r)
        radius[st] = r
    theta_f = robot.states.flight.theta_deg
    if theta_f is None:
        raise ConfigError("states.flight.theta_deg", "needs the flight target angle")
    if robot.triggers.takeoff_r_m <= robot.triggers.launch_r_max_m:
        raise ConfigError("triggers.takeoff_r_m", "must exceed launch_r_max_m (the exertion stroke)",
                          robot.triggers.takeoff_r_m)
    return radius, theta_f


def _toward(value: float, goal: float, step: float) -> float:
    """``value`` moved toward ``goal`` by at most ``step`` (>= 0)."""
    return value + min(step, max(-step, goal - value))


def _finite(*values: float) -> bool:
    return all(v - v == 0.0 for v in values)  # False for NaN and +-inf


class ControllerCore:
    """The state machine.  Construct with the robot config; feed :meth:`step` once per tick.

    Plans: a plan from jump 0 is adopted when the core has none, and a course plan (``request_id`` -1) also while
    it has not launched yet; later a plan is adopted only when it answers the core's pending replan request
    (``first_jump`` = the requested jump, and its ``request_id`` unless that is -1) before
    ``control.replan_timeout_s``; then it replaces the jumps from there on.
    While a replan is pending the launch waits; on timeout the old plan stays.

    :param robot: the robot config (``control.feedback`` and ``control.backflip`` choose the modes).
    :param plan: an initial plan (else the first Plan passed in :class:`Inputs` is adopted).
    """

    def __init__(self, robot: RobotConfig, plan: Plan | None = None) -> None:
        self.robot = robot
        self._leg = LegGeometry.from_config(robot.geometry)
        self._l1, self._l2 = self._leg.l1_m, self._leg.l2_m
        self._tr = robot.triggers
        st = robot.states
        self._gains: dict[State, StateGains] = {
            State.STAGING: st.staging, State.EXERTION: st.exertion, State.FLIGHT: st.flight,
            State.TOUCHDOWN: st.touchdown, State.REPOSITION: st.reposition,
        }
        self._radius, self._flight_theta_deg = _checked_targets(robot, self._leg)
        self._limit = robot.servos.torque_limit_nm
        self._table = LaunchTable.from_config(robot) if robot.control.launch_model == "table" else None
        self._map = LaunchMap(robot) if robot.control.launch_model == "map" else None
        self.state = State.STAGING
        self.k = 0
        self.plan_id = -1
        self.clip_count = 0
        self._jumps: list[_Jump] = []
        self._final_theta_s_deg = st.final_staging_theta_deg
        self._target: tuple[float, float] | None = None
        self._force = (0.0, 0.0)
        self._feedback: tuple[int, float, float] | None = None
        self._pending: tuple[int, int, float] | None = None  # (request id, jump, deadline s)
        self._settled_since: float | None = None  # REPOSITION: first tick of the current settled stretch (s)
        self._placement: FootPlacement | None = None  # FLIGHT with control.flight_placement
        self._ramp: tuple[float, float] | None = None  # the slewed PD target (control.target_slew_radps)
        self._fell = False
        self._ramp_t = 0.0
        self._drift_asks: dict[int, int] = {}  # jump -> replans asked for because the foot drifted before launch
        self._drift_ask = False  # the STAGING trigger found a drift this tick: step() sends the request
        self._next_request = 0
        self._stopped = False
        self._hold_reason = ""
        self._hold_q: tuple[float, float] | None = None
        self._last_q: tuple[float, float] | None = None
        self._clipping = False
        self._events: list[Event] = []
        self._joining: Plan | None = None  # a fresh core's first plan, until the foot is at one of its take-offs
        self._join_refused = ""
        if plan is not None:
            self._offer_plan(plan, 0.0)

    # ------------------------------------------------------------------------------ public API
    @property
    def n_jumps(self) -> int:
        """Jumps in the current plan (N)."""
        return len(self._jumps)

    @property
    def pending_request(self) -> int | None:
        """The id of the replan request the core waits on (the launch waits for its answer), or None."""
        return None if self._pending is None else self._pending[0]

    @property
    def hold_reason(self) -> str:
        """Why the core holds its safe posture ('' when running): stop, invalid, stale, no_plan or numeric."""
        return self._hold_reason

    def snapshot(self) -> dict[str, float]:
        """Numbers for status and state queries."""
        return {"jump": float(self.k), "n_jumps": float(len(self._jumps)), "plan_id": float(self.plan_id),
                "clip_count": float(self.clip_count), "holding": float(bool(self._hold_reason)),
                "stopped": float(self._stopped), "replan_pending": float(self._pending is not None)}

    def step(self, inp: Inputs) -> tuple[Command, list[Event]]:
        """Run one tick: returns the command for this tick and the events it produced."""
        events: list[Event] = []
        self._events = events
        if inp.plan is not None and self.plan_id < 0:  # a fresh core (a restarted controller): join where the foot is
            self._joining = inp.plan
        if self._joining is not None:
            self._join(inp)
        elif inp.plan is not None:
            self._offer_plan(inp.plan, inp.t_s)
        if inp.stop and not self._stopped:
            self._stopped = True
            self._event("stop", HOLD_LABEL)
        if self._pending is not None and inp.t_s > self._pending[2]:
            self._event("replan_timeout", self.state.value, {"request_id": float(self._pending[0])})
            self._pending = None
        reason = self._hold_check(inp)
        if reason:
            return self._hold(reason, inp), events
        if self._hold_reason:
            self._event("resume", self.state.value, from_state=HOLD_LABEL)
            self._hold_reason = ""
            self._hold_q = None
        q1, q2 = inp.hip_pos_rad, inp.knee_pos_rad
        self._last_q = (q1, q2)
        leg = leg_sample(q1, q2, inp.hip_vel_radps, inp.knee_vel_radps, l1=self._l1, l2=self._l2)
        entered = self._transition(inp, leg)
        cmd = self._command(inp, leg)
        if not _finite(cmd.tau_hip_nm, cmd.tau_knee_nm):  # a degenerate pose: never send a non-finite command
            return self._hold("numeric", inp), events
        drift_ask, self._drift_ask = self._drift_ask, False
        if self.robot.control.feedback == "replan" and (entered is State.STAGING or drift_ask):
            ask = self._replan_ask(inp)
            if ask is not None:
                cmd = dataclasses.replace(cmd, replan=ask)
        return cmd, events

    def _event(self, name: str, to_state: str, values: dict[str, float] | None = None,
               from_state: str | None = None) -> None:
        self._events.append(Event(name, from_state or self.state.value, to_state, self.k, values or {}))

    # ------------------------------------------------------------------------------ plans
    def _theta_s_deg(self, k: int) -> float:
        return self._jumps[k].theta_s_deg if k < len(self._jumps) else self._final_theta_s_deg

    def _build_jumps(self, plan: Plan, keep: list[_Jump]) -> list[_Jump]:
        c = self.robot.contact
        theta_f = math.radians(self._flight_theta_deg)
        jumps = keep[: plan.first_jump]
        for pj in plan.jumps:
            dz = pj.z_land_m - pj.z_takeoff_m
            thr = c.climb_threshold_nm if dz > c.climb_height_m else c.threshold_nm
            theta_s = pj.staging_theta_deg
            if self._map is not None:  # stage where the identified launch leaves at the planned angle
                theta_s = 180.0 - self._map.staging_for(pj.v_mps, pj.theta_deg)
            jumps.append(_Jump(pj.v_mps, theta_s, math.radians(theta_s), theta_f, pj.x_land_m, dz, thr,
                               pj.z_land_m, pj.x_takeoff_m, pj.z_takeoff_m))
        self._final_theta_s_deg = self.robot.states.final_staging_theta_deg
        if self.robot.control.backflip:  # the last flight and the final staging turn a full circle
            jumps[-1] = dataclasses.replace(jumps[-1], theta_f_rad=jumps[-1].theta_f_rad - TWO_PI)
            self._final_theta_s_deg -= 360.0
        return jumps

    @staticmethod
    def _plan_usable(plan: Plan) -> bool:
        return plan.first_jump >= 0 and bool(plan.jumps) and all(
            _finite(j.v_mps, j.staging_theta_deg, j.x_land_m, j.z_land_m, j.z_takeoff_m) and j.v_mps > 0.0
            for j in plan.jumps)

    def _offer_plan(self, plan: Plan, t_s: float) -> None:
        values = {"plan_id": float(plan.plan_id), "first_jump": float(plan.first_jump)}
        here = self.state.value
        if not self._plan_usable(plan):
            self._event("plan_rejected", here, values)
            return
        fresh = plan.first_jump == 0 and (  # a replan's answer (or its certified copy) never restarts the course
            self.plan_id < 0 or (plan.request_id < 0 and self.k == 0 and self.state is State.STAGING))
        answers = (self._pending is not None and plan.first_jump == self._pending[1] == self.k
                   and plan.request_id in (-1, self._pending[0]))  # -1: a planner that does not say
        if not (fresh or answers):
            self._event("plan_ignored", here, values)
            return
        self._jumps = self._build_jumps(plan, self._jumps if answers else [])
        self.plan_id = plan.plan_id
        self._pending = None
        if self.state is not State.EXERTION and self.state is not State.FLIGHT:
            self._set_target(self.state)
        self._event("plan_adopted", here, {**values, "n_jumps": float(len(self._jumps)), "t_s": t_s})

    def _join(self, inp: Inputs) -> None:
        """A fresh core's first plan: fly it from the jump the foot stands at, never the course again from jump 0
        (services/controller/resume.py); hold while the foot is at no take-off point of it.  Inputs without a foot
        position (a rig without boom encoders) cannot be judged: there a course plan is flown from its start."""
        plan = self._joining
        assert plan is not None
        if not inp.valid:  # wait for an estimate to judge by
            return
        if not _finite(inp.foot_x_m, inp.foot_z_m):  # an input without the foot (no boom encoders): as before
            self._joining = None
            self._offer_plan(plan, inp.t_s)
            return
        d = resume.decide(plan, inp.foot_x_m, inp.foot_z_m, self.robot.control.resume_tol_m)
        if d.action == "refuse":
            if d.reason != self._join_refused:
                self._join_refused = d.reason
                self._event("resume_refused", HOLD_LABEL, {"plan_id": float(plan.plan_id)})
            return
        self._joining = None
        if d.action == "start" and plan.first_jump == 0:
            self._offer_plan(plan, inp.t_s)
            return
        if not self._plan_usable(plan):
            self._event("plan_rejected", self.state.value, {"plan_id": float(plan.plan_id)})
            return
        built = self._build_jumps(plan, [])
        self._jumps = [built[0]] * plan.first_jump + built  # earlier jumps are flown: never read again
        self.k, self.plan_id = d.next_jump, plan.plan_id
        self._set_target(self.state)
        self._event("plan_adopted", self.state.value, {"plan_id": float(plan.plan_id),
                    "first_jump": float(plan.first_jump), "n_jumps": float(len(self._jumps)), "t_s": inp.t_s,
                    "resumed_at_jump": float(d.next_jump)})

    def _drifted(self, inp: Inputs) -> bool:
        """Ready to launch (called from the STAGING trigger) but the foot is more than
        ``control.replan_drift_m`` from the take-off point of the plan it would launch: replan from here
        (at most ``control.replan_drift_max`` times per jump)."""
        c = self.robot.control
        if c.replan_drift_m <= 0.0 or not 0 < self.k < len(self._jumps) or not _finite(inp.foot_x_m, inp.foot_z_m):
            return False
        j = self._jumps[self.k]
        drift = math.hypot(inp.foot_x_m - j.x_takeoff_m, inp.foot_z_m - j.z_takeoff_m)
        if not drift > c.replan_drift_m or self._drift_asks.get(self.k, 0) >= c.replan_drift_max:
            return False
        self._drift_asks[self.k] = self._drift_asks.get(self.k, 0) + 1
        self._event("takeoff_drift", State.STAGING.value, {"drift_m": drift, "x_m": inp.foot_x_m,
                                                          "x_takeoff_m": j.x_takeoff_m})
        return True

    def _replan_ask(self, inp: Inputs) -> ReplanAsk | None:
        """On entry to STAGING after a landing: ask for the rest of the course from the estimated foot."""
        if not 0 < self.k < len(self._jumps) or not _finite(inp.foot_x_m, inp.foot_z_m):
            return None
        rid = self._next_request
        self._next_request += 1
        self._pending = (rid, self.k, inp.t_s + self.robot.control.replan_timeout_s)
        self._event("replan_request", State.STAGING.value,
                    {"request_id": float(rid), "x_m": inp.foot_x_m, "z_m": inp.foot_z_m})
        return ReplanAsk(rid, inp.foot_x_m, inp.foot_z_m, self.k)

    # ------------------------------------------------------------------------------ safety
    def _hold_check(self, inp: Inputs) -> str:
        if self._stopped:
            return "stop"
        if not inp.valid or not _finite(inp.hip_pos_rad, inp.knee_pos_rad, inp.hip_vel_radps,
                                        inp.knee_vel_radps, inp.hip_tau_nm, inp.knee_tau_nm, inp.yaw_pos_rad):
            return "invalid"
        if not inp.age_s <= self.robot.control.input_staleness_s:  # NaN age counts as stale
            return "stale"
        if self.plan_id < 0:
            return "no_plan"
        return ""

    def _hold(self, reason: str, inp: Inputs) -> Command:
        """Safe posture: REPOSITION gains at the current joint target, else where the leg is (or last was)."""
        if reason != self._hold_reason:
            self._event("hold", HOLD_LABEL, {f"reason_{reason}": 1.0})
            self._hold_reason = reason
        g = self.robot.states.reposition
        target = self._target if self.state is not State.EXERTION else None
        if target is None:
            if self._hold_q is None:
                here = (inp.hip_pos_rad, inp.knee_pos_rad)
                self._hold_q = here if reason != "invalid" and _finite(*here) else self._last_q
            target = self._hold_q
        if target is None:  # nothing known yet: damping only
            return self._finish(HOLD_LABEL, (0.0, 0.0), (0.0, 0.0), inp, kp=(0.0, 0.0), kd=g.kd)
        return self._finish(HOLD_LABEL, target, (0.0, 0.0), inp, kp=g.kp, kd=g.kd)

    # ------------------------------------------------------------------------------ state machine
    def _set_target(self, state: State) -> None:
        """Joint target of ``state`` (not FLIGHT): its radius, at its configured angle or theta_s[k]."""
        theta = self._gains[state].theta_deg
        self._target = leg_ik(self._radius[state], math.radians(self._theta_s_deg(self.k) if theta is None else theta),
                              self._leg)

    def _go(self, to: State, leg: LegSample, inp: Inputs, **extra: float) -> State:
        self._event("transition", to.value, {"r_m": leg.r_m, "theta_deg": math.degrees(leg.theta_rad),
                                             "speed_mps": leg.speed_mps, "hip_tau_nm": inp.hip_tau_nm,
                                             "knee_tau_nm": inp.knee_tau_nm, **extra})
        self.state = to
        self._settled_since = None
        self._fell = False  # FLIGHT: the foot has fallen faster than triggers.touchdown_descent_mps
        self._ramp = None  # a PD state's target ramps from where the leg is at its entry
        return to

    def _transition(self, inp: Inputs, leg: LegSample) -> State | None:
        """Evaluate the current state's trigger on this sample; on a hit, enter the next state (returned)."""
        tr = self._tr
        st = self.state
        r = leg.r_m
        if st is State.STAGING:
            if (leg.speed_mps < tr.launch_speed_max_mps and tr.launch_r_min_m <= r <= tr.launch_r_max_m
                    and abs(math.degrees(leg.theta_rad) - self._theta_s_deg(self.k)) <= tr.launch_theta_tol_deg
                    and self.k < len(self._jumps) and self._pending is None and self._standing(inp)):
                if self.robot.control.feedback == "replan" and self._drifted(inp):
                    self._drift_ask = True  # step() sends the request; the launch waits for its answer
                    return None
                return self._enter_exertion(leg, inp)
        elif st is State.EXERTION:
            if r >= tr.takeoff_r_m:
                j = self._jumps[self.k]
                self._target = leg_ik(self._radius[State.FLIGHT], j.theta_f_rad, self._leg)
                if self.robot.control.flight_placement:
                    self._placement = FootPlacement(self.robot, inp.t_s, j.theta_f_rad, (j.x_land_m, j.z_land_m))
                self.k += 1
                return self._go(State.FLIGHT, leg, inp)
        elif st is State.FLIGHT:
            thr = self._jumps[self.k - 1].contact_threshold_nm
            torque = (abs(inp.hip_tau_nm) > thr or abs(inp.knee_tau_nm) > thr) and r <= tr.touchdown_r_max_m
            settled = r <= tr.settled_touchdown_r_m and leg.speed_mps < tr.landed_speed_max_mps
            arrested = self._descent_arrested(inp)
            if torque or settled or arrested:
                self._set_target(State.TOUCHDOWN)
                place, self._placement = self._placement, None
                extra = {} if place is None else {"placement_deg": place.offset_deg}
                return self._go(State.TOUCHDOWN, leg, inp, threshold_nm=thr, settled=float(settled and not torque),
                                arrested=float(arrested and not torque), **extra)
        elif st is State.TOUCHDOWN:
            if r <= tr.landed_r_max_m and leg.speed_mps < tr.landed_speed_max_mps:
                self._set_target(State.REPOSITION)
                return self._go(State.REPOSITION, leg, inp)
        elif leg.speed_mps >= tr.align_speed_max_mps:  # REPOSITION, still moving
            self._settled_since = None
        elif (abs(math.degrees(leg.theta_rad) - self._theta_s_deg(self.k)) <= tr.align_theta_tol_deg
              or self._settled_too_long(inp.t_s)):
            self._set_target(State.STAGING)
            self._thesis_feedback(leg, inp)
            return self._go(State.STAGING, leg, inp)
        return None

    def _descent_arrested(self, inp: Inputs) -> bool:
        """FLIGHT: the foot fell faster than ``triggers.touchdown_descent_mps`` and has stopped falling."""
        limit = self._tr.touchdown_descent_mps
        if limit <= 0.0 or not math.isfinite(inp.foot_vz_mps):
            return False
        if inp.foot_vz_mps < -limit:
            self._fell = True
        return self._fell and inp.foot_vz_mps >= 0.0

    def _standing(self, inp: Inputs) -> bool:
        """The foot is still in the parkour frame (``triggers.launch_foot_speed_max_mps``; True when off or unknown)."""
        limit = self._tr.launch_foot_speed_max_mps
        if limit <= 0.0 or not _finite(inp.foot_vx_mps, inp.foot_vz_mps):
            return True
        return math.hypot(inp.foot_vx_mps, inp.foot_vz_mps) < limit

    def _settled_too_long(self, t_s: float) -> bool:
        """REPOSITION has had a settled leg for ``triggers.align_timeout_s`` (call only while it is settled)."""
        timeout = self._tr.align_timeout_s
        if timeout <= 0.0:
            return False
        if self._settled_since is None:
            self._settled_since = t_s
        return t_s - self._settled_since >= timeout

    def _thesis_feedback(self, leg: LegSample, inp: Inputs) -> None:
        """On entry to STAGING (ROBOT_FACTS §9): the remaining step from x_now = yaw arc - r cos(theta)."""
        k = self.k
        self._feedback = None
        if self.robot.control.feedback != "thesis" or not 0 < k < len(self._jumps):
            return
        j = self._jumps[k]
        r = leg.r_m
        x_now = self.robot.geometry.parkour_length_per_turn_m * inp.yaw_pos_rad / TWO_PI - r * math.cos(leg.theta_rad)
        rf = self._radius[State.FLIGHT]
        dx = abs((j.x_land_m - x_now) - (-r * math.cos(j.theta_s_rad) + rf * math.cos(j.theta_f_rad)))
        dz = j.dz_m - (-r * math.sin(j.theta_s_rad) + rf * math.sin(j.theta_f_rad))
        self._feedback = (k, dx, dz)

    def _launch_speed(self) -> tuple[float, float]:
        """(desired launch speed in m/s, 1.0 if it came from the thesis feedback else 0.0)."""
        j = self._jumps[self.k]
        fb = self._feedback
        if fb is None or fb[0] != self.k:
            return j.v_mps, 0.0
        _, dx, dz = fb
        alpha = math.pi - j.theta_s_rad
        arg = (dx * math.tan(alpha) - dz) / (self.robot.control.g_feedback_mps2 / 2.0)
        if not arg > 0.0:  # no ballistic solution for this step: keep the plan's speed
            return j.v_mps, 0.0
        return max(self.robot.planner.v_min_mps, dx / (math.sqrt(arg) * math.cos(alpha))), 1.0

    def _enter_exertion(self, leg: LegSample, inp: Inputs) -> State:
        """Freeze the launch force: d = r_takeoff - r, v with the angle correction, F = m v^2 / (2 d)."""
        j = self._jumps[self.k]
        v_des, from_feedback = self._launch_speed()
        ratio = math.sin(2.0 * j.theta_s_rad) / math.sin(2.0 * leg.theta_rad)
        v_real = v_des * math.sqrt(ratio) if ratio > 0.0 else v_des
        stroke = self._tr.takeoff_r_m - leg.r_m
        if self._map is not None and _finite(inp.foot_x_m, inp.foot_z_m):
            # land the identified arc from the measured contact on the planned landing, at the angle staged
            force = self._map.force_for_landing(180.0 - math.degrees(leg.theta_rad), (inp.foot_x_m, inp.foot_z_m),
                                                (j.x_land_m, j.z_land_m))
            ref = self.robot.control.launch_map_stroke_m
            if ref > 0.0 and stroke > 0.0:  # same work as at the identified stroke
                force *= ref / stroke
        elif self._table is not None:
            force = self._table.force_for(v_real, 180.0 - j.theta_s_deg, j.dz_m)
        else:
            force = self.robot.masses.exertion_mass_kg * v_real * v_real / (2.0 * stroke)
        self._force = (force * math.sin(leg.theta_rad), -force * math.cos(leg.theta_rad))
        return self._go(State.EXERTION, leg, inp, v_des_mps=v_des, v_real_mps=v_real, force_n=force,
                        stroke_m=stroke, from_feedback=from_feedback)

    # ------------------------------------------------------------------------------ output
    def _command(self, inp: Inputs, leg: LegSample) -> Command:
        st = self.state
        g = self._gains[st]
        if st is State.EXERTION:  # tau = J(q)^T F with J of this tick's measured angles
            fa, fb = self._force
            tau_ff = (leg.j00 * fa + leg.j10 * fb, leg.j01 * fa + leg.j11 * fb)
            return self._finish(st.value, (inp.hip_pos_rad, inp.knee_pos_rad), tau_ff, inp, kp=g.kp, kd=g.kd)
        if st is State.FLIGHT and self._placement is not None:
            theta = self._placement.step(inp.t_s, (inp.hip_x_m, inp.hip_z_m), (inp.foot_x_m, inp.foot_z_m),
                                         (leg.r_m, leg.theta_rad))
            self._target = leg_ik(self._radius[State.FLIGHT], theta, self._leg)
        assert self._target is not None  # set when the plan is adopted and on every state entry
        target = self._target if st is State.FLIGHT else self._slewed(inp)
        return self._finish(st.value, target, (0.0, 0.0), inp, kp=g.kp, kd=g.kd)

    def _slewed(self, inp: Inputs) -> tuple[float, float]:
        """The PD target on its way to ``_target`` at <= ``control.target_slew_radps`` per joint, from the joint
        angles at the state's entry (the target itself when the slew is off or the angles are unusable)."""
        assert self._target is not None
        rate = self.robot.control.target_slew_radps
        if rate <= 0.0 or not _finite(inp.hip_pos_rad, inp.knee_pos_rad):
            return self._target
        if self._ramp is None:
            self._ramp = (inp.hip_pos_rad, inp.knee_pos_rad)
            self._ramp_t = inp.t_s
        step = rate * max(0.0, inp.t_s - self._ramp_t)
        self._ramp_t = inp.t_s
        self._ramp = (_toward(self._ramp[0], self._target[0], step), _toward(self._ramp[1], self._target[1], step))
        return self._ramp

    def _finish(self, label: str, q_des: tuple[float, float], tau_ff: tuple[float, float], inp: Inputs, *,
                kp: tuple[float, float], kd: tuple[float, float]) -> Command:
        """Build the command; limit the torque it gives at the measured state to ``servos.torque_limit_nm``.

        Limiting moves the feedforward so that PD + feedforward equals the limit at this sample -- when the PD is
        evaluated at this sample (``servos.pd_in = "bridge"``).  A PD running in the servo (``"servo"``) moves on
        from this sample, so a moved feedforward would stay on as a bias: there the servo's own torque limit
        (``maximum_torque``) limits, and the clip is only counted.
        """
        th = kp[0] * (q_des[0] - inp.hip_pos_rad) + kd[0] * (0.0 - inp.hip_vel_radps) + tau_ff[0]
        tk = kp[1] * (q_des[1] - inp.knee_pos_rad) + kd[1] * (0.0 - inp.knee_vel_radps) + tau_ff[1]
        ff_h, ff_k = tau_ff
        lim = self._limit
        fold = self.robot.servos.pd_in == "bridge"
        clipped = False
        if abs(th) > lim:  # False for NaN: an unusable measurement has nothing to limit against
            ff_h += (math.copysign(lim, th) - th) if fold else 0.0
            clipped = True
        if abs(tk) > lim:
            ff_k += (math.copysign(lim, tk) - tk) if fold else 0.0
            clipped = True
        if clipped:
            self.clip_count += 1
            if not self._clipping:
                self._event("torque_clip", label, {"hip_tau_nm": th, "knee_tau_nm": tk, "limit_nm": lim,
                                                   "count": float(self.clip_count)}, from_state=label)
        self._clipping = clipped
        return Command(JointTarget(q_des[0], 0.0, kp[0], kd[0], ff_h), JointTarget(q_des[1], 0.0, kp[1], kd[1], ff_k),
                       label, self.k, th, tk, clipped)
