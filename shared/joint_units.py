"""Joint side (rad, rad/s, Nm) <-> servo side (moteus output shaft: rev, rev/s, Nm) of one servo.

One definition for the motor bridge (servo replies -> joint state, joint torques -> servo commands) and the
simulator (joint state -> what a servo reports), from the robot file's ``servos.<joint>``: with gear ratio ``g``
(servo turns per joint turn), sign ``s`` and zero offset ``z`` (servo-side rad), ``q = s (2 pi rev - z) / g`` and
``tau_joint = s g tau_servo``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.config import Servo

TAU = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class JointUnits:
    """The unit conversion of one servo (``servos.hip`` / ``servos.knee``)."""

    gear_ratio: float
    sign: int
    zero_offset_rad: float

    @classmethod
    def from_config(cls, servo: Servo) -> JointUnits:
        return cls(servo.gear_ratio, servo.sign, servo.zero_offset_rad)

    def joint_rad(self, rev: float) -> float:
        """Servo output position (rev) -> joint angle (rad)."""
        return self.sign * (rev * TAU - self.zero_offset_rad) / self.gear_ratio

    def joint_radps(self, rps: float) -> float:
        """Servo output velocity (rev/s) -> joint velocity (rad/s)."""
        return self.sign * rps * TAU / self.gear_ratio

    def joint_torque(self, servo_nm: float) -> float:
        """Servo output torque (Nm) -> joint torque (Nm)."""
        return self.sign * servo_nm * self.gear_ratio

    def servo_torque(self, joint_nm: float) -> float:
        """Joint torque (Nm) -> servo output torque (Nm)."""
        return self.sign * joint_nm / self.gear_ratio

    def servo_rev(self, q_rad: float) -> float:
        """Joint angle (rad) -> servo output position (rev)."""
        return (self.sign * self.gear_ratio * q_rad + self.zero_offset_rad) / TAU

    def servo_rps(self, qd_radps: float) -> float:
        """Joint velocity (rad/s) -> servo output velocity (rev/s)."""
        return self.sign * self.gear_ratio * qd_radps / TAU

    def gain_scale(self, joint_gain: float, servo_gain_per_rev: float) -> float:
        """A joint-side PD gain (Nm/rad or Nm s/rad) as the scale of a servo-side gain (Nm/rev or Nm s/rev):
        tau_servo = s tau_joint / g and a joint error dq is s g dq / 2 pi rev, so the scale is
        joint_gain 2 pi / (g^2 servo_gain)."""
        return joint_gain * TAU / (self.gear_ratio ** 2 * servo_gain_per_rev)
