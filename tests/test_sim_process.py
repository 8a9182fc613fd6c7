"""hopper-sim as a process: moteus over the hopper_zenoh link, lockstep ticks, truth, watchdog, faults, CLI.

The test plays the motor bridge with the real moteus library (``moteus.PythonCan`` on ``hopper_zenoh``).
"""

from __future__ import annotations

import asyncio
import math
import queue
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import moteus
import pytest
from moteus.protocol import Mode, Register

from shared import messages as m
from shared import topics as t
from shared.config import load_robot
from shared.mcap_io import McapLogWriter, read_log
from shared.runtime import Service, query_status, wait_alive
from shared.zenoh_config import ZenohSettings

ROBOT = load_robot()
HIP_ID, KNEE_ID = ROBOT.servos.hip.id, ROBOT.servos.knee.id
PERIOD_NS = round(1e9 / ROBOT.sim.rate_hz)
REPLY_TIMEOUT_S = 2.0
START_TIMEOUT_S = 20.0  # process start-up (imports of mujoco, moteus, zenoh) on a loaded 2-core box
TWO_PI = 2.0 * math.pi


@pytest.fixture
def client(router: ZenohSettings) -> Iterator[Service]:
    with Service("sim-test", router) as svc:
        yield svc


def start_sim(spawn: Any, client: Service, endpoint: str, *args: str) -> Any:
    proc = spawn("hopper-sim", "--connect", endpoint, "--log-level", "WARNING", *args)
    assert not wait_alive(client.session, {"sim"}, START_TIMEOUT_S), proc.stderr()
    return proc


def sim_info(client: Service) -> dict[str, float]:
    for status in query_status(client.session, timeout=1.0):
        if status.service == "sim":
            return dict(status.info)
    return {}


class Bridge:
    """The moteus side of the link, as the motor bridge runs it."""

    def __init__(self, endpoint: str) -> None:
        self.transport = moteus.PythonCan(interface="hopper_zenoh", channel=ROBOT.servos.channel,
                                          zenoh_connect=endpoint, sender="test-bridge")
        qr = moteus.QueryResolution()
        qr._extra = dict.fromkeys((Register.ENCODER_1_POSITION, Register.ENCODER_1_VELOCITY,
                                   Register.ENCODER_2_POSITION, Register.ENCODER_2_VELOCITY), moteus.F32)
        self.ctrl = {HIP_ID: moteus.Controller(id=HIP_ID, transport=self.transport, query_resolution=qr),
                     KNEE_ID: moteus.Controller(id=KNEE_ID, transport=self.transport)}

    def torque(self, sid: int, joint_nm: float, watchdog_s: float = 0.1) -> moteus.Command:
        servo = ROBOT.servos.hip if sid == HIP_ID else ROBOT.servos.knee
        return self.ctrl[sid].make_position(position=math.nan, kp_scale=0.0, kd_scale=0.0,
                                            feedforward_torque=servo.sign * joint_nm / servo.gear_ratio,
                                            maximum_torque=ROBOT.servos.torque_limit_nm / servo.gear_ratio,
                                            watchdog_timeout=watchdog_s, query=True)

    async def cycle(self, cmds: list[moteus.Command]) -> dict[int, dict[int, Any]]:
        results = await asyncio.wait_for(self.transport.cycle(cmds), REPLY_TIMEOUT_S)
        return {r.id: dict(r.values) for r in results}

    async def connect(self) -> dict[int, Any]:
        """Query the hip alone until the sim answers (its subscription may still be propagating).  A frame for
        one servo never completes a lockstep tick, so retries do not move the sim clock."""
        hip = self.ctrl[HIP_ID]
        for _ in range(50):
            try:
                (result,) = await asyncio.wait_for(self.transport.cycle([hip.make_query()]), 0.2)
                return dict(result.values)
            except TimeoutError:
                continue
        raise AssertionError("the simulated servos never answered")


def run_async(fn: Callable[[], Any]) -> Any:
    return asyncio.run(fn())


def lockstep_run(endpoint: str, client: Service, ticks: int) -> list[Any]:
    """Drive ``ticks`` lockstep ticks with a scripted torque profile; every reply value and truth message."""
    tick_q = client.fifo(t.SIM_TICK)
    truth_q = client.fifo(t.SIM_TRUTH)

    async def go() -> list[Any]:
        bridge = Bridge(endpoint)
        await bridge.connect()
        out: list[Any] = [await bridge.cycle([c.make_stop(query=True) for c in bridge.ctrl.values()])]
        out.append(tick_q.get(timeout=REPLY_TIMEOUT_S))  # the stop cycle is tick 0 -> 1
        for k in range(ticks):
            knee = 6.0 if 20 <= k < 50 else -0.3
            out.append(await bridge.cycle([bridge.torque(HIP_ID, 0.2 * math.sin(k / 10)),
                                           bridge.torque(KNEE_ID, knee)]))
            out.append(tick_q.get(timeout=REPLY_TIMEOUT_S))
        bridge.transport.close()
        return out

    out = run_async(go)
    truths: list[m.SimTruth] = []
    while len(truths) < ticks + 1:  # ticks 1..ticks+1 (the start-up truth may precede our subscription)
        tr = truth_q.get(timeout=REPLY_TIMEOUT_S)
        if tr.stamp_ns > 0:
            truths.append(tr)
    return out + truths


# ------------------------------------------------------------------------------------------- tests
def test_replies_match_the_ground_truth_tick_by_tick(spawn: Any, client: Service, router_endpoint: str) -> None:
    start_sim(spawn, client, router_endpoint)
    truth_q = client.fifo(t.SIM_TRUTH)
    out = lockstep_run(router_endpoint, client, 100)
    replies = [o for o in out if isinstance(o, dict)]
    ticks = [o for o in out if isinstance(o, m.SimTick)]
    assert [tk.tick for tk in ticks] == list(range(1, 102))
    assert all(tk.sim_time_ns == tk.tick * PERIOD_NS for tk in ticks)
    truths: dict[int, m.SimTruth] = {}
    while True:
        try:
            tr = truth_q.get(timeout=0.5)
        except queue.Empty:
            break
        truths[tr.stamp_ns] = tr
    pitch_aux, yaw_aux = ROBOT.servos.pitch_encoder.aux, ROBOT.servos.yaw_encoder.aux
    checked = 0
    for k, reply in enumerate(replies[1:], start=1):  # the reply of cycle k is the state at tick k
        tr = truths.get(k * PERIOD_NS)
        if tr is None:
            continue
        hip = reply[HIP_ID]
        enc = {1: hip[Register.ENCODER_1_POSITION], 2: hip[Register.ENCODER_2_POSITION]}
        assert TWO_PI * enc[pitch_aux] == pytest.approx(tr.pitch_rad, abs=1e-5)
        assert TWO_PI * enc[yaw_aux] == pytest.approx(tr.yaw_rad, abs=1e-5)
        assert hip[Register.MODE] == Mode.POSITION and reply[KNEE_ID][Register.FAULT] == 0
        checked += 1
    assert checked > 90
    assert max(abs(r[KNEE_ID][Register.VELOCITY]) for r in replies) > 0.5  # the knee torque moved the leg


def test_two_lockstep_runs_are_identical(spawn: Any, client: Service, router_endpoint: str, wait_until: Any,
                                        tmp_path: Path) -> None:
    logs = []
    for i in range(2):
        proc = start_sim(spawn, client, router_endpoint)
        out = lockstep_run(router_endpoint, client, 150)
        assert proc.stop() == 0
        wait_until(lambda: "sim" not in client.alive(0.5), timeout=10.0, what="the sim gone")
        logs.append(tmp_path / f"run{i}.mcap")
        with McapLogWriter(logs[-1]) as log:  # the sim's outputs, logged at sim time
            for msg in out:
                if isinstance(msg, m.SimTick):
                    log.write_msg(t.SIM_TICK.key(), msg, log_time_ns=msg.sim_time_ns)
                elif isinstance(msg, m.SimTruth):
                    log.write_msg(t.SIM_TRUTH.key(), msg, log_time_ns=msg.stamp_ns)
                else:  # this cycle's replies, as moteus parsed them
                    log.write(t.CAN_FRAMES.key(channel="replies"), repr(sorted(msg.items())).encode(), 0, 0)
    first, second = ([(r.key, r.log_time_ns, r.payload) for r in read_log(p)] for p in logs)
    assert first == second
    assert logs[0].read_bytes() == logs[1].read_bytes()
    assert len({r[2] for r in first if r[0] == t.SIM_TRUTH.key()}) > 100  # and the rig moved


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_servos_time_out_on_their_own_when_the_commander_dies(spawn: Any, client: Service, router_endpoint: str,
                                                              wait_until: Any, mode: str) -> None:
    start_sim(spawn, client, router_endpoint, "--time-mode", mode, "--set", "lockstep.stuck_s=0.2")
    drive = spawn.module("services.sim.drive", "--connect", router_endpoint, "--knee-torque", "0.5",
                         "--time-mode", mode, "--log-level", "WARNING")
    modes = (f"servo{HIP_ID}_mode", f"servo{KNEE_ID}_mode")

    def in_mode(mode_value: int, min_tick: float = 0.0) -> dict[str, float] | None:
        info = sim_info(client)
        ok = info.get("tick", 0) > min_tick and all(info.get(k) == mode_value for k in modes)
        return info if ok else None

    info = wait_until(lambda: in_mode(Mode.POSITION, 100), timeout=START_TIMEOUT_S,
                      what="the drive commanding both servos")
    drive.signal(signal.SIGKILL)
    drive.wait()
    killed_at = sim_info(client)["sim_time_s"]
    done = wait_until(lambda: in_mode(Mode.TIMEOUT), timeout=10.0, what="both servos in moteus mode TIMEOUT")
    print(f"{mode}: commanded up to tick {info['tick']:.0f}; TIMEOUT by sim time {done['sim_time_s']:.3f} s "
          f"(kill seen at {killed_at:.3f} s)")
    assert done["sim_time_s"] - killed_at < 1.0
    if mode == "lockstep":
        assert done["stalls"] >= 1


def test_injected_fault_reaches_the_bridge_and_stop_clears_it(spawn: Any, client: Service,
                                                              router_endpoint: str) -> None:
    start_sim(spawn, client, router_endpoint)
    control = client.publisher(t.SIM_CONTROL)

    async def go() -> tuple[dict[int, Any], dict[int, Any]]:
        bridge = Bridge(router_endpoint)
        await bridge.connect()
        await bridge.cycle([c.make_stop(query=True) for c in bridge.ctrl.values()])
        for _ in range(100):
            control.put(m.SimControl(stamp_ns=0, seq=control.next_seq(), command="inject_fault", servo_id=KNEE_ID,
                                     value=33))
            faulted = await bridge.cycle([bridge.torque(HIP_ID, 0.0), bridge.torque(KNEE_ID, 1.0)])
            if faulted[KNEE_ID][Register.MODE] == Mode.FAULT:
                break
        cleared = await bridge.cycle([c.make_stop(query=True) for c in bridge.ctrl.values()])
        bridge.transport.close()
        return faulted, cleared

    faulted, cleared = run_async(go)
    assert (faulted[KNEE_ID][Register.MODE], faulted[KNEE_ID][Register.FAULT]) == (Mode.FAULT, 33)
    assert faulted[KNEE_ID][Register.TORQUE] == 0.0
    assert faulted[HIP_ID][Register.MODE] == Mode.POSITION
    assert (cleared[KNEE_ID][Register.MODE], cleared[KNEE_ID][Register.FAULT]) == (Mode.STOPPED, 0)


def test_pause_holds_the_clock_and_bad_frames_are_counted(spawn: Any, client: Service, router_endpoint: str,
                                                          wait_until: Any) -> None:
    start_sim(spawn, client, router_endpoint)
    control = client.publisher(t.SIM_CONTROL)
    ticks = client.fifo(t.SIM_TICK)
    junk = can.Bus(interface="hopper_zenoh", channel=ROBOT.servos.channel, zenoh_connect=router_endpoint,
                   sender="junk")
    try:
        for _ in range(3):
            junk.send(can.Message(arbitration_id=0x8000 | HIP_ID, data=b"\x0f\xff\xff\xff\xff\xff",
                                  is_extended_id=True, is_fd=True))
        wait_until(lambda: sim_info(client).get("bad_frames", 0) >= 1, timeout=5.0, what="bad frames counted")
    finally:
        junk.shutdown()

    def request(command: str, paused: float) -> bool:
        control.put(m.SimControl(stamp_ns=0, seq=control.next_seq(), command=command, servo_id=0, value=0))
        return sim_info(client).get("paused") == paused

    wait_until(lambda: request("pause", 1.0), timeout=5.0, what="the sim paused")

    async def go() -> dict[int, dict[int, Any]]:
        bridge = Bridge(router_endpoint)
        await bridge.connect()
        reply = await bridge.cycle([c.make_stop(query=True) for c in bridge.ctrl.values()])  # answered, paused
        bridge.transport.close()
        return reply

    reply = run_async(go)
    assert reply[HIP_ID][Register.MODE] == Mode.STOPPED and reply[KNEE_ID][Register.MODE] == Mode.STOPPED
    with pytest.raises(queue.Empty):
        ticks.get(timeout=0.3)  # no tick while paused (a bounded wait for something that must not happen)
    assert sim_info(client)["tick"] == 0
    wait_until(lambda: request("resume", 0.0), timeout=5.0, what="the sim resumed")

    async def one_tick() -> None:
        bridge = Bridge(router_endpoint)
        await bridge.connect()
        await bridge.cycle([c.make_query() for c in bridge.ctrl.values()])
        bridge.transport.close()

    run_async(one_tick)
    assert ticks.get(timeout=REPLY_TIMEOUT_S).tick == 1  # the paused cycles were not counted


@pytest.mark.parametrize("args", [["--set", "sim.rate_hz=-5"], ["--set", "sim.no_such=1"], ["--robot", "/nope.toml"]])
def test_bad_configuration_exits_2_with_one_line(spawn: Any, args: list[str], router_endpoint: str) -> None:
    proc = spawn("hopper-sim", "--connect", router_endpoint, *args)
    assert proc.wait(START_TIMEOUT_S) == 2
    err = proc.stderr().strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hopper-sim: error:") and "Traceback" not in proc.stderr()
