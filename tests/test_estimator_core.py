"""The estimator's pure core: velocity filter, contact rule and thresholds, jump tracking, bad-input handling."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.estimator.core import BoomRateFilter, EstimatorCore
from shared.config import load_robot
from shared.kinematics import LegGeometry, leg_ik
from shared.messages import FootState, JointState, Plan, PlanJump, decode, encode

ROBOT = load_robot()
NAN = float("nan")
DT_NS = 7_692_308  # 130 Hz
LEG = LegGeometry.from_config(ROBOT.geometry)
Q_STAGE = leg_ik(0.14, math.radians(115.0), LEG)
Q_LIFT = leg_ik(0.205, math.radians(115.0), LEG)  # beyond the take-off radius
Q_LAND = leg_ik(0.16, math.radians(95.0), LEG)  # compressed below the touchdown radius


def js(seq: int, stamp_ns: int | None = None, q: tuple[float, float] = Q_STAGE, tau: tuple[float, float] = (0.0, 0.0),
       **kw: float) -> JointState:
    fields = {"hip_pos_rad": q[0], "hip_vel_radps": 0.0, "hip_tau_nm": tau[0], "knee_pos_rad": q[1],
              "knee_vel_radps": 0.0, "knee_tau_nm": tau[1], "pitch_pos_rad": 0.0, "yaw_pos_rad": 0.0,
              "pitch_vel_radps": 0.0, "yaw_vel_radps": 0.0}
    fields.update(kw)
    return JointState(stamp_ns=seq * DT_NS if stamp_ns is None else stamp_ns, seq=seq, hip_mode=10, knee_mode=10,
                      hip_fault=0, knee_fault=0, **fields)


def plan(dz: list[float], first_jump: int = 0) -> Plan:
    jumps = tuple(PlanJump(t_s=0.4, v_mps=2.5, theta_deg=65.0, x_takeoff_m=float(i), z_takeoff_m=0.0,
                           x_land_m=float(i + 1), z_land_m=d, surface=-1, surface_height_m=d,
                           staging_theta_deg=115.0) for i, d in enumerate(dz))
    return Plan(stamp_ns=0, seq=0, plan_id=1, course_name="t", status="ok", objective_s=1.0, bound_s=1.0, gap=0.0,
                solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0, first_jump=first_jump, jumps=jumps, message="")


# ------------------------------------------------------------------------------------ velocity filter
@pytest.mark.parametrize(("window", "order"), [(5, 2), (7, 3), (3, 1)])
def test_rate_filter_is_exact_for_polynomials_at_the_newest_sample(window: int, order: int) -> None:
    f = BoomRateFilter(window, order)
    coeffs = (0.3, -1.2, 4.0, 2.5)[: order + 1]

    def y(t: float) -> float:
        return sum(c * t**k for k, c in enumerate(coeffs))

    def dy(t: float) -> float:
        return sum(k * c * t ** (k - 1) for k, c in enumerate(coeffs) if k)

    times = [0.0, 0.0071, 0.0155, 0.0229, 0.0391, 0.0460, 0.0533, 0.0612, 0.0700]  # jitter and a missing sample
    for i, t in enumerate(times):
        rp, ry = f.update(t, y(t), -2.0 * y(t))
        if i >= order:  # enough samples for the full degree
            assert rp == pytest.approx(dy(t), rel=1e-7, abs=1e-7)
            assert ry == pytest.approx(-2.0 * dy(t), rel=1e-7, abs=1e-7)


def test_rate_filter_warm_up_and_reset() -> None:
    f = BoomRateFilter(5, 2)
    assert f.update(1.0, 0.5, 0.1) == (0.0, 0.0)  # one sample: no derivative yet
    assert f.update(1.01, 0.52, 0.1) == pytest.approx((2.0, 0.0))  # two samples: the slope
    f.reset()
    assert f.update(2.0, 9.0, 9.0) == (0.0, 0.0)


# ------------------------------------------------------------------------------------ estimates
def test_estimate_keeps_stamp_seq_and_raw_values() -> None:
    core = EstimatorCore(ROBOT)
    est = core.step(js(7, stamp_ns=123_456, hip_vel_radps=1.0))
    assert (est.stamp_ns, est.seq, est.valid) == (123_456, 7, True)
    assert (est.hip_pos_rad, est.knee_pos_rad, est.hip_vel_radps) == (Q_STAGE[0], Q_STAGE[1], 1.0)
    assert est.r_m == pytest.approx(0.14)
    assert est.theta_rad == pytest.approx(math.radians(115.0))
    assert est.foot_z_m == pytest.approx(0.0, abs=0.02)  # start pose: the foot on the floor


def test_foot_speed_is_norm_of_j_qdot() -> None:
    core = EstimatorCore(ROBOT)
    est = core.step(js(0, hip_vel_radps=2.0, knee_vel_radps=-1.0))
    q1, q2 = Q_STAGE
    l1, l2 = ROBOT.geometry.thigh_length_m, ROBOT.geometry.shank_length_m
    ad = -l1 * math.sin(q1) * 2.0 - l2 * math.sin(q1 + q2) * 1.0
    bd = l1 * math.cos(q1) * 2.0 + l2 * math.cos(q1 + q2) * 1.0
    assert est.foot_speed_mps == pytest.approx(math.hypot(ad, bd))


def test_boom_motion_gives_foot_velocity_along_the_circle() -> None:
    core = EstimatorCore(ROBOT)
    rate = 0.5  # rad/s of yaw
    for i in range(10):
        est = core.step(js(i, yaw_pos_rad=rate * i * DT_NS * 1e-9))
    radius = ROBOT.geometry.parkour_length_per_turn_m / (2 * math.pi)
    assert est.vx_mps == pytest.approx(rate * radius, rel=1e-6)
    assert est.vz_mps == pytest.approx(0.0, abs=1e-9)


# ------------------------------------------------------------------------------------ contact
def test_contact_rule_and_plan_thresholds() -> None:
    core = EstimatorCore(ROBOT)
    assert not core.step(js(0, tau=(0.9, -0.9))).contact
    assert core.step(js(1, tau=(0.0, -1.1))).contact
    assert core.step(js(2, tau=(1.01, 0.0))).contact_source == "torque"
    core.set_plan(plan([0.0, 0.35, 0.2, 0.1999]))
    c = ROBOT.contact
    assert core.thresholds == (c.threshold_nm, c.climb_threshold_nm, c.threshold_nm, c.threshold_nm)
    core.set_plan(plan([0.35], first_jump=3))  # a replan from jump 3 keeps the earlier jumps
    assert core.thresholds == (c.threshold_nm, c.climb_threshold_nm, c.threshold_nm, c.climb_threshold_nm)


def test_tracker_counts_jumps_and_uses_the_jump_threshold() -> None:
    core = EstimatorCore(ROBOT, plan([0.35, 0.0]))  # jump 0 climbs: 0.5 Nm
    seq = iter(range(100))
    core.step(js(next(seq), q=Q_STAGE, tau=(3.0, 3.0)))
    assert not core.info.airborne
    core.step(js(next(seq), q=Q_LIFT, tau=(0.0, 8.0)))
    assert core.info.takeoff and core.info.airborne and core.info.jump == 0
    assert not core.step(js(next(seq), q=Q_LIFT, tau=(0.4, 0.0))).contact
    est = core.step(js(next(seq), q=Q_LIFT, tau=(0.6, 0.0)))  # torque over 0.5 Nm but r > 0.17: no touchdown
    assert est.contact and not core.info.touchdown
    core.step(js(next(seq), q=Q_LAND, tau=(0.6, 0.0)))
    assert core.info.touchdown and not core.info.airborne
    core.step(js(next(seq), q=Q_LIFT))
    assert core.info.jump == 1 and core.info.threshold_nm == ROBOT.contact.threshold_nm
    core.step(js(next(seq), q=Q_LAND, tau=(0.6, 0.0)))  # below 1.0 Nm: still in the air
    assert core.info.airborne
    assert core.counts["takeoffs"] == 2 and core.counts["touchdowns"] == 1


# ------------------------------------------------------------------------------------ bad input
def test_duplicates_reordering_and_gaps_are_counted_and_flagged() -> None:
    core = EstimatorCore(ROBOT)
    out = [core.step(js(s)) for s in (0, 1, 2, 2, 1, 5, 6)]
    assert [e.seq for e in out] == [0, 1, 2, 2, 1, 5, 6]
    assert [e.valid for e in out] == [True, True, True, False, False, True, True]
    c = core.counts
    assert (c["duplicate"], c["out_of_order"], c["missing"], c["invalid"], c["samples"]) == (1, 1, 2, 2, 7)


def test_non_finite_readings_give_invalid_but_wire_valid_estimates() -> None:
    core = EstimatorCore(ROBOT)
    good = core.step(js(0, yaw_pos_rad=0.01, tau=(2.0, 0.0)))
    bad_inputs = ({"pitch_pos_rad": NAN}, {"knee_tau_nm": math.inf}, {"hip_pos_rad": NAN},
                  {"hip_vel_radps": -math.inf})
    out = [core.step(js(i, yaw_pos_rad=0.01, **bad)) for i, bad in enumerate(bad_inputs, start=1)]
    for i, est in enumerate(out, start=1):
        assert not est.valid and est.seq == i
        assert decode(encode(est), FootState) == est  # no NaN on the wire
    no_pitch, no_torque, no_hip, no_speed = out
    assert (no_pitch.foot_x_m, no_pitch.foot_z_m) == (good.foot_x_m, good.foot_z_m)  # held from the last valid
    assert no_torque.contact_source == "invalid" and not no_torque.contact
    assert no_hip.r_m == good.r_m
    assert no_speed.foot_speed_mps == good.foot_speed_mps and no_speed.foot_x_m == pytest.approx(good.foot_x_m)
    assert core.counts["non_finite"] == 4 and core.counts["invalid"] == 4
    after = core.step(js(9, yaw_pos_rad=0.01))
    assert after.valid and core.counts["missing"] == 4


def test_stale_gap_flags_invalid_and_restarts_the_filter() -> None:
    core = EstimatorCore(ROBOT)
    for i in range(5):
        core.step(js(i, yaw_pos_rad=0.01 * i))
    late = core.step(js(5, stamp_ns=5 * DT_NS + round(ROBOT.estimator.input_staleness_s * 1e9) + DT_NS,
                        yaw_pos_rad=5.0))
    assert not late.valid and core.counts["stale"] == 1
    assert late.vx_mps == pytest.approx(0.0, abs=1e-9)  # no derivative across the gap
    assert core.step(js(6, stamp_ns=late.stamp_ns + DT_NS, yaw_pos_rad=5.0)).valid


def test_publisher_restart_is_accepted() -> None:
    core = EstimatorCore(ROBOT)
    for i in range(3):
        core.step(js(100 + i))
    est = core.step(js(0, stamp_ns=103 * DT_NS))
    assert est.valid and core.counts["restarts"] == 1 and core.counts["out_of_order"] == 0


def test_every_constant_comes_from_config() -> None:
    robot = dataclasses.replace(ROBOT, contact=dataclasses.replace(ROBOT.contact, threshold_nm=5.0))
    core = EstimatorCore(robot)
    assert not core.step(js(0, tau=(4.0, 4.0))).contact
    assert core.step(js(1, tau=(5.5, 0.0))).contact


def test_clock_jump_back_resyncs_after_a_window() -> None:
    core = EstimatorCore(ROBOT)
    for i in range(5):
        core.step(js(i, stamp_ns=10**12 + i * DT_NS))  # then the clock jumps back by ~1000 s
    window = ROBOT.estimator.velocity_window
    out = [core.step(js(5 + i)) for i in range(window + 3)]
    assert [e.valid for e in out] == [False] * window + [True] * 3
    assert core.counts["restarts"] == 1 and core.counts["out_of_order"] == window


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10.0, 10.0))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(-5, 60), st.integers(0, 10**12), st.lists(finite_or_not, min_size=8,
                                                                                   max_size=8)),
                min_size=1, max_size=40))
def test_any_input_gives_a_wire_valid_estimate(stream: list[tuple[int, int, list[float]]]) -> None:
    core = EstimatorCore(ROBOT, plan([0.35, 0.0]))
    names = ("hip_pos_rad", "hip_vel_radps", "hip_tau_nm", "knee_pos_rad", "knee_vel_radps", "knee_tau_nm",
             "pitch_pos_rad", "yaw_pos_rad")
    for seq, stamp, values in stream:
        sample = js(max(seq, 0), stamp_ns=stamp, **dict(zip(names, values)))
        est = core.step(sample)
        assert (est.stamp_ns, est.seq) == (sample.stamp_ns, sample.seq)
        assert decode(encode(est), FootState) == est
    c = core.counts
    assert c["samples"] == len(stream) == c["valid"] + c["invalid"]
