"""The estimator's pure core: one :class:`~shared.messages.JointState` in, one :class:`~shared.messages.FootState` out.

No clock, no network: time is the input's ``stamp_ns``.  Per sample (plain floats, no numpy):

- **Position**: hip, knee and foot in cylinder coordinates by the exact boom chain
  (:class:`shared.kinematics.RigKinematics`); the polar leg state ``(r, theta)``.
- **Velocity**: the boom encoders report no velocity, so their angles are differentiated by a causal
  Savitzky–Golay filter (:class:`BoomRateFilter`): a least-squares polynomial of degree
  ``estimator.velocity_polyorder`` over the last ``estimator.velocity_window`` accepted samples, fitted
  against the real sample times (missing samples and jitter are handled) and differentiated at the
  **newest** sample.  *Delay: zero at low frequency* — the estimate is exact for any signal that is a
  polynomial of degree <= polyorder over the window; the price is noise (window 5, order 2 at 130 Hz:
  noise gain 1.11/dt against 0.32/dt for the centred filter, which lags 2 samples = 15 ms) and a gain
  error that grows with frequency (+8 %, 0.9 ms lead at 5 Hz).  The leg joints use the servo-reported
  velocities.  The foot velocity ``(vx, vz)`` in cylinder coordinates follows by the chain rule; the foot
  speed ``|J q_dot|`` (what the state machine triggers on) uses the servo velocities only.
- **Contact** (ROBOT_FACTS §7): any ``abs(measured joint torque) > threshold``.  The threshold belongs to
  the jump in flight (or the next one on the ground): ``contact.climb_threshold_nm`` when the plan's
  jump climbs more than ``contact.climb_height_m`` (strictly, as the recorded phases confirm for the
  thesis' exact 0.2 m climb), else ``contact.threshold_nm``; without a plan always the latter.  A small
  tracker counts jumps: take-off when ``r >= triggers.takeoff_r_m`` on the ground, touchdown when in the
  air ``contact and r <= triggers.touchdown_r_max_m`` (the thesis' FLIGHT -> TOUCHDOWN rule).
- **Validity**: an estimate is invalid (``valid=False``) when its sample is a duplicate or arrives out of
  order (by ``seq``), carries a non-finite reading (or one so absurd that a result overflows), or ends a
  gap longer than ``estimator.input_staleness_s`` (stale input: the velocity filter restarts).  Out-of-order
  and duplicate samples touch neither the filter nor the tracker, non-finite ones not the tracker;
  non-finite outputs of an invalid estimate repeat the last valid values (the wire format forbids NaN).
  A lower ``seq`` with a newer stamp is a publisher restart; more than ``velocity_window`` newer-seq
  samples in a row without a newer stamp mean the publisher's clock jumped back: both restart the
  filter and are accepted.  Every case is counted (:attr:`EstimatorCore.counts`).

Units: m, m/s, rad, rad/s, Nm, ns for stamps.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, get_type_hints

from shared.config import RobotConfig
from shared.kinematics import RigKinematics
from shared.messages import FootState, JointState, Plan

SOURCE_TORQUE = "torque"
SOURCE_INVALID = "invalid"
_FLOAT_FIELDS = tuple(name for name, tp in get_type_hints(FootState).items() if tp is float)
_JS_FLOATS = tuple(name for name, tp in get_type_hints(JointState).items() if tp is float)


def _finite(*values: float) -> bool:
    total = sum(values)
    return total - total == 0.0  # False if any value is NaN or +-inf


def _nan_for_inf(js: JointState) -> JointState:
    """The sample with every infinite reading replaced by NaN (math.sin(inf) raises, NaN propagates)."""
    values: dict[str, Any] = {n: math.nan for n in _JS_FLOATS if math.isinf(getattr(js, n))}
    return replace(js, **values) if values else js


def _solve(a: list[list[float]], rhs: list[list[float]]) -> list[list[float]]:
    """Solve ``a x = rhs`` (small, symmetric positive definite) for several right-hand sides in place."""
    n = len(a)
    for i in range(n):
        piv = a[i][i]
        for j in range(i + 1, n):
            f = a[j][i] / piv
            if f:
                row_i, row_j = a[i], a[j]
                for k in range(i, n):
                    row_j[k] -= f * row_i[k]
                for r in rhs:
                    r[j] -= f * r[i]
    for r in rhs:
        for i in range(n - 1, -1, -1):
            s = r[i] - sum(a[i][k] * r[k] for k in range(i + 1, n))
            r[i] = s / a[i][i]
    return rhs


class BoomRateFilter:
    """Causal Savitzky–Golay derivative of (pitch, yaw), evaluated at the newest sample (see module doc).

    :param window: number of samples in the fit (odd, >= 3).
    :param order: polynomial degree; fewer samples (start, after a reset) use degree ``len - 1``.
    """

    def __init__(self, window: int, order: int) -> None:
        self.order = order
        self._buf: deque[tuple[float, float, float]] = deque(maxlen=window)

    def reset(self) -> None:
        self._buf.clear()

    def update(self, t_s: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float]:
        """Add one sample; return ``(d pitch/dt, d yaw/dt)`` in rad/s at ``t_s``."""
        buf = self._buf
        buf.append((t_s, pitch_rad, yaw_rad))
        deg = min(self.order, len(buf) - 1)
        if deg == 0:
            return 0.0, 0.0
        span = t_s - buf[0][0]
        if deg <= 2:
            return self._low_degree(deg == 2, t_s, pitch_rad, yaw_rad, span)
        return self._general(deg, t_s, pitch_rad, yaw_rad, span)

    def _low_degree(self, quadratic: bool, t_s: float, p0: float, y0: float, span: float) -> tuple[float, float]:
        """Degree 1 or 2 in closed form (the hot path): power sums, then Cramer's rule for the slope."""
        s0 = float(len(self._buf))
        s1 = s2 = s3 = s4 = 0.0
        p1 = p2 = y1 = y2 = pr = yr = 0.0
        inv = 1.0 / span
        for t, p, y in self._buf:
            tau = (t - t_s) * inv  # in [-1, 0]; the newest sample adds only to s0
            tau2 = tau * tau
            dp, dy = p - p0, y - y0
            s1 += tau
            s2 += tau2
            pr += dp
            yr += dy
            p1 += tau * dp
            y1 += tau * dy
            if quadratic:
                s3 += tau2 * tau
                s4 += tau2 * tau2
                p2 += tau2 * dp
                y2 += tau2 * dy
        if not quadratic:
            det = s0 * s2 - s1 * s1
            if det == 0.0:
                return 0.0, 0.0
            return (s0 * p1 - s1 * pr) / det * inv, (s0 * y1 - s1 * yr) / det * inv
        c0 = s2 * s3 - s1 * s4  # cofactors of the slope row of the 3x3 normal matrix
        c1 = s0 * s4 - s2 * s2
        c2 = s1 * s2 - s0 * s3
        det = s0 * (s2 * s4 - s3 * s3) + s1 * c0 + s2 * (s1 * s3 - s2 * s2)
        if det == 0.0:  # only for (near-)coincident sample times
            return 0.0, 0.0
        return (c0 * pr + c1 * p1 + c2 * p2) / det * inv, (c0 * yr + c1 * y1 + c2 * y2) / det * inv

    def _general(self, deg: int, t_s: float, p0: float, y0: float, span: float) -> tuple[float, float]:
        """Any degree: normal equations solved by elimination."""
        m = 2 * deg + 1
        sums = [0.0] * m
        rp = [0.0] * (deg + 1)
        ry = [0.0] * (deg + 1)
        for t, p, y in self._buf:
            tau = (t - t_s) / span
            dp, dy = p - p0, y - y0
            pw = 1.0
            for k in range(m):
                sums[k] += pw
                if k <= deg:
                    rp[k] += pw * dp
                    ry[k] += pw * dy
                pw *= tau
        a = [[sums[i + j] for j in range(deg + 1)] for i in range(deg + 1)]
        try:
            cp, cy = _solve(a, [rp, ry])
        except ZeroDivisionError:  # only for (near-)coincident sample times
            return 0.0, 0.0
        return cp[1] / span, cy[1] / span


@dataclass
class StepInfo:
    """What the tracker saw on the last accepted sample (for replay and tests)."""

    takeoff: bool = False
    touchdown: bool = False
    airborne: bool = False
    jump: int = 0
    threshold_nm: float = 0.0


COUNT_NAMES = ("samples", "valid", "invalid", "duplicate", "out_of_order", "missing", "non_finite", "stale",
               "restarts", "takeoffs", "touchdowns")


class EstimatorCore:
    """Joint/encoder samples -> foot state.  Construct with the robot config; call :meth:`step` per sample.

    :param plan: initial plan for the per-jump contact thresholds (also later via :meth:`set_plan`).
    """

    def __init__(self, robot: RobotConfig, plan: Plan | None = None) -> None:
        self.kin = RigKinematics.from_config(robot.geometry)
        est = robot.estimator
        self._filter = BoomRateFilter(est.velocity_window, est.velocity_polyorder)
        self._stale_ns = round(est.input_staleness_s * 1e9)
        self._contact = robot.contact
        self._takeoff_r = robot.triggers.takeoff_r_m
        self._touchdown_r = robot.triggers.touchdown_r_max_m
        self._thresholds: list[float] = []
        self._last_seq: int | None = None
        self._last_stamp = 0
        self._time_known = False
        self._stuck = 0  # consecutive samples with a newer seq but no newer stamp
        self._resync_after = est.velocity_window
        self._last_good: FootState | None = None
        self.info = StepInfo(threshold_nm=robot.contact.threshold_nm)
        self.counts: dict[str, int] = dict.fromkeys(COUNT_NAMES, 0)
        if plan is not None:
            self.set_plan(plan)

    # ------------------------------------------------------------------------------ plan
    def set_plan(self, plan: Plan) -> None:
        """Adopt a plan's contact thresholds from ``plan.first_jump`` on (earlier jumps keep theirs)."""
        c = self._contact
        keep = self._thresholds[: max(0, plan.first_jump)]
        keep += [c.threshold_nm] * (max(0, plan.first_jump) - len(keep))
        self._thresholds = keep + [
            c.climb_threshold_nm if j.z_land_m - j.z_takeoff_m > c.climb_height_m else c.threshold_nm
            for j in plan.jumps]

    @property
    def thresholds(self) -> Sequence[float]:
        """Contact threshold per global jump index (Nm); jumps beyond use ``contact.threshold_nm``."""
        return tuple(self._thresholds)

    def _threshold(self, jump: int) -> float:
        return self._thresholds[jump] if 0 <= jump < len(self._thresholds) else self._contact.threshold_nm

    # ------------------------------------------------------------------------------ per sample
    def _order(self, js: JointState) -> bool:
        """Sequence bookkeeping; True if the sample is new and in order."""
        c = self.counts
        last = self._last_seq
        if last is not None:
            if js.seq == last:
                c["duplicate"] += 1
                return False
            newer_time = js.stamp_ns > self._last_stamp
            if js.seq < last:
                if not newer_time:
                    c["out_of_order"] += 1  # a late (reordered) sample
                    return False
                self._restart()  # the publisher restarted: seq from scratch, time moves on
            elif not newer_time:
                self._stuck += 1
                if self._stuck <= self._resync_after:
                    c["out_of_order"] += 1  # newer seq but not newer time: cannot be differentiated
                    return False
                self._restart()  # that many in a row: the publisher's clock jumped back
            elif js.seq > last + 1:
                c["missing"] += js.seq - last - 1
        self._last_seq = js.seq
        self._stuck = 0
        return True

    def _restart(self) -> None:
        self.counts["restarts"] += 1
        self._filter.reset()
        self._time_known = False

    def _boom_rates(self, js: JointState) -> tuple[float, float, bool]:
        """Feed an in-order sample's boom angles to the filter: ``(pitch rate, yaw rate, ended a stale gap)``."""
        if not _finite(js.pitch_pos_rad, js.yaw_pos_rad):
            return 0.0, 0.0, False
        gap = self._time_known and js.stamp_ns - self._last_stamp > self._stale_ns
        if gap:
            self.counts["stale"] += 1
            self._filter.reset()
        self._time_known = True
        self._last_stamp = js.stamp_ns
        rp, ry = self._filter.update(js.stamp_ns * 1e-9, js.pitch_pos_rad, js.yaw_pos_rad)
        return rp, ry, gap

    def step(self, js: JointState) -> FootState:
        """Estimate the foot state for one sample (same ``stamp_ns`` and ``seq`` as the input)."""
        c = self.counts
        c["samples"] += 1
        self.info.takeoff = self.info.touchdown = False
        in_order = self._order(js)
        finite = _finite(js.hip_pos_rad, js.knee_pos_rad, js.hip_vel_radps, js.knee_vel_radps,
                         js.hip_tau_nm, js.knee_tau_nm, js.pitch_pos_rad, js.yaw_pos_rad)
        if not finite:
            c["non_finite"] += 1
            js = _nan_for_inf(js)
        rp, ry, gap = self._boom_rates(js) if in_order else (0.0, 0.0, False)
        valid = in_order and finite and not gap
        est = self._estimate(js, (rp, ry), valid, track=in_order and finite)
        if valid and not _finite(est.foot_x_m, est.foot_z_m, est.hip_x_m, est.hip_z_m, est.knee_x_m, est.knee_z_m,
                                 est.vx_mps, est.vz_mps, est.foot_speed_mps, est.r_m, est.theta_rad):
            c["non_finite"] += 1  # finite but absurd readings overflowed
            est = replace(est, valid=False)
            valid = False
        if valid:
            c["valid"] += 1
            self._last_good = est
        else:
            c["invalid"] += 1
            est = self._patch(est)
        return est

    def _estimate(self, js: JointState, rates: tuple[float, float], valid: bool, track: bool) -> FootState:
        kin = self.kin
        q1, q2, qd1, qd2 = js.hip_pos_rad, js.knee_pos_rad, js.hip_vel_radps, js.knee_vel_radps
        pose = kin.cylinder_pose(js.pitch_pos_rad, js.yaw_pos_rad, q1, q2)
        vx, vz = kin.foot_velocity(js.pitch_pos_rad, js.yaw_pos_rad, q1, q2, pitch_rate_radps=rates[0],
                                   yaw_rate_radps=rates[1], q1_rate_radps=qd1, q2_rate_radps=qd2)
        l1, l2 = kin.leg.l1_m, kin.leg.l2_m
        s1, c1 = math.sin(q1), math.cos(q1)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        a_dot = -l1 * s1 * qd1 - l2 * s12 * (qd1 + qd2)
        b_dot = l1 * c1 * qd1 + l2 * c12 * (qd1 + qd2)
        r = math.hypot(pose.a_m, pose.b_m)
        theta = math.acos(max(-1.0, min(1.0, -pose.b_m / r))) if r > 0.0 else math.pi / 2.0
        info = self.info
        thr = self._threshold(info.jump if info.airborne else self.counts["takeoffs"])
        torque_ok = _finite(js.hip_tau_nm, js.knee_tau_nm)
        contact = torque_ok and (abs(js.hip_tau_nm) > thr or abs(js.knee_tau_nm) > thr)
        if track:
            self._track(r, contact, thr)
        return FootState(
            stamp_ns=js.stamp_ns, seq=js.seq, valid=valid,
            foot_x_m=pose.foot_x_m, foot_z_m=pose.foot_z_m, hip_x_m=pose.hip_x_m, hip_z_m=pose.hip_z_m,
            knee_x_m=pose.knee_x_m, knee_z_m=pose.knee_z_m, vx_mps=vx, vz_mps=vz,
            foot_speed_mps=math.hypot(a_dot, b_dot), r_m=r, theta_rad=theta, contact=contact,
            contact_source=SOURCE_TORQUE if torque_ok else SOURCE_INVALID,
            hip_pos_rad=q1, knee_pos_rad=q2, hip_vel_radps=qd1, knee_vel_radps=qd2,
            hip_tau_nm=js.hip_tau_nm, knee_tau_nm=js.knee_tau_nm, yaw_pos_rad=js.yaw_pos_rad)

    def _track(self, r: float, contact: bool, thr: float) -> None:
        info, c = self.info, self.counts
        info.threshold_nm = thr
        if not info.airborne and r >= self._takeoff_r:
            info.airborne = info.takeoff = True
            info.jump = c["takeoffs"]
            c["takeoffs"] += 1
        elif info.airborne and contact and r <= self._touchdown_r:
            info.airborne = False
            info.touchdown = True
            c["touchdowns"] += 1

    def _patch(self, est: FootState) -> FootState:
        """An invalid estimate with every non-finite float replaced by the last valid value (or 0)."""
        bad = [n for n in _FLOAT_FIELDS if not _finite(getattr(est, n))]
        if not bad:
            return est
        good = self._last_good
        values: dict[str, Any] = {n: getattr(good, n) if good is not None else 0.0 for n in bad}
        return replace(est, **values)
