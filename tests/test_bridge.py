"""Motor bridge + simulator in separate processes on a loopback router (the real ``hopper-sim``).

Stack per test: an in-process router, ``hopper-sim`` (flat floor), ``hopper-motor-bridge`` and a stand-in
controller (``python -m services.motor_bridge.hold``) as subprocesses; a probe session in the test
records joint states, sim truth, bridge events and commands.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from services.sim.model import default_start_pose
from shared import messages as m
from shared import topics
from shared.config import load_robot
from shared.kinematics import RigKinematics
from shared.runtime import Service, query_status
from shared.zenoh_config import ZenohSettings

ROBOT = load_robot()
SERVOS = ROBOT.servos
PERIOD_NS = round(1e9 / ROBOT.sim.rate_hz)
STALE_NS = round(SERVOS.command_staleness_s * 1e9)
WAIT_S = 60.0  # generous: process start-up on a loaded 2-core CI box
HELD_NM = 0.2  # the static joint torque of the leg carrying the boom on the floor exceeds this
F32_ANGLE_RAD = 2 * math.pi * 2.0**-23  # one float32 ulp of a position below 1 rev, in rad
FAST_WAIT_S = 0.25  # a stuck (silent, on the bus) controller's ticks pass this fast (wall s each) in the lockstep
FAST_STALE = ("--set", f"lockstep.stuck_s={FAST_WAIT_S}")  # staleness tests (the protocol's last resort)


class Probe:
    """Records the bus in the test process."""

    def __init__(self, settings: ZenohSettings) -> None:
        self.svc = Service("probe", settings).__enter__()
        self.states: list[m.JointState] = []
        self.truth: dict[int, m.SimTruth] = {}
        self.events: list[m.SafetyEvent] = []
        self.commands: list[m.JointCommand] = []
        self._lock = threading.Lock()
        self.svc.subscribe(topics.JOINT_STATE, self.states.append)
        self.svc.subscribe(topics.SIM_TRUTH, lambda t: self.truth.__setitem__(t.stamp_ns, t))
        self.svc.subscribe(topics.BRIDGE_EVENTS, self.events.append)
        self.svc.subscribe(topics.JOINT_COMMAND, self.commands.append)
        self.control = self.svc.publisher(topics.SIM_CONTROL)

    def close(self) -> None:
        self.svc.close()

    def event(self, kind: str, after: int = 0) -> m.SafetyEvent | None:
        """The first event of ``kind`` at index >= ``after``."""
        return next((e for e in self.events[after:] if e.kind == kind), None)

    def status(self, service: str) -> dict[str, float]:
        for st in query_status(self.svc.session, timeout=2.0):
            if st.service == service:
                return st.info
        return {}

    def state_by_seq(self, seq: int) -> m.JointState:
        return next(s for s in self.states if s.seq == seq)


@pytest.fixture
def probe(router: ZenohSettings) -> Iterator[Probe]:
    p = Probe(router)
    try:
        yield p
    finally:
        p.close()


class Stack:
    """Starts the processes of one test."""

    def __init__(self, spawn: Any, endpoint: str, probe: Probe, wait_until: Callable[..., Any]) -> None:
        self.spawn, self.endpoint, self.probe, self.wait_until = spawn, endpoint, probe, wait_until

    def start(self, mode: str, *bridge_args: str, hold: tuple[tuple[float, ...], tuple[float, ...]] | None = None
              ) -> tuple[Any, Any, Any]:
        """Sim, then the stand-in controller (if ``hold``), then the bridge; returns once the bridge is ready."""
        sim = self.spawn("hopper-sim", "--connect", self.endpoint, "--time-mode", mode, "--flat")
        ctl = None if hold is None else self.hold(*hold)
        if ctl is not None:
            self.wait_until(lambda: "controller" in self.probe.svc.alive(), WAIT_S, what="controller up")
        bridge = self.spawn("hopper-motor-bridge", "--connect", self.endpoint, "--time-mode", mode, *bridge_args)
        self.wait_until(lambda: self.probe.event("ready") or bridge.poll() is not None, WAIT_S, what="bridge ready")
        assert bridge.poll() is None, bridge.stderr()[-2000:]
        if ctl is not None:  # the stand-in controller arms the bridge (hold --arm): it moves only when armed
            self.wait_until(lambda: self.probe.event("armed"), WAIT_S, what="bridge armed")
        self.wait_until(lambda: self.probe.states, WAIT_S, what="first joint state")
        return sim, bridge, ctl

    def hold(self, hip: tuple[float, ...], knee: tuple[float, ...]) -> Any:
        return self.spawn.module("services.motor_bridge.hold", "--connect", self.endpoint, "--arm",
                                 "--hip", *map(str, hip), "--knee", *map(str, knee))

    def wait_active(self, ticks: int) -> None:
        start = len(self.probe.commands)
        self.wait_until(lambda: len(self.probe.commands) >= start + ticks, WAIT_S, what=f"{ticks} commands")


def start_pose_hold(hip_ff: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """PD hold of the sim's start pose with the thesis staging gains, plus a feedforward on the hip (Nm)."""
    pose = default_start_pose(ROBOT)
    kp, kd = ROBOT.states.staging.kp, ROBOT.states.staging.kd
    return (pose.hip_rad, 0.0, kp[0], kd[0], hip_ff), (pose.knee_rad, 0.0, kp[1], kd[1], 0.0)


@pytest.fixture
def stack(spawn: Any, router_endpoint: str, probe: Probe, wait_until: Callable[..., Any]) -> Stack:
    return Stack(spawn, router_endpoint, probe, wait_until)


def pd_torque(t: m.JointTarget, q: float, qd: float) -> float:
    tau = t.kp_nm_per_rad * (t.q_des_rad - q) + t.kd_nms_per_rad * (t.qd_des_radps - qd) + t.tau_ff_nm
    return max(-SERVOS.torque_limit_nm, min(SERVOS.torque_limit_nm, tau))


def holding_torque(s: m.JointState) -> float:
    """The larger joint torque (Nm): the leg carries the boom on the floor."""
    return max(abs(s.hip_tau_nm), abs(s.knee_tau_nm))


def last_answered_stamp(probe: Probe, before_stamp: int) -> int:
    """Stamp of the joint state answered by the last command the bridge could have used."""
    seqs = [c.source_seq for c in probe.commands]
    stamps = [probe.state_by_seq(s).stamp_ns for s in seqs]
    return max(t for t in stamps if t < before_stamp)


# ------------------------------------------------------------------------------------------- tests
def test_bridge_reads_back_what_the_sim_simulates(stack: Stack, probe: Probe, wait_until: Callable[..., Any]) -> None:
    """Positions, velocities, torques and both boom encoders agree with the sim's ground truth."""
    _, bridge, hold = stack.start("lockstep", hold=start_pose_hold(hip_ff=1.0))
    stack.wait_active(300)
    cmd = probe.commands[-1]
    states = [s for s in probe.states if s.hip_mode == 10]  # position mode: commanded by the bridge
    assert len(states) >= 250
    assert [s.stamp_ns for s in states] == [states[0].stamp_ns + i * PERIOD_NS for i in range(len(states))]
    kin = RigKinematics.from_config(ROBOT.geometry)
    period_s = PERIOD_NS * 1e-9
    worst = dict.fromkeys(("boom", "foot", "hip_z", "tau", "vel"), 0.0)
    for prev, s in itertools.pairwise(states):
        truth = probe.truth[s.stamp_ns]
        worst["boom"] = max(worst["boom"], abs(s.pitch_pos_rad - truth.pitch_rad), abs(s.yaw_pos_rad - truth.yaw_rad))
        pose = kin.cylinder_pose(s.pitch_pos_rad, s.yaw_pos_rad, s.hip_pos_rad, s.knee_pos_rad)
        worst["foot"] = max(worst["foot"], abs(pose.foot_x_m - truth.foot_x_m), abs(pose.foot_z_m - truth.foot_z_m))
        worst["hip_z"] = max(worst["hip_z"], abs(pose.hip_z_m - truth.hip_z_m))
        # the torque a servo reports is the PD the bridge evaluated on the previous state
        for tau, target, q, qd in ((s.hip_tau_nm, cmd.hip, prev.hip_pos_rad, prev.hip_vel_radps),
                                   (s.knee_tau_nm, cmd.knee, prev.knee_pos_rad, prev.knee_vel_radps)):
            worst["tau"] = max(worst["tau"], abs(tau - pd_torque(target, q, qd)))
        # velocities integrate to the positions: trapezoid over one period, up to the sub-step integration
        # (semi-implicit Euler), whose difference from the trapezoid is at most half a period times dv
        for q0, q1, v0, v1 in ((prev.hip_pos_rad, s.hip_pos_rad, prev.hip_vel_radps, s.hip_vel_radps),
                               (prev.knee_pos_rad, s.knee_pos_rad, prev.knee_vel_radps, s.knee_vel_radps),
                               (prev.pitch_pos_rad, s.pitch_pos_rad, prev.pitch_vel_radps, s.pitch_vel_radps),
                               (prev.yaw_pos_rad, s.yaw_pos_rad, prev.yaw_vel_radps, s.yaw_vel_radps)):
            err = abs((q1 - q0) - 0.5 * (v0 + v1) * period_s)
            worst["vel"] = max(worst["vel"], err / (1e-6 + 0.5 * period_s * abs(v1 - v0)))
    print("worst disagreement:", worst)
    assert worst["boom"] <= 2 * F32_ANGLE_RAD
    assert worst["foot"] <= 2e-6 and worst["hip_z"] <= 2e-6  # float32 joint angles -> well below 1 um
    assert worst["tau"] <= 1e-4
    assert worst["vel"] <= 1.0  # as a fraction of the allowed error
    moved = max(abs(s.hip_vel_radps) + abs(s.knee_vel_radps) + abs(s.pitch_vel_radps) for s in states)
    assert moved > 0.05, "the leg never moved: the velocity check would be vacuous"
    assert min(holding_torque(s) for s in states[-50:]) > HELD_NM
    hold.stop()
    assert bridge.stop() == 0
    shutdown = probe.event("shutdown")
    assert shutdown is not None and shutdown.reason == "servos stopped"
    status = probe.status("sim")
    assert status[f"servo{SERVOS.hip.id}_mode"] == 0 and status[f"servo{SERVOS.knee.id}_mode"] == 0


def test_lockstep_waits_for_a_controller_that_waits_on_a_plan(stack: Stack, probe: Probe,
                                                              wait_until: Callable[..., Any]) -> None:
    """A silent controller that shows its plan-wait token (topics.PLAN_WAIT) holds the lockstep loop, even past
    lockstep.stuck_s: sim time stands still and no safe state follows; once the token goes, the stuck clock runs and
    the usual staleness puts the bridge in the safe state."""
    _, _, hold = stack.start("lockstep", *FAST_STALE, hold=start_pose_hold(hip_ff=1.0))
    stack.wait_active(40)
    token = probe.svc.session.liveliness().declare_token(topics.PLAN_WAIT.key(probe.svc.ns, service="controller"))
    wait_until(lambda: probe.status("motor_bridge").get("controller_plan_wait") == 1.0, WAIT_S,
               what="the bridge sees the plan-wait token")
    n_ev = len(probe.events)
    hold.signal(signal.SIGSTOP)
    # an observation window, not a synchronisation: without the token the bridge would tick on after
    # lockstep.stuck_s per state and be in the safe state after command_staleness_s of sim time
    ticks_to_stale = math.ceil(STALE_NS / PERIOD_NS) + 1
    window_s = 2 * ticks_to_stale * FAST_WAIT_S
    time.sleep(window_s)
    assert probe.event("safe_state", n_ev) is None
    assert probe.status("motor_bridge")["command_wait_timeouts"] == 0.0  # still waiting on the first state
    token.undeclare()
    wait_until(lambda: probe.event("safe_state", n_ev), WAIT_S, what="safe state (stale) once the token is gone")
    ev = probe.event("safe_state", n_ev)
    assert ev is not None and "stale" in ev.reason
    assert 0 < ev.stamp_ns - last_answered_stamp(probe, ev.stamp_ns) <= STALE_NS
    hold.signal(signal.SIGCONT)


def test_watchdog_lockstep(stack: Stack, probe: Probe, wait_until: Callable[..., Any]) -> None:
    """Stale commands (controller frozen) and a dead controller (SIGKILL) -> damping within 20 ms of sim
    time; then with the bridge killed too the simulated servos time out on their own watchdog."""
    _, bridge, hold = stack.start("lockstep", *FAST_STALE, hold=start_pose_hold(hip_ff=1.0))
    stack.wait_active(40)
    assert holding_torque(probe.states[-1]) > HELD_NM
    n_ev = len(probe.events)
    hold.signal(signal.SIGSTOP)  # alive (token present) but silent: staleness must catch it
    wait_until(lambda: probe.event("safe_state", n_ev), WAIT_S, what="safe state (stale)")
    ev = probe.event("safe_state", n_ev)
    assert ev is not None and "stale" in ev.reason and ev.safe_state == "damping"
    assert 0 < ev.stamp_ns - last_answered_stamp(probe, ev.stamp_ns) <= STALE_NS
    wait_until(lambda: probe.states[-1].stamp_ns >= ev.stamp_ns + 20 * PERIOD_NS, WAIT_S, what="damped states")
    damped = [s for s in probe.states if s.stamp_ns >= ev.stamp_ns]
    for prev, s in itertools.pairwise(damped):  # torque = -kd * the velocity measured one tick earlier
        assert s.hip_tau_nm == pytest.approx(-SERVOS.damping_kd * prev.hip_vel_radps, abs=1e-4)
        assert s.knee_tau_nm == pytest.approx(-SERVOS.damping_kd * prev.knee_vel_radps, abs=1e-4)

    n_ev = len(probe.events)
    hold.signal(signal.SIGCONT)
    wait_until(lambda: probe.event("recovered", n_ev), WAIT_S, what="recovery")
    stack.wait_active(20)
    n_ev = len(probe.events)
    hold.signal(signal.SIGKILL)
    wait_until(lambda: probe.event("safe_state", n_ev), WAIT_S, what="safe state (controller gone)")
    ev = probe.event("safe_state", n_ev)
    assert ev is not None and "liveliness" in ev.reason
    assert 0 < ev.stamp_ns - last_answered_stamp(probe, ev.stamp_ns) <= STALE_NS, ev.reason

    bridge.signal(signal.SIGKILL)
    hip, knee = f"servo{SERVOS.hip.id}_mode", f"servo{SERVOS.knee.id}_mode"
    wait_until(lambda: (st := probe.status("sim")) and st[hip] == 11 and st[knee] == 11, WAIT_S,
               what="servo watchdog timeout (mode 11)")


@contextlib.contextmanager
def _explained(probe: Probe) -> Iterator[None]:
    """A failed wait inside says what the bridge did: its events and its state (a FAULTED bridge names the fault)."""
    try:
        yield
    except pytest.fail.Exception as exc:
        st = probe.status("motor_bridge")
        state = {k: v for k, v in st.items() if k.startswith("state_") or k in ("controller_alive", "faults")}
        pytest.fail(f"{exc}; bridge events {[(e.kind, e.reason) for e in probe.events]}; bridge status {state}")


@pytest.fixture
def rt_probe(router_process: str) -> Iterator[Probe]:
    p = Probe(ZenohSettings(connect=(router_process,)))
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def rt_stack(spawn: Any, router_process: str, rt_probe: Probe, wait_until: Callable[..., Any]) -> Stack:
    """The stack on a ``hopper-router`` process scheduled as in ``hopper run`` (the robot's [realtime.router]:
    SCHED_FIFO above the loop where the OS allows it).  The in-process router of :func:`stack` runs at the test
    process's normal priority: a stall of it over the servos' 40 ms watchdog held the CAN frames back, the servos
    timed out and the bridge latched FAULTED before the controller was killed (a flake of the test, not the
    bridge)."""
    return Stack(spawn, router_process, rt_probe, wait_until)


def test_watchdog_realtime(rt_stack: Stack, rt_probe: Probe, wait_until: Callable[..., Any]) -> None:
    """Real time: SIGKILL the controller -> both servos damped within 20 ms wall time of its last command;
    SIGKILL the bridge -> the servos time out on their own watchdog."""
    stack, probe = rt_stack, rt_probe
    _, bridge, hold = stack.start("realtime", "--set", f"control.rate_hz={ROBOT.sim.rate_hz}",
                                  hold=start_pose_hold(hip_ff=1.0))
    stack.wait_active(40)
    # the bridge commands the servos (ACTIVE), not only the controller its commands: late (stale) commands on a
    # loaded box kept it IDLE, and a controller killed then left it IDLE and latched, never in its safe state
    with _explained(probe):
        wait_until(lambda: probe.status("motor_bridge").get("state_active"), WAIT_S, what="the bridge active")
        hold.signal(signal.SIGKILL)

        def safe_last() -> bool:  # the bridge's latest safe-state entry or recovery is an entry (events arrive late)
            marks = [e for e in probe.events if e.kind in ("safe_state", "recovered")]
            return bool(marks) and marks[-1].kind == "safe_state"

        wait_until(lambda: (st := probe.status("motor_bridge")) and st.get("state_safe") and not st["controller_alive"]
                   and safe_last(), WAIT_S, what="bridge in the safe state with the controller gone")
    # On a loaded box a late command may already have put the bridge in the safe state just before the
    # kill (then it stayed there); either way the last safe-state entry follows the last command by <= 20 ms.
    ev = [e for e in probe.events if e.kind == "safe_state"][-1]
    assert not [e for e in probe.events if e.kind == "recovered" and e.stamp_ns > ev.stamp_ns]
    last_cmd_ns = max(c.stamp_ns for c in probe.commands)  # CLOCK_MONOTONIC of the sender, same host
    latency_ms = (ev.stamp_ns - last_cmd_ns) * 1e-6
    # The bridge decides at its ticks: the bound holds for a tick on schedule.  A tick the OS ran late
    # (loaded box) adds its lateness, measured from the joint-state stamps (each tick's actual start).
    before = max(s.stamp_ns for s in probe.states if s.stamp_ns < ev.stamp_ns)
    late_ms = max(0.0, (ev.stamp_ns - before) * 1e-6 - 1e3 / ROBOT.sim.rate_hz)
    print(f"safe state {latency_ms:.2f} ms after the last command, that tick {late_ms:.2f} ms late ({ev.reason})")
    assert latency_ms <= SERVOS.command_staleness_s * 1e3 + late_ms
    t_kill = time.monotonic()
    bridge.signal(signal.SIGKILL)
    hip, knee = f"servo{SERVOS.hip.id}_mode", f"servo{SERVOS.knee.id}_mode"
    wait_until(lambda: (st := probe.status("sim")) and st[hip] == 11 and st[knee] == 11, WAIT_S,
               what="servo watchdog timeout (mode 11)")
    print(f"servo watchdog seen {time.monotonic() - t_kill:.2f} s after the bridge was killed")


def test_torque_clamp_and_injected_fault(stack: Stack, probe: Probe, wait_until: Callable[..., Any]) -> None:
    """Over-limit torque is clamped and counted; an injected servo fault -> fault event and the safe state
    (here ``stop``)."""
    over = 1.5 * SERVOS.torque_limit_nm
    stack.start("lockstep", "--set", 'servos.safe_mode="stop"', hold=((0.0,) * 5, (0.0, 0.0, 0.0, 0.0, over)))
    wait_until(lambda: probe.event("clamp"), WAIT_S, what="clamp event")
    stack.wait_active(10)
    # the first ticks, before the knee spins up into the simulated motor's torque-speed limit
    clamped = [s for s in probe.states if s.knee_mode == 10][:5]
    assert all(s.knee_tau_nm == pytest.approx(SERVOS.torque_limit_nm, abs=1e-3) for s in clamped)
    assert probe.status("motor_bridge")["torque_clamps"] > 0
    n_ev = len(probe.events)
    probe.control.put(m.SimControl(stamp_ns=time.monotonic_ns(), seq=0, command="inject_fault",
                                   servo_id=SERVOS.knee.id, value=33.0))
    wait_until(lambda: probe.event("fault", n_ev), WAIT_S, what="fault event")
    ev = probe.event("fault", n_ev)
    assert ev is not None and "fault 33" in ev.reason and f"id {SERVOS.knee.id}" in ev.reason
    assert ev.safe_state == "stop" and ev.knee_mode == 1
    wait_until(lambda: probe.states[-1].stamp_ns > ev.stamp_ns + 5 * PERIOD_NS, WAIT_S, what="states after fault")
    after = [s for s in probe.states if s.stamp_ns > ev.stamp_ns]
    assert all(s.hip_mode == 0 and s.knee_mode == 0 for s in after)  # both stopped (stop clears the sim fault)
    assert probe.status("motor_bridge")["state_faulted"] == 1.0


def test_lockstep_runs_are_identical(spawn: Any, router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    """Same inputs, same joint states: two lockstep runs (fresh sim, bridge and controller each)."""
    runs = []
    for _ in range(2):
        probe = Probe(router)
        try:
            stack = Stack(spawn, router.connect[0], probe, wait_until)
            procs = stack.start("lockstep", hold=start_pose_hold(hip_ff=1.0))
            wait_until(lambda p=probe: len(p.states) >= 200, WAIT_S, what="200 joint states")
            runs.append(probe.states[:200])
            status = probe.status("motor_bridge")
            # a wait that timed out (an overloaded box) would let a tick go without its input
            assert status["command_wait_timeouts"] == status["tick_wait_timeouts"] == status["no_reply"] == 0, status
            for proc in reversed(procs):
                proc.stop()
        finally:
            probe.close()
    first_diff = next((i for i, (a, b) in enumerate(zip(*runs)) if a != b), None)
    assert first_diff is None, (first_diff, runs[0][first_diff], runs[1][first_diff])
    assert len({(s.hip_pos_rad, s.knee_pos_rad) for s in runs[0]}) > 100  # the leg moved: not trivially equal


def test_hold_tool_rejects_negative_gains(spawn: Any, router_endpoint: str) -> None:
    proc = spawn.module("services.motor_bridge.hold", "--connect", router_endpoint, "--hip", "0", "0", "-1", "0", "0")
    assert proc.wait(WAIT_S) == 2 and "gains must be >= 0" in proc.stderr() and "Traceback" not in proc.stderr()


@pytest.mark.parametrize("args, message", [
    (["--set", "servos.safe_mode=bogus"], "safe_mode"),
    (["--encoders", "nope"], "--encoders"),
    (["--startup-timeout", "0.3"], "no simulator"),
    (["--startup-timeout", "0.3", "--time-mode", "realtime"], "not ready"),
])
def test_cli_errors_exit_2_with_one_line(spawn: Any, router_endpoint: str, args: list[str], message: str) -> None:
    proc = spawn("hopper-motor-bridge", "--connect", router_endpoint, *args)
    assert proc.wait(WAIT_S) == 2
    err = [line for line in proc.stderr().splitlines() if "error" in line]
    assert len(err) == 1 and message in err[0] and "Traceback" not in proc.stderr()


def test_unreachable_router_exits_2(spawn: Any, free_port: int) -> None:
    proc = spawn("hopper-motor-bridge", "--connect", f"tcp/127.0.0.1:{free_port}")
    assert proc.wait(WAIT_S) == 2
    assert "Traceback" not in proc.stderr() and "error" in proc.stderr()


def test_lockstep_holds_for_a_hung_controller_until_it_leaves_the_bus(stack: Stack, probe: Probe,
                                                                     wait_until: Callable[..., Any]) -> None:
    """The lockstep protocol (shared/lockstep.py): a controller that stops answering but stays on the bus holds the
    loop -- no wall-clock guess ends the wait, so sim time stands still and nothing goes stale -- and the wait ends
    when its liveliness token goes (killed here; a hung one after its zenoh lease): then the safe state follows
    within the staleness, in sim time."""
    _, _, hold = stack.start("lockstep", hold=start_pose_hold(hip_ff=1.0))
    stack.wait_active(40)
    n_ev = len(probe.events)
    hold.signal(signal.SIGSTOP)
    wait_until(lambda: probe.status("motor_bridge").get("command_wait_timeouts") is not None, WAIT_S,
               what="the bridge's status")
    frozen = probe.status("sim")["tick"]
    time.sleep(3.0)  # an observation window (the old wall-clock answer wait was 1 s), not a synchronisation
    assert probe.status("sim")["tick"] == frozen  # the clock stood
    assert probe.event("safe_state", n_ev) is None
    assert probe.status("motor_bridge")["command_wait_timeouts"] == 0.0
    hold.signal(signal.SIGKILL)
    wait_until(lambda: probe.event("safe_state", n_ev), WAIT_S, what="safe state once the controller is gone")
    ev = probe.event("safe_state", n_ev)
    assert ev is not None and "liveliness" in ev.reason
    assert 0 < ev.stamp_ns - last_answered_stamp(probe, ev.stamp_ns) <= STALE_NS, ev.reason
