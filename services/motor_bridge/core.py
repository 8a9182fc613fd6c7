"""Motor-bridge core: the controller's joint commands in, per-servo moteus commands out.  No clock, no I/O.

Command semantics (a documented choice): the controller's joint-space PD
``tau = kp (q_des - q) + kd (qd_des - qd) + tau_ff`` is evaluated **here**, on the latest measured
joint state, and sent to each servo as pure torque -- moteus position mode with ``kp_scale = kd_scale = 0``,
``position = NaN`` and the torque as feedforward (the thesis rig ran its servos the same way, motor-side
kp = kd = 0).  So the result never depends on the gains configured inside the servos.

Units: joint side = after the gear stage (rad, rad/s, Nm); servo side = moteus output shaft
(rev, rev/s, Nm).  For a servo with gear ratio ``g``, sign ``s`` and zero offset ``z`` (servo-side rad)::

    rev = (s * g * q + z) / 2 pi        tau_servo = s * tau_joint / g

A boom encoder (moteus aux encoder ``ENCODER_<aux>_POSITION/VELOCITY`` of one servo) reads
``angle = s * (2 pi * rev - z)`` in the thesis logging convention.

Safety state machine (:class:`BridgeState`)::

    IDLE (not armed yet) --arm, fresh command, controller alive--> ACTIVE
    ACTIVE --stale command | no servo reply--> SAFE --fresh command newer than the entry, still armed--> ACTIVE
    ACTIVE/SAFE --latch--> SAFE, disarmed --arm, then a fresh command newer than the arm--> ACTIVE
    any --servo FAULT or TIMEOUT mode--> FAULTED (latched until the bridge restarts; an arm is refused)

The bridge moves the servos only while **armed**: an explicit :class:`~shared.messages.ArmRequest` from the operator
(``hopper arm``; ``hopper run`` arms after its checks).  It disarms itself -- latches its safe state -- on
(``[safety]`` of the robot config):

- the controller's liveliness token going (a restart), or a command from another controller session
  (``JointCommand.session``) than the one armed;
- ``safety.max_safe_entries`` safe-state entries within ``safety.safe_entry_window_s`` (a loop that flips);
- the divergence guard (:class:`Guard`): a joint speed over ``safety.max_joint_speed_radps``, a boom speed along the
  course over ``safety.max_boom_speed_mps`` forward or ``safety.max_reverse_speed_mps`` backward, each for
  ``safety.guard_persist_s``, a joint outside ``safety.hip_range_rad`` / ``knee_range_rad`` as long, or the foot
  further than ``safety.plan_margin_m`` outside every plan's x range;
- a disarm request.

IDLE sends moteus stop; SAFE and FAULTED send the configured safe state (``servos.safe_mode``:
``damping`` = joint torque ``-damping_kd * qd``, ``stop`` = moteus stop).  A command is used on a
tick only while it will still be younger than ``servos.command_staleness_s`` at the next tick; its
age is measured from the stamp of the joint state it answers (``source_seq``), so the controller's own
latency counts too.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import importlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

from moteus import multiplex as mp
from moteus.protocol import Mode, Register

from shared import config
from shared import messages as m
from shared.errors import ConfigError
from shared.joint_units import JointUnits
from shared.kinematics import RigKinematics

TAU = 2.0 * math.pi
SERVO_NAMES = ("hip", "knee")
FAULT_MODES = (int(Mode.FAULT), int(Mode.TIMEOUT))
NO_VALUE = -1  # mode / fault code when a reply lacks the register
SEQ_HISTORY = 512  # joint-state stamps kept to age the commands that answer them
_ENCODER_REGS = {1: (Register.ENCODER_1_POSITION, Register.ENCODER_1_VELOCITY),
                 2: (Register.ENCODER_2_POSITION, Register.ENCODER_2_VELOCITY)}


# ------------------------------------------------------------------------------------------- replies
def _num(values: Mapping[int, object], reg: int) -> float:
    v = values.get(reg)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def _code(values: Mapping[int, object], reg: int) -> int:
    v = _num(values, reg)
    return int(v) if math.isfinite(v) else NO_VALUE


@dataclass(frozen=True)
class ServoReply:
    """One servo's query reply, servo side; ``registers`` holds every value by register number."""

    mode: int
    fault: int
    position_rev: float
    velocity_rps: float
    torque_nm: float
    registers: Mapping[int, float]

    @classmethod
    def from_values(cls, values: Mapping[int, object]) -> ServoReply:
        """From ``moteus.Result.values``; missing or non-numeric registers become NaN / -1."""
        regs = {int(k): _num(values, k) for k in values}
        return cls(_code(values, Register.MODE), _code(values, Register.FAULT), _num(values, Register.POSITION),
                   _num(values, Register.VELOCITY), _num(values, Register.TORQUE), regs)

    @property
    def complete(self) -> bool:
        """True when mode, position, velocity and torque are all present and finite."""
        return self.mode != NO_VALUE and all(math.isfinite(v) for v in
                                             (self.position_rev, self.velocity_rps, self.torque_nm))


# ------------------------------------------------------------------------------------------- boom encoders
@dataclass(frozen=True)
class BoomReading:
    """Boom angles in the thesis logging convention (rad, rad/s); NaN when not measured."""

    pitch_rad: float
    yaw_rad: float
    pitch_vel_radps: float
    yaw_vel_radps: float


NO_BOOM = BoomReading(math.nan, math.nan, math.nan, math.nan)


class EncoderSource(Protocol):
    """Where the boom angles come from.  Plug in another one with ``--encoders module:factory``."""

    def query_registers(self, servo: str) -> dict[int, int]:
        """Extra registers (register -> moteus resolution) to add to ``servo``'s query."""
        ...

    def read(self, replies: Mapping[str, ServoReply]) -> BoomReading:
        """The boom angles from this tick's replies (keyed by servo name)."""
        ...


class AuxEncoderSource:
    """Boom encoders wired to moteus aux ports: ``servos.pitch_encoder`` / ``servos.yaw_encoder``."""

    def __init__(self, pitch: config.EncoderSource, yaw: config.EncoderSource) -> None:
        self._pitch = pitch
        self._yaw = yaw

    def query_registers(self, servo: str) -> dict[int, int]:
        return {int(r): mp.F32 for enc in (self._pitch, self._yaw) if enc.servo == servo
                for r in _ENCODER_REGS[enc.aux]}

    @staticmethod
    def _angle(enc: config.EncoderSource, replies: Mapping[str, ServoReply]) -> tuple[float, float]:
        pos_reg, vel_reg = _ENCODER_REGS[enc.aux]
        regs = replies[enc.servo].registers
        rev, rps = regs.get(int(pos_reg), math.nan), regs.get(int(vel_reg), math.nan)
        return enc.sign * (TAU * rev - enc.zero_offset_rad), enc.sign * TAU * rps

    def read(self, replies: Mapping[str, ServoReply]) -> BoomReading:
        pitch, pitch_vel = self._angle(self._pitch, replies)
        yaw, yaw_vel = self._angle(self._yaw, replies)
        return BoomReading(pitch, yaw, pitch_vel, yaw_vel)


class NoEncoderSource:
    """A rig without boom encoders on the servos: boom angles are NaN."""

    def query_registers(self, servo: str) -> dict[int, int]:
        return {}

    def read(self, replies: Mapping[str, ServoReply]) -> BoomReading:
        return NO_BOOM


def make_encoder_source(spec: str, servos: config.Servos) -> EncoderSource:
    """``aux`` (default: moteus aux encoders per config), ``none``, or ``package.module:factory``.

    A factory is called with the :class:`~shared.config.Servos` config and returns an :class:`EncoderSource`.

    :raises ConfigError: unknown spec or a factory that cannot be imported.
    """
    if spec == "aux":
        return AuxEncoderSource(servos.pitch_encoder, servos.yaw_encoder)
    if spec == "none":
        return NoEncoderSource()
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ConfigError("--encoders", "must be aux, none or package.module:factory", spec, source="cli")
    try:
        source: EncoderSource = getattr(importlib.import_module(module), attr)(servos)
    except (ImportError, AttributeError, TypeError) as exc:
        raise ConfigError("--encoders", f"cannot make the encoder source: {exc}", spec, source="cli") from None
    return source


# ------------------------------------------------------------------------------------------- commands
@dataclass(frozen=True)
class ServoCommand:
    """One servo's command this tick, servo side: moteus stop, or position mode with a torque limit: pure torque
    (the defaults: ``position_rev`` NaN, scales 0) or, with ``servos.pd_in = "servo"``, the PD targets and gains."""

    stop: bool
    torque_nm: float = 0.0
    max_torque_nm: float = 0.0
    position_rev: float = math.nan
    velocity_rps: float = 0.0
    kp_scale: float = 0.0
    kd_scale: float = 0.0


STOP = ServoCommand(stop=True)


class BridgeState(enum.Enum):
    IDLE = "idle"
    ACTIVE = "active"
    SAFE = "safe"
    FAULTED = "faulted"


@dataclass(frozen=True)
class Event:
    """A safety/lifecycle event for ``topics.BRIDGE_EVENTS`` (kinds as in :class:`~shared.messages.SafetyEvent`)."""

    kind: str
    reason: str


@dataclass
class Counters:
    """Running counts, reported in the service status."""

    commands: int = 0
    rejected: int = 0
    unmatched: int = 0
    torque_clamps: int = 0
    position_clamps: int = 0
    safe_entries: int = 0
    recoveries: int = 0
    faults: int = 0
    no_reply: int = 0
    arms: int = 0
    arm_refusals: int = 0
    latches: int = 0
    guard_trips: int = 0
    foreign_session: int = 0  # commands from a controller session other than the armed one
    # ticks per state; every key exists from the start, so the status thread never sees the dict grow
    by_state: collections.Counter[str] = field(
        default_factory=lambda: collections.Counter(dict.fromkeys((s.value for s in BridgeState), 0)))


# ------------------------------------------------------------------------------------------- divergence guard
class Guard:
    """Trips when the measured motion diverges from anything the plan allows (the runaway of issue 16: a leg
    flailing in STAGING drove the boom 70 m backwards in 60 s).

    Per joint state: a joint speed over ``max_joint_speed_radps``, a boom speed along the course (yaw rate x
    parkour radius) over ``max_boom_speed_mps`` forward or ``max_reverse_speed_mps`` backward, each sustained for
    ``guard_persist_s`` (single noisy samples do not trip it); a joint angle outside ``hip_range_rad`` /
    ``knee_range_rad`` as long (a leg flailing at speeds that change sign too often to be sustained); the foot
    further than ``plan_margin_m`` outside the x range of every plan seen (not checked before a plan).  The boom and
    foot checks need ``kinematics`` (the parkour radius and the foot position) and boom encoders: NaN readings are not
    checked.
    """

    def __init__(self, safety: config.Safety, kinematics: RigKinematics | None = None) -> None:
        self.cfg = safety
        self.kin = kinematics
        self.radius_m = kinematics.boom.parkour_radius_m if kinematics is not None else math.nan
        self.persist_ns = round(safety.guard_persist_s * 1e9)
        self._since: dict[str, int] = {}
        self.plan_x: tuple[float, float] | None = None  # the x range of every plan seen (m)
        self.foot_x_m = math.nan

    def on_plan(self, plan: m.Plan) -> None:
        """Widen the plan x range by this plan's take-off and landing points."""
        xs = [plan.start_x_m] + [x for j in plan.jumps for x in (j.x_takeoff_m, j.x_land_m)]
        xs = [x for x in xs if math.isfinite(x)]
        if not xs:
            return
        lo, hi = min(xs), max(xs)
        if self.plan_x is not None:
            lo, hi = min(lo, self.plan_x[0]), max(hi, self.plan_x[1])
        self.plan_x = (lo, hi)

    def reset(self) -> None:
        """Forget the sustained excursions (after an arm)."""
        self._since.clear()

    def _sustained(self, name: str, over: bool, now_ns: int) -> bool:
        if not over:
            self._since.pop(name, None)
            return False
        since = self._since.setdefault(name, now_ns)
        return now_ns - since >= self.persist_ns

    def check(self, s: m.JointState) -> str | None:
        """The reason the guard trips on joint state ``s``, or None."""
        c, now = self.cfg, s.stamp_ns
        for name, v in (("hip", s.hip_vel_radps), ("knee", s.knee_vel_radps)):
            if self._sustained(name, abs(v) > c.max_joint_speed_radps, now):
                return (f"{name} joint speed {v:+.1f} rad/s beyond {c.max_joint_speed_radps} rad/s for "
                        f"{(now - self._since[name]) * 1e-9:.3f} s")
        for name, q, (lo, hi) in (("hip", s.hip_pos_rad, c.hip_range_rad), ("knee", s.knee_pos_rad, c.knee_range_rad)):
            if self._sustained(f"{name}_range", math.isfinite(q) and not lo <= q <= hi, now):
                return (f"{name} at {q:+.2f} rad, outside its range {lo:g} to {hi:g} rad for "
                        f"{(now - self._since[f'{name}_range']) * 1e-9:.3f} s")
        boom_mps = s.yaw_vel_radps * self.radius_m
        if self._sustained("forward", boom_mps > c.max_boom_speed_mps, now):
            return f"boom speed {boom_mps:+.2f} m/s beyond {c.max_boom_speed_mps} m/s forward"
        if self._sustained("reverse", boom_mps < -c.max_reverse_speed_mps, now):
            return (f"boom running backwards at {-boom_mps:.2f} m/s (limit {c.max_reverse_speed_mps} m/s) for "
                    f"{(now - self._since['reverse']) * 1e-9:.3f} s")
        if self.kin is not None and self.plan_x is not None:
            x = self.kin.cylinder_pose(s.pitch_pos_rad, s.yaw_pos_rad, s.hip_pos_rad, s.knee_pos_rad).foot_x_m
            self.foot_x_m = x
            lo, hi = self.plan_x
            off = max(lo - x, x - hi)
            if self._sustained("plan", off > c.plan_margin_m, now):
                return (f"foot at x = {x:.2f} m, {off:.2f} m outside every plan (x {lo:.2f} to {hi:.2f} m, "
                        f"margin {c.plan_margin_m} m)")
        return None


@dataclass(frozen=True)
class _Measured:
    q_rad: float
    qd_radps: float


class BridgeCore:
    """The bridge's decisions.  Per tick: :meth:`step` (commands to send), then :meth:`on_replies`.

    :param servos: the ``[servos]`` config (ids, gear ratios, limits, staleness, safe mode).
    :param encoders: where the boom angles come from.
    :param period_ns: tick period (sim time in lockstep, wall time in real time), ns.
    :param safety: the ``[safety]`` config (latch triggers, guard limits); its defaults if None.
    :param kinematics: the rig's kinematics, for the guard's foot-outside-every-plan check (off if None).
    """

    def __init__(self, servos: config.Servos, encoders: EncoderSource, period_ns: int,
                 safety: config.Safety | None = None, kinematics: RigKinematics | None = None) -> None:
        self.cfg = servos
        self.safety = safety or config.Safety()
        self.guard = Guard(self.safety, kinematics)
        self.armed = False
        self.latch_reason = "not armed yet"
        self._session: str | None = None  # the controller session the arm holds for (None: the next to command)
        self._safe_entry_ns: collections.deque[int] = collections.deque()
        self._pending: list[Event] = []  # events raised between ticks (arm, latch), sent with the next step
        self._arms_honoured: collections.deque[tuple[str, int]] = collections.deque(maxlen=64)  # (operator, stamp)
        self.encoders = encoders
        self.period_ns = period_ns
        self.maps = {name: JointUnits.from_config(getattr(servos, name)) for name in SERVO_NAMES}
        self.staleness_ns = round(servos.command_staleness_s * 1e9)
        self.state = BridgeState.IDLE
        self.counters = Counters()
        self.controller_alive = False
        self._command: m.JointCommand | None = None
        self._command_stamp_ns = 0
        self._safe_since_ns = 0
        self._stamps: dict[int, int] = {}
        self._stamp_order: collections.deque[int] = collections.deque()
        self._seq = 0
        self._measured: dict[str, _Measured] = {}
        self._clamped_last_tick = False
        self._clamps_this_tick = 0
        self.modes = dict.fromkeys(SERVO_NAMES, -1)  # the servos' last reported modes (for the events)

    # ---------------------------------------------------------------------------------- inputs
    def on_controller_alive(self, alive: bool) -> None:
        """The controller's liveliness token appeared (True) or went away (False: latched, a restart needs an arm)."""
        if self.controller_alive and not alive:
            self.latch("controller liveliness token gone: a restarted controller needs a new arm")
            # its last command is never used again: an arm without a session binds to the next controller to
            # command (not the dead one's session), and a lockstep bridge waits for the new one's first command
            self._command = None
        self.controller_alive = alive

    def on_arm(self, req: m.ArmRequest) -> Event:
        """An operator's arm (or disarm) request; the event says what came of it (the caller publishes it)."""
        if req.disarm:
            if not self.armed:
                return Event("latched", f"disarm by {req.operator}: was not armed ({self.latch_reason})")
            self.latch(f"disarmed by {req.operator}: {req.reason}")
            return self._pending.pop()
        if self.state is BridgeState.FAULTED:
            self.counters.arm_refusals += 1
            return Event("arm_refused", "servo fault latched: restart the bridge")
        key = (req.operator, req.stamp_ns)  # stamp 0: unstamped (in-process tools), never taken for a repeat
        if req.stamp_ns and key in self._arms_honoured:  # a repeat of a request honoured (re-sent until answered)
            if self.armed:
                return Event("armed", f"armed by {req.operator} (a repeat of the request honoured): {req.reason}")
            self.counters.arm_refusals += 1
            return Event("arm_refused", f"a late repeat of {req.operator}'s arm request honoured before the latch "
                                        f"({self.latch_reason}): a new arm is needed")
        self._arms_honoured.append(key)
        session = req.controller_session or (self._command.session if self._command is not None else None)
        self.armed, self._session = True, session
        self.latch_reason = ""
        self._safe_entry_ns.clear()
        self.guard.reset()
        self.counters.arms += 1
        who = f"controller session {session!r}" if session else "the next controller to command"
        return Event("armed", f"armed by {req.operator} for {who}: {req.reason}")

    def on_plan(self, plan: m.Plan) -> None:
        """A plan on the bus: the guard's foot check allows its x range."""
        self.guard.on_plan(plan)

    def latch(self, reason: str) -> None:
        """Disarm: hold the safe state until a new arm (raises a ``latched`` event once)."""
        if not self.armed:
            return
        self.armed = False
        self.latch_reason = reason
        self.counters.latches += 1
        self._pending.append(Event("latched", reason))

    def on_command(self, cmd: m.JointCommand) -> bool:
        """Take a controller command; False (and counted) if it is rejected or answers no known state."""
        targets = (cmd.hip, cmd.knee)
        if any(t.kp_nm_per_rad < 0 or t.kd_nms_per_rad < 0 for t in targets):
            self.counters.rejected += 1
            return False
        if self.armed and self._session is not None and cmd.session != self._session:
            self.counters.foreign_session += 1
            self.latch(f"a command from controller session {cmd.session!r}, armed for {self._session!r}: "
                       "a new controller needs a new arm")
            return False
        if self.armed and self._session is None:
            self._session = cmd.session
        stamp = self._stamps.get(cmd.source_seq)
        if stamp is None or (self._command is not None and cmd.source_seq < self._command.source_seq):
            self.counters.unmatched += 1
            return False
        self._command, self._command_stamp_ns = cmd, stamp
        self.counters.commands += 1
        return True

    @property
    def command_source_seq(self) -> int:
        """``source_seq`` of the command in use (-1 before the first)."""
        return -1 if self._command is None else self._command.source_seq

    # ---------------------------------------------------------------------------------- decisions
    def step(self, now_ns: int) -> tuple[dict[str, ServoCommand], list[Event]]:
        """The commands for the tick starting at ``now_ns``, and the events the decision raised."""
        events, self._pending = self._pending, []
        events += self._transition(now_ns)
        self.counters.by_state[self.state.value] += 1
        if self.state is BridgeState.ACTIVE:
            commands = self._active_commands()
            clamped = self._clamps_this_tick > 0
            if clamped and not self._clamped_last_tick:
                events.append(Event("clamp", f"command clamped (torque {self.counters.torque_clamps}, "
                                             f"position {self.counters.position_clamps} so far)"))
            self._clamped_last_tick = clamped
        elif self.state is BridgeState.IDLE:
            commands = dict.fromkeys(SERVO_NAMES, STOP)
        else:
            commands = self._safe_commands()
        return commands, events

    def _fresh(self, now_ns: int) -> bool:
        """The command will still be within the staleness limit at the next tick."""
        return self._command is not None and now_ns + self.period_ns - self._command_stamp_ns <= self.staleness_ns

    def _transition(self, now_ns: int) -> list[Event]:
        fresh = self._fresh(now_ns)
        if self.state is BridgeState.ACTIVE and not (fresh and self.controller_alive and self.armed):
            why = (self._why_not_fresh(now_ns) if self.controller_alive and self.armed else
                   "controller liveliness token gone" if not self.controller_alive else f"latched: {self.latch_reason}")
            return self._enter_safe(now_ns, why)
        go = fresh and self.controller_alive and self.armed
        if self.state is BridgeState.IDLE and go:
            self.state = BridgeState.ACTIVE
        elif self.state is BridgeState.SAFE and go and self._command_stamp_ns >= self._safe_since_ns:
            self.state = BridgeState.ACTIVE
            self.counters.recoveries += 1
            return [Event("recovered", f"fresh command answering state {self.command_source_seq}")]
        return []

    def _why_not_fresh(self, now_ns: int) -> str:
        age_ms = (now_ns - self._command_stamp_ns) * 1e-6
        return (f"command stale: it answers state {self.command_source_seq}, {age_ms:.1f} ms old "
                f"(limit {self.staleness_ns * 1e-6:.1f} ms incl. one {self.period_ns * 1e-6:.1f} ms tick)")

    def _enter_safe(self, now_ns: int, reason: str) -> list[Event]:
        """ACTIVE -> SAFE; the entry that makes ``safety.max_safe_entries`` within the window also latches."""
        self.state = BridgeState.SAFE
        self._safe_since_ns = now_ns
        self.counters.safe_entries += 1
        window = self._safe_entry_ns
        window.append(now_ns)
        while window and now_ns - window[0] > round(self.safety.safe_entry_window_s * 1e9):
            window.popleft()
        if len(window) >= self.safety.max_safe_entries:
            self.latch(f"{len(window)} safe-state entries within {self.safety.safe_entry_window_s:g} s "
                       f"(limit {self.safety.max_safe_entries})")
        events, self._pending = self._pending, []
        return [*events, Event("safe_state", reason)]

    def _torque_command(self, name: str, joint_nm: float) -> ServoCommand:
        lim = self.cfg.torque_limit_nm
        if not abs(joint_nm) <= lim:  # over the limit, or NaN from an overflowing command (inf - inf)
            joint_nm = 0.0 if math.isnan(joint_nm) else math.copysign(lim, joint_nm)
            self.counters.torque_clamps += 1
            self._clamps_this_tick += 1
        jm = self.maps[name]
        return ServoCommand(stop=False, torque_nm=jm.servo_torque(joint_nm), max_torque_nm=lim / jm.gear_ratio)

    def _active_commands(self) -> dict[str, ServoCommand]:
        assert self._command is not None
        self._clamps_this_tick = 0
        lo, hi = self.cfg.position_limits_rad
        out = {}
        for name, target in zip(SERVO_NAMES, (self._command.hip, self._command.knee)):
            q_des = min(max(target.q_des_rad, lo), hi)
            if q_des != target.q_des_rad:
                self.counters.position_clamps += 1
                self._clamps_this_tick += 1
            meas = self._measured[name]
            tau = (target if q_des == target.q_des_rad else dataclasses.replace(target, q_des_rad=q_des)).torque_nm(
                meas.q_rad, meas.qd_radps)
            cmd = self._torque_command(name, tau)  # counts a clamp of the PD torque at the last measured state
            if self.cfg.pd_in == "servo":
                cmd = self._servo_pd_command(name, target, q_des, cmd.max_torque_nm)
            out[name] = cmd
        return out

    def _servo_pd_command(self, name: str, target: m.JointTarget, q_des: float, max_torque_nm: float
                          ) -> ServoCommand:
        """The PD targets and gains for the servo's own position loop (``servos.pd_in = "servo"``)."""
        jm, cfg = self.maps[name], self.cfg
        lim = cfg.torque_limit_nm
        ff = min(max(target.tau_ff_nm, -lim), lim)
        return ServoCommand(stop=False, torque_nm=jm.servo_torque(ff), max_torque_nm=max_torque_nm,
                            position_rev=jm.servo_rev(q_des), velocity_rps=jm.servo_rps(target.qd_des_radps),
                            kp_scale=jm.gain_scale(target.kp_nm_per_rad, cfg.pid_kp_nm_per_rev),
                            kd_scale=jm.gain_scale(target.kd_nms_per_rad, cfg.pid_kd_nms_per_rev))

    def _safe_commands(self) -> dict[str, ServoCommand]:
        if self.cfg.safe_mode == "stop":
            return dict.fromkeys(SERVO_NAMES, STOP)
        self._clamps_this_tick = 0
        if self.cfg.pd_in == "servo":  # damping in the servo's own loop: zero-velocity target, no position term
            return {name: ServoCommand(stop=False, max_torque_nm=self.cfg.torque_limit_nm / jm.gear_ratio,
                                       kd_scale=jm.gain_scale(self.cfg.damping_kd, self.cfg.pid_kd_nms_per_rev))
                    for name, jm in self.maps.items()}
        return {name: self._torque_command(name, -self.cfg.damping_kd * self._measured[name].qd_radps)
                for name in SERVO_NAMES}

    # ---------------------------------------------------------------------------------- feedback
    def on_replies(self, replies: Mapping[str, ServoReply] | None, stamp_ns: int
                   ) -> tuple[m.JointState | None, list[Event]]:
        """This tick's servo replies (None: a servo did not answer in time) -> the joint state and events."""
        if replies is None or not all(name in replies and replies[name].complete for name in SERVO_NAMES):
            self.counters.no_reply += 1
            if self.state is BridgeState.ACTIVE:
                return None, self._enter_safe(stamp_ns, "no complete reply from both servos")
            return None, []
        events = self._check_faults(replies)
        state = self._joint_state(replies, stamp_ns)
        self.modes = {"hip": state.hip_mode, "knee": state.knee_mode}
        self._remember(state.seq, stamp_ns)
        if self.armed:
            trip = self.guard.check(state)
            if trip is not None:
                self.counters.guard_trips += 1
                self.latch(f"divergence guard: {trip}")
                events += self._pending
                self._pending = []
        return state, events

    def on_startup_replies(self, replies: Mapping[str, ServoReply]) -> str:
        """The replies to a start-up stop cycle: '' when both servos report STOPPED without fault, else what is
        wrong (the bridge stops them again until they do)."""
        self.modes = {name: r.mode for name, r in replies.items()}
        return ", ".join(f"{name} mode {r.mode} fault {r.fault}" for name, r in replies.items()
                         if r.mode != Mode.STOPPED or r.fault != 0)

    def event_message(self, ev: Event, stamp_ns: int, seq: int, source: str) -> m.SafetyEvent:
        """``ev`` as the bus message, with the safe state and the servos' last modes."""
        return m.SafetyEvent(stamp_ns=stamp_ns, seq=seq, source=source, kind=ev.kind, reason=ev.reason,
                             safe_state=self.cfg.safe_mode, hip_mode=self.modes["hip"], knee_mode=self.modes["knee"])

    def _check_faults(self, replies: Mapping[str, ServoReply]) -> list[Event]:
        if self.state is BridgeState.FAULTED:
            return []
        bad = [f"{name} (id {getattr(self.cfg, name).id}) mode {r.mode} "
               f"{'watchdog timeout' if r.mode == Mode.TIMEOUT else f'fault {r.fault}'}"
               for name, r in replies.items() if r.mode in FAULT_MODES]
        if not bad:
            return []
        self.state = BridgeState.FAULTED
        self.counters.faults += 1
        return [Event("fault", "; ".join(bad))]

    def _joint_state(self, replies: Mapping[str, ServoReply], stamp_ns: int) -> m.JointState:
        joints = {}
        for name in SERVO_NAMES:
            r, jm = replies[name], self.maps[name]
            joints[name] = (jm.joint_rad(r.position_rev), jm.joint_radps(r.velocity_rps), jm.joint_torque(r.torque_nm))
            self._measured[name] = _Measured(joints[name][0], joints[name][1])
        boom = self.encoders.read(replies)
        seq, self._seq = self._seq, self._seq + 1
        (hq, hv, ht), (kq, kv, kt) = joints["hip"], joints["knee"]
        return m.JointState(stamp_ns=stamp_ns, seq=seq, hip_pos_rad=hq, hip_vel_radps=hv, hip_tau_nm=ht,
                            knee_pos_rad=kq, knee_vel_radps=kv, knee_tau_nm=kt, pitch_pos_rad=boom.pitch_rad,
                            yaw_pos_rad=boom.yaw_rad, pitch_vel_radps=boom.pitch_vel_radps,
                            yaw_vel_radps=boom.yaw_vel_radps, hip_mode=replies["hip"].mode,
                            knee_mode=replies["knee"].mode, hip_fault=replies["hip"].fault,
                            knee_fault=replies["knee"].fault)

    def _remember(self, seq: int, stamp_ns: int) -> None:
        self._stamps[seq] = stamp_ns
        self._stamp_order.append(seq)
        while len(self._stamp_order) > SEQ_HISTORY:
            self._stamps.pop(self._stamp_order.popleft(), None)

    # ---------------------------------------------------------------------------------- status
    def info(self) -> dict[str, float]:
        """Counters and state for the status queryable."""
        c = self.counters
        out = {k: float(getattr(c, k)) for k in ("commands", "rejected", "unmatched", "torque_clamps",
                                                  "position_clamps", "safe_entries", "recoveries", "faults",
                                                  "no_reply", "arms", "arm_refusals", "latches", "guard_trips",
                                                  "foreign_session")}
        out["armed"] = float(self.armed)
        out.update({f"ticks_{k}": float(v) for k, v in c.by_state.items()})
        out["state_" + self.state.value] = 1.0
        out["controller_alive"] = float(self.controller_alive)
        return out
