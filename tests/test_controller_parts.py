"""The controller's parts and the shared vocabulary on their own: touchdown rule order, the config tables'
``enabled`` checks, the planner/controller radius agreement, joint units and the flight model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.controller.leg import leg_sample
from services.controller.touchdown import Rule, TouchdownRules
from shared.config import DescentTouchdown, SettledTouchdown, load_robot, resolve_robot_path
from shared.errors import ConfigError
from shared.flight import FlightModel
from shared.joint_units import JointUnits
from shared.kinematics import LegGeometry, leg_ik
from shared.recorded_runs import chain_contacts
from shared.typed_config import override

ROBOT = load_robot()
LEG = LegGeometry.from_config(ROBOT.geometry)


def _leg(r: float, theta_deg: float = 95.0):
    q1, q2 = leg_ik(r, math.radians(theta_deg), LEG)
    return leg_sample(q1, q2, 0.0, 0.0, l1=LEG.l1_m, l2=LEG.l2_m)


def test_touchdown_reports_the_rule_that_fired_torque_first() -> None:
    tr = dataclasses.replace(ROBOT.triggers, settled_touchdown=SettledTouchdown(True, 0.16),
                             descent_touchdown=DescentTouchdown(True, 0.2))
    rules = TouchdownRules(tr)
    low = _leg(0.15)
    assert rules.check(low, 5.0, 0.0, math.nan, 1.0) is Rule.TORQUE  # torque and settled both hold: torque
    assert rules.check(low, 0.0, 0.0, math.nan, 1.0) is Rule.SETTLED
    flying = _leg(0.19)
    rules.start()
    assert rules.check(flying, 0.0, 0.0, -0.5, 1.0) is None  # falling
    assert rules.check(flying, 0.0, 0.0, 0.0, 1.0) is Rule.DESCENT  # stopped falling
    rules.start()  # a new flight forgets the fall
    assert rules.check(flying, 0.0, 0.0, 0.0, 1.0) is None
    assert TouchdownRules(ROBOT.triggers).check(low, 0.0, 0.0, 0.0, 1.0) is None  # the thesis: torque only


def test_the_descent_rule_counts_a_fall_only_after_the_hips_apex() -> None:
    """Right after a slow lift-off the leg's swing moves the foot down faster than the hip rises: that fall, and its
    end, are no landing (real time, course 1: a 'landing' 13 ms into the flight, 25 cm short)."""
    tr = dataclasses.replace(ROBOT.triggers, descent_touchdown=DescentTouchdown(True, 0.2))
    rules = TouchdownRules(tr)
    flying = _leg(0.19)
    rules.start()
    assert rules.check(flying, 0.0, 0.0, -0.5, 1.0, hip_z_m=0.300) is None  # the foot falls, the hip rises
    assert rules.check(flying, 0.0, 0.0, 0.0, 1.0, hip_z_m=0.305) is None  # ... stops falling: still rising
    assert rules.check(flying, 0.0, 0.0, 0.0, 1.0, hip_z_m=0.340) is None  # the apex
    assert rules.check(flying, 0.0, 0.0, -0.8, 1.0, hip_z_m=0.330) is None  # past it, falling
    assert rules.check(flying, 0.0, 0.0, 0.0, 1.0, hip_z_m=0.250) is Rule.DESCENT  # and stopped: landed
    rules.start()  # the next flight starts its apex again
    assert rules.check(flying, 0.0, 0.0, -0.5, 1.0, hip_z_m=0.250) is None
    assert rules.check(flying, 0.0, 0.0, 0.0, 1.0, hip_z_m=0.252) is None


@pytest.mark.parametrize(("field", "value"), [("triggers.settled_touchdown", "{enabled = true, r_m = 0.0}"),
                                              ("control.target_slew", "{enabled = true}"),
                                              ("control.replan_drift", "{enabled = true, distance_m = 0.0}")])
def test_an_enabled_behaviour_needs_its_value(field: str, value: str) -> None:
    with pytest.raises(ConfigError, match="when enabled") as ei:
        override(ROBOT, field, value)
    assert ei.value.field.startswith(field)


def test_planner_radii_must_match_the_controllers() -> None:
    tuned = load_robot(resolve_robot_path("sim_tuned"))
    with pytest.raises(ConfigError, match=r"triggers\.takeoff_r_m") as ei:
        override(tuned, "triggers.takeoff_r_m", "0.22")
    assert ei.value.field == "planner.takeoff_r_m"
    with pytest.raises(ConfigError) as ei:
        override(tuned, "states.flight.r_m", "0.18")
    assert ei.value.field == "planner.flight_r_m"


@pytest.mark.parametrize(("gear", "sign", "zero"), [(1.0, 1, 0.0), (2.0, -1, 0.3)])
def test_joint_units_round_trip(gear: float, sign: int, zero: float) -> None:
    u = JointUnits(gear, sign, zero)
    for q in (-2.0, 0.0, 0.7):
        assert u.joint_rad(u.servo_rev(q)) == pytest.approx(q, abs=1e-12)
        assert u.joint_radps(u.servo_rps(q)) == pytest.approx(q, abs=1e-12)
        assert u.joint_torque(u.servo_torque(q)) == pytest.approx(q, abs=1e-12)


def test_flight_model_chains_like_the_thesis_plans() -> None:
    pm = ROBOT.planner
    fm = FlightModel.from_config(pm)
    xs = chain_contacts([0.4, 0.5], [2.0, 2.2], [65.0, 70.0], pm)
    assert xs[1] == fm.landing_x(0.0, math.radians(65.0), 2.0, 0.4)
    x, z = fm.arc(0.0, 0.0, math.radians(65.0), 2.0, np.array([0.0, 0.4]))
    assert (x[0], z[0]) == fm.lift_off(0.0, 0.0, math.radians(65.0))
    assert x[1] == pytest.approx(xs[1], abs=1e-12)
