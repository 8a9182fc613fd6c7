"""Simulated moteus servos that answer real moteus CAN-FD frames.  Pure: no clock, no I/O.

Frames are decoded with ``moteus.parse_registers`` and replies are encoded with the library's
``multiplex.WriteCombiner`` and ``protocol.Writer``, so the bridge runs exactly the code path it runs on
hardware.  Arbitration ids follow ``moteus.transport`` (TECH_FACTS §3): a request is
``dest | 0x8000 (reply wanted) | source << 8 | prefix << 16``, the reply ``prefix << 16 | servo << 8 | source``.

Each :class:`SimServo` models the moteus firmware as far as the bridge can tell:

* ``MODE`` = STOPPED stops and clears a fault or watchdog timeout; POSITION (re)starts position mode and
  resets every command register the frame leaves out to its moteus default (position 0, velocity 0,
  feedforward 0, kp/kd scale 1, maximum torque = configured, watchdog = configured default);
  ZERO_VELOCITY and BRAKE damp with the configured kd.  Position-mode commands are refused while the
  servo is in FAULT or TIMEOUT (send STOPPED first, as on hardware).
* the servo-side PD, evaluated by :meth:`SimServo.torque_nm` at every physics sub-step::

      tau = kp * kp_scale * (pos_cmd + vel_cmd * (t - t_cmd) - pos) + kd * kd_scale * (vel_cmd - vel) + ff

  ``COMMAND_POSITION`` NaN holds the position measured when the command arrived.  ``tau`` is clipped to
  ``min(POSITION_MAX_TORQUE, configured limit)`` and, while it drives the motion, to the motor's
  torque-speed line ``stall * (1 - |vel| / no_load_speed)``.
* the watchdog: without a new command for ``COMMAND_TIMEOUT`` seconds (0 = the configured default,
  NaN = never) the servo enters mode TIMEOUT (11) and damps.
* fault injection (:meth:`SimServo.inject_fault`): mode FAULT (1) with a fault code, zero torque.

All values are servo side (moteus output shaft: rev, rev/s, Nm); :class:`JointUnits` converts with the
bridge's convention ``rev = (sign * gear * q + zero) / 2 pi``, ``tau_servo = sign * tau_joint / gear``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from moteus import multiplex as mp
from moteus.protocol import Mode, Register, Writer, parse_registers

from shared.config import RobotConfig, Servo
from shared.moteus_frames import fast_parse

TAU = 2.0 * math.pi
REPLY_FLAG = 0x8000
REPORTED_VOLTAGE_V = 24.0  # telemetry constants: the sim has no electrical or thermal model
REPORTED_TEMPERATURE_C = 30.0
DAMPING_MODES = (int(Mode.ZERO_VELOCITY), int(Mode.BRAKE))
UNDER_COMMAND = (int(Mode.POSITION), *DAMPING_MODES)  # modes whose torque only a frame or the watchdog ends

_POSITION_REGS = (Register.POSITION, Register.ABS_POSITION, Register.ENCODER_0_POSITION,
                  Register.ENCODER_1_POSITION, Register.ENCODER_2_POSITION, Register.CONTROL_POSITION)
_VELOCITY_REGS = (Register.VELOCITY, Register.ENCODER_0_VELOCITY, Register.ENCODER_1_VELOCITY,
                  Register.ENCODER_2_VELOCITY, Register.CONTROL_VELOCITY)
_TORQUE_REGS = (Register.TORQUE, Register.CONTROL_TORQUE)
_COMMAND_REGS = frozenset(range(int(Register.COMMAND_POSITION), int(Register.COMMAND_IGNORE_POSITION_BOUNDS) + 1))


def _writer_for(reg: int) -> Callable[[Writer, float, int], None]:
    """The moteus ``Writer`` method that scales register ``reg`` (plain integer for the rest)."""
    if reg in _POSITION_REGS:
        return Writer.write_position
    if reg in _VELOCITY_REGS:
        return Writer.write_velocity
    if reg in _TORQUE_REGS:
        return Writer.write_torque
    if reg == Register.VOLTAGE:
        return Writer.write_voltage
    if reg == Register.TEMPERATURE:
        return Writer.write_temperature
    return Writer.write_int


_WRITERS = {r: _writer_for(r) for r in range(0x100)}


def _finite(value: float) -> float:
    """A NaN/inf command value (the int encodings' "no value") counts as 0."""
    return value if math.isfinite(value) else 0.0


# ------------------------------------------------------------------------------------------- units
def encoder_rev(angle_rad: float, sign: int, zero_offset_rad: float) -> float:
    """A boom angle (thesis logging convention, rad) as the aux encoder reads it (rev)."""
    return (sign * angle_rad + zero_offset_rad) / TAU


# ------------------------------------------------------------------------------------------- one servo
@dataclass(frozen=True, slots=True)
class ServoParams:
    """What the (simulated) servo's flash config holds, servo side."""

    kp_nm_per_rev: float
    kd_nms_per_rev: float
    max_torque_nm: float
    default_timeout_s: float
    stall_torque_nm: float
    no_load_speed_rps: float

    @classmethod
    def from_config(cls, robot: RobotConfig, servo: Servo) -> ServoParams:
        s = robot.sim
        return cls(s.servo_kp_nm_per_rev, s.servo_kd_nms_per_rev,
                   robot.servos.torque_limit_nm / servo.gear_ratio, s.servo_watchdog_s,
                   s.servo_stall_torque_nm, s.servo_no_load_speed_rps)


class SimServo:
    """Register state and control law of one moteus servo.  Times are sim seconds."""

    def __init__(self, params: ServoParams) -> None:
        self.p = params
        self.mode = int(Mode.STOPPED)
        self.fault = 0
        self.refused = 0
        self.unsupported = 0
        self.last_command_s = math.nan  # sim time of the last frame that (re)started the watchdog
        self.timeout_at_s = math.nan  # sim time the watchdog last tripped
        self._set_defaults(0.0, 0.0)

    def _set_defaults(self, now_s: float, pos_rev: float) -> None:
        self.position_rev = 0.0
        self.velocity_rps = 0.0
        self.feedforward_nm = 0.0
        self.kp_scale = 1.0
        self.kd_scale = 1.0
        self.max_torque_nm = self.p.max_torque_nm
        self.timeout_s = 0.0
        self._t_cmd = now_s
        self._hold_rev = pos_rev
        self._deadline_s = math.inf

    # ---------------------------------------------------------------------------------- writes
    def write(self, regs: Mapping[int, float], now_s: float, pos_rev: float) -> None:
        """Apply one frame's register writes (scaled values) at sim time ``now_s``, position ``pos_rev``."""
        mode = regs.get(Register.MODE)
        if mode is not None:
            self._write_mode(int(mode), now_s, pos_rev)
        if self.mode == Mode.POSITION and _COMMAND_REGS.intersection(regs):
            self._write_command(regs, now_s, pos_rev)

    def _write_mode(self, mode: int, now_s: float, pos_rev: float) -> None:
        if mode == Mode.STOPPED:
            self.mode, self.fault = mode, 0
            self._set_defaults(now_s, pos_rev)
        elif mode in (Mode.FAULT, Mode.TIMEOUT) or self.mode in (Mode.FAULT, Mode.TIMEOUT):
            self.refused += 1
        elif mode == Mode.POSITION or mode in DAMPING_MODES:
            self.mode = mode
            self._set_defaults(now_s, pos_rev)
            self._arm(now_s)
        else:
            self.unsupported += 1

    def _write_command(self, regs: Mapping[int, float], now_s: float, pos_rev: float) -> None:
        get = regs.get
        self.position_rev = get(Register.COMMAND_POSITION, self.position_rev)  # NaN/inf: hold
        self.velocity_rps = _finite(get(Register.COMMAND_VELOCITY, self.velocity_rps))
        self.feedforward_nm = _finite(get(Register.COMMAND_FEEDFORWARD_TORQUE, self.feedforward_nm))
        self.kp_scale = _finite(get(Register.COMMAND_KP_SCALE, self.kp_scale))
        self.kd_scale = _finite(get(Register.COMMAND_KD_SCALE, self.kd_scale))
        self.max_torque_nm = get(Register.COMMAND_POSITION_MAX_TORQUE, self.max_torque_nm)  # NaN: configured
        self.timeout_s = get(Register.COMMAND_TIMEOUT, self.timeout_s)  # NaN: no watchdog
        self._t_cmd = now_s
        self._hold_rev = pos_rev
        self._arm(now_s)

    def _arm(self, now_s: float) -> None:
        self.last_command_s = now_s
        timeout = self.p.default_timeout_s if self.timeout_s == 0.0 else self.timeout_s
        self._deadline_s = math.inf if math.isnan(timeout) else now_s + timeout

    def inject_fault(self, code: int) -> None:
        """Enter mode FAULT with ``code`` (e.g. 33 motor driver, 39 outside limit); STOPPED clears it."""
        self.mode, self.fault = int(Mode.FAULT), code

    # ---------------------------------------------------------------------------------- control law
    def check_watchdog(self, now_s: float) -> None:
        """Enter TIMEOUT once the last command's watchdog expired."""
        if now_s > self._deadline_s and self.mode in (Mode.POSITION, *DAMPING_MODES):
            self.mode = int(Mode.TIMEOUT)
            self.timeout_at_s = now_s

    def torque_nm(self, pos_rev: float, vel_rps: float, now_s: float) -> float:
        """Servo output torque now (Nm, servo side), after the watchdog check."""
        self.check_watchdog(now_s)
        mode = self.mode
        if mode == Mode.POSITION:
            target = self.position_rev if math.isfinite(self.position_rev) else self._hold_rev
            target += self.velocity_rps * (now_s - self._t_cmd)
            tau = (self.p.kp_nm_per_rev * self.kp_scale * (target - pos_rev)
                   + self.p.kd_nms_per_rev * self.kd_scale * (self.velocity_rps - vel_rps) + self.feedforward_nm)
            limit = self.p.max_torque_nm if math.isnan(self.max_torque_nm) else max(0.0, min(self.max_torque_nm,
                                                                                             self.p.max_torque_nm))
        elif mode == Mode.TIMEOUT or mode in DAMPING_MODES:
            tau, limit = -self.p.kd_nms_per_rev * vel_rps, self.p.max_torque_nm
        else:
            return 0.0
        tau = max(-limit, min(limit, tau))
        if tau * vel_rps > 0.0:  # motoring: the back-EMF limits the torque
            cap = max(0.0, self.p.stall_torque_nm * (1.0 - abs(vel_rps) / self.p.no_load_speed_rps))
            tau = max(-cap, min(cap, tau))
        return tau


# ------------------------------------------------------------------------------------------- frames
@dataclass(frozen=True, slots=True)
class Readout:
    """What one servo measures now, servo side, plus its aux encoder registers (register -> value)."""

    position_rev: float
    velocity_rps: float
    torque_nm: float
    aux: Mapping[int, float]


@dataclass(frozen=True, slots=True)
class Reply:
    arbitration_id: int
    data: bytes


def _runs(query: list[tuple[int, int]]) -> list[tuple[int, list[int]]]:
    """Group a query's (register, resolution) pairs into contiguous runs: [(start, [res, ...]), ...]."""
    runs: list[tuple[int, list[int]]] = []
    for reg, res in sorted(query):
        if runs and reg == runs[-1][0] + len(runs[-1][1]):
            runs[-1][1].append(res)
        elif not runs or reg >= runs[-1][0] + len(runs[-1][1]):
            runs.append((reg, [res]))
    return runs


def encode_reply(query: list[tuple[int, int]], values: Mapping[int, float]) -> bytes:
    """The reply payload for a query, with moteus' WriteCombiner (registers not in ``values`` read 0)."""
    buf = io.BytesIO()
    writer = Writer(buf)
    for start, resolutions in _runs(query):
        combiner = mp.WriteCombiner(writer, mp.REPLY_BASE, start, resolutions)
        for i, res in enumerate(resolutions):
            if combiner.maybe_write():
                reg = start + i
                _WRITERS.get(reg, Writer.write_int)(writer, values.get(reg, 0), res)
    return buf.getvalue()


def register_values(servo: SimServo, readout: Readout) -> dict[int, float]:
    """Every register the simulated servo can report."""
    values = {int(Register.MODE): servo.mode, int(Register.POSITION): readout.position_rev,
              int(Register.VELOCITY): readout.velocity_rps, int(Register.TORQUE): readout.torque_nm,
              int(Register.VOLTAGE): REPORTED_VOLTAGE_V, int(Register.TEMPERATURE): REPORTED_TEMPERATURE_C,
              int(Register.FAULT): servo.fault, int(Register.ENCODER_0_POSITION): readout.position_rev,
              int(Register.ENCODER_0_VELOCITY): readout.velocity_rps}
    values.update(readout.aux)
    return values


@dataclass(frozen=True, slots=True)
class Request:
    """A decoded request frame addressed to one servo."""

    servo_id: int
    source: int
    prefix: int
    reply_wanted: bool
    writes: dict[int, float]
    query: list[tuple[int, int]]

    def reply_id(self) -> int:
        return (self.prefix << 16) | (self.servo_id << 8) | self.source


def decode_request(arbitration_id: int, data: bytes, servo_ids: frozenset[int]) -> Request | None:
    """Decode a frame for one of ``servo_ids``; None when it is for no simulated servo (or is a reply).

    :raises ValueError: the payload is not a valid moteus multiplex frame.
    """
    dest = arbitration_id & 0x7F
    source = (arbitration_id >> 8) & 0x7F
    if dest not in servo_ids or source in servo_ids:
        return None
    fast = fast_parse(data)
    if fast is not None:
        writes, query = fast.writes, fast.query
    else:  # anything but plain writes and reads (and garbage): moteus' own parser decides
        try:
            regs = parse_registers(data)
        except Exception as exc:  # the moteus parser raises assorted types on garbage
            raise ValueError(f"bad moteus frame for servo {dest}: {type(exc).__name__}: {exc}") from None
        writes, query = {int(k): v for k, v in regs.command.items()}, [(int(r), int(res)) for r, res in regs.query]
    return Request(dest, source, arbitration_id >> 16, bool(arbitration_id & REPLY_FLAG), writes, query)
