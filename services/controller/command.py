"""What the core sends: the command (PD targets + feedforward per joint, limited to the servos' torque limit) and
its events."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from services.controller.leg import finite, toward
from services.controller.plans import ReplanAsk
from shared.messages import JointTarget


@dataclass(frozen=True, slots=True)
class Command:
    """Per-joint PD target + feedforward, and the torque it gives at the measured state.

    ``tau_*_nm`` is the resulting torque before the limit (NaN when the measurement is unusable);
    the targets are already limited (``clipped`` says whether that changed anything).
    """

    hip: JointTarget
    knee: JointTarget
    state: str
    jump: int
    tau_hip_nm: float
    tau_knee_nm: float
    clipped: bool
    replan: ReplanAsk | None = None


@dataclass(frozen=True, slots=True)
class Event:
    """A transition or notable happening, with the values that triggered it and a detail word.

    Names: :class:`~shared.messages.ControllerEventName`; ``jump`` is k after the event.  A ``transition`` carries
    r, theta, foot speed and measured torques, on entry to EXERTION also v_des, v_real, force, stroke (detail: the
    speed's source, ``plan`` or ``feedback``), on entry to TOUCHDOWN the threshold and ``placement_deg`` (detail:
    the rule); ``hold`` (detail: the reason) and ``resume``; ``stop``; ``torque_clip`` (first tick of a clipping
    episode); ``plan_adopted``/``_ignored``/``_rejected``; ``replan_request``/``_timeout``; ``takeoff_drift``.
    """

    event: str
    from_state: str
    to_state: str
    jump: int
    values: dict[str, float] = field(default_factory=dict)
    detail: str = ""


class ClipEpisodes:
    """Counts the commands the torque limit changed; a clipping episode's first tick is worth an event."""

    def __init__(self, limit_nm: float) -> None:
        self.limit_nm = limit_nm
        self.total = 0
        self._clipping = False

    def count(self, cmd: Command) -> dict[str, float] | None:
        """The event values when ``cmd`` starts a clipping episode, else None."""
        first = cmd.clipped and not self._clipping
        self.total += cmd.clipped
        self._clipping = cmd.clipped
        return {"hip_tau_nm": cmd.tau_hip_nm, "knee_tau_nm": cmd.tau_knee_nm, "limit_nm": self.limit_nm,
                "count": float(self.total)} if first else None


def flipped(t: JointTarget, q: float, qd: float) -> JointTarget:
    """The target whose PD torque at ``(q, qd)`` is ``t``'s negated, with the same (non-negative) gains: targets
    mirrored about the measured state, feedforward negated (``control.fault_flip_torque``: an injected runaway)."""
    return JointTarget(2.0 * q - t.q_des_rad, 2.0 * qd - t.qd_des_radps, t.kp_nm_per_rad, t.kd_nms_per_rad,
                       -t.tau_ff_nm)


def limited_command(label: str, jump: int, hip: JointTarget, knee: JointTarget, *, q: tuple[float, float],
                    qd: tuple[float, float], limit_nm: float, fold: bool = True, flip: bool = False) -> Command:
    """The command of ``hip`` and ``knee`` at the measured joint angles ``q`` and velocities ``qd``, each torque
    limited to ``limit_nm`` by moving the feedforward so that PD + feedforward equals the limit at this sample.

    ``fold`` False (``servos.pd_in = "servo"``: the PD runs in the servo and moves on from this sample, so a moved
    feedforward would stay on as a bias): the servo's own ``maximum_torque`` limits and the clip is only counted.
    ``flip`` (fault injection only): both torques negated at this sample (:func:`flipped`), a runaway loop.
    """
    if flip and all(map(math.isfinite, (*q, *qd))):
        hip, knee = flipped(hip, q[0], qd[0]), flipped(knee, q[1], qd[1])
    th, tk = hip.torque_nm(q[0], qd[0]), knee.torque_nm(q[1], qd[1])
    clipped = False
    if abs(th) > limit_nm:  # False for NaN: an unusable measurement has nothing to limit against
        hip = dataclasses.replace(hip, tau_ff_nm=hip.tau_ff_nm + ((math.copysign(limit_nm, th) - th) if fold else 0.0))
        clipped = True
    if abs(tk) > limit_nm:
        knee = dataclasses.replace(knee, tau_ff_nm=knee.tau_ff_nm + ((math.copysign(limit_nm, tk) - tk) if fold
                                                                     else 0.0))
        clipped = True
    return Command(hip, knee, label, jump, th, tk, clipped)


class TargetRamp:
    """A PD target that moves toward its goal at <= ``rate_radps`` per joint from the joint angles it starts at
    (``control.target_slew``); :meth:`restart` at each state entry."""

    def __init__(self, rate_radps: float) -> None:
        self._rate = rate_radps
        self._ramp: tuple[float, float] | None = None
        self._t = 0.0

    def restart(self) -> None:
        self._ramp = None

    def step(self, t_s: float, goal: tuple[float, float], q: tuple[float, float]) -> tuple[float, float]:
        """The target at ``t_s`` on its way to ``goal`` (the goal itself while ``q`` is unusable at the start)."""
        if not finite(*q):
            return goal
        if self._ramp is None:
            self._ramp = q
            self._t = t_s
        step = self._rate * max(0.0, t_s - self._t)
        self._t = t_s
        self._ramp = (toward(self._ramp[0], goal[0], step), toward(self._ramp[1], goal[1], step))
        return self._ramp
