"""The controller's pure core: the thesis' extended state machine (ROBOT_FACTS §6-§9), as parts.

No I/O, no clock, no globals: :meth:`ControllerCore.step` takes one :class:`Inputs` (the joint values of one
estimate, plus what the shell knows about freshness, stop requests and new plans) and returns one
:class:`~services.controller.command.Command` and a list of :class:`Event`.  Every gain, target, threshold and
limit comes from the robot config.  The parts: :mod:`.leg` (the polar leg state, from the raw joint values of
each tick, so a replay of recorded joint values reproduces the rig's commands exactly), :mod:`.plans` (plan
adoption, replan requests), :mod:`.launch` (launch speed and exertion force, ``tau = J(q)^T F``),
:mod:`.placement` (flight foot placement), :mod:`.touchdown` (the rule that saw a landing) and :mod:`.command`
(torque limit, target slew, the events: :class:`~services.controller.command.Event`), :mod:`.gates` (the hold
check).  Targets are set on entry to a state; the jump index k goes up on entry to FLIGHT; speed thresholds are
strict (``<``), radius/angle windows inclusive.  Units: Nm, rad unless a name says ``_deg``, m, m/s, s.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from services.controller import resume
from services.controller.command import ClipEpisodes, Command, Event, TargetRamp, limited_command
from services.controller.gates import AlignTimer, hold_reason, standing
from services.controller.launch import Launcher, LaunchTable
from services.controller.leg import LegSample, checked_targets, finite, leg_sample
from services.controller.placement import FootPlacement
from services.controller.plans import Jump, Offer, PlanBook, ReplanAsk
from services.controller.touchdown import TouchdownRules
from shared.config import RobotConfig, StateGains
from shared.kinematics import LegGeometry, leg_ik
from shared.messages import HOLD_LABEL, FootState, JointTarget, Plan
from shared.messages import ControllerEventName as Ev
from shared.messages import ControllerState as State

__all__ = ["HOLD_LABEL", "Command", "ControllerCore", "Event", "FootPlacement", "Inputs", "LaunchTable",
           "LegSample", "ReplanAsk", "State", "inputs_from_estimate", "leg_sample"]

NAN = float("nan")


@dataclass(frozen=True, slots=True)
class Inputs:
    """One tick of input: the controller's part of one estimate (:func:`inputs_from_estimate`; a replay of recorded
    joint values fills the joint fields only), and what the shell knows about freshness, stops and new plans."""

    t_s: float  # time of this tick (monotonic or log time, s); only the replan deadline and ramps use it
    hip_pos_rad: float  # joint angles (joint side), velocities (rad/s), measured torques (Nm), boom yaw (rad)
    knee_pos_rad: float
    hip_vel_radps: float
    knee_vel_radps: float
    hip_tau_nm: float
    knee_tau_nm: float
    yaw_pos_rad: float
    foot_x_m: float = NAN  # the estimator's foot and hip in the parkour frame (m): replan, resume, placement
    foot_z_m: float = NAN
    hip_x_m: float = NAN
    hip_z_m: float = NAN
    foot_vx_mps: float = NAN  # the foot's velocity there (m/s): standing launch, descent touchdown rule
    foot_vz_mps: float = NAN
    valid: bool = True  # False when the estimator marked the sample invalid
    age_s: float = 0.0  # age of the sample when this tick runs, measured by the shell (s)
    stop: bool = False  # a stop request arrived (latched by the core)
    plan: Plan | None = None  # a Plan that arrived since the last tick


def inputs_from_estimate(fs: FootState, t_s: float, *, age_s: float = 0.0, stop: bool = False,
                         plan: Plan | None = None) -> Inputs:
    """The core's tick input from one estimator output ``fs``, at time ``t_s`` (s)."""
    return Inputs(t_s, fs.hip_pos_rad, fs.knee_pos_rad, fs.hip_vel_radps, fs.knee_vel_radps, fs.hip_tau_nm,
                  fs.knee_tau_nm, fs.yaw_pos_rad, foot_x_m=fs.foot_x_m, foot_z_m=fs.foot_z_m, hip_x_m=fs.hip_x_m,
                  hip_z_m=fs.hip_z_m, foot_vx_mps=fs.vx_mps, foot_vz_mps=fs.vz_mps, valid=fs.valid, age_s=age_s,
                  stop=stop, plan=plan)


class ControllerCore:
    """The state machine.  Construct with the robot config; feed :meth:`step` once per tick.

    Plans (:class:`~services.controller.plans.PlanBook`): while a replan is pending the launch waits; on timeout
    the old plan stays.

    :param robot: the robot config (``control.feedback`` and ``control.backflip`` choose the modes).
    :param plan: an initial plan (else the first Plan passed in :class:`Inputs` is adopted).
    """

    def __init__(self, robot: RobotConfig, plan: Plan | None = None) -> None:
        self.robot = robot
        self._leg = LegGeometry.from_config(robot.geometry)
        self._tr = robot.triggers
        self._gains: dict[State, StateGains] = {s: getattr(robot.states, s.name.lower()) for s in State}
        # TOUCHDOWN's gains after a climb (states.touchdown_climb), chosen once per landing at its entry
        td, climb = robot.states.touchdown, robot.states.touchdown_climb
        self._climb: tuple[StateGains, float] | None = (  # (gains, the rise from take-off that makes a climb, m)
            None if climb is None else (StateGains(climb.kp, climb.kd, td.r_m, td.theta_deg), climb.min_rise_m))
        self._touchdown_gains = td
        self._radius, flight_theta_deg = checked_targets(robot, self._leg)
        self._limit = robot.servos.torque_limit_nm
        self._launcher = Launcher(robot, self._radius[State.FLIGHT])
        self._plans = PlanBook(robot, flight_theta_deg)
        self._touchdown = TouchdownRules(robot.triggers)
        self.state = State.STAGING
        self.k = 0
        self._clips = ClipEpisodes(self._limit)
        self._target: tuple[float, float] | None = None
        self._force = (0.0, 0.0)
        self._align = AlignTimer(robot.triggers.align_timeout)
        self._placement: FootPlacement | None = None  # FLIGHT with control.placement
        slew = robot.control.target_slew
        self._ramp = TargetRamp(slew.rate_radps) if slew.enabled else None
        self._drift_ask = False  # the STAGING trigger found a drift this tick: step() sends the request
        self._stopped = False
        self._hold_reason = ""
        self._hold_q: tuple[float, float] | None = None
        self._last_q: tuple[float, float] | None = None
        self._events: list[Event] = []
        self._joining: Plan | None = None  # a fresh core's first plan, until the foot is at one of its take-offs
        self._join_refused = ""
        if plan is not None:
            self._offer_plan(plan, 0.0)

    # ------------------------------------------------------------------------------ public API
    @property
    def plan_id(self) -> int:
        """The id of the plan the core runs (-1: none yet)."""
        return self._plans.plan_id

    @property
    def n_jumps(self) -> int:
        """Jumps in the current plan (N)."""
        return len(self._plans.jumps)

    @property
    def pending_request(self) -> int | None:
        """The id of the replan request the core waits on (the launch waits for its answer), or None."""
        p = self._plans.pending
        return None if p is None else p.request_id

    @property
    def clip_count(self) -> int:
        """Ticks whose command the torque limit changed."""
        return self._clips.total

    @property
    def hold_reason(self) -> str:
        """Why the core holds its safe posture ('' when running): stop, invalid, stale, no_plan or numeric."""
        return self._hold_reason

    def snapshot(self) -> dict[str, float]:
        """Numbers for status and state queries (the hold reason is :attr:`hold_reason`)."""
        pending = self.pending_request
        return {"jump": float(self.k), "n_jumps": float(self.n_jumps), "plan_id": float(self.plan_id),
                "clip_count": float(self.clip_count), "replan_request_id": -1.0 if pending is None else float(pending)}

    def step(self, inp: Inputs) -> tuple[Command, list[Event]]:
        """Run one tick: returns the command for this tick and the events it produced."""
        events: list[Event] = []
        self._events = events
        if inp.plan is not None and self.plan_id < 0:  # a fresh core (a restarted controller): join where the foot is
            self._joining = inp.plan
        if self._joining is not None:
            self._join(inp)
        elif inp.plan is not None:
            self._offer_plan(inp.plan, inp.t_s)
        if inp.stop and not self._stopped:
            self._stopped = True
            self._event(Ev.STOP, HOLD_LABEL)
        late = self._plans.timed_out(inp.t_s)
        if late is not None:
            self._event(Ev.REPLAN_TIMEOUT, self.state.value, {"request_id": float(late.request_id)})
        reason = hold_reason((inp.hip_pos_rad, inp.knee_pos_rad, inp.hip_vel_radps, inp.knee_vel_radps,
                              inp.hip_tau_nm, inp.knee_tau_nm, inp.yaw_pos_rad), stopped=self._stopped,
                             valid=inp.valid, age_s=inp.age_s, staleness_s=self.robot.control.input_staleness_s,
                             has_plan=self.plan_id >= 0)
        if reason:
            return self._hold(reason, inp), events
        if self._hold_reason:
            self._event(Ev.RESUME, self.state.value, from_state=HOLD_LABEL)
            self._hold_reason = ""
            self._hold_q = None
        q1, q2 = inp.hip_pos_rad, inp.knee_pos_rad
        self._last_q = (q1, q2)
        leg = leg_sample(q1, q2, inp.hip_vel_radps, inp.knee_vel_radps, l1=self._leg.l1_m, l2=self._leg.l2_m)
        entered = self._transition(inp, leg)
        cmd = self._command(inp, leg)
        if not finite(cmd.tau_hip_nm, cmd.tau_knee_nm):  # a degenerate pose: never send a non-finite command
            return self._hold("numeric", inp), events
        drift_ask, self._drift_ask = self._drift_ask, False
        if self.robot.control.feedback == "replan" and (entered is State.STAGING or drift_ask):
            ask = self._plans.ask(self.k, inp.t_s, inp.foot_x_m, inp.foot_z_m, drift=drift_ask)
            if ask is not None:
                self._event(Ev.REPLAN_REQUEST, State.STAGING.value,
                            {"request_id": float(ask.request_id), "x_m": ask.x_m, "z_m": ask.z_m})
                cmd = dataclasses.replace(cmd, replan=ask)
        return cmd, events

    def _event(self, name: Ev, to_state: str, values: dict[str, float] | None = None, from_state: str | None = None,
               detail: str = "") -> None:
        self._events.append(Event(name.value, from_state or self.state.value, to_state, self.k, values or {}, detail))

    # ------------------------------------------------------------------------------ plans
    def _offer_plan(self, plan: Plan, t_s: float) -> None:
        values = {"plan_id": float(plan.plan_id), "first_jump": float(plan.first_jump)}
        verdict = self._plans.offer(plan, k=self.k, may_restart=self.k == 0 and self.state is State.STAGING,
                                    launching=self.state is State.EXERTION)
        if verdict is Offer.ADOPTED:
            if self.state is not State.EXERTION and self.state is not State.FLIGHT:
                self._set_target(self.state)
            values |= {"n_jumps": float(self.n_jumps), "t_s": t_s}
        self._event(Ev(verdict.value), self.state.value, values)

    def _join(self, inp: Inputs) -> None:
        """A fresh core's first plan: fly it from the jump the foot stands at (:func:`.resume.join`), or hold."""
        plan = self._joining
        assert plan is not None
        step, d = resume.join(plan, inp.valid, inp.foot_x_m, inp.foot_z_m, self.robot.control.resume_tol_m)
        if step in ("wait", "refuse"):
            if step == "refuse" and d.reason != self._join_refused:
                self._join_refused = d.reason
                self._event(Ev.RESUME_REFUSED, HOLD_LABEL, {"plan_id": float(plan.plan_id)}, detail=d.reason)
            return
        self._joining = None
        if step == "offer":
            self._offer_plan(plan, inp.t_s)
        elif step == "reject":
            self._event(Ev.PLAN_REJECTED, self.state.value, {"plan_id": float(plan.plan_id)})
        else:
            self._plans.resume(plan)
            self.k = d.next_jump
            self._set_target(self.state)
            self._event(Ev.PLAN_ADOPTED, self.state.value, {
                "plan_id": float(plan.plan_id), "first_jump": float(plan.first_jump), "n_jumps": float(self.n_jumps),
                "t_s": inp.t_s, "resumed_at_jump": float(d.next_jump)})

    # ------------------------------------------------------------------------------ safety
    def _hold(self, reason: str, inp: Inputs) -> Command:
        """Safe posture: REPOSITION gains at the current joint target, else where the leg is (or last was)."""
        if reason != self._hold_reason:
            self._event(Ev.HOLD, HOLD_LABEL, detail=reason)
            self._hold_reason = reason
        g = self.robot.states.reposition
        target = self._target if self.state is not State.EXERTION else None
        if target is None:
            if self._hold_q is None:
                here = (inp.hip_pos_rad, inp.knee_pos_rad)
                self._hold_q = here if reason != "invalid" and finite(*here) else self._last_q
            target = self._hold_q
        if target is None:  # nothing known yet: damping only
            return self._finish(HOLD_LABEL, (0.0, 0.0), (0.0, 0.0), inp, kp=(0.0, 0.0), kd=g.kd)
        return self._finish(HOLD_LABEL, target, (0.0, 0.0), inp, kp=g.kp, kd=g.kd)

    # ------------------------------------------------------------------------------ state machine
    def _set_target(self, state: State) -> None:
        """Joint target of ``state`` (not FLIGHT): its radius, at its configured angle or theta_s[k]."""
        theta = self._gains[state].theta_deg
        theta_deg = self._plans.theta_s_deg(self.k) if theta is None else theta
        self._target = leg_ik(self._radius[state], math.radians(theta_deg), self._leg)

    def _go(self, to: State, leg: LegSample, inp: Inputs, detail: str = "", **extra: float) -> State:
        self._event(Ev.TRANSITION, to.value, {"r_m": leg.r_m, "theta_deg": math.degrees(leg.theta_rad),
                                              "speed_mps": leg.speed_mps, "hip_tau_nm": inp.hip_tau_nm,
                                              "knee_tau_nm": inp.knee_tau_nm, **extra}, detail=detail)
        self.state = to
        self._align.reset()
        self._touchdown.start()
        if self._ramp is not None:  # a PD state's target ramps from where the leg is at its entry
            self._ramp.restart()
        return to

    def _transition(self, inp: Inputs, leg: LegSample) -> State | None:
        """Evaluate the current state's trigger on this sample; on a hit, enter the next state (returned)."""
        tr = self._tr
        st = self.state
        r = leg.r_m
        jumps = self._plans.jumps
        if st is State.STAGING:
            if (leg.speed_mps < tr.launch_speed_max_mps and tr.launch_r_min_m <= r <= tr.launch_r_max_m
                    and abs(math.degrees(leg.theta_rad) - self._plans.theta_s_deg(self.k)) <= tr.launch_theta_tol_deg
                    and self.k < len(jumps) and self._plans.pending is None
                    and standing(tr.standing_launch, inp.foot_vx_mps, inp.foot_vz_mps)):
                if self.robot.control.feedback == "replan" and self._drifted(inp):
                    self._drift_ask = True  # step() sends the request; the launch waits for its answer
                    return None
                return self._enter_exertion(leg, inp)
        elif st is State.EXERTION:
            if r >= tr.takeoff_r_m:
                j = jumps[self.k]
                self._target = leg_ik(self._radius[State.FLIGHT], j.theta_f_rad, self._leg)
                if self.robot.control.placement.enabled:
                    self._placement = FootPlacement(self.robot, inp.t_s, j.theta_f_rad, (j.x_land_m, j.z_land_m))
                self.k += 1
                return self._go(State.FLIGHT, leg, inp)
        elif st is State.FLIGHT:
            thr = jumps[self.k - 1].contact_threshold_nm
            rule = self._touchdown.check(leg, inp.hip_tau_nm, inp.knee_tau_nm, inp.foot_vz_mps, thr,
                                         hip_z_m=inp.hip_z_m)
            if rule is not None:
                self._set_target(State.TOUCHDOWN)
                self._touchdown_gains = self._landing_gains(jumps[self.k - 1])
                place, self._placement = self._placement, None
                extra = {} if place is None else {"placement_deg": place.offset_deg}
                return self._go(State.TOUCHDOWN, leg, inp, detail=rule.value, threshold_nm=thr, **extra)
        elif st is State.TOUCHDOWN:
            if r <= tr.landed_r_max_m and leg.speed_mps < tr.landed_speed_max_mps:
                self._set_target(State.REPOSITION)
                return self._go(State.REPOSITION, leg, inp)
        elif leg.speed_mps >= tr.align_speed_max_mps:  # REPOSITION, still moving
            self._align.reset()
        elif (abs(math.degrees(leg.theta_rad) - self._plans.theta_s_deg(self.k)) <= tr.align_theta_tol_deg
              or self._align.expired(inp.t_s)):
            self._set_target(State.STAGING)
            jump = self._plans.jumps[self.k] if 0 < self.k < self.n_jumps else None
            self._launcher.staged(jump, self.k, inp.yaw_pos_rad, leg.r_m, leg.theta_rad)
            return self._go(State.STAGING, leg, inp)
        return None

    def _landing_gains(self, jump: Jump) -> StateGains:
        """TOUCHDOWN's gains for the landing of ``jump``: the climb gains after a climb, else the state's."""
        if self._climb is not None and jump.z_land_m - jump.z_takeoff_m >= self._climb[1]:
            return self._climb[0]
        return self._gains[State.TOUCHDOWN]

    def _drifted(self, inp: Inputs) -> bool:
        """Ready to launch, but the foot slid off the take-off point (``control.replan_drift``): replan from here."""
        drift = self._plans.drift_m(self.k, inp.foot_x_m, inp.foot_z_m)
        if drift is None:
            return False
        self._event(Ev.TAKEOFF_DRIFT, State.STAGING.value, {"drift_m": drift, "x_m": inp.foot_x_m,
                                                            "x_takeoff_m": self._plans.jumps[self.k].x_takeoff_m})
        return True

    def _enter_exertion(self, leg: LegSample, inp: Inputs) -> State:
        ex = self._launcher.exert(self._plans.jumps[self.k], self.k, leg.r_m, leg.theta_rad)
        self._force = ex.force_ab_n
        return self._go(State.EXERTION, leg, inp, detail="feedback" if ex.from_feedback else "plan",
                        v_des_mps=ex.v_des_mps, v_real_mps=ex.v_real_mps, force_n=ex.force_n, stroke_m=ex.stroke_m)

    # ------------------------------------------------------------------------------ output
    def _command(self, inp: Inputs, leg: LegSample) -> Command:
        st = self.state
        g = self._touchdown_gains if st is State.TOUCHDOWN else self._gains[st]
        if st is State.EXERTION:  # tau = J(q)^T F with J of this tick's measured angles
            return self._finish(st.value, (inp.hip_pos_rad, inp.knee_pos_rad), leg.jt_force(*self._force), inp,
                                kp=g.kp, kd=g.kd)
        if st is State.FLIGHT and self._placement is not None:
            theta = self._placement.step(inp.t_s, (inp.hip_x_m, inp.hip_z_m), (inp.foot_x_m, inp.foot_z_m),
                                         (leg.r_m, leg.theta_rad))
            self._target = leg_ik(self._radius[State.FLIGHT], theta, self._leg)
        assert self._target is not None  # set when the plan is adopted and on every state entry
        target = self._target
        if st is not State.FLIGHT and self._ramp is not None:
            target = self._ramp.step(inp.t_s, target, (inp.hip_pos_rad, inp.knee_pos_rad))
        return self._finish(st.value, target, (0.0, 0.0), inp, kp=g.kp, kd=g.kd)

    def _finish(self, label: str, q_des: tuple[float, float], tau_ff: tuple[float, float], inp: Inputs, *,
                kp: tuple[float, float], kd: tuple[float, float]) -> Command:
        """The command, limited to ``servos.torque_limit_nm`` at the measured state (a clip episode is an event)."""
        cmd = limited_command(label, self.k, JointTarget(q_des[0], 0.0, kp[0], kd[0], tau_ff[0]),
                              JointTarget(q_des[1], 0.0, kp[1], kd[1], tau_ff[1]),
                              q=(inp.hip_pos_rad, inp.knee_pos_rad), qd=(inp.hip_vel_radps, inp.knee_vel_radps),
                              limit_nm=self._limit, fold=self.robot.servos.pd_in == "bridge",
                              flip=self.robot.control.fault_flip_torque)
        first = self._clips.count(cmd)
        if first:
            self._event(Ev.TORQUE_CLIP, label, first, from_state=label)
        return cmd
