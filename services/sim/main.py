"""``hopper-sim``: the MuJoCo rig with simulated moteus servos, on the bus.

The servos answer moteus CAN-FD frames on the servo link (:mod:`.links`), exactly as the real servos answer the
bridge on socketcan.  ``lockstep`` (default, deterministic): each frame is applied and answered at once with the
state at sim time t_k; when every servo has had its frame of the tick the sim advances one control period
(``1 / sim.rate_hz``, ``sim.substeps`` physics steps) and publishes ``SIM_TICK`` (tick k+1) and ``SIM_TRUTH``;
without frames it runs on in real time as :mod:`.lockstep` says, so the servos' own watchdogs still fire.
``realtime``: the sim steps physics with the monotonic clock and answers frames from the state of now.
``SIM_CONTROL`` requests: ``inject_fault`` (servo id, fault code), ``pause``, ``resume``.

The boxes (issue 18): the sim shows where they stand on ``SIM_OBSTACLES`` at start, on every move and, while a
tracker is on the bus, at ``tracker.rate_hz`` (sim time; the tracker observes that), plays ``--scenario``'s moves
and carries out ``OBSTACLE_MOVE`` requests (a hand on a box, ``hopper course move``); each move it begins goes out
on ``OBSTACLE_MOVED``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import can

from services.sim.cli import build_parser
from services.sim.core import SimCore
from services.sim.links import can_drops, open_servo_bus
from services.sim.lockstep import FrameWatch
from shared import messages as m
from shared import topics as t
from shared.errors import ConfigError
from shared.runtime import Publisher, Service, setup_logging
from shared.scenario import Started, load_scenario
from shared.service_cli import load_common, run_main

log = logging.getLogger("hopper.sim")
RECV_POLL_S = 0.05  # longest wait for a frame before checking the stop event
BRIDGE = "motor_bridge"  # the service whose frames drive the lockstep clock
TRACKER = "tracker"  # the boxes are shown at tracker.rate_hz while it is on the bus
BAD_LOG_INTERVAL_S = 1.0
MOVES_REMEMBERED = 64  # hand-move requests kept to recognise one sent again


class SimShell:
    """Owns the core, the CAN bus and the publishers; all core access is under :attr:`lock`."""

    def __init__(self, core: SimCore, svc: Service, bus: can.BusABC) -> None:
        self.core = core
        self.svc = svc
        self.bus = bus
        self.lock = threading.Lock()
        self.paused = False
        self.counts = {"frames": 0, "replies": 0, "bad_frames": 0, "stalls": 0, "overruns": 0,
                       "controls": 0, "bad_controls": 0, "obstacle_moves": 0, "bad_moves": 0}
        self._bad_log_next = 0.0
        self._tick_pub: Publisher[m.SimTick] = svc.publisher(t.SIM_TICK)
        self._truth_pub: Publisher[m.SimTruth] = svc.publisher(t.SIM_TRUTH)
        self._boxes_pub: Publisher[m.ObstaclePoses] = svc.publisher(t.SIM_OBSTACLES)
        self._moved_pub: Publisher[m.ObstacleMove] = svc.publisher(t.OBSTACLE_MOVED)
        # the boxes are shown every this many ticks (tracker.rate_hz of sim time, at most once a tick)
        self._boxes_every = max(1, round(core.robot.sim.rate_hz / core.robot.tracker.rate_hz))
        self._moves_done: dict[tuple[int, int], Started] = {}  # hand moves carried out, by request (stamp, seq)
        self.tracker_on = False  # a tracker is on the bus: show the boxes at its rate (else at start and on moves)
        self.watch = FrameWatch(BRIDGE)
        svc.subscribe(t.SIM_CONTROL, self.on_control)
        svc.subscribe(t.OBSTACLE_MOVE, self.on_move)
        svc.watch_tokens(t.PLAN_WAIT, self.on_plan_wait)
        svc.watch_alive(self.on_alive)

    # ---------------------------------------------------------------------------------- inputs
    def on_frame(self, msg: can.Message) -> None:
        """Apply one received frame and send the reply, if any (caller holds the lock)."""
        self.counts["frames"] += 1
        try:
            reply = self.core.handle_frame(msg.arbitration_id, bytes(msg.data))
        except ValueError as exc:
            self._bad(str(exc))
            return
        self._log_modes()
        if reply is None:
            return
        self.bus.send(can.Message(arbitration_id=reply.arbitration_id, data=reply.data, is_extended_id=True,
                                  is_fd=True, bitrate_switch=True))
        self.counts["replies"] += 1

    def _bad(self, error: str) -> None:
        self.counts["bad_frames"] += 1
        now = time.monotonic()
        if now >= self._bad_log_next:
            log.warning("dropped bad frame (%d so far): %s", self.counts["bad_frames"], error)
            self._bad_log_next = now + BAD_LOG_INTERVAL_S

    def on_control(self, msg: m.SimControl) -> None:
        """A ``SIM_CONTROL`` request (zenoh callback thread)."""
        with self.lock:
            if msg.command == "inject_fault" and self.core.inject_fault(msg.servo_id, int(msg.value)):
                log.info("fault %d injected into servo %d", int(msg.value), msg.servo_id)
            elif msg.command in ("pause", "resume"):
                self.paused = msg.command == "pause"
                log.info("%s at tick %d", "paused" if self.paused else "resumed", self.core.tick)
            else:
                self.counts["bad_controls"] += 1
                log.warning("ignored sim control %r (servo %d)", msg.command, msg.servo_id)
                return
            self.counts["controls"] += 1

    def on_move(self, msg: m.ObstacleMove) -> None:
        """An ``OBSTACLE_MOVE`` request (a hand on a box; zenoh callback thread): begun at the current sim time."""
        with self.lock:
            key = (msg.stamp_ns, msg.seq)
            if key in self._moves_done:  # hopper course move sends its request again until confirmed
                self._publish_moved(self._moves_done[key])
                return
            try:
                why = f"by hand: {msg.reason}" if msg.reason else "by hand"
                started = self.core.hand_move(msg.box, msg.x_m, msg.speed_mps, why)
            except ConfigError as exc:
                self.counts["bad_moves"] += 1
                log.warning("ignored obstacle move: %s", exc)
                return
            self._moves_done[key] = started
            while len(self._moves_done) > MOVES_REMEMBERED:
                self._moves_done.pop(next(iter(self._moves_done)))
            self._publish_moves()

    def _publish_moves(self) -> None:
        """Log and publish the moves begun since the last call (caller holds the lock)."""
        for mv in self.core.take_moves():
            self.counts["obstacle_moves"] += 1
            log.info("t = %.3f s: box %d moves %.3f -> %.3f m (%s)", mv.t_s, mv.box, mv.from_m, mv.to_m, mv.why)
            self._publish_moved(mv)
            self.publish_boxes()

    def _publish_moved(self, mv: Started) -> None:
        self._moved_pub.put(m.ObstacleMove(stamp_ns=round(mv.t_s * 1e9), seq=self._moved_pub.next_seq(), box=mv.box,
                                           x_m=mv.to_m, speed_mps=mv.speed_mps, reason=mv.why))

    def publish_boxes(self) -> None:
        if self.core.obstacles:
            self._boxes_pub.put(self.core.obstacle_poses(self._boxes_pub.next_seq()))

    def on_plan_wait(self, name: str, present: bool) -> None:
        with self.lock:
            self.watch.on_plan_wait(name, present)

    def on_alive(self, name: str, alive: bool) -> None:
        with self.lock:
            self.watch.on_alive(name, alive)
            if name == TRACKER:
                self.tracker_on = alive

    def _log_modes(self) -> None:
        """One line per servo mode change, with sim time (caller holds the lock); a watchdog timeout says how long
        after the servo's last command frame (sim time) it tripped -- the fault benches read these lines."""
        for c in self.core.mode_changes():
            log.log(logging.WARNING if c.watchdog else logging.INFO, "%s", c.describe())

    # ---------------------------------------------------------------------------------- outputs
    def advance(self) -> None:
        """Step one control period and publish the tick and the truth (caller holds the lock)."""
        self.core.step()
        self._publish_tick()

    def _publish_tick(self) -> None:
        self._log_modes()
        tick, now_ns = self.core.tick, self.core.time_ns
        self._tick_pub.put(m.SimTick(stamp_ns=now_ns, seq=self._tick_pub.next_seq(), tick=tick, sim_time_ns=now_ns))
        self.publish_truth()
        if self.core.moves:
            self._publish_moves()
        elif self.tracker_on and tick % self._boxes_every == 0:
            self.publish_boxes()

    def publish_truth(self) -> None:
        self._truth_pub.put(self.core.truth().message(self._truth_pub.next_seq()))

    def info(self) -> dict[str, float]:
        """Status-queryable values: counters, tick, sim time, servo modes and faults."""
        with self.lock:
            return {**{k: float(v) for k, v in self.counts.items()}, **self.core.status(), "paused": float(self.paused),
                    "can_dropped_bad": float(can_drops(self.bus))}  # undecodable CAN messages (the buses')

    # ---------------------------------------------------------------------------------- loops
    def run_lockstep(self, stop: threading.Event, stall_s: float) -> None:
        """Advance when every servo had its frame.  Once frames have flowed, the bridge's token gone with a servo under
        command, or ``stall_s`` (wall, ``lockstep.stuck_s``: the last resort) without a frame or a plan wait, runs the
        clock on in real time until frames come back."""
        period_s = self.core.period_ns * 1e-9
        last_frame: float | None = None
        next_free: float | None = None
        while not stop.is_set():
            now = time.monotonic()
            with self.lock:
                orphaned = next_free is None and self.watch.orphaned(last_frame, self.core.under_command)
            if orphaned:
                self.counts["stalls"] += 1
                log.warning("%s gone with servos under command: running on in real time", BRIDGE)
                next_free = now
            elif next_free is None and self.watch.stalled(now, last_frame, stall_s):
                self.counts["stalls"] += 1
                log.warning("no frames for %.2f s: running on in real time", stall_s)
                next_free = now
            wait = RECV_POLL_S if next_free is None else min(RECV_POLL_S, max(0.0, next_free - now))
            msg = self.bus.recv(wait)
            with self.lock:
                if msg is not None:
                    last_frame, next_free = time.monotonic(), None
                    self.on_frame(msg)
                    if self.core.all_commanded and self.paused:
                        self.core.discard_tick()
                    elif self.core.all_commanded:
                        self.advance()
                elif next_free is not None and time.monotonic() >= next_free:
                    if not self.paused:
                        self.advance()
                    next_free = max(next_free + period_s, time.monotonic() - period_s)

    def run_realtime(self, stop: threading.Event) -> None:
        """Step physics with the wall clock, in this one thread (no GIL hand-off between a stepping and a receiving
        thread): before each frame is answered it steps up to now (``SimCore.step_substeps``, one physics step of
        resolution), so the reply is the state of now and the command acts from now, as on the rig; while idle it
        wakes only at tick boundaries, steps the tick's rest and publishes the tick and the truth.  (Waking at every
        0.5 ms physics step instead cost ~2000 wake-ups a second: the sim was the stack's largest real-time CPU user,
        and a real-time stack that keeps a CPU busy starves normal tasks until the kernel's fair server takes 50 ms
        from every real-time thread on it, tests/host_probe.py.)  The clock starts at the first frame (as in lockstep,
        the rig stands still until the bridge talks to it).  More than two periods behind (a stall) re-anchors the
        clock: counted in ``overruns``, never made up in a burst."""
        core = self.core
        sub_ns = core.substep_ns
        start: int | None = None  # monotonic ns of the physics step count's zero
        done = 0  # physics steps since start
        while not stop.is_set():
            timeout = RECV_POLL_S
            if start is not None:  # while idle, wake at the next tick boundary (a frame steps up to now first)
                boundary = done + core.substeps - core.substep_in_tick
                timeout = min(RECV_POLL_S, max(0.0, (start + boundary * sub_ns - time.monotonic_ns()) * 1e-9))
            msg = self.bus.recv(timeout)
            now = time.monotonic_ns()
            if start is not None:
                due = (now - start) // sub_ns
                if due - done > 2 * core.substeps:
                    self.counts["overruns"] += 1
                    start, due = now - (done + 1) * sub_ns, done + 1
                with self.lock:
                    while done < due:
                        k = min(due - done, core.substeps - core.substep_in_tick)
                        done += k
                        if self.paused:
                            continue
                        if core.step_substeps(k):
                            self._publish_tick()
            if msg is not None:
                with self.lock:
                    self.on_frame(msg)
                if start is None:
                    start = time.monotonic_ns()


def run(args: argparse.Namespace) -> int:
    setup_logging("sim", args.log_level)
    common = load_common(args)
    robot = common.robot
    scenario = load_scenario(args.scenario) if args.scenario else None
    core = SimCore(robot, None if args.flat else common.course, scenario=scenario)
    channel = args.channel or robot.servos.channel
    shell: SimShell | None = None

    def info() -> dict[str, float]:
        return shell.info() if shell is not None else {}

    bus = open_servo_bus(args, channel, common.zenoh)
    try:
        with Service("sim", common.zenoh, info=info) as svc:
            svc.install_signal_handlers()
            shell = SimShell(core, svc, bus)
            svc.add_drop_source(lambda: can_drops(bus) + shell.counts["bad_frames"])
            with shell.lock:
                shell.publish_truth()
                shell.publish_boxes()
            log.info("ready: %s mode, %.0f Hz x %d substeps, servos %s on %s", args.time_mode, robot.sim.rate_hz,
                     robot.sim.substeps, sorted(core.servo_ids), bus.channel_info)
            if args.time_mode == "lockstep":
                shell.run_lockstep(svc.stop_event, robot.lockstep.stuck_s)
            else:
                shell.run_realtime(svc.stop_event)
    finally:
        bus.shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-sim", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
