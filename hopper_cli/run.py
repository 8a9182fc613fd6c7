"""``hopper run``: plan a course and run it to the goal, every service in its own process.

Starts the router, the recorder, the simulator (or, with ``--hardware``, nothing: the bridge talks to
the real CAN interface of the robot config), the planner, the estimator, the controller and the motor
bridge; watches the run (jump k/N, state, landing error per jump); stops everything cleanly; writes
``run.mcap``, ``summary.json`` and the plots into the output folder.
"""

from __future__ import annotations

import argparse
import atexit
import collections
import contextlib
import json
import math
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from hopper_cli import hardware, progress
from hopper_cli.procs import ProcessGroup, wait_router
from hopper_cli.run_summary import SURFACE_TOL_M, RunSummary, final_line, summarize
from hopper_cli.stop import send_stop
from shared import messages as m
from shared import run_info
from shared import security as bus_security
from shared import topics as t
from shared.arming import ArmWatch, arm_bridge
from shared.config import RobotConfig, load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.errors import ConfigError, HopperError
from shared.landings import JumpBook
from shared.mcap_io import read_log, repair
from shared.messages import ControllerEventName as Ev
from shared.messages import ControllerState as State
from shared.runtime import Service, query_status, setup_logging, wait_alive
from shared.scenario import load_scenario, resolve_scenario_path
from shared.service_cli import apply_overrides, describe_realtime, latency_hold
from shared.zenoh_config import ZenohSettings, free_loopback_port

FOOT_HISTORY = 2048  # estimates kept for judging touchdowns (~8 s at 250 Hz)
LANDING_WAIT_S = 5.0  # at the end, how long the last landing waits for its tick's estimate (wall s)
SERVICES_SIM = ("sim", "planner", "estimator", "controller")


def build_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--course", default=None,
                   help="course name or TOML path (default: the --scenario's course, else seed_parkour)")
    p.add_argument("--scenario", default=None, metavar="NAME_OR_TOML",
                   help="a changing world: the sim moves the course's boxes as this scenario file says "
                        "(config/scenarios/), the obstacle tracker reports them, the planner replans around them")
    p.add_argument("--dynamic", action="store_true",
                   help="a changing world without a script: the tracker runs, and boxes move by hand "
                        "(hopper course move BOX X)")
    p.add_argument("--robot", default=None,
                   help="robot config name or TOML path (default: sim_rt, the thesis leg tuned for the sim, one file "
                        "for lockstep and --realtime; with --hardware thesis_leg_v2, the rig as the thesis ran it)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override a robot config field for every service, e.g. control.feedback=replan")
    p.add_argument("--realtime", action="store_true", help="run the sim at wall-clock rate (default: lockstep)")
    p.add_argument("--hardware", action="store_true",
                   help="no sim: the bridge drives the real servos in real time (robot thesis_leg_v2 by default; "
                        "sim-only settings are refused; see docs/hardware.md)")
    p.add_argument("--transport", default=None, metavar="INTERFACE[:CHANNEL]",
                   help="--hardware: the servos' moteus transport, e.g. fdcanusb:/dev/ttyACM0, fdcanusb (detect), "
                        "pi3hat, socketcan:can0, auto (default: servos.interface/channel of the robot file)")
    p.add_argument("--rehearsal", action="store_true",
                   help="--hardware through the real transport code with simulated servos: the sim serves them as "
                        "a simulated fdcanusb on a pseudo-terminal that the bridge opens with moteus.Fdcanusb")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<timestamp>/)")
    p.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free port)")
    p.add_argument("--timeout-s", type=float, default=180.0, help="wall-clock limit of the whole run (s)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--keep-going", action="store_true",
                   help="do not end the run at a landing off the planned surface (default: that is a failure)")
    p.add_argument("--security-dir", type=Path, default=None, metavar="DIR",
                   help=f"bus credentials (default ${bus_security.ENV_DIR}, else {bus_security.DEFAULT_DIR} if it "
                        "holds some, else ephemeral ones made for this run in a private temp folder)")
    p.add_argument("--insecure", action="store_true", help="an open bus: no login, no access control")


@dataclass
class Monitor:
    """Watches the bus during a run: plan, controller transitions, foot state, deaths."""

    n_jumps: int = 0
    state: str = "?"
    jump: int = 0
    foot: m.FootState | None = None
    finished: threading.Event = field(default_factory=threading.Event)
    failure: str = ""
    lines: list[str] = field(default_factory=list)
    # the plan each jump was launched on: the one the controller adopted (its event may come before the plan itself)
    _book: JumpBook = field(default_factory=JumpBook)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    surface_tol_m: float = SURFACE_TOL_M
    watched: set[str] = field(default_factory=set)  # the services this run started: only their deaths fail it
    bridge_ready: threading.Event = field(default_factory=threading.Event)
    plan_adopted: threading.Event = field(default_factory=threading.Event)
    # the recent estimates (foot states arrive on their own subscription, in no fixed order with the events): a
    # touchdown is judged on the estimate of its tick (stamped as its event), or the first one after it
    _feet: collections.deque[m.FootState] = field(default_factory=lambda: collections.deque(maxlen=FOOT_HISTORY))
    _pending: list[tuple[int, int, float]] = field(default_factory=list)  # (jump, event stamp, received): touchdowns
    _foot_came: threading.Event = field(default_factory=threading.Event)  # awaiting their estimate
    # a changing world (issue 18): each box move the sim began and each lift-off, as received (monotonic s)
    _moves: list[tuple[float, m.ObstacleMove]] = field(default_factory=list)
    _liftoff_rx: dict[int, float] = field(default_factory=dict)
    moved_in_flight: int = 0  # landings off their planned surface because a box moved during the flight

    def on_plan(self, plan: m.Plan) -> None:
        with self._lock:
            self._book.on_plan(plan)
            if plan.status == "infeasible":
                self.fail(f"the planner found no plan: {plan.message}")
            else:
                self.say(f"plan {plan.plan_id}: {len(plan.jumps)} jumps from jump {plan.first_jump + 1}, "
                         f"total flight {plan.objective_s:.4f} s, status {plan.status}, gap {plan.gap:.1e}")

    def on_event(self, ev: m.ControllerEvent) -> None:
        with self._lock:  # the controller's plan: its jumps and their number count (a replan can add or drop
            landing = self._book.on_event(ev)  # jumps; a plan the controller ignored counts for nothing)
            if ev.event == Ev.PLAN_ADOPTED and self._book.n_jumps is not None:
                self.n_jumps = self._book.n_jumps
        if ev.event == Ev.PLAN_ADOPTED:
            self.plan_adopted.set()
            return
        if ev.event != Ev.TRANSITION:
            return
        with self._lock:
            self.state, self.jump = ev.to_state, ev.jump
            if ev.to_state == State.FLIGHT:
                self._liftoff_rx[ev.jump - 1] = time.monotonic()
            if landing is not None:  # the plan it was launched on may have come after the launch: looked up now
                self._pending.append((landing.k + 1, ev.stamp_ns, time.monotonic()))
                self._judge_landings()
            # done once the last landing has settled (REPOSITION); the final alignment to the last staging
            # angle moves no further along the course (and never ends after a backflip)
            if self.n_jumps and ev.jump >= self.n_jumps and ev.to_state in (State.REPOSITION, State.STAGING):
                self.finished.set()

    def planned(self, k: int) -> tuple[float, float]:
        """Planned landing (x, z in m) of jump index ``k`` on the plan it was launched on; NaN if unknown."""
        pj = self._book.planned(k)
        return (math.nan, math.nan) if pj is None else (pj.x_land_m, pj.z_land_m)

    def _judge_landings(self) -> None:
        """Judge each pending touchdown whose tick's estimate is in (an estimate stamped at or after its event
        arrived), in order (caller holds the lock)."""
        while self._pending and self._feet and self._feet[-1].stamp_ns >= self._pending[0][1]:
            jump, stamp_ns, rx = self._pending.pop(0)
            self._touchdown(jump, self._foot_at(stamp_ns), rx)

    def _foot_at(self, stamp_ns: int) -> m.FootState | None:
        """The estimate of the tick stamped ``stamp_ns`` (the controller stamps its events with the estimate it
        answers); if this subscription lost that one (a state topic drops under load), the first one after it (the
        foot is down by then, an estimate before it may be in the air); the latest before it if none came after."""
        after = [f for f in self._feet if f.stamp_ns >= stamp_ns]
        if after:
            return after[0]
        return self._feet[-1] if self._feet else None

    def flush_landings(self, timeout_s: float = LANDING_WAIT_S) -> None:
        """At the end: judge the touchdowns still waiting once the estimates of their ticks came (the run ends on the
        last landing's events, and this process's estimate subscription may lag behind them), or after ``timeout_s``
        on the estimates that came."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if not self._pending:
                    return
                self._foot_came.clear()
            self._foot_came.wait(min(0.05, max(0.0, deadline - time.monotonic())))
        with self._lock:
            while self._pending:
                jump, stamp_ns, rx = self._pending.pop(0)
                self._touchdown(jump, self._foot_at(stamp_ns), rx)

    def _touchdown(self, jump: int, foot: m.FootState | None, rx: float = math.inf) -> None:
        """Report the landing of ``jump`` (1-based) at estimate ``foot`` (its event received at ``rx``); a landing off
        the planned surface ends the run, unless a box moved during that flight (the world changed under it)."""
        x, z = (foot.foot_x_m, foot.foot_z_m) if foot is not None else (math.nan, math.nan)
        xp, zp = self.planned(jump - 1)
        self.say(f"jump {jump}/{self.n_jumps}: touchdown at x = {x:.3f} m, z = {z:+.3f} m "
                 f"(planned {xp:.3f} m, error {100 * (x - xp):+.1f} cm)")
        if self.surface_tol_m > 0.0 and not abs(z - zp) <= self.surface_tol_m:
            lift = self._liftoff_rx.get(jump - 1, math.inf)
            moves = [mv for t_rx, mv in self._moves if lift <= t_rx <= rx]
            if moves:
                self.moved_in_flight += 1
                self.say(f"jump {jump} landed off its planned surface (z = {z:+.3f} m, planned {zp:.3f} m): "
                         f"{'; '.join(f'box {mv.box} moved to {mv.x_m:.3f} m' for mv in moves)} during its flight; "
                         "the replan from here says what changed")
                return
            self.fail(f"jump {jump} missed its landing: foot at z = {z:+.3f} m, planned surface z = {zp:.3f} m "
                      f"(x = {x:.3f} m, planned {xp:.3f} m)")

    def on_foot(self, foot: m.FootState) -> None:
        self.foot = foot
        with self._lock:
            self._feet.append(foot)
            if self._pending:
                self._judge_landings()
        self._foot_came.set()

    def on_moved(self, mv: m.ObstacleMove) -> None:
        """A box move the sim began (scripted or by hand)."""
        with self._lock:
            self._moves.append((time.monotonic(), mv))
        self.say(f"box {mv.box} moves to x = {mv.x_m:.3f} m ({mv.reason})")

    def on_bridge(self, ev: m.SafetyEvent) -> None:
        if ev.kind == "ready":
            self.bridge_ready.set()
        if ev.kind == "fault":
            self.fail(f"servo fault reported by {ev.source}: {ev.reason}")
        # a latch for a vanished controller: the liveliness watch names the dead service (the clearer message)
        if ev.kind == "latched" and not self.finished.is_set() and "liveliness token gone" not in ev.reason:
            self.fail(f"the motor bridge latched its safe state: {ev.reason}")

    def on_alive(self, name: str, alive: bool) -> None:
        """A liveliness token came or went: only the services this run started count (``watched``); viewers and
        replays (``hopper foxglove``, ``hopper replay``, ...) come and go freely."""
        if not alive and name in self.watched and not self.finished.is_set():
            self.fail(f"service {name} died (its liveliness token is gone)")

    def fail(self, why: str) -> None:
        if not self.failure:
            self.failure = why
        self.finished.set()

    def say(self, line: str) -> None:
        self.lines.append(line)


def _service_args(name: str, ep: str, *, robot_path: Path, course_path: Path, overrides: list[str],
                  realtime: bool, out: Path, rt_in_lockstep: bool = False, scenario: Path | None = None) -> list[str]:
    robot_args = ["--robot", str(robot_path)]
    for o in overrides:
        robot_args += ["--set", o]
    if not realtime and not rt_in_lockstep:  # lockstep waits for every process: keep the OS scheduling
        robot_args += ["--set", "realtime.enabled=false"]
    if name == "router":
        return ["--listen", ep, *robot_args]  # the robot file's [realtime.router] scheduling
    args = ["--connect", ep]
    if name == "recorder":
        return [*args, "-o", str(out / "run.mcap"), *robot_args]
    args += robot_args
    if name in ("sim", "planner"):
        args += ["--course", str(course_path)]
    if name == "sim" and scenario is not None:
        args += ["--scenario", str(scenario)]
    if name in ("sim", "motor_bridge", "controller", "estimator"):  # lockstep: the loop runs on the sim's clock
        args += ["--time-mode", "realtime" if realtime else "lockstep"]
    return args




def _security(args: argparse.Namespace) -> tuple[bus_security.Security | None, str]:
    """The run's bus credentials and how they were chosen; ephemeral ones are deleted when the run exits."""
    if args.insecure:
        return None, "open bus (--insecure)"
    given = args.security_dir or bus_security.from_env()
    if given is not None:
        sec = given if isinstance(given, bus_security.Security) else bus_security.Security(given)
        return sec, f"credentials {sec.dir}"
    if bus_security.Security(bus_security.DEFAULT_DIR).dictionary.exists():
        return bus_security.Security(bus_security.DEFAULT_DIR), f"credentials {bus_security.DEFAULT_DIR}"
    tmp = tempfile.mkdtemp(prefix="hopper-run-security-")  # 0700, this user's only
    atexit.register(shutil.rmtree, tmp, True)
    return bus_security.init(Path(tmp) / "bus"), "ephemeral credentials"


def _terminated(signum: int, frame: object) -> None:
    """SIGTERM (a kill, a supervisor, a CI timeout) ends the run like Ctrl-C: e-stop, then every service stopped."""
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    setup_logging("run", "WARNING")
    signal.signal(signal.SIGTERM, _terminated)  # the default action would leave every started service running
    args.hardware = args.hardware or args.rehearsal
    if args.transport and not args.hardware:
        raise ConfigError("--transport", "needs --hardware (the sim has its own CAN link)", args.transport, "cli")
    out: Path = args.out or Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    rig = hardware.plan(out, rehearsal=args.rehearsal, transport=args.transport) if args.hardware else None
    if rig is not None:
        args.overrides = [*args.overrides, *rig.overrides]
    robot_path = resolve_robot_path(args.robot or hardware.default_robot(args.hardware))
    scenario_path = resolve_scenario_path(args.scenario) if args.scenario else None
    scenario = load_scenario(scenario_path) if scenario_path is not None else None
    course_path = resolve_course_path(args.course or (scenario.course if scenario and scenario.course else
                                                      "seed_parkour"))
    robot: RobotConfig = apply_overrides(load_robot(robot_path), args.overrides)
    course = load_course(course_path)
    if scenario is not None:
        if args.hardware:
            raise ConfigError("--scenario", "moves the sim's boxes: not with --hardware (use --dynamic with a real "
                              "tracker)", args.scenario, "cli")
        scenario.check_course(course)
    if args.timeout_s <= 0:
        raise ConfigError("--timeout-s", "must be > 0", args.timeout_s, source="cli")
    if args.hardware:
        hardware.check(robot, args.overrides, rehearsal=args.rehearsal)
        args.realtime = True  # real servos run on the wall clock; lockstep needs the sim's ticks
    out.mkdir(parents=True, exist_ok=True)
    mode = ("hardware rehearsal" if args.rehearsal else "hardware" if args.hardware
            else "sim real-time" if args.realtime else "sim lockstep")
    run_info.write_description(run_info.describe(robot, course, robot_file=robot_path, course_file=course_path,
                                                 overrides=args.overrides, mode=mode, scenario=scenario,
                                                 scenario_file=scenario_path or ""), out / "run_info.json")
    extra_args = {name: list(a) for name, a in (rig.extra_args.items() if rig is not None else ())}
    extra_args.setdefault("recorder", []).extend(["--describe", str(out / "run_info.json")])  # what ran, in run.mcap
    port = args.port or free_loopback_port()
    ep = f"tcp/127.0.0.1:{port}"
    sec, sec_note = _security(args)
    prog = progress.RunProgress(None, enabled=not args.quiet and sys.stderr.isatty(), lockstep=not args.realtime)
    say = (lambda s: None) if args.quiet else prog.say
    say(f"hopper run: course {course.name} ({course_path}), robot {robot.name}, "
        f"{'real-time' if args.realtime else 'lockstep'}"
        f"{', hardware rehearsal (simulated fdcanusb)' if args.rehearsal else ', hardware' if args.hardware else ''}"
        f"{'' if not args.hardware else f', transport {robot.servos.interface} {robot.servos.channel}'}"
        f"{f', scenario {scenario.name} ({len(scenario.move)} moves)' if scenario else ''}"
        f"{', boxes tracked (hopper course move)' if args.dynamic else ''}; output {out}/; bus: {sec_note}")
    mon = Monitor(n_jumps=course.n_jumps or 0,
                  surface_tol_m=0.0 if args.keep_going else SURFACE_TOL_M)
    prog.mon = mon
    prog.start()  # planning time, then jumps done, sim time, ETA (a terminal only)
    services: tuple[str, ...] = (("planner", "estimator", "controller") if args.hardware and not args.rehearsal
                                 else SERVICES_SIM)
    if scenario is not None or args.dynamic:
        services = (*services, "tracker")
    say(describe_realtime(robot, ("router", "recorder", *services, "motor_bridge"), lockstep=not args.realtime))
    t0 = time.monotonic()
    with latency_hold(robot, "hopper run"), ProcessGroup(log_dir=out / "logs", security=sec) as pg:
        def start(name: str) -> None:
            pg.start(name, [*_service_args(name, ep, robot_path=robot_path, course_path=course_path,
                                           overrides=args.overrides, realtime=args.realtime, out=out,
                                           rt_in_lockstep=robot.realtime.in_lockstep, scenario=scenario_path),
                            *extra_args.get(name, [])])

        start("router")
        wait_router(port, pg)
        with Service("run", ZenohSettings(connect=(ep,), security=sec)) as svc:
            svc.subscribe(t.PLAN, mon.on_plan)
            svc.subscribe(t.CONTROLLER_EVENTS, mon.on_event)
            svc.subscribe(t.FOOT_STATE, mon.on_foot)
            svc.subscribe(t.BRIDGE_EVENTS, mon.on_bridge)
            svc.subscribe(t.OBSTACLE_MOVED, mon.on_moved)
            start("recorder")
            _require_alive(svc, pg, {"recorder"}, 20.0)
            for name in services:
                start(name)
            _require_alive(svc, pg, set(services), 60.0)
            start("motor_bridge")
            _require_alive(svc, pg, {"motor_bridge"}, 30.0)
            mon.watched = {p.name for p in pg.procs}  # watch only what we started
            svc.watch_alive(mon.on_alive)
            # the first plan may take long beside a busy box (the seed course's took over 60 s beside two CPU
            # hogs): the arm waits for it within the run's own --timeout-s
            _arm(svc, mon, pg, say, timeout_s=max(1.0, args.timeout_s - (time.monotonic() - t0)))
            with contextlib.suppress(OSError):  # a full disk: the run goes on (its summary finds room elsewhere)
                (out / "pids.json").write_text(json.dumps({p.name: p.popen.pid for p in pg.procs}))
            say("all services up; running")
            printed = 0
            try:
                while not mon.finished.wait(0.2):
                    printed = _flush_lines(mon, printed, say)
                    dead = sorted(pg.dead(), key=lambda p: p.name != "router")  # a dead router explains the rest
                    if dead:
                        mon.fail(f"the router died, and the bus with it: {dead[0].exit_message()}"
                                 if dead[0].name == "router" else f"service {dead[0].exit_message()}")
                    elif time.monotonic() - t0 > args.timeout_s:
                        mon.fail(f"timed out after {args.timeout_s:.0f} s in state {mon.state}, "
                                 f"jump {mon.jump}/{mon.n_jumps}")
            except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the e-stop, then the normal shutdown (bridge stops servos)
                send_stop(svc, "Ctrl-C or SIGTERM in hopper run", timeout_s=0.5)
                mon.fail("interrupted (Ctrl-C or SIGTERM): StopRequest sent, services stopped")
            _explain_death(mon, pg, out)
            mon.flush_landings()
            _flush_lines(mon, printed, say)
            mon.finished.set()
            # every service's status (deadline accounting) while all still run, before any is stopped
            started = [p.name for p in pg.procs]
            statuses = _collect_statuses(svc, set(started))
        prog.close()
        codes = pg.stop_all()
    rec = statuses.get("recorder", {})
    if rec.get("write_failed"):  # a full disk: the stack ran on, the log stops where the disk filled
        mon.fail(f"the recorder could not write {out / 'run.mcap'} (disk full?) after {rec.get('recorded', 0):.0f} "
                 f"messages, {rec.get('dropped_unwritten', 0):.0f} not written (see {out / 'logs' / 'recorder.log'})")
    log_path, summary = _summarize(out / "run.mcap", course.goal_x_m, mon, codes)
    summary.add_statuses({k: v for k, v in statuses.items() if k in started}, started)
    summary_path = _write_where_room(out / "summary.json", json.dumps(summary.to_json(), indent=2))
    if not args.no_plots:
        try:
            _plots(log_path, out, course_path, robot, say)
        except OSError as exc:
            say(f"plots skipped: {exc.strerror or exc}")
    wall = time.monotonic() - t0
    for line in summary.timing_lines():
        say(line)
    last, failed = final_line(summary, wall, str(summary_path), str(log_path))
    print(last, file=sys.stderr if failed else sys.stdout, flush=True)
    if failed:
        return 1
    return 0 if summary.reached_goal else 1


def _arm(svc: Service, mon: Monitor, pg: ProcessGroup, say: Callable[[str], None], timeout_s: float = 60.0) -> None:
    """The operator's go: once the bridge is ready and the controller adopted a plan, arm the bridge."""
    deadline = time.monotonic() + timeout_s
    checks = (("the motor bridge ready", mon.bridge_ready), ("the controller's plan adopted", mon.plan_adopted))
    for what, flag in checks:
        while not flag.wait(0.2):
            if mon.finished.is_set():
                return  # failed meanwhile: the run loop reports why
            dead = pg.dead()
            if dead:
                raise HopperError(f"service {dead[0].name} exited with code {dead[0].popen.returncode} before the "
                                  f"arm (see its log in {pg.log_dir})")
            if time.monotonic() > deadline:
                raise HopperError(f"not armed: no sign of {what} within {timeout_s:.0f} s (the rest of --timeout-s)")
    watch = ArmWatch()
    svc.subscribe(t.BRIDGE_EVENTS, watch.on_event)
    answer = arm_bridge(svc, watch, f"hopper run: bridge ready, plan {mon._book.adopted_id} adopted",
                        timeout_s=max(1.0, deadline - time.monotonic()), operator="hopper run")
    say(f"armed: {answer.reason}")


def _explain_death(mon: Monitor, pg: ProcessGroup, out: Path, wait_s: float = 3.0) -> None:
    """A liveliness token vanished: if that process has exited, say so with its exit code (the clearer message)."""
    if "liveliness token is gone" not in mon.failure:
        return
    for p in pg.procs:  # a dead router takes every token with it: name it, not whichever token went first
        if p.name == "router":
            try:
                p.popen.wait(min(1.0, wait_s))
            except subprocess.TimeoutExpired:
                break
            mon.failure = f"the router died, and the bus with it: {p.exit_message()}"
            return
    name = mon.failure.split()[1]
    procs = [p for p in pg.procs if p.name == name]
    if not procs:
        return
    try:
        procs[0].popen.wait(wait_s)
    except subprocess.TimeoutExpired:
        return  # still running: it hung or lost its session; the liveliness message stands
    mon.failure = f"service {procs[0].exit_message()}"


def _collect_statuses(svc: Service, names: set[str],
                      timeouts_s: tuple[float, ...] = (3.0, 5.0)) -> dict[str, dict[str, float]]:
    """Each started service's status info; a service that is slow to answer (a busy recorder) is asked again."""
    out: dict[str, dict[str, float]] = {}
    for timeout in timeouts_s:
        out.update({st.service: st.info for st in query_status(svc.session, svc.ns, timeout=timeout)
                    if st.service in names})
        if names <= set(out):
            break
    return out


def _flush_lines(mon: Monitor, printed: int, say: object) -> int:
    lines = mon.lines
    for line in lines[printed:]:
        say(line)  # type: ignore[operator]
    return len(lines)


def _require_alive(svc: Service, pg: ProcessGroup, names: set[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    missing = set(names)
    while missing and time.monotonic() < deadline:
        dead = [p for p in pg.dead() if p.name in names]
        if dead:
            raise HopperError(f"service {dead[0].exit_message()} at start-up")
        missing = wait_alive(svc.session, missing, min(1.0, max(0.1, deadline - time.monotonic())), svc.ns)
    if missing:
        raise HopperError(f"service(s) {', '.join(sorted(missing))} did not come up within {timeout_s:.0f} s")


def _write_where_room(path: Path, text: str) -> Path:
    """Write ``text`` to ``path``, or (a full disk) to a new temporary folder, said on stderr; the path written."""
    try:
        path.write_text(text)
        return path
    except OSError as exc:
        path.unlink(missing_ok=True)
        spare = Path(tempfile.mkdtemp(prefix="hopper-run-")) / path.name
        spare.write_text(text)
        print(f"hopper run: {path}: {exc.strerror or exc}; written to {spare} instead", file=sys.stderr, flush=True)
        return spare


def _repaired(log_path: Path) -> Path:
    """A truncated log made whole: beside it (replacing it), or in a temporary folder when its disk is full."""
    repaired = log_path.with_suffix(".repaired.mcap")
    try:
        repair(log_path, repaired)
        repaired.replace(log_path)
        return log_path
    except OSError:
        repaired.unlink(missing_ok=True)
    spare = Path(tempfile.mkdtemp(prefix="hopper-run-")) / log_path.name
    repair(log_path, spare)
    print(f"hopper run: no room to repair {log_path} beside it; repaired into {spare}", file=sys.stderr, flush=True)
    return spare


def _summarize(log_path: Path, goal_x_m: float, mon: Monitor, codes: dict[str, int | None]
               ) -> tuple[Path, RunSummary]:
    """The run's summary from its log (repaired if truncated); the log read and the summary."""
    try:
        summary = summarize(read_log(log_path), goal_x_m)
    except HopperError:
        log_path = _repaired(log_path)
        summary = summarize(read_log(log_path), goal_x_m)
    summary.failure = mon.failure
    if not summary.failure and not summary.reached_goal:
        summary.failure = "the run ended without reaching the goal"
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    if bad and not summary.failure:
        summary.failure = "unclean shutdown: " + ", ".join(f"{k} exited {v}" for k, v in bad.items())
    return log_path, summary


def _plots(log_path: Path, out: Path, course_path: Path, robot: RobotConfig, say: object) -> None:
    """The figures, drawn with the run's robot (its planner model draws the planned arcs)."""
    try:
        from hopper_cli import plot
    except ImportError:
        return
    try:
        result = plot.make_plots(log_path, out, course_path=course_path, robot=robot)
    except HopperError as exc:
        say(f"plots skipped: {exc}")  # type: ignore[operator]
        return
    for w in result.warnings:
        say(f"plot warning: {w}")  # type: ignore[operator]
    for f in result.files:
        say(f"figure: {f}")  # type: ignore[operator]
