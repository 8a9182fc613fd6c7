"""Motor-bridge benchmark (prints figures; not a test).  Run: ``.venv/bin/python bench/bridge.py``.

1. Where a tick's CPU time goes, measured in this process: the moteus builders (``make_position``,
   ``make_stop``), the moteus reply parser (``parse_registers`` and the Controller's result parser), the
   ``hopper_zenoh`` frame codec, the bridge core (``step`` + ``on_replies``) and the JointState encoding.
2. Where a cycle's wall time goes: a single ``hopper_zenoh`` frame ping-pong (blocking ``recv``) with an
   echo process, then a moteus 2-servo ``transport.cycle`` (asyncio, ``moteus.PythonCan``) against a
   physics-free responder (the sim's frame codec only) and against ``hopper-sim`` in lockstep; then the
   bridge's own cycle (command + query for both servos: bridge -> router -> sim -> router -> bridge),
   p50/p99, from its status queryable.
3. The highest real-time control rate with zero missed ticks: ``hopper-sim --time-mode realtime`` and
   the bridge at each rate of ``--rates`` for ``--seconds`` each, a stand-in controller answering every state.
4. The wall time of ``--robot-seconds`` (22) of robot time in lockstep (bridge + sim + stand-in controller).

Every process is a subprocess on 127.0.0.1 (a ``hopper-router`` on a free port); every wait is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import moteus
import zenoh
from moteus.protocol import Register, parse_registers
from moteus.transport_device import Frame, TransportDevice

from hopper_cli.procs import terminate
from services.motor_bridge.core import SERVO_NAMES, AuxEncoderSource, BridgeCore, ServoReply
from services.motor_bridge.moteus_io import make_controllers
from services.sim.model import default_start_pose
from services.sim.servos import decode_request, encode_reply
from shared import messages as m
from shared import stats, topics
from shared.can_cycle import CycleServerBus, ZenohCycleDevice
from shared.config import RobotConfig, load_robot
from shared.runtime import Service, query_status
from shared.zenoh_config import ZenohSettings, free_loopback_port, open_session

BIN = Path(sys.executable).parent
START_TIMEOUT_S = 60.0
RAW_PING, RAW_PONG = "bench/raw/ping", "bench/raw/pong"  # outside hopper/**: not recorded




def percentiles_us(samples_ns: list[int]) -> tuple[float, float]:
    """(p50, p99) in µs."""
    p50, p99 = stats.percentiles(samples_ns, (0.5, 0.99))
    return p50 / 1e3, p99 / 1e3


def per_call_us(fn: Callable[[], object], n: int = 2000, repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean time of ``n`` calls, µs."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter_ns() - t0) / n / 1e3)
    return statistics.median(runs)


# ------------------------------------------------------------------------------------------ 1. CPU cost
def cpu_costs(robot: RobotConfig) -> dict[str, float]:
    servos = robot.servos
    encoders = AuxEncoderSource(servos.pitch_encoder, servos.yaw_encoder)
    ctl = make_controllers(servos, encoders, None)  # the builders and parsers need no transport
    hip = ctl["hip"]
    cmd = hip.make_position(position=math.nan, velocity=0.0, feedforward_torque=0.5, kp_scale=0.0, kd_scale=0.0,
                            maximum_torque=10.0, watchdog_timeout=0.1, query=True)
    values = {int(r): 0.1 for r in (Register.POSITION, Register.VELOCITY, Register.TORQUE, Register.ENCODER_1_POSITION,
                                    Register.ENCODER_1_VELOCITY, Register.ENCODER_2_POSITION,
                                    Register.ENCODER_2_VELOCITY)}
    values.update({int(Register.MODE): 10, int(Register.FAULT): 0, int(Register.VOLTAGE): 24,
                   int(Register.TEMPERATURE): 30})
    query = [(int(r), int(res)) for r, res in parse_registers(cmd.data).query]
    reply = encode_reply(query, values)
    reply_frame = Frame(arbitration_id=(servos.hip.id << 8), data=reply, dlc=len(reply), is_extended_id=True,
                        is_fd=True, bitrate_switch=True)
    can_frame = m.CanFrame(stamp_ns=0, seq=0, sender="bench", arbitration_id=0x8009, data=cmd.data,
                           is_extended_id=True, is_fd=True, bitrate_switch=True)
    wire = m.encode(can_frame)
    period_ns = round(1e9 / robot.sim.rate_hz)
    core = BridgeCore(servos, encoders, period_ns)
    core.on_controller_alive(True)
    core.on_arm(m.ArmRequest(stamp_ns=0, seq=0, operator="bench", controller_session="",
                                reason="in-process loop"))  # the bridge moves only when armed (issue 16)
    parsed = ServoReply.from_values(parse_registers(reply).response)
    replies = dict.fromkeys(SERVO_NAMES, parsed)
    target = m.JointTarget(0.1, 0.0, 11.0, 0.3, 0.5)
    tick = [0]

    def core_tick() -> None:
        now = tick[0] * period_ns
        core.step(now)
        state, _ = core.on_replies(replies, now)
        assert state is not None
        core.on_command(m.JointCommand(stamp_ns=now, seq=state.seq, hip=target, knee=target, state="s", jump=0,
                                       source_seq=state.seq))
        tick[0] += 1

    state, _ = core.on_replies(replies, 0)
    assert state is not None
    encode_cost = per_call_us(lambda: encode_reply(query, values))
    return {
        "make_position (1 servo)": per_call_us(lambda: hip.make_position(
            position=math.nan, velocity=0.0, feedforward_torque=0.5, kp_scale=0.0, kd_scale=0.0, maximum_torque=10.0,
            watchdog_timeout=0.1, query=True)),
        "make_stop (1 servo)": per_call_us(lambda: hip.make_stop(query=True)),
        "parse_registers (1 reply)": per_call_us(lambda: parse_registers(reply)),
        "Controller result parser (1 reply)": per_call_us(lambda: cmd.parse(reply_frame)),
        "hopper_zenoh encode (1 frame)": per_call_us(lambda: m.encode(can_frame)),
        "hopper_zenoh decode (1 frame)": per_call_us(lambda: m.decode(wire, m.CanFrame)),
        "core step + on_replies + on_command": per_call_us(core_tick),
        "JointState encode": per_call_us(lambda: m.encode(state)),
        "responder: parse + encode_reply (1 frame)": per_call_us(lambda: parse_registers(cmd.data)) + encode_cost,
        "moteus 2-servo cycle, instant in-process responder": instant_cycle_us(robot, values),
    }


class InstantServos(TransportDevice):
    """A moteus transport device that answers every query at once, in-process (no bus, no threads)."""

    def __init__(self, values: dict[int, float]) -> None:
        super().__init__()
        self.values = values

    def empty_bus_tx_safe(self) -> bool:
        return True

    async def transaction(self, requests: list[TransportDevice.Request], **kwargs: Any) -> None:
        for req in requests:
            arb = req.frame.arbitration_id
            query = [(int(r), int(res)) for r, res in parse_registers(req.frame.data).query]
            data = encode_reply(query, self.values)
            req.responses.append(Frame(arbitration_id=((arb & 0x7F) << 8) | ((arb >> 8) & 0x7F), data=data,
                                       dlc=len(data), is_extended_id=True, is_fd=True, bitrate_switch=True))


def instant_cycle_us(robot: RobotConfig, values: dict[int, float], n: int = 1000) -> float:
    """Median µs of a 2-servo ``transport.cycle`` through moteus' machinery with an instant responder
    (includes the responder's own parse + encode of each frame)."""
    servos = robot.servos
    transport = moteus.Transport(InstantServos(values))
    ctl = make_controllers(servos, AuxEncoderSource(servos.pitch_encoder, servos.yaw_encoder), transport)

    async def run() -> list[int]:
        samples = []
        for _ in range(n):
            frames = [c.make_position(position=math.nan, velocity=0.0, feedforward_torque=0.0, kp_scale=0.0,
                                      kd_scale=0.0, maximum_torque=1.0, watchdog_timeout=0.1, query=True)
                      for c in ctl.values()]
            t0 = time.perf_counter_ns()
            await transport.cycle(frames)
            samples.append(time.perf_counter_ns() - t0)
        return samples

    return statistics.median(asyncio.run(run())) / 1e3


# ------------------------------------------------------------------------------------------ 2. transport
def echo_servos(endpoint: str, robot: RobotConfig) -> None:
    """Child role: answer moteus queries for both servo ids with fixed values (no physics), and bounce
    any other frame back (id | 0x100); exits after 5 s without frames."""
    ids = frozenset((robot.servos.hip.id, robot.servos.knee.id))
    values = {int(Register.MODE): 0, int(Register.POSITION): 0.1, int(Register.VELOCITY): 0.0,
              int(Register.TORQUE): 0.0, int(Register.FAULT): 0}
    inner = can.Bus(interface="hopper_zenoh", channel=robot.servos.channel, zenoh_connect=endpoint, sender="echo")
    with CycleServerBus(robot.servos.channel, ZenohSettings(connect=(endpoint,)), inner=inner) as bus, \
            open_session(ZenohSettings(connect=(endpoint,)), "echo") as raw:
        pong = raw.declare_publisher(RAW_PONG, congestion_control=zenoh.CongestionControl.BLOCK,
                                     priority=zenoh.Priority.REAL_TIME, express=True)
        raw.declare_subscriber(RAW_PING, zenoh.handlers.Callback(lambda smp: pong.put(smp.payload), indirect=False))
        while (msg := bus.recv(5.0)) is not None:
            req = decode_request(msg.arbitration_id, bytes(msg.data), ids)
            if req is None:
                bus.send(can.Message(arbitration_id=msg.arbitration_id | 0x100, data=msg.data, is_extended_id=True,
                                     is_fd=True))
            elif req.reply_wanted:
                bus.send(can.Message(arbitration_id=req.reply_id(), data=encode_reply(req.query, values),
                                     is_extended_id=True, is_fd=True, bitrate_switch=True))


def frame_ping_pong(endpoint: str, channel: str, n: int, gap_s: float) -> tuple[float, float]:
    """One frame out, one back, blocking ``recv`` (no asyncio, no moteus); ``gap_s`` idle between pings."""
    with can.Bus(interface="hopper_zenoh", channel=channel, zenoh_connect=endpoint, sender="bench") as bus:
        ping = can.Message(arbitration_id=0x7E, data=bytes(32), is_extended_id=True, is_fd=True)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:  # until the echo's subscription reached us
            bus.send(ping)
            if bus.recv(0.05) is not None:
                break
            if time.monotonic() > deadline:
                raise RuntimeError("no echo")
        while bus.recv(0.05) is not None:
            pass
        samples = []
        for _ in range(n):
            if gap_s:
                time.sleep(gap_s)  # idle like a control loop between ticks, not a synchronisation
            t0 = time.perf_counter_ns()
            bus.send(ping)
            if bus.recv(1.0) is None:
                raise RuntimeError("echo lost")
            samples.append(time.perf_counter_ns() - t0)
    return percentiles_us(samples)


def raw_zenoh_rtt(endpoint: str, n: int, size: int = 64) -> tuple[float, float]:
    """Plain zenoh ping-pong through the same router with the echo child (no codec, no Service)."""
    with open_session(ZenohSettings(connect=(endpoint,)), "bench") as s:
        sub = s.declare_subscriber(RAW_PONG, zenoh.handlers.FifoChannel(16))
        pub = s.declare_publisher(RAW_PING, congestion_control=zenoh.CongestionControl.BLOCK,
                                  priority=zenoh.Priority.REAL_TIME, express=True)
        payload = bytes(size)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:  # until the echo path is routed
            pub.put(payload)
            if sub.try_recv() is not None:
                break
            if time.monotonic() > deadline:
                raise RuntimeError("no raw echo")
            time.sleep(0.01)  # poll interval of the handshake, bounded by the deadline
        while sub.try_recv() is not None:
            pass
        samples = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            pub.put(payload)
            sub.recv()
            samples.append(time.perf_counter_ns() - t0)
    return percentiles_us(samples)


def moteus_cycles(endpoint: str, robot: RobotConfig, n: int, cycle_link: bool = False) -> tuple[float, float]:
    """2-servo ``transport.cycle`` (command + query each) as the bridge sends it, without the bridge shell.

    ``cycle_link``: over shared/can_cycle.py (one message per cycle each way) instead of ``hopper_zenoh``.
    """
    servos = robot.servos

    async def run() -> list[int]:
        transport = (moteus.Transport(ZenohCycleDevice(ZenohSettings(connect=(endpoint,)), servos.channel))
                     if cycle_link else
                     moteus.PythonCan(interface="hopper_zenoh", channel=servos.channel, zenoh_connect=endpoint,
                                      sender="bench"))
        try:
            ctl = make_controllers(servos, AuxEncoderSource(servos.pitch_encoder, servos.yaw_encoder), transport)

            def frames() -> list[Any]:  # what the bridge sends: pure torque (here 0 Nm) + the query
                return [c.make_position(position=math.nan, velocity=0.0, feedforward_torque=0.0, kp_scale=0.0,
                                        kd_scale=0.0, maximum_torque=1.0, watchdog_timeout=servos.watchdog_timeout_s,
                                        query=True) for c in ctl.values()]

            deadline = time.monotonic() + START_TIMEOUT_S
            while True:
                try:
                    await asyncio.wait_for(transport.cycle(frames()), 0.2)
                    break
                except TimeoutError:
                    if time.monotonic() > deadline:
                        raise
            samples = []
            for _ in range(n):
                t0 = time.perf_counter_ns()
                await asyncio.wait_for(transport.cycle(frames()), 1.0)
                samples.append(time.perf_counter_ns() - t0)
            return samples
        finally:
            transport.close()

    return percentiles_us(asyncio.run(run()))


# ------------------------------------------------------------------------------------------ processes
class Bench:
    """A router, the sim, a stand-in controller and the bridge as subprocesses, plus a probe session."""

    def __init__(self, robot: RobotConfig) -> None:
        self.robot = robot
        self.port = free_loopback_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.start("router", [str(BIN / "hopper-router"), "--listen", self.endpoint])
        self.probe = self._connect()
        self.events: list[m.SafetyEvent] = []
        self.last_stamp_ns = 0
        self.probe.subscribe(topics.BRIDGE_EVENTS, self.events.append)
        self.probe.subscribe(topics.JOINT_STATE, self._on_state)

    def _connect(self) -> Service:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                return Service("bench", ZenohSettings.client(self.port)).__enter__()
            except Exception:  # the router is still starting
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def _on_state(self, s: m.JointState) -> None:
        self.last_stamp_ns = s.stamp_ns

    def start(self, name: str, argv: list[str]) -> None:
        self.procs[name] = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL)

    def stop(self, name: str) -> None:
        proc = self.procs.pop(name, None)
        if proc is not None:
            terminate(proc, 10.0, name)

    def close(self) -> None:
        for name in reversed(list(self.procs)):
            if name != "router":
                self.stop(name)
        self.probe.close()
        self.stop("router")

    def sim(self, mode: str) -> None:
        self.start("sim", [str(BIN / "hopper-sim"), "--connect", self.endpoint, "--time-mode", mode, "--flat"])

    def hold(self) -> None:
        pose = default_start_pose(self.robot)
        kp, kd = self.robot.states.staging.kp, self.robot.states.staging.kd
        self.start("hold", [sys.executable, "-m", "services.motor_bridge.hold", "--arm", "--connect", self.endpoint,
                            "--log-level", "WARNING", "--hip", str(pose.hip_rad), "0", str(kp[0]), str(kd[0]), "0",
                            "--knee", str(pose.knee_rad), "0", str(kp[1]), str(kd[1]), "0"])

    def bridge(self, mode: str, *extra: str) -> float:
        """Start the bridge; the monotonic time it reported ready."""
        n = len(self.events)
        self.start("bridge", [str(BIN / "hopper-motor-bridge"), "--connect", self.endpoint, "--time-mode", mode,
                              "--log-level", "WARNING", *extra])
        deadline = time.monotonic() + START_TIMEOUT_S
        while not any(e.kind == "ready" for e in self.events[n:]):
            if time.monotonic() > deadline or self.procs["bridge"].poll() is not None:
                raise RuntimeError("the bridge did not become ready")
            time.sleep(0.01)
        return time.monotonic()

    def status(self, service: str) -> dict[str, float]:
        for st in query_status(self.probe.session, timeout=2.0):
            if st.service == service:
                return st.info
        return {}


def realtime_sweep(bench: Bench, rates: list[float], seconds: float, link: str) -> list[dict[str, Any]]:
    bench.sim("realtime")
    bench.hold()
    rows = []
    for rate in rates:
        bench.bridge("realtime", "--set", f"control.rate_hz={rate}", "--set", f"servos.interface={link}")
        time.sleep(seconds)  # the measurement window itself, not a synchronisation
        st = bench.status("motor_bridge")
        bench.stop("bridge")
        rows.append({"rate_hz": rate, "ticks": st.get("cycles", 0.0), "missed": st.get("missed_ticks", math.nan),
                     "p50_us": st.get("cycle_p50_us", math.nan), "p99_us": st.get("cycle_p99_us", math.nan),
                     "safe": st.get("safe_entries", math.nan)})
        print(f"  {rate:7.0f} Hz: {rows[-1]['ticks']:7.0f} ticks, {rows[-1]['missed']:5.0f} missed, "
              f"cycle p50 {rows[-1]['p50_us']:6.0f} us p99 {rows[-1]['p99_us']:6.0f} us, "
              f"safe-state entries {rows[-1]['safe']:.0f}", flush=True)
    bench.stop("hold")
    bench.stop("sim")
    return rows


def transport_breakdown(bench: Bench, n: int) -> None:
    channel = bench.robot.servos.channel
    bench.start("echo", [sys.executable, __file__, "--echo-servos", bench.endpoint])
    rows = [("plain zenoh ping-pong (64 B, no codec), back to back", raw_zenoh_rtt(bench.endpoint, n)),
            ("hopper_zenoh frame ping-pong, back to back", frame_ping_pong(bench.endpoint, channel, n, 0.0)),
            ("hopper_zenoh frame ping-pong, 1 ms idle between", frame_ping_pong(bench.endpoint, channel, n, 1e-3)),
            ("moteus 2-servo cycle vs physics-free responder", moteus_cycles(bench.endpoint, bench.robot, n)),
            ("  same, one message per cycle (hopper_zenoh_cycle)", moteus_cycles(bench.endpoint, bench.robot, n, True))]
    bench.stop("echo")
    bench.sim("lockstep")
    rows.append(("moteus 2-servo cycle vs hopper-sim (lockstep)", moteus_cycles(bench.endpoint, bench.robot, n)))
    rows.append(("  same, one message per cycle (hopper_zenoh_cycle)",
                 moteus_cycles(bench.endpoint, bench.robot, n, True)))
    bench.stop("sim")
    for name, (p50, p99) in rows:
        print(f"  {name:50s} p50 {p50:6.0f} us  p99 {p99:6.0f} us", flush=True)


def lockstep_run(bench: Bench, robot_seconds: float, link: str) -> tuple[float, dict[str, float]]:
    bench.sim("lockstep")
    bench.hold()
    t_ready = bench.bridge("lockstep", "--set", f"servos.interface={link}")
    bench.last_stamp_ns = 0  # forget earlier runs' (monotonic) stamps
    target_ns = round(robot_seconds * 1e9)
    deadline = t_ready + 20 * robot_seconds
    while bench.last_stamp_ns < target_ns:
        if time.monotonic() > deadline:
            raise RuntimeError("lockstep run too slow")
        time.sleep(0.005)
    wall = time.monotonic() - t_ready
    st = bench.status("motor_bridge")
    for name in ("bridge", "hold", "sim"):
        bench.stop(name)
    return wall, st


def cpu_section(robot: RobotConfig) -> None:
    print("1. CPU cost per call, in this process (µs)")
    costs = cpu_costs(robot)
    for name, us in costs.items():
        print(f"  {name:40s} {us:7.1f}")
    per_tick = (2 * costs["make_position (1 servo)"] + 2 * costs["Controller result parser (1 reply)"]
                + 2 * costs["hopper_zenoh encode (1 frame)"] + 2 * costs["hopper_zenoh decode (1 frame)"]
                + costs["core step + on_replies + on_command"] + costs["JointState encode"])
    print(f"  => bridge-side CPU per 2-servo tick (builders, parsers, frame codec, core, state encode): "
          f"{per_tick:.0f} µs", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rates", type=float, nargs="+", default=[130, 250, 500, 750, 1000],
                   help="real-time control rates to try, Hz (default: the thesis rig's 130 Hz up to 1 kHz)")
    p.add_argument("--seconds", type=float, default=5.0, help="measurement window per rate (default 5)")
    p.add_argument("--robot-seconds", type=float, default=22.0, help="lockstep run length in sim time (default 22)")
    p.add_argument("--samples", type=int, default=2000, help="round trips per transport measurement (default 2000)")
    p.add_argument("--links", nargs="+", default=["hopper_zenoh", "hopper_zenoh_cycle"],
                   help="the bridge's servos.interface values to compare in 3. and 4. (default: both sim links)")
    p.add_argument("--skip-cpu", action="store_true", help="skip 1. (the CPU cost per call)")
    p.add_argument("--echo-servos", metavar="ENDPOINT", help=argparse.SUPPRESS)  # child role
    args = p.parse_args(argv)
    robot = load_robot()
    if args.echo_servos:
        echo_servos(args.echo_servos, robot)
        return 0

    if not args.skip_cpu:
        cpu_section(robot)

    bench = Bench(robot)
    try:
        print(f"2. transport, {args.samples} round trips each", flush=True)
        transport_breakdown(bench, args.samples)
        for link in args.links:
            print(f"2./3. real time, bridge on {link}: bridge cycle and missed ticks per control rate "
                  f"({args.seconds:.0f} s each; sim realtime at {robot.sim.rate_hz:.0f} Hz)", flush=True)
            rows = realtime_sweep(bench, args.rates, args.seconds, link)
            ok = [r["rate_hz"] for r in rows if r["missed"] == 0 and r["ticks"] > 0]
            print(f"  => highest rate with zero missed ticks: {max(ok):.0f} Hz" if ok else "  => none without misses")
        for link in args.links:
            print(f"4. lockstep, bridge on {link}: {args.robot_seconds:.0f} s of robot time at "
                  f"{robot.sim.rate_hz:.0f} Hz", flush=True)
            wall, st = lockstep_run(bench, args.robot_seconds, link)
            print(f"  wall time {wall:.1f} s ({args.robot_seconds / wall:.2f}x real time), "
                  f"{wall / args.robot_seconds * 1e6 / robot.sim.rate_hz:.0f} us per tick; "
                  f"{st.get('command_wait_timeouts', math.nan):.0f} command wait timeouts")
            for phase in ("cycle", "tick_wait", "command_wait"):
                print(f"    {phase:13s} p50 {st.get(f'{phase}_p50_us', math.nan):6.0f} us  "
                      f"p99 {st.get(f'{phase}_p99_us', math.nan):6.0f} us")
    finally:
        bench.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
