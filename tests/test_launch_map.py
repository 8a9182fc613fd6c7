"""The identified launch map of the controller (``control.launch_model = "map"``): bilinear prediction, the
staging-angle inversion, the landing-targeted force, its use by the core, and config validation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.controller.core import ControllerCore, LaunchMap, State
from shared.config import load_robot
from shared.errors import ConfigError
from tests.test_controller_core import make_plan, pose, robot_with, seen

ROBOT = load_robot()
THETAS = (60.0, 70.0, 80.0)
FORCES = (10.0, 40.0, 70.0)
# a smooth made-up rig: the speed grows with the force, the launch leaves 1-2 deg steeper than staged
V = tuple(tuple(0.8 + 0.015 * f - 0.001 * (th - 60.0) for f in FORCES) for th in THETAS)
ANG = tuple(tuple(th + 1.0 + 0.015 * f for f in FORCES) for th in THETAS)


def map_robot():
    return robot_with(ROBOT, control={"launch_model": "map", "launch_map_theta_deg": THETAS,
                                      "launch_map_force_n": FORCES, "launch_map_v_mps": V,
                                      "launch_map_angle_deg": ANG})


def test_predict_is_exact_on_the_grid_and_bilinear_between():
    lm = LaunchMap(map_robot())
    for i, th in enumerate(THETAS):
        for j, f in enumerate(FORCES):
            v, a = lm.predict(th, f)
            assert v == pytest.approx(V[i][j]) and a == pytest.approx(ANG[i][j])
    v, a = lm.predict(65.0, 25.0)  # the made-up map is bilinear itself: interpolation reproduces it
    assert v == pytest.approx(0.8 + 0.015 * 25.0 - 0.005) and a == pytest.approx(66.0 + 0.375)


def test_staging_inverts_the_launch_angle():
    lm = LaunchMap(map_robot())
    f = 30.0
    v_want, a_want = 0.8 + 0.015 * f - 0.001 * (72.0 - 60.0), 72.0 + 1.0 + 0.015 * f
    th = lm.staging_for(v_want, a_want)
    assert th == pytest.approx(72.0, abs=0.15)


def test_force_lands_the_predicted_arc_on_the_target():
    lm = LaunchMap(map_robot())
    contact = (1.0, 0.1)
    v, a = lm.predict(70.0, 37.0)
    target_x = float(lm.landing_x(v, a, contact, 0.2))
    f = lm.force_for_landing(70.0, contact, (target_x, 0.2))
    assert f == pytest.approx(37.0, abs=0.05)
    v2, a2 = lm.predict(70.0, f)
    assert float(lm.landing_x(v2, a2, contact, 0.2)) == pytest.approx(target_x, abs=1e-4)
    # out of reach: the strongest launch
    assert lm.force_for_landing(70.0, contact, (target_x + 5.0, 0.2)) == pytest.approx(FORCES[-1])


def test_core_stages_at_the_inverted_angle_and_freezes_the_landing_force():
    robot = map_robot()
    lm = LaunchMap(robot)
    plan = make_plan(theta_s=180.0 - 74.0, v=1.3)
    core = ControllerCore(robot, plan)
    theta_s = 180.0 - lm.staging_for(1.3, 74.0)
    assert core._theta_s_deg(0) == pytest.approx(theta_s)
    assert core._theta_s_deg(0) != pytest.approx(180.0 - 74.0)
    inp = pose(0.128, theta_s + 0.5, foot_x_m=0.0, foot_z_m=0.0)  # in the launch window, 0.5 deg off
    _, events = core.step(inp)
    entry = [e for e in events if e.event == "transition" and e.to_state == State.EXERTION.value]
    assert entry, [e.event for e in events]
    staged = 180.0 - math.degrees(seen(inp).theta_rad)
    want = lm.force_for_landing(staged, (0.0, 0.0), (plan.jumps[0].x_land_m, plan.jumps[0].z_land_m))
    assert entry[0].values["force_n"] == pytest.approx(want, rel=1e-3)


@pytest.mark.parametrize(("change", "field"), [
    ({"launch_map_theta_deg": (70.0, 60.0, 80.0)}, "launch_map_theta_deg"),
    ({"launch_map_force_n": (10.0,)}, "launch_map_theta_deg"),
    ({"launch_map_v_mps": V[:2]}, "launch_map_v_mps"),
    ({"launch_map_angle_deg": (ANG[0], ANG[1], (1.0, math.nan, 2.0))}, "launch_map_angle_deg"),
])
def test_bad_maps_name_the_field(change, field):
    c = dataclasses.replace(map_robot().control, **change)
    with pytest.raises(ConfigError) as exc:
        c.validate()
    assert field in str(exc.value)


def test_map_arrays_are_numpy():
    lm = LaunchMap(map_robot())
    assert isinstance(lm.v_mps, np.ndarray) and lm.v_mps.shape == (3, 3)


def test_force_is_scaled_to_the_identified_stroke():
    ref = 0.09
    robot = robot_with(map_robot(), control={**{f.name: getattr(map_robot().control, f.name)
                                                for f in dataclasses.fields(map_robot().control)},
                                             "launch_map_stroke_m": ref})
    lm = LaunchMap(robot)
    plan = make_plan(theta_s=180.0 - 74.0, v=1.3)
    core = ControllerCore(robot, plan)
    theta_s = core._theta_s_deg(0)
    inp = pose(0.128, theta_s, foot_x_m=0.0, foot_z_m=0.0)
    _, events = core.step(inp)
    (entry,) = [e for e in events if e.event == "transition" and e.to_state == State.EXERTION.value]
    s = seen(inp)
    base = lm.force_for_landing(180.0 - math.degrees(s.theta_rad), (0.0, 0.0),
                                (plan.jumps[0].x_land_m, plan.jumps[0].z_land_m))
    stroke = robot.triggers.takeoff_r_m - s.r_m
    assert entry.values["stroke_m"] == pytest.approx(stroke)
    assert entry.values["force_n"] == pytest.approx(base * ref / stroke, rel=1e-9)
