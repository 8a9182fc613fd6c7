"""The MuJoCo model: built from the robot config and course, thesis kinematics, start pose, obstacles."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from services.sim import model as mdl
from services.sim.core import SimCore
from shared.config import Course, RobotConfig, load_course, load_robot
from shared.errors import ConfigError
from shared.kinematics import LegGeometry, leg_fk, leg_polar

ROBOT = load_robot()
COURSE = load_course()
SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def built(robot: RobotConfig = ROBOT, course: Course | None = None) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_string(mdl.build_mjcf(robot, course))
    return m, mujoco.MjData(m)


def test_masses_rates_and_limits_come_from_config() -> None:
    m, _ = built()
    ms = ROBOT.masses
    assert m.body("hip_bracket").mass[0] == pytest.approx(ms.hip_bracket.mass_kg)
    assert m.body("thigh").mass[0] == pytest.approx(ms.thigh.mass_kg)
    assert m.body("shank").mass[0] == pytest.approx(ms.shank.mass_kg)
    assert m.body("boom").mass[0] == pytest.approx(ms.boom_mass_kg)
    assert m.opt.timestep == pytest.approx(1.0 / (ROBOT.sim.rate_hz * ROBOT.sim.substeps))
    assert tuple(m.jnt_range[m.joint("pitch").id]) == pytest.approx(ROBOT.geometry.pitch_limits_rad)
    assert m.geom("foot").size[0] == pytest.approx(ms.foot_radius_m)
    assert m.body_gravcomp[m.body("boom").id] == pytest.approx(mdl.boom_gravcomp(ROBOT))


def test_geometry_changes_follow_the_config() -> None:
    longer = dataclasses.replace(ROBOT, geometry=dataclasses.replace(ROBOT.geometry, boom_to_hip_m=1.3,
                                                                      pitch_axis_height_m=0.5))
    m, d = built(longer)
    d.qpos[:] = 0.0
    mujoco.mj_kinematics(m, d)
    assert d.xpos[m.body("thigh").id] == pytest.approx((longer.geometry.hip_tangential_offset_m, -1.3, 0.5))


def closed_form_foot(pitch: float, yaw: float, hip: float, knee: float) -> tuple[float, float]:
    """ROBOT_FACTS §3: foot (x, z) in the parkour frame for boom angles p (below horizontal), psi."""
    g = ROBOT.geometry
    a = g.thigh_length_m * math.cos(hip) + g.shank_length_m * math.cos(hip + knee)
    b = g.thigh_length_m * math.sin(hip) + g.shank_length_m * math.sin(hip + knee)
    reach = g.boom_to_hip_m + g.leg_plane_offset_m
    u = reach * math.cos(pitch) - a * math.sin(pitch)
    z = g.pitch_axis_height_m - reach * math.sin(pitch) - a * math.cos(pitch)
    return g.parkour_radius_m * (yaw + math.atan2(g.hip_tangential_offset_m - b, u)), z


@pytest.mark.parametrize("q", [(0.27, 0.06, 1.44, -2.14), (-0.1, 1.3, 0.85, -1.89), (0.05, 5.9, -1.2, -0.4)])
def test_foot_matches_the_thesis_closed_form(q: tuple[float, float, float, float]) -> None:
    pitch, yaw, hip, knee = q
    core = SimCore(ROBOT, None, mdl.Pose(yaw, pitch, hip, knee))
    truth = core.truth()
    x, z = closed_form_foot(pitch, yaw, hip, knee)
    assert truth.foot_x_m == pytest.approx(x, abs=1e-9)
    assert truth.foot_z_m == pytest.approx(z, abs=1e-9)
    assert truth.hip_z_m == pytest.approx(ROBOT.geometry.pitch_axis_height_m
                                          - ROBOT.geometry.boom_to_hip_m * math.sin(pitch), abs=1e-9)


def test_foot_matches_the_authors_hyrodyn_fk() -> None:
    plot = SHARED / "data" / "thesis_runs" / "author_fk_plot" / "full_run_plot.csv"
    run = SHARED / "data" / "thesis_runs" / "full_run" / "full_run.csv"
    if not plot.exists() or not run.exists():
        pytest.skip(f"thesis data not available beside the repo ({SHARED})")
    with plot.open() as f:
        ref = list(csv.DictReader(f))
    with run.open() as f:
        rows = list(csv.DictReader(f))
    m, d = built()
    site = m.site("foot").id
    worst = 0.0
    for i in range(0, len(ref), 97):
        r = rows[i]
        pose = mdl.pose_from_encoders(ROBOT, float(r["pitch_pos"]), float(r["yaw_pos"]), float(r["Hip"]),
                                      float(r["Knee"]))
        d.qpos[:] = pose.qpos
        mujoco.mj_kinematics(m, d)
        want = np.array([float(ref[i][k]) for k in ("X", "Y", "Z")])
        worst = max(worst, float(np.abs(d.site_xpos[site] - want).max()))
    assert worst < 1e-5


def test_start_pose_is_crouched_with_the_foot_on_the_floor_at_x0() -> None:
    pose = mdl.default_start_pose(ROBOT)
    r, theta = leg_polar(pose.hip_rad, pose.knee_rad, LegGeometry.from_config(ROBOT.geometry))
    assert r == pytest.approx(ROBOT.states.staging.r_m)
    assert math.degrees(theta) == pytest.approx(ROBOT.sim.start_theta_deg)
    truth = SimCore(ROBOT, COURSE).truth()
    assert truth.foot_x_m == pytest.approx(0.0, abs=1e-9)
    assert truth.foot_z_m == pytest.approx(0.0, abs=1e-9)
    # the encoders are zeroed where the thesis zeroed them: within 0.2 deg of this start pose
    assert abs(truth.pitch_pos_rad) < math.radians(0.2) and abs(truth.yaw_pos_rad) < math.radians(0.2)


def test_obstacles_sit_on_the_parkour_circle_with_their_width_along_the_arc() -> None:
    m, _ = built(course=COURSE)
    radius = ROBOT.geometry.parkour_radius_m
    for i, ob in enumerate(COURSE.obstacles):
        gid = m.geom(f"obstacle{i}").id
        assert m.body(f"obstacle{i}").mocapid[0] >= 0  # a mocap body: the sim can move it (issue 18)
        pos, half = m.body_pos[m.body(f"obstacle{i}").id], m.geom_size[gid]
        assert math.remainder(math.atan2(pos[0], -pos[1]) - ob.x_m / radius, 2 * math.pi) == pytest.approx(0, abs=1e-7)
        assert math.hypot(pos[0], pos[1]) == pytest.approx(radius)
        assert 2.0 * math.atan2(half[0], radius) * radius == pytest.approx(ob.width_m)  # edges at front/back
        assert pos[2] + half[2] == pytest.approx(ob.height_m - ROBOT.masses.foot_radius_m)  # foot centre at h


def test_a_foot_resting_on_an_obstacle_is_at_its_height() -> None:
    ob = max(COURSE.obstacles, key=lambda o: o.height_m)
    core = SimCore(ROBOT, COURSE)
    hip, knee = core.data.qpos[2], core.data.qpos[3]
    a, b = leg_fk(hip, knee, LegGeometry.from_config(ROBOT.geometry))
    pitch = mdl.pitch_for_foot_height(a, ob.height_m + 0.01, ROBOT)
    core.set_pose(mdl.Pose(mdl.yaw_for_foot_x(pitch, a, b, ob.x_m, ROBOT), pitch, hip, knee))
    for _ in range(100):  # servos stopped: the rig drops 1 cm onto the box and sags on the passive leg
        core.step()
        if core.foot_contact():
            break
    truth = core.truth()
    assert truth.contact
    assert truth.foot_z_m == pytest.approx(ob.height_m, abs=0.005)
    assert truth.foot_x_m == pytest.approx(ob.x_m, abs=0.01)


def test_an_impossible_boom_inertia_is_a_config_error() -> None:
    bad = dataclasses.replace(ROBOT, sim=dataclasses.replace(ROBOT.sim, boom_inertia_kgm2=0.01))
    with pytest.raises(ConfigError, match="boom_inertia_kgm2"):
        mdl.build_mjcf(bad)
