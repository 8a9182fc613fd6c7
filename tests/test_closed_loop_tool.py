"""The in-process closed loop (tools/identify/closed_loop.py), the fast stand-in for ``hopper run`` in lockstep that
robot files are tuned with: it must fly the servo-side PD (``servos.pd_in = "servo"``) and stop where the bridge
latches, as the services do."""

from __future__ import annotations

import dataclasses

from shared.config import load_course, load_robot, resolve_course_path, resolve_robot_path
from tools.identify.closed_loop import run_loop


def test_the_servo_side_pd_flies_course1_in_the_in_process_loop() -> None:
    robot = load_robot(resolve_robot_path("sim_rt"))
    assert robot.servos.pd_in == "servo"
    res = run_loop(robot, load_course(resolve_course_path("course1")), 20.0)
    assert res.latch == ""
    assert res.final_jump == 3 and res.final_state == "STAGING" and len(res.landings) == 3
    assert res.rms_m <= 0.02 and res.max_m <= 0.04, [ln.error_m for ln in res.landings]


def test_the_loop_stops_where_the_bridges_guard_latches() -> None:
    robot = load_robot(resolve_robot_path("sim_rt"))
    tight = dataclasses.replace(robot, safety=dataclasses.replace(robot.safety, max_boom_speed_mps=0.3))
    res = run_loop(tight, load_course(resolve_course_path("course1")), 20.0)
    assert "boom" in res.latch and "divergence guard" in res.latch
    assert res.final_jump < 3 and res.sim_time_s < 5.0
