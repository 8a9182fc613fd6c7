""":class:`FakeServos`: both servos in-process, a :class:`~.servo_transport.ServoTransport` for fast tests (no bus,
no router), with fault injection: a fault code on a servo, a servo that stops answering, a late answer.

Each servo is a deterministic moteus-like model, servo side:

- a stop command: mode STOPPED, no torque, the rotor at rest; it clears a fault and a watchdog timeout (a fault
  injected with ``sticky=True`` stays, as a hardware fault would);
- a position command: mode POSITION, torque = feedforward + kp * kp_scale * (target - position) + kd * kd_scale *
  (velocity target - velocity) (no position term for a NaN target), clamped to ``max_torque_nm``; the velocity
  integrates torque / ``inertia_kgm2`` and the position integrates the velocity over ``period_s`` per cycle;
- the watchdog: a servo in POSITION mode left longer than ``servos.watchdog_timeout_s`` without a command (see
  :meth:`FakeServos.advance`) enters TIMEOUT and ignores position commands until a stop;
- FAULT (injected): position commands are ignored, no torque, the fault code in every reply.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

from moteus.protocol import Mode, Register

from services.motor_bridge.core import SERVO_NAMES, EncoderSource, ServoCommand, ServoReply
from services.motor_bridge.servo_transport import Bound, Commands, Replies
from shared.config import Servos

TAU = 2.0 * math.pi


@dataclass
class FakeServo:
    """One servo's model state and injected faults."""

    id: int
    position_rev: float = 0.0
    velocity_rps: float = 0.0
    torque_nm: float = 0.0
    mode: int = int(Mode.STOPPED)
    fault: int = 0
    since_command_s: float = 0.0  # time since the last position command (the watchdog's clock)
    sticky_fault: bool = False
    silent: bool = False  # answers no cycle
    extra: dict[int, float] = field(default_factory=dict)  # further registers queried (boom encoders)

    def values(self) -> dict[int, float]:
        return {Register.MODE: self.mode, Register.POSITION: self.position_rev, Register.VELOCITY: self.velocity_rps,
                Register.TORQUE: self.torque_nm, Register.FAULT: self.fault, **self.extra}


class FakeServos:
    """Both servos of ``servos`` in-process; ``sent`` keeps every cycle's commands in order.

    :param period_s: model time per cycle.
    :param encoders: its query registers are answered with 0.0 (an aux encoder at rest); None: none.
    :param inertia_kgm2: rotor-side inertia of each servo's load.
    """

    def __init__(self, servos: Servos, period_s: float, encoders: EncoderSource | None = None,
                 inertia_kgm2: float = 0.01) -> None:
        if not (period_s > 0 and inertia_kgm2 > 0):
            raise ValueError(f"period_s {period_s!r} and inertia_kgm2 {inertia_kgm2!r} must be > 0")
        self.cfg, self.period_s, self.inertia_kgm2 = servos, period_s, inertia_kgm2
        self.ids = {name: getattr(servos, name).id for name in SERVO_NAMES}
        self.servo = {name: FakeServo(self.ids[name], extra=dict.fromkeys(
            encoders.query_registers(name) if encoders else (), 0.0)) for name in SERVO_NAMES}
        self.sent: list[Commands] = []
        self.late_s = 0.0  # every answer comes this much wall time late (a bound shorter than it times out)
        self.cycles = 0
        self.closed = False

    # ------------------------------------------------------------------------------ fault injection
    def inject_fault(self, name: str, code: int, sticky: bool = False) -> None:
        """Servo ``name`` reports FAULT with ``code`` from now on (until a stop, or for good if ``sticky``)."""
        s = self.servo[name]
        s.mode, s.fault, s.torque_nm, s.sticky_fault = int(Mode.FAULT), code, 0.0, sticky

    def silence(self, name: str, silent: bool = True) -> None:
        """Servo ``name`` stops (or resumes) answering; a cycle without its answer returns None."""
        self.servo[name].silent = silent

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` pass without a cycle (a stalled bridge): each servo keeps its last torque, the watchdog runs."""
        for s in self.servo.values():
            self._integrate(s, dt_s)

    # ------------------------------------------------------------------------------ ServoTransport
    async def cycle(self, commands: Commands, bound: Bound) -> Replies | None:
        self.sent.append(dict(commands))
        try:
            return await bound(self._answer(commands))  # type: ignore[no-any-return]
        except TimeoutError:
            return None

    def info(self) -> dict[str, float]:
        return {"cycles": float(self.cycles)}

    def dropped_bad(self) -> int:
        return 0

    def close(self) -> None:
        self.closed = True

    # ------------------------------------------------------------------------------ the model
    async def _answer(self, commands: Commands) -> Replies | None:
        if self.late_s > 0:
            await asyncio.sleep(self.late_s)  # the answer's latency (the caller's bound decides if it is too late)
        for name in SERVO_NAMES:
            s = self.servo[name]
            self._apply(s, commands[name])
            self._integrate(s, self.period_s)
        self.cycles += 1
        if any(s.silent for s in self.servo.values()):
            return None
        return {name: ServoReply.from_values(s.values()) for name, s in self.servo.items()}

    def _apply(self, s: FakeServo, cmd: ServoCommand) -> None:
        if cmd.stop:
            if not s.sticky_fault:
                s.mode, s.fault = int(Mode.STOPPED), 0
            s.torque_nm = s.velocity_rps = 0.0
            return
        if s.mode in (int(Mode.FAULT), int(Mode.TIMEOUT)):
            return  # ignored until a stop
        s.mode, s.since_command_s = int(Mode.POSITION), 0.0
        pos_term = 0.0 if math.isnan(cmd.position_rev) else (
            self.cfg.pid_kp_nm_per_rev * cmd.kp_scale * (cmd.position_rev - s.position_rev))
        nm = cmd.torque_nm + pos_term + self.cfg.pid_kd_nms_per_rev * cmd.kd_scale * (cmd.velocity_rps - s.velocity_rps)
        s.torque_nm = min(max(nm, -cmd.max_torque_nm), cmd.max_torque_nm)

    def _integrate(self, s: FakeServo, dt_s: float) -> None:
        if s.mode != int(Mode.POSITION):
            return
        s.since_command_s += dt_s
        if s.since_command_s > self.cfg.watchdog_timeout_s:
            s.mode, s.torque_nm = int(Mode.TIMEOUT), 0.0
            return
        s.velocity_rps += s.torque_nm / self.inertia_kgm2 / TAU * dt_s
        s.position_rev += s.velocity_rps * dt_s
