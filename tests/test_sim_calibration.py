"""Boom calibration: the simulated hip decelerates like the real one, and replayed launches fly as long.

The committed ``[sim]`` values are the calibration tool's output (``python -m services.sim.calibrate``);
these tests check the simulator with them against the recorded runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.sim.replay import logged_flights, replay_jump
from shared.config import load_course, load_robot, resolve_robot_path
from shared.errors import HopperError
from shared.recorded_runs import ThesisRun, load_run
from tools.identify import calibrate as cal

ROBOT = load_robot()
COURSE = load_course()  # full_run's course (ROBOT_FACTS §10, course 2)


@pytest.fixture(scope="module")
def runs() -> dict[str, ThesisRun]:
    base = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "thesis_runs"
    if not base.is_dir():
        pytest.skip(f"thesis runs not available: {base} is absent (clone shared/ beside the repo)")
    return {name: load_run(base / name) for name in cal.FLIGHT_RUNS}


@pytest.mark.parametrize("v0_mps", [1.2, 1.5, 1.8])
def test_simulated_hip_decelerates_at_4_5_in_flight(v0_mps: float) -> None:
    accel = cal.simulated_deceleration(ROBOT, v0_mps)
    print(f"simulated hip deceleration at launch {v0_mps} m/s: {-accel:.3f} m/s^2")
    assert accel == pytest.approx(-4.5, abs=0.3)


def test_the_recorded_flights_decelerate_at_4_5(runs: dict[str, ThesisRun]) -> None:
    fits = cal.flight_fits(ROBOT, list(runs.values()))
    accel = np.array([f.accel_mps2 for f in fits])
    assert len(fits) == 41  # 12 + 12 + 11 + 3 + 3 FLIGHT phases
    assert -4.6 < accel.mean() < -4.4 and accel.std() < 0.1


def test_committed_inertia_is_the_identified_one(runs: dict[str, ThesisRun]) -> None:
    fits = cal.flight_fits(ROBOT, list(runs.values()))
    target = float(np.mean([f.accel_mps2 for f in fits]))
    v0 = float(np.mean([f.v0_mps for f in fits]))
    inertia = cal.identify_boom_inertia(ROBOT, target, v0)
    print(f"identified boom inertia {inertia:.4f} kg m^2 (committed {ROBOT.sim.boom_inertia_kgm2})")
    assert inertia == pytest.approx(ROBOT.sim.boom_inertia_kgm2, rel=0.03)


def test_committed_counterbalance_fits_the_launches_better_than_a_weaker_one(runs: dict[str, ThesisRun]) -> None:
    fit_run = runs["full_run"]
    jumps = cal.REPLAY_JUMPS
    target, v0 = -4.53, 1.51
    cb = ROBOT.sim.counterbalance_nm
    assert cb <= cal.max_counterbalance(ROBOT, target, v0)
    errors = {}
    for delta in (0.0, -1.0):
        r = cal.with_boom(ROBOT, cb + delta)
        r = cal.with_boom(r, cb + delta, cal.identify_boom_inertia(r, target, v0))
        errors[delta] = cal.replay_hip_error(r, COURSE, fit_run, jumps)
    print(f"replayed hip height RMS: {errors}")
    assert errors[0.0] < errors[-1.0]
    assert errors[0.0] < 0.04


def test_statics_agree_with_the_counterbalance(runs: dict[str, ThesisRun]) -> None:
    static, n = cal.static_counterbalance(ROBOT, list(runs.values()))
    assert n > 50
    assert static == pytest.approx(ROBOT.sim.counterbalance_nm, rel=0.15)


def test_replaying_full_run_from_its_start_pose_flies_the_first_jump_as_long(runs: dict[str, ThesisRun]) -> None:
    r = replay_jump(ROBOT, COURSE, runs["full_run"], 1, from_start=True)
    print(f"first flight: logged {r.logged_s:.3f} s, open-loop replay {r.simulated_s:.3f} s ({100 * r.error:+.1f} %)")
    assert abs(r.error) < 0.15


def test_every_replayed_launch_flies_as_long_as_logged(runs: dict[str, ThesisRun]) -> None:
    """Jumps 1-11, the launches the calibration fits.  Jump 12 is the backflip: the leg turns a full circle in
    the air and its foot passes the floor by millimetres, so its replayed flight ends wherever that pass
    touches (-25 % with the committed values), a test of the leg's rotation, not of the launch."""
    run = runs["full_run"]
    assert run.encoder is not None
    assert len(logged_flights(run.encoder)) == 12
    errors = [replay_jump(ROBOT, COURSE, run, j).error for j in cal.REPLAY_JUMPS]
    print("flight duration errors (%):", np.round(100 * np.array(errors), 1))
    assert len(errors) == 11
    assert max(abs(e) for e in errors) < 0.08


# ------------------------------------------------------------------------------------------- motor envelope
def test_torque_speed_fit_recovers_a_known_line_and_stays_above_delivered_torques() -> None:
    rng = np.random.default_rng(3)
    stall, no_load = 6.0, 9.0
    speed = rng.uniform(3.2, 7.5, 60)
    saturated = np.column_stack([speed, stall * (1 - speed / no_load) + rng.normal(0, 0.05, 60), np.full(60, 9.0)])
    slow = rng.uniform(0.5, 7.5, 200)
    delivered = np.column_stack([slow, rng.uniform(0.0, 1.0, 200) * stall * (1 - slow / no_load) - 0.2,
                                 np.full(200, 9.0)])
    line = cal.fit_torque_speed(saturated, delivered)
    assert line.stall_torque_nm == pytest.approx(stall, rel=0.03)
    assert line.no_load_speed_rps == pytest.approx(no_load, rel=0.03)
    assert np.all(line.torque_nm(delivered[:, 0]) >= delivered[:, 1] - 1e-6)
    # a delivered torque above the saturated cloud lifts the line: it may not pass below what a servo delivered
    lifted = cal.fit_torque_speed(saturated, np.vstack([delivered, [[7.0, 2.0, 9.0]]]))
    assert lifted.torque_nm(7.0) >= 2.0 - 1e-6 > line.torque_nm(7.0)


def test_torque_speed_fit_needs_saturated_samples() -> None:
    with pytest.raises(HopperError, match="saturated samples"):
        cal.fit_torque_speed(np.array([[4.0, 3.0, 5.0]]), np.zeros((0, 3)))


def test_committed_torque_speed_line_is_the_fit_of_the_motor_records() -> None:
    base = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "thesis_runs"
    if not base.is_dir():
        pytest.skip(f"thesis runs not available: {base} is absent (clone shared/ beside the repo)")
    saturated, delivered = cal.driving_samples(ROBOT, [load_run(base / name) for name in cal.MOTOR_RUNS])
    line = cal.fit_torque_speed(saturated, delivered)
    print(f"fitted line {line}")
    assert line.fitted > 50
    assert line.stall_torque_nm == pytest.approx(ROBOT.sim.servo_stall_torque_nm, rel=0.01)
    assert line.no_load_speed_rps == pytest.approx(ROBOT.sim.servo_no_load_speed_rps, rel=0.01)


def test_real_feet_leave_the_ground_where_the_sim_tuned_push_ends(runs: dict[str, ThesisRun]) -> None:
    radii = cal.liftoff_radii(ROBOT, [runs["full_run"]])
    assert len(radii) == 12
    assert all(ROBOT.triggers.takeoff_r_m < r < 0.26 for r in radii)  # the thesis loop pushes past its trigger
    tuned = load_robot(resolve_robot_path("sim_tuned"))
    everyone = cal.liftoff_radii(ROBOT, list(runs.values()))
    assert tuned.triggers.takeoff_r_m == pytest.approx(float(np.median(everyone)), abs=0.005)
    assert tuned.planner.takeoff_r_m == tuned.triggers.takeoff_r_m
