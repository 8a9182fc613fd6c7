"""Leg and boom kinematics, pure numpy/math, parametrised by the robot config.

Leg plane conventions (ROBOT_FACTS §2): ``a`` points down, ``b`` points backward;
``a = L1 cos q1 + L2 cos(q1+q2)``, ``b = L1 sin q1 + L2 sin(q1+q2)``.  Polar form:
``r = hypot(a, b)``, ``theta = arccos(-b / r)`` in [0, pi]; 90 deg = foot under the hip,
> 90 deg = foot behind the hip.

Boom chain (ROBOT_FACTS §3), every constant from ``robot.geometry``:

- *world*: the thesis URDF's frame. Origin on the floor under the yaw axis, z up; at yaw 0 the boom
  points along -y and the direction of travel is +x.
- *boom frame* (turns with yaw and pitch), axes ``t`` (direction of travel), ``u`` (outward along the
  boom), ``w`` (perpendicular to the boom, up when it is level); origin on the pitch/yaw axes, which sit
  ``pitch_axis_height_m`` above the floor.  The hip joint is at ``(hip_tangential_offset_m,
  boom_to_hip_m, 0)``; the leg plane lies ``leg_plane_offset_m`` further out, so a leg-plane point
  ``(a down, b back)`` is at ``hip + M (-b, leg_plane_offset_m, -a)`` with ``M`` the (tiny) mount
  rotation ``hip_mount_rpy_rad``.
- encoders: boom angle below horizontal ``p = pitch_zero - pitch_pos``, yaw ``psi = yaw_pos + yaw_zero``.
- *cylinder coordinates*: ``x`` = arc length on the unrolled circle, measured by angle
  (``parkour_length_per_turn_m`` per turn): ``x = R (psi + atan2(t, u_h))`` with ``u_h`` the horizontal
  distance from the yaw axis; ``z`` = height above the floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from shared.config import Geometry


@dataclass(frozen=True, slots=True)
class LegGeometry:
    """Link lengths of the leg: thigh ``l1_m`` (hip -> knee) and shank ``l2_m`` (knee -> foot)."""

    l1_m: float
    l2_m: float

    @classmethod
    def from_config(cls, geometry: Geometry) -> LegGeometry:
        return cls(geometry.thigh_length_m, geometry.shank_length_m)


def leg_fk(q1: float, q2: float, leg: LegGeometry) -> tuple[float, float]:
    """Foot offset from the hip in the leg plane: ``(a_down_m, b_back_m)``."""
    q12 = q1 + q2
    return (leg.l1_m * math.cos(q1) + leg.l2_m * math.cos(q12),
            leg.l1_m * math.sin(q1) + leg.l2_m * math.sin(q12))


def leg_polar(q1: float, q2: float, leg: LegGeometry) -> tuple[float, float]:
    """Polar leg state ``(r_m, theta_rad)`` with ``theta = arccos(-b / r)``."""
    a, b = leg_fk(q1, q2, leg)
    r = math.hypot(a, b)
    return r, math.acos(max(-1.0, min(1.0, -b / r)))


def leg_jacobian(q1: float, q2: float, leg: LegGeometry) -> np.ndarray:
    """``d(a, b) / d(q1, q2)`` as a 2x2 array (rows a, b)."""
    s1, c1 = math.sin(q1), math.cos(q1)
    s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
    return np.array([[-leg.l1_m * s1 - leg.l2_m * s12, -leg.l2_m * s12],
                     [leg.l1_m * c1 + leg.l2_m * c12, leg.l2_m * c12]])


def leg_ik(r_m: float, theta_rad: float, leg: LegGeometry) -> tuple[float, float]:
    """Joint targets ``(q1, q2)`` for a polar target (the thesis' ``kinematics_new_frame``).

    ``theta_rad`` may lie outside [0, pi] (the backflip target is shifted by -2 pi).
    """
    l1, l2 = leg.l1_m, leg.l2_m
    c = math.acos((l1 * l1 + l2 * l2 - r_m * r_m) / (2.0 * l1 * l2))
    e = math.acos((r_m * r_m + l2 * l2 - l1 * l1) / (2.0 * r_m * l2))
    return theta_rad - math.pi / 2.0 + (math.pi - c - e), c - math.pi


# ----------------------------------------------------------------------------------------- boom
Mat3 = tuple[float, float, float, float, float, float, float, float, float]
Vec3 = tuple[float, float, float]


def _mount_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat3:
    """Row-major ``Rw(yaw) Ru(pitch) Rt(roll)`` in boom axes (t, u, w) (extrinsic t-u-w angles)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
            sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
            -sp, cp * sr, cp * cr)


@dataclass(frozen=True, slots=True)
class BoomGeometry:
    """Constants of the boom chain (lengths in m, angles in rad); see the module docstring for frames."""

    mast_height_m: float
    boom_to_hip_m: float
    leg_plane_offset_m: float
    hip_tangential_offset_m: float
    pitch_zero_rad: float
    yaw_zero_rad: float
    parkour_radius_m: float
    mount: Mat3

    @classmethod
    def from_config(cls, geometry: Geometry) -> BoomGeometry:
        return cls(geometry.pitch_axis_height_m, geometry.boom_to_hip_m, geometry.leg_plane_offset_m,
                   geometry.hip_tangential_offset_m, math.radians(geometry.pitch_zero_deg),
                   math.radians(geometry.yaw_zero_deg), geometry.parkour_radius_m,
                   _mount_matrix(*geometry.hip_mount_rpy_rad))

    def angles(self, pitch_pos_rad: float, yaw_pos_rad: float) -> tuple[float, float]:
        """Logged encoder values -> ``(p, psi)``: boom angle below horizontal and boom yaw (rad)."""
        return self.pitch_zero_rad - pitch_pos_rad, yaw_pos_rad + self.yaw_zero_rad

    @property
    def hip_point(self) -> Vec3:
        """The hip joint centre in boom coordinates ``(t, u, w)`` (m)."""
        return self.hip_tangential_offset_m, self.boom_to_hip_m, 0.0

    def leg_point(self, a_m: float, b_m: float) -> Vec3:
        """A leg-plane point (``a`` down, ``b`` back from the hip, m) in boom coordinates ``(t, u, w)`` (m)."""
        m = self.mount
        c = self.leg_plane_offset_m
        return (self.hip_tangential_offset_m - m[0] * b_m + m[1] * c - m[2] * a_m,
                self.boom_to_hip_m - m[3] * b_m + m[4] * c - m[5] * a_m,
                -m[6] * b_m + m[7] * c - m[8] * a_m)

    def to_cylinder(self, point: Vec3, p_rad: float, psi_rad: float) -> tuple[float, float]:
        """Boom coordinates at boom angles ``(p, psi)`` -> cylinder ``(x, z)`` (m)."""
        t, u, w = point
        cp, sp = math.cos(p_rad), math.sin(p_rad)
        return (self.parkour_radius_m * (psi_rad + math.atan2(t, u * cp + w * sp)),
                self.mast_height_m - u * sp + w * cp)

    def to_world(self, point: Vec3, p_rad: float, psi_rad: float) -> Vec3:
        """Boom coordinates at boom angles ``(p, psi)`` -> world ``(X, Y, Z)`` (m, the URDF frame)."""
        t, u, w = point
        cp, sp = math.cos(p_rad), math.sin(p_rad)
        cy, sy = math.cos(psi_rad), math.sin(psi_rad)
        u_h = u * cp + w * sp
        return t * cy + u_h * sy, t * sy - u_h * cy, self.mast_height_m - u * sp + w * cp


class CylinderPose(NamedTuple):
    """Hip, knee and foot in cylinder coordinates (x along the unrolled circle, z height; m).

    ``a_m``/``b_m`` are the foot's leg-plane offset from the hip (down, back), as :func:`leg_fk` gives them.
    """

    foot_x_m: float
    foot_z_m: float
    hip_x_m: float
    hip_z_m: float
    knee_x_m: float
    knee_z_m: float
    a_m: float
    b_m: float


@dataclass(frozen=True, slots=True)
class RigKinematics:
    """Leg plus boom: joint angles and logged encoder values (rad) -> cylinder and world coordinates.

    ``pitch_pos_rad``/``yaw_pos_rad`` follow the thesis logging convention (:class:`~shared.messages.JointState`).
    """

    leg: LegGeometry
    boom: BoomGeometry

    @classmethod
    def from_config(cls, geometry: Geometry) -> RigKinematics:
        return cls(LegGeometry.from_config(geometry), BoomGeometry.from_config(geometry))

    def foot_world(self, pitch_pos_rad: float, yaw_pos_rad: float, q1: float, q2: float) -> Vec3:
        """World foot position ``(X, Y, Z)`` (m)."""
        boom = self.boom
        p, psi = boom.angles(pitch_pos_rad, yaw_pos_rad)
        return boom.to_world(boom.leg_point(*leg_fk(q1, q2, self.leg)), p, psi)

    def cylinder_pose(self, pitch_pos_rad: float, yaw_pos_rad: float, q1: float, q2: float) -> CylinderPose:
        """Hip, knee and foot in cylinder coordinates."""
        boom, l1 = self.boom, self.leg.l1_m
        p, psi = boom.angles(pitch_pos_rad, yaw_pos_rad)
        ak, bk = l1 * math.cos(q1), l1 * math.sin(q1)
        a = ak + self.leg.l2_m * math.cos(q1 + q2)
        b = bk + self.leg.l2_m * math.sin(q1 + q2)
        fx, fz = boom.to_cylinder(boom.leg_point(a, b), p, psi)
        kx, kz = boom.to_cylinder(boom.leg_point(ak, bk), p, psi)
        hx, hz = boom.to_cylinder(boom.hip_point, p, psi)
        return CylinderPose(fx, fz, hx, hz, kx, kz, a, b)

    def foot_velocity(self, pitch_pos_rad: float, yaw_pos_rad: float, q1: float, q2: float, *,
                      pitch_rate_radps: float, yaw_rate_radps: float, q1_rate_radps: float,
                      q2_rate_radps: float) -> tuple[float, float]:
        """Foot velocity in cylinder coordinates ``(vx, vz)`` (m/s), by the chain rule.

        :param pitch_rate_radps: d(pitch_pos)/dt; ``yaw_rate_radps``: d(yaw_pos)/dt (rad/s).
        :param q1_rate_radps: joint velocities (rad/s), e.g. as the servos report them.
        """
        boom, l1, l2 = self.boom, self.leg.l1_m, self.leg.l2_m
        p = boom.pitch_zero_rad - pitch_pos_rad
        s1, c1 = math.sin(q1), math.cos(q1)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        w12 = q1_rate_radps + q2_rate_radps
        a_dot = -l1 * s1 * q1_rate_radps - l2 * s12 * w12
        b_dot = l1 * c1 * q1_rate_radps + l2 * c12 * w12
        t, u, w = boom.leg_point(l1 * c1 + l2 * c12, l1 * s1 + l2 * s12)
        m = boom.mount
        t_dot = -m[0] * b_dot - m[2] * a_dot
        u_dot = -m[3] * b_dot - m[5] * a_dot
        w_dot = -m[6] * b_dot - m[8] * a_dot
        cp, sp = math.cos(p), math.sin(p)
        u_h = u * cp + w * sp
        u_h_dot = u_dot * cp + w_dot * sp - pitch_rate_radps * (w * cp - u * sp)
        z_dot = -u_dot * sp + w_dot * cp + pitch_rate_radps * u_h
        phi_dot = (u_h * t_dot - t * u_h_dot) / (t * t + u_h * u_h)
        return boom.parkour_radius_m * (yaw_rate_radps + phi_dot), z_dot
