"""The MuJoCo model of the rig, generated from the robot config and a course (nothing hard-coded).

World frame (as the thesis URDF, ROBOT_FACTS §3): z up, the yaw axis at x = y = 0, at yaw 0 the boom
points along -y and the direction of travel is +x.  The chain is::

    world -- mast (pitch_axis_height_m) -- yaw hinge (+z) -- pitch hinge (+x, + lowers the boom end)
          -- boom (boom_to_hip_m along -y; counterweight on the +y side) -- hip bracket
          -- hip hinge (+y, + swings the foot backward) -- thigh -- knee (leg_plane_offset_m further out)
          -- knee hinge (+y) -- shank -- foot sphere (foot_radius_m)

Joint values are the physical angles: ``yaw`` is the boom yaw (the thesis' yaw_pos + yaw_zero),
``pitch`` the boom angle below horizontal (pitch_zero - pitch_pos), ``hip``/``knee`` the joint angles
of ROBOT_FACTS §2.

The floor and the obstacle tops sit ``foot_radius_m`` below their nominal heights, so the *centre*
of the foot sphere -- the kinematic foot point of the thesis FK -- is at z = 0 on the floor and at
z = h on an obstacle of height h, exactly as in the recorded runs and the planner.

The boom's counterbalance (``sim.counterbalance_nm``, identified by ``tools/identify/calibrate.py``) is
MuJoCo gravity compensation of the boom body: a lifting moment that scales with cos(pitch) like a
counterweight's, without adding inertia.  Only the foot and the leg links collide, with the world only.

Obstacles are boxes on the parkour circle (radius ``parkour_length_per_turn_m / 2 pi``): an obstacle
at parkour x spans the angles front_m / R ... back_m / R, its width along the arc, its radial depth
``sim.obstacle_depth_m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.etree import ElementTree as ET

from shared.config import Course, Link, RobotConfig
from shared.errors import ConfigError
from shared.kinematics import LegGeometry, leg_fk, leg_ik

JOINTS = ("yaw", "pitch", "hip", "knee")
FOOT_GEOM = "foot"
FLOOR_GEOM = "floor"
# collision classes: the foot touches the world; leg links touch the world but not the foot or each other
_WORLD = {"contype": "1", "conaffinity": "3"}
_FOOT = {"contype": "1", "conaffinity": "1"}
_LINK = {"contype": "2", "conaffinity": "0"}
_VISUAL = {"contype": "0", "conaffinity": "0", "group": "1"}
POINT_INERTIA_KGM2 = 1e-6  # rotational inertia given to point masses (MuJoCo needs a positive one)
CONTACT_SOLIMP = (0.99, 0.99, 0.001)  # constant impedance: the contact is the solref spring-damper alone


@dataclass(frozen=True, slots=True)
class Pose:
    """Joint positions (rad) and velocities (rad/s) of the four joints, in :data:`JOINTS` order."""

    yaw_rad: float
    pitch_rad: float
    hip_rad: float
    knee_rad: float
    yaw_vel_radps: float = 0.0
    pitch_vel_radps: float = 0.0
    hip_vel_radps: float = 0.0
    knee_vel_radps: float = 0.0

    @property
    def qpos(self) -> tuple[float, float, float, float]:
        return (self.yaw_rad, self.pitch_rad, self.hip_rad, self.knee_rad)

    @property
    def qvel(self) -> tuple[float, float, float, float]:
        return (self.yaw_vel_radps, self.pitch_vel_radps, self.hip_vel_radps, self.knee_vel_radps)


def _sub(parent: ET.Element, tag: str, **attrs: str) -> ET.Element:
    """A child element with string attributes."""
    return ET.SubElement(parent, tag, attrs)


def _fmt(*values: float) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _urdf_link_to_leg(v: tuple[float, float, float]) -> tuple[float, float, float]:
    """A link-frame vector of the thesis URDF (x_u against the link, z_u against the joint axis) in the
    frame used here (x along travel, y along the hip axis, z up at zero angles): (y_u, z_u, x_u)."""
    return (v[1], v[2], v[0])


def _inertial(parent: ET.Element, mass_kg: float, pos: tuple[float, float, float],
              inertia: tuple[float, float, float]) -> None:
    _sub(parent, "inertial", pos=_fmt(*pos), mass=_fmt(mass_kg), diaginertia=_fmt(*inertia))


def _link_inertial(parent: ET.Element, link: Link) -> None:
    _inertial(parent, link.mass_kg, _urdf_link_to_leg(link.com_m), _urdf_link_to_leg(link.inertia_kgm2))


def boom_com_inertia(robot: RobotConfig) -> float:
    """Boom inertia about its own centre of mass, perpendicular to the boom (kg m^2).

    ``sim.boom_inertia_kgm2`` is the boom's inertia about the pitch axis (leg and counterweight
    excluded); the parallel-axis part ``boom_mass * boom_com^2`` is taken off here.

    :raises ConfigError: the inertia is smaller than the parallel-axis part.
    """
    s, m = robot.sim, robot.masses
    own = s.boom_inertia_kgm2 - m.boom_mass_kg * s.boom_com_m ** 2
    if own <= 0.0:
        raise ConfigError("sim.boom_inertia_kgm2", f"must exceed masses.boom_mass_kg * sim.boom_com_m^2 "
                          f"({m.boom_mass_kg * s.boom_com_m ** 2:.4g} kg m^2)", s.boom_inertia_kgm2)
    return own


def boom_gravcomp(robot: RobotConfig) -> float:
    """MuJoCo ``gravcomp`` of the boom body that makes ``sim.counterbalance_nm`` (the lifting moment about the
    pitch axis with the boom level; it scales with cos(pitch) like a counterweight, but adds no inertia).

    :raises ConfigError: a counterbalance with no boom moment to scale (zero boom mass or COM distance).
    """
    s, m = robot.sim, robot.masses
    if s.counterbalance_nm == 0.0:
        return 0.0
    moment = s.gravity_mps2 * m.boom_mass_kg * s.boom_com_m
    if moment <= 0.0:
        raise ConfigError("sim.counterbalance_nm", "needs masses.boom_mass_kg > 0 and sim.boom_com_m > 0",
                          s.counterbalance_nm)
    return s.counterbalance_nm / moment


def _boom(pitch: ET.Element, robot: RobotConfig) -> None:
    g, s, m = robot.geometry, robot.sim, robot.masses
    i_perp = boom_com_inertia(robot)
    pitch.set("gravcomp", _fmt(boom_gravcomp(robot)))
    _inertial(pitch, m.boom_mass_kg, (0.0, -s.boom_com_m, 0.0), (i_perp, POINT_INERTIA_KGM2, i_perp))
    _sub(pitch, "geom", name="boom", type="capsule", size=_fmt(m.foot_radius_m),
         fromto=_fmt(0.0, 0.0, 0.0, 0.0, -g.boom_to_hip_m, 0.0), mass="0", **_VISUAL)
    if s.counterweight_kg > 0.0:
        cw = _sub(pitch, "body", name="counterweight", pos=_fmt(0.0, s.counterweight_arm_m, 0.0))
        _inertial(cw, s.counterweight_kg, (0.0, 0.0, 0.0), (POINT_INERTIA_KGM2,) * 3)
        _sub(cw, "geom", type="sphere", size=_fmt(2.0 * m.foot_radius_m), mass="0", **_VISUAL)


def _leg(pitch: ET.Element, robot: RobotConfig) -> None:
    g, m, s = robot.geometry, robot.masses, robot.sim
    bracket = _sub(pitch, "body", name="hip_bracket", pos=_fmt(g.hip_tangential_offset_m, -g.boom_to_hip_m, 0))
    _link_inertial(bracket, m.hip_bracket)
    _sub(bracket, "geom", name="hip_bracket", type="sphere", size=_fmt(2.0 * m.foot_radius_m), mass="0",
         **_LINK)
    thigh = _sub(bracket, "body", name="thigh")
    _sub(thigh, "joint", name="hip", type="hinge", axis="0 1 0", armature=_fmt(s.armature_kgm2[0]),
         damping=_fmt(s.joint_damping_nms[0]), frictionloss=_fmt(s.joint_frictionloss_nm[0]))
    _link_inertial(thigh, m.thigh)
    knee_pos = (0.0, -g.leg_plane_offset_m, -g.thigh_length_m)
    _sub(thigh, "geom", name="thigh", type="capsule", size=_fmt(robot.masses.foot_radius_m / 2.0),
         fromto=_fmt(0.0, 0.0, 0.0, *knee_pos), mass="0", **_LINK)
    shank = _sub(thigh, "body", name="shank", pos=_fmt(*knee_pos))
    _sub(shank, "joint", name="knee", type="hinge", axis="0 1 0", armature=_fmt(s.armature_kgm2[1]),
         damping=_fmt(s.joint_damping_nms[1]), frictionloss=_fmt(s.joint_frictionloss_nm[1]))
    _link_inertial(shank, m.shank)
    _sub(shank, "geom", name="shank", type="capsule", size=_fmt(robot.masses.foot_radius_m / 2.0),
         fromto=_fmt(0.0, 0.0, 0.0, 0.0, 0.0, -g.shank_length_m), mass="0", **_LINK)
    _sub(shank, "geom", name=FOOT_GEOM, type="sphere", size=_fmt(m.foot_radius_m),
         pos=_fmt(0.0, 0.0, -g.shank_length_m), mass="0", friction=_fmt(s.friction),
         **_FOOT)
    _sub(shank, "site", name="foot", pos=_fmt(0.0, 0.0, -g.shank_length_m))


def obstacle_pose(robot: RobotConfig, x_m: float, height_m: float
                  ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """World position and orientation (w, x, y, z) of the centre of a box at parkour x ``x_m`` (on the circle, its
    long side along the arc)."""
    radius = robot.geometry.parkour_radius_m
    angle = x_m / radius
    centre = (radius * math.sin(angle), -radius * math.cos(angle), height_m / 2.0 - robot.masses.foot_radius_m)
    return centre, (math.cos(angle / 2.0), 0.0, 0.0, math.sin(angle / 2.0))


def _obstacles(world: ET.Element, robot: RobotConfig, course: Course | None) -> None:
    """Each box is a mocap body (``obstacle<i>``): fixed for the physics, moved by the sim between steps."""
    if course is None:
        return
    turn = robot.geometry.parkour_length_per_turn_m
    if course.laps > 1 and abs(course.lap_m - turn) > 1e-9:  # a course with laps places its boxes once per turn
        raise ConfigError("lap_m", f"must equal the rig's parkour length per turn ({turn} m) for a course with laps",
                          course.lap_m)
    radius = robot.geometry.parkour_radius_m
    for i, ob in enumerate(course.obstacles):
        half_width = radius * math.tan(ob.width_m / (2.0 * radius))
        pos, quat = obstacle_pose(robot, ob.x_m, ob.height_m)
        body = _sub(world, "body", name=f"obstacle{i}", mocap="true", pos=_fmt(*pos), quat=_fmt(*quat))
        _sub(body, "geom", name=f"obstacle{i}", type="box",
             size=_fmt(half_width, robot.sim.obstacle_depth_m / 2.0, ob.height_m / 2.0),
             friction=_fmt(robot.sim.friction), rgba="0.8 0.5 0.2 1", **_WORLD)


def build_mjcf(robot: RobotConfig, course: Course | None = None) -> str:
    """The MJCF XML of the rig (and the course's obstacles, if given)."""
    g, s = robot.geometry, robot.sim
    root = ET.Element("mujoco", model=f"hopper_{robot.name}")
    _sub(root, "compiler", angle="radian", autolimits="true")
    _sub(root, "option", timestep=_fmt(1.0 / (s.rate_hz * s.substeps)), gravity=_fmt(0, 0, -s.gravity_mps2),
         integrator="implicitfast")
    _sub(_sub(root, "default"), "geom",
         solref=_fmt(-s.contact_stiffness_per_s2, -s.contact_damping_per_s),
         solimp=_fmt(*CONTACT_SOLIMP))
    world = _sub(root, "worldbody")
    reach = g.boom_to_hip_m + g.leg_plane_offset_m + g.thigh_length_m + g.shank_length_m
    _sub(world, "geom", name=FLOOR_GEOM, type="plane", size=_fmt(reach, reach, reach),  # infinite for contacts
         pos=_fmt(0.0, 0.0, -robot.masses.foot_radius_m), friction=_fmt(s.friction),
         **_WORLD)
    _sub(world, "geom", name="mast", type="cylinder", size=_fmt(robot.masses.foot_radius_m),
         fromto=_fmt(0, 0, -robot.masses.foot_radius_m, 0, 0, g.pitch_axis_height_m), **_VISUAL)
    _obstacles(world, robot, course)
    # one body, two hinges: MuJoCo applies them in order, so pitch turns about the yawed x axis
    pitch = _sub(world, "body", name="boom", pos=_fmt(0.0, 0.0, g.pitch_axis_height_m))
    _sub(pitch, "joint", name="yaw", type="hinge", axis="0 0 1", damping=_fmt(s.boom_damping_nms[0]))
    lo, hi = g.pitch_limits_rad
    _sub(pitch, "joint", name="pitch", type="hinge", axis="1 0 0", range=_fmt(lo, hi),
         damping=_fmt(s.boom_damping_nms[1]))
    _boom(pitch, robot)
    _leg(pitch, robot)
    return ET.tostring(root, encoding="unicode")


# ------------------------------------------------------------------------------------ start pose
def pitch_for_foot_height(a_down_m: float, foot_z_m: float, robot: RobotConfig) -> float:
    """Boom angle below horizontal (rad) that puts the foot point at height ``foot_z_m``.

    Solves ``z_f = H - A sin p - a cos p`` (ROBOT_FACTS §3) with A = boom_to_hip + leg_plane_offset.
    """
    g = robot.geometry
    reach = g.boom_to_hip_m + g.leg_plane_offset_m
    return math.asin((g.pitch_axis_height_m - foot_z_m) / math.hypot(reach, a_down_m)) - math.atan2(a_down_m, reach)


def yaw_for_foot_x(pitch_rad: float, a_down_m: float, b_back_m: float, foot_x_m: float, robot: RobotConfig) -> float:
    """Boom yaw (rad) that puts the foot point at parkour x ``foot_x_m`` (inverse of ROBOT_FACTS §3 x_f)."""
    g = robot.geometry
    radial = (g.boom_to_hip_m + g.leg_plane_offset_m) * math.cos(pitch_rad) - a_down_m * math.sin(pitch_rad)
    return foot_x_m / g.parkour_radius_m - math.atan2(g.hip_tangential_offset_m - b_back_m, radial)


def pose_on_floor(robot: RobotConfig, hip_rad: float, knee_rad: float, foot_x_m: float = 0.0) -> Pose:
    """The pose with these joint angles whose foot rests on the floor (z = 0) at parkour x ``foot_x_m``."""
    a, b = leg_fk(hip_rad, knee_rad, LegGeometry.from_config(robot.geometry))
    pitch = pitch_for_foot_height(a, 0.0, robot)
    return Pose(yaw_for_foot_x(pitch, a, b, foot_x_m, robot), pitch, hip_rad, knee_rad)


def default_start_pose(robot: RobotConfig) -> Pose:
    """Crouched at the staging target (``states.staging.r_m``, ``sim.start_theta_deg``), foot on the floor
    at parkour x = 0."""
    r_m = robot.states.staging.r_m
    if r_m is None:
        raise ConfigError("states.staging.r_m", "the sim's start pose needs the staging radius")
    hip, knee = leg_ik(r_m, math.radians(robot.sim.start_theta_deg), LegGeometry.from_config(robot.geometry))
    return pose_on_floor(robot, hip, knee)


def pose_from_encoders(robot: RobotConfig, pitch_pos_rad: float, yaw_pos_rad: float, hip_rad: float,
                       knee_rad: float) -> Pose:
    """The pose of a logged sample: boom encoders in the thesis convention (zeroed at pitch_zero_deg /
    yaw_zero_deg), joints in rad."""
    g = robot.geometry
    return Pose(yaw_pos_rad + math.radians(g.yaw_zero_deg), math.radians(g.pitch_zero_deg) - pitch_pos_rad,
                hip_rad, knee_rad)


def encoders_from_pose(robot: RobotConfig, yaw_rad: float, pitch_rad: float) -> tuple[float, float]:
    """(pitch_pos, yaw_pos) in the thesis logging convention for boom joint angles (inverse of the above)."""
    g = robot.geometry
    return math.radians(g.pitch_zero_deg) - pitch_rad, yaw_rad - math.radians(g.yaw_zero_deg)
