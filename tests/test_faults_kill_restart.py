"""A restarted controller never re-flies the course, and the bridge needs an arm to move again (issue 16), with real
processes: the lockstep stack (sim on course 0, planner, estimator, controller, motor bridge) on a loopback router,
the controller SIGKILLed while it stages for jump 2, and a new controller process started on the same bus.

The new controller joins the planner's plan at the jump the foot stands at (services/controller/resume.py) or
refuses and holds; it never launches jump 1 again.  The bridge latched its safe state when the old controller's
token went, and stays there -- disarmed, commanding damping -- while the new one commands, until an ArmRequest."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from moteus.protocol import Mode, Register

from services.motor_bridge.core import SERVO_NAMES, BridgeCore, BridgeState, NoEncoderSource, ServoReply
from shared import messages as m
from shared import topics
from shared.arming import ArmWatch, arm_bridge
from shared.config import CONFIG_DIR, load_robot
from shared.messages import ControllerEventName as Ev
from shared.messages import ControllerState as State
from shared.runtime import Service, query_status
from shared.zenoh_config import ZenohSettings

ROBOT_ARGS = ("--robot", str(CONFIG_DIR / "robots" / "sim_tuned.toml"), "--set", "realtime.enabled=false")
COURSE = ("--course", "course0")
WAIT_S = 120.0  # process start-up and planning on a loaded 2-core box
PERIOD_NS = 2_000_000
TARGET = m.JointTarget(q_des_rad=0.0, qd_des_radps=0.0, kp_nm_per_rad=0.0, kd_nms_per_rad=0.0, tau_ff_nm=0.0)


class Watch:
    """The probe's record of the controller's events, the bridge's events and the commands' sessions."""

    def __init__(self, settings: ZenohSettings) -> None:
        self.svc = Service("probe", settings).__enter__()
        self.lock = threading.Lock()
        self.controller: list[m.ControllerEvent] = []
        self.bridge: list[m.SafetyEvent] = []
        self.sessions: dict[str, int] = {}
        self.arm = ArmWatch()
        self.svc.subscribe(topics.CONTROLLER_EVENTS, self.controller.append)
        self.svc.subscribe(topics.BRIDGE_EVENTS, self.bridge.append)
        self.svc.subscribe(topics.BRIDGE_EVENTS, self.arm.on_event)
        self.svc.subscribe(topics.JOINT_COMMAND, self._on_command)

    def _on_command(self, cmd: m.JointCommand) -> None:
        with self.lock:
            self.sessions[cmd.session] = self.sessions.get(cmd.session, 0) + 1

    def transitions(self, after: int = 0) -> list[m.ControllerEvent]:
        return [e for e in self.controller[after:] if e.event == Ev.TRANSITION]

    def bridge_kinds(self, after: int = 0) -> list[str]:
        return [e.kind for e in self.bridge[after:]]

    def status(self, service: str) -> dict[str, float]:
        for st in query_status(self.svc.session, timeout=2.0):
            if st.service == service:
                return st.info
        return {}


@pytest.fixture
def watch(router: ZenohSettings) -> Iterator[Watch]:
    w = Watch(router)
    try:
        yield w
    finally:
        w.svc.close()


@pytest.mark.slow
def test_a_restarted_controller_resumes_or_holds_and_the_bridge_waits_for_an_arm(
        router_endpoint: str, spawn: Any, watch: Watch, wait_until: Callable[..., Any]) -> None:
    ep = ("--connect", router_endpoint)
    lock = ("--time-mode", "lockstep")
    spawn("hopper-sim", *ep, *lock, *COURSE, *ROBOT_ARGS)
    spawn("hopper-planner", *ep, *COURSE, *ROBOT_ARGS)
    spawn("hopper-estimator", *ep, *lock, *ROBOT_ARGS)
    old = spawn("hopper-controller", *ep, *lock, *ROBOT_ARGS)
    wait_until(lambda: {"sim", "planner", "estimator", "controller"} <= watch.svc.alive(), WAIT_S, what="services up")
    bridge = spawn("hopper-motor-bridge", *ep, *lock, *ROBOT_ARGS)
    wait_until(lambda: "ready" in watch.bridge_kinds() or bridge.poll() is not None, WAIT_S, what="bridge ready")
    assert bridge.poll() is None, bridge.stderr()[-2000:]
    wait_until(lambda: any(e.event == Ev.PLAN_ADOPTED for e in watch.controller), WAIT_S, what="first plan adopted")
    arm_bridge(watch.svc, watch.arm, "test: first controller", timeout_s=30.0, operator="test")

    def staging_for_jump_2() -> bool:
        tr = watch.transitions()
        landed = next((i for i, e in enumerate(tr) if e.to_state == State.TOUCHDOWN), None)
        return landed is not None and any(e.to_state == State.STAGING for e in tr[landed:])

    wait_until(staging_for_jump_2, WAIT_S, what="jump 1 landed and the controller staging for jump 2")
    assert [e.jump for e in watch.transitions() if e.to_state == State.EXERTION] == [0]
    old_sessions = set(watch.sessions)
    n_ctl, n_br = len(watch.controller), len(watch.bridge)
    old.signal(signal.SIGKILL)
    wait_until(lambda: "latched" in watch.bridge_kinds(n_br), WAIT_S, what="the bridge latches its safe state")
    latch = next(e for e in watch.bridge[n_br:] if e.kind == "latched")
    assert "liveliness token gone" in latch.reason, latch.reason

    spawn("hopper-controller", *ep, *lock, *ROBOT_ARGS)  # the restart: a new process, a new session
    joined = (Ev.PLAN_ADOPTED, Ev.RESUME_REFUSED)
    wait_until(lambda: any(e.event in joined for e in watch.controller[n_ctl:]), WAIT_S,
               what="the new controller adopts a plan (resumed) or refuses to resume")
    wait_until(lambda: set(watch.sessions) - old_sessions, WAIT_S, what="commands from the new controller")
    new_session = (set(watch.sessions) - old_sessions).pop()
    # the new controller commands, the bridge hears it and stays disarmed in its safe state
    st = wait_until(lambda: (s := watch.status("motor_bridge")) and s.get("controller_alive") == 1.0 and s,
                    WAIT_S, what="the bridge sees the new controller")
    assert st["armed"] == 0.0 and st.get("state_safe") == 1.0, st
    assert not {"armed", "recovered"} & set(watch.bridge_kinds(n_br)), watch.bridge_kinds(n_br)
    joined_ev = next(e for e in watch.controller[n_ctl:] if e.event in joined)
    print(f"the new controller: {joined_ev.event} {joined_ev.detail} {joined_ev.values}")

    n_br = len(watch.bridge)
    answer = arm_bridge(watch.svc, watch.arm, "test: the restarted controller", timeout_s=30.0,
                        controller_session=new_session, operator="test")
    assert answer.kind == "armed"
    wait_until(lambda: watch.status("motor_bridge").get("state_active") == 1.0, WAIT_S,
               what="the bridge ACTIVE again after the arm")
    if joined_ev.event == Ev.PLAN_ADOPTED:  # resumed: it flies on from jump 2, never jump 1 again
        assert joined_ev.values["resumed_at_jump"] >= 1.0, joined_ev.values
        wait_until(lambda: any(e.to_state == State.EXERTION for e in watch.transitions(n_ctl)), WAIT_S,
                   what="the new controller's first launch")
    launched = [e.jump for e in watch.transitions(n_ctl) if e.to_state == State.EXERTION]
    assert 0 not in launched, f"the restarted controller launched jump 1 again: {launched}"
    assert all(k >= 1 for k in launched), launched


def test_a_dead_controllers_command_and_session_are_forgotten() -> None:
    """The bridge core after the controller's token went: no command in use (command_source_seq -1, so the lockstep
    bridge does not hold the clock for an arm before the new controller commanded), and an arm without a session
    binds to the new controller, whose commands then move the servos -- the dead one's session is not armed for."""
    core = BridgeCore(load_robot().servos, NoEncoderSource(), PERIOD_NS)
    replies = {name: ServoReply.from_values({Register.MODE: int(Mode.POSITION), Register.POSITION: 0.0,
                                             Register.VELOCITY: 0.0, Register.TORQUE: 0.0, Register.FAULT: 0})
               for name in SERVO_NAMES}
    now = 0

    def tick(session: str | None = None) -> BridgeState:
        nonlocal now
        core.step(now)
        state, _ = core.on_replies(replies, now)
        now += PERIOD_NS
        if session is not None and state is not None:
            core.on_command(m.JointCommand(stamp_ns=0, seq=state.seq, hip=TARGET, knee=TARGET, state="STAGING",
                                           jump=1, source_seq=state.seq, session=session))
        return core.state

    core.on_controller_alive(True)
    core.on_arm(m.ArmRequest(stamp_ns=0, seq=0, operator="test", controller_session="", reason="first"))
    for _ in range(3):
        tick("old")
    assert tick("old") is BridgeState.ACTIVE and core.command_source_seq >= 0
    core.on_controller_alive(False)
    assert tick() is BridgeState.SAFE and not core.armed and core.command_source_seq == -1
    core.on_controller_alive(True)  # the new controller process
    for _ in range(3):
        assert tick("new") is BridgeState.SAFE and not core.armed  # it commands; no arm, no motion
    core.on_arm(m.ArmRequest(stamp_ns=0, seq=1, operator="test", controller_session="", reason="restart"))
    assert [tick("new") for _ in range(2)][-1] is BridgeState.ACTIVE and core.armed
    assert core.counters.foreign_session == 0
