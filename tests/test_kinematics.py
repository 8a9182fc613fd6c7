"""Leg and boom kinematics: ROBOT_FACTS §2 test values, Jacobian and velocity vs finite differences, and the
boom chain against the author's own FK output (author_fk_plot, ≤ 1 µm on every row)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.config import load_robot
from shared.kinematics import LegGeometry, RigKinematics, leg_fk, leg_ik, leg_jacobian, leg_polar
from shared.recorded_runs import load_encoder_csv

ROBOT = load_robot()
KIN = RigKinematics.from_config(ROBOT.geometry)
LEG = KIN.leg
FK_RUNS = ("full_run", "self_middle_v7", "self_short_v2")
angle = st.floats(-3.0, 3.0, allow_nan=False)
rate = st.floats(-20.0, 20.0, allow_nan=False)


@pytest.mark.parametrize(("r", "theta_deg", "q1", "q2"), [
    (0.14, 115.0, 1.4418, -2.1361),
    (0.15, 115.0, 1.4074, -2.0563),
    (0.17, 87.0, 0.8452, -1.8905),
    (0.14, 104.15, 1.2524, -2.1361),
])
def test_leg_ik_matches_the_robot_facts_test_values(r: float, theta_deg: float, q1: float, q2: float) -> None:
    got = leg_ik(r, math.radians(theta_deg), LEG)
    assert got == pytest.approx((q1, q2), abs=5e-5)
    assert leg_polar(*got, LEG) == pytest.approx((r, math.radians(theta_deg)), abs=1e-12)


def test_leg_conventions() -> None:
    assert leg_fk(0.0, 0.0, LEG) == pytest.approx((0.29, 0.0))  # straight down
    assert leg_fk(0.3, 0.0, LEG)[1] > 0.0  # +q1 swings the foot backward
    assert math.degrees(leg_polar(0.3, 0.0, LEG)[1]) > 90.0  # behind the hip -> theta > 90 deg


@settings(max_examples=200, deadline=None)
@given(angle, angle)
def test_jacobian_matches_finite_differences(q1: float, q2: float) -> None:
    h = 1e-6
    fd = np.column_stack([
        (np.subtract(leg_fk(q1 + h, q2, LEG), leg_fk(q1 - h, q2, LEG))) / (2 * h),
        (np.subtract(leg_fk(q1, q2 + h, LEG), leg_fk(q1, q2 - h, LEG))) / (2 * h),
    ])
    np.testing.assert_allclose(leg_jacobian(q1, q2, LEG), fd, atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.floats(-0.6, 0.6), st.floats(-7.0, 7.0), angle, angle), st.tuples(rate, rate, rate, rate))
def test_foot_velocity_matches_finite_differences(q: tuple[float, float, float, float],
                                                  qd: tuple[float, float, float, float]) -> None:
    (pitch, yaw, q1, q2), (dp, dy, d1, d2) = q, qd
    h = 1e-6

    def xz(s: float) -> np.ndarray:
        pose = KIN.cylinder_pose(pitch + s * dp, yaw + s * dy, q1 + s * d1, q2 + s * d2)
        return np.array([pose.foot_x_m, pose.foot_z_m])

    fd = (xz(h) - xz(-h)) / (2 * h)
    got = KIN.foot_velocity(pitch, yaw, q1, q2, pitch_rate_radps=dp, yaw_rate_radps=dy,
                            q1_rate_radps=d1, q2_rate_radps=d2)
    np.testing.assert_allclose(got, fd, atol=1e-6)


def test_start_pose_and_level_boom() -> None:
    g = ROBOT.geometry
    start = KIN.cylinder_pose(0.0, 0.0, 0.0, 0.0)
    assert start.hip_z_m == pytest.approx(0.44 - 1.11935 * math.sin(math.radians(15.29)), abs=1e-12)
    assert start.hip_z_m == pytest.approx(0.1448, abs=1e-4)
    level = KIN.cylinder_pose(math.radians(g.pitch_zero_deg), 0.0, 0.0, 0.0)  # boom horizontal, leg down
    assert level.hip_z_m == pytest.approx(g.pitch_axis_height_m, abs=1e-12)
    assert level.foot_z_m == pytest.approx(g.pitch_axis_height_m - 0.29, abs=1e-6)
    assert level.knee_z_m == pytest.approx(g.pitch_axis_height_m - 0.15, abs=1e-6)


def test_parkour_x_is_arc_length_by_angle() -> None:
    one = KIN.cylinder_pose(0.1, 0.0, 1.0, -2.0)
    turn = KIN.cylinder_pose(0.1, 2.0 * math.pi, 1.0, -2.0)  # one more yaw turn
    assert turn.foot_x_m - one.foot_x_m == pytest.approx(ROBOT.geometry.parkour_length_per_turn_m, abs=1e-12)
    assert turn.foot_z_m == pytest.approx(one.foot_z_m, abs=1e-12)


def test_geometry_is_config_only() -> None:
    g = dataclasses.replace(ROBOT.geometry, parkour_length_per_turn_m=3.6, hip_mount_rpy_rad=(0.0, 0.0, 0.0))
    half = RigKinematics.from_config(g)
    full = RigKinematics.from_config(dataclasses.replace(g, parkour_length_per_turn_m=7.2))
    args = (0.2, 1.0, 1.2, -2.0)
    assert half.cylinder_pose(*args).foot_x_m == pytest.approx(full.cylinder_pose(*args).foot_x_m / 2, abs=1e-12)
    no_shank = RigKinematics(LegGeometry(0.15, 0.0), full.boom)
    pose = no_shank.cylinder_pose(*args)
    assert (pose.knee_x_m, pose.knee_z_m) == pytest.approx((pose.foot_x_m, pose.foot_z_m), abs=1e-12)
    higher = RigKinematics.from_config(dataclasses.replace(g, pitch_axis_height_m=0.54))
    assert higher.cylinder_pose(*args).foot_z_m - half.cylinder_pose(*args).foot_z_m == pytest.approx(0.1)


@pytest.mark.parametrize("run", FK_RUNS)
def test_boom_fk_matches_the_authors_fk_on_every_row(shared_dir: Path, run: str) -> None:
    runs = shared_dir / "data" / "thesis_runs"
    enc = load_encoder_csv(runs / run / f"{run}.csv")
    ref = np.genfromtxt(runs / "author_fk_plot" / f"{run}_plot.csv", delimiter=",", names=True)
    n = len(ref)
    assert n > 500 and len(enc.time) >= n
    world = np.array([KIN.foot_world(enc.pitch_pos[i], enc.yaw_pos[i], enc.hip[i], enc.knee[i]) for i in range(n)])
    x_park = np.array([KIN.cylinder_pose(enc.pitch_pos[i], enc.yaw_pos[i], enc.hip[i], enc.knee[i]).foot_x_m
                       for i in range(n)])
    for name, got in (("X", world[:, 0]), ("Y", world[:, 1]), ("Z", world[:, 2]), ("x_park", x_park)):
        err = np.abs(got - ref[name])
        assert err.max() <= 1e-6, f"{run} {name}: max error {err.max():.3e} m at row {int(err.argmax())}"
