"""Kill -9 one service of a ``hopper run`` mid-flight and measure how fast the servos reach zero torque or damping
(issue 16: within 50 ms of the last good command, in both clock modes, and ``hopper run`` names the dead service).

:func:`kill_run` starts ``hopper run`` (its own router port and credentials), watches the controller's transitions
as ``viewer``, SIGKILLs the named service at the N-th entry into a controller state, waits for the run to end and
reads what happened from three records:

- the servo side, ``logs/sim.log``: the simulated moteus logs each watchdog timeout with its sim time and how long
  after the servo's last command frame it tripped (``services/sim/main.py``) -- the record when nothing commands
  the servos any more (bridge or router dead);
- the bridge side: its first safe-state entry (or latch, or shutdown stop) after the kill, from the bridge events
  (seen live), against the last good command: the joint state the newest command before that answers, from
  ``run.mcap`` -- the bridge's own staleness measure (both stamps on the bridge's clock: sim time in lockstep,
  CLOCK_MONOTONIC in real time); the damping frame goes out in the same tick;
- ``hopper run``'s last line (FAILED: ... naming the dead service).

What "within 50 ms" means in lockstep: the sim's clock advances only with the bridge's frames, so a dead peer
stops physical time; the figure is **sim time** (what the rig feels) and the wall time from the kill is reported
beside it.  In real time both are wall time.  ``bench/faults.py`` runs the whole matrix.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

from hopper_cli.procs import script_path
from shared import messages as m
from shared import security as bus_security
from shared import topics as t
from shared.errors import HopperError
from shared.mcap_io import read_log
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings, free_loopback_port

SERVICES = ("controller", "estimator", "motor_bridge", "router", "sim", "planner", "recorder")
CLOCKS: dict[str, tuple[str, ...]] = {"lockstep": (), "realtime": ("--realtime", "--robot", "sim_rt")}
BOUND_MS = 50.0  # issue 16: zero torque or damping within 50 ms of the last good command
SAFE_KINDS = ("safe_state", "latched", "fault", "shutdown")  # bridge events that end the commanded torque
_LOG_TS = r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3})"
SIM_TIMEOUT_RE = re.compile(_LOG_TS + r" sim WARNING servo (\d+): mode \d+ -> 11 \(watchdog timeout\) at sim t = "
                            r"([-\d.]+) s, ([-\d.naninf]+) ms after its last command frame")
KILLED_BY_WATCHDOG = ("motor_bridge", "router")  # nothing commands the servos any more: only their watchdog
ARMED = "ARMED"  # --at ARMED[:MS]: kill MS ms after the bridge's arm


@dataclass
class Outcome:
    """One kill: what ended the torque and when."""

    clock: str
    service: str
    at: str  # the controller state entry the kill was sent at, e.g. EXERTION:2
    safe: str = ""  # what ended the commanded torque (servo watchdog, bridge damping, stop, ...)
    last_good_to_safe_ms: float = math.nan  # the bound's figure: sim time in lockstep, wall time in real time
    time_base: str = ""
    kill_to_safe_wall_ms: float = math.nan
    message: str = ""  # hopper run's last line
    names_service: bool = False
    rc: int | None = None
    note: str = ""
    out: str = ""
    details: dict[str, float] = field(default_factory=dict)

    def meets_bound(self) -> bool | None:
        """The bound held (None where it does not apply: the sim is the world, or the log does not say)."""
        return None if math.isnan(self.last_good_to_safe_ms) else self.last_good_to_safe_ms <= BOUND_MS

    def to_json(self) -> dict[str, object]:
        d = asdict(self)
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


@dataclass
class _Watch:
    """Live record of the low-rate event topics (receive time in CLOCK_MONOTONIC ns)."""

    transitions: list[tuple[int, m.ControllerEvent]] = field(default_factory=list)
    bridge: list[tuple[int, m.SafetyEvent]] = field(default_factory=list)
    entered: threading.Event = field(default_factory=threading.Event)
    state: str = ""
    nth: int = 1

    def on_controller(self, ev: m.ControllerEvent) -> None:
        if ev.event != m.ControllerEventName.TRANSITION:
            return
        self.transitions.append((time.monotonic_ns(), ev))
        if sum(e.to_state == self.state for _, e in self.transitions) >= self.nth:
            self.entered.set()

    def on_bridge(self, ev: m.SafetyEvent) -> None:
        self.bridge.append((time.monotonic_ns(), ev))
        if self.state == ARMED and ev.kind == "armed":
            self.entered.set()


def parse_at(at: str) -> tuple[str, int]:
    """``STATE[:N]`` -> (state, n): the N-th entry (default 1) into a controller state; ``ARMED[:MS]``: MS ms
    (default 300) after the bridge's arm (the loop commanding, before the first push)."""
    state, _, n = at.partition(":")
    if state == ARMED:
        try:
            return state, int(n) if n else 300
        except ValueError:
            raise HopperError(f"--at {at!r}: MS must be an integer") from None
    if state not in {s.value for s in m.ControllerState}:
        raise HopperError(f"--at {at!r}: the state must be one of {[s.value for s in m.ControllerState]}")
    try:
        nth = int(n) if n else 1
    except ValueError:
        raise HopperError(f"--at {at!r}: N must be an integer") from None
    if nth < 1:
        raise HopperError(f"--at {at!r}: N must be >= 1")
    return state, nth


def sim_timeouts(log_path: Path, after_wall_s: float = -math.inf) -> list[tuple[float, int, float, float]]:
    """The simulated servos' watchdog timeouts in a sim log: (wall s, servo id, sim t s, ms after its last command
    frame), those logged at or after ``after_wall_s``."""
    out = []
    with contextlib.suppress(OSError):
        for line in log_path.read_text(errors="replace").splitlines():
            hit = SIM_TIMEOUT_RE.match(line)
            if hit:
                wall = datetime.strptime(hit.group(1), "%Y-%m-%d %H:%M:%S.%f").timestamp()
                if wall >= after_wall_s - 0.002:  # the log's ms resolution
                    out.append((wall, int(hit.group(2)), float(hit.group(3)), float(hit.group(4))))
    return out


def last_good_command_ns(log_path: Path, before_ns: int) -> int | None:
    """The stamp of the joint state that the newest command answering a state at or before ``before_ns`` answers:
    the bridge's own age reference for its last good command (None if the log has no such command)."""
    stamps: dict[int, int] = {}
    answered: list[int] = []
    with contextlib.suppress(HopperError, OSError):
        for rec in read_log(log_path, keys=[t.JOINT_STATE.key(), t.JOINT_COMMAND.key()]):
            if isinstance(rec.msg, m.JointState):
                stamps[rec.msg.seq] = rec.msg.stamp_ns
            elif isinstance(rec.msg, m.JointCommand):
                answered.append(rec.msg.source_seq)
    good = [stamps[s] for s in answered if s in stamps and stamps[s] <= before_ns]
    return max(good) if good else None


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.startswith("hopper run")]
    return lines[-1] if lines else (text.strip().splitlines() or [""])[-1]


def _wait_pids(out: Path, proc: subprocess.Popen[bytes], timeout_s: float) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    path = out / "pids.json"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise HopperError(f"hopper run ended (code {proc.returncode}) before its stack was up: "
                              f"{_last_line((out / 'run.stderr').read_text(errors='replace'))}")
        with contextlib.suppress(OSError, ValueError):
            pids = json.loads(path.read_text())
            if isinstance(pids, dict) and set(SERVICES) <= set(pids):
                return {str(k): int(v) for k, v in pids.items()}
        time.sleep(0.1)  # poll interval for the file hopper run writes once armed
    raise HopperError(f"no {path} after {timeout_s:.0f} s")


def kill_run(service: str, clock: str, out: Path, *, at: str = "EXERTION:2", course: str = "course0",
             extra: tuple[str, ...] = (), run_timeout_s: float = 240.0, up_timeout_s: float = 180.0) -> Outcome:
    """Start ``hopper run`` into ``out``, SIGKILL ``service`` at the controller state entry ``at``, measure.

    :raises HopperError: an unknown service or clock, a run that never comes up or never reaches the state.
    """
    if service not in SERVICES:
        raise HopperError(f"unknown service {service!r}: one of {list(SERVICES)}")
    if clock not in CLOCKS:
        raise HopperError(f"unknown clock {clock!r}: one of {list(CLOCKS)}")
    state, nth = parse_at(at)
    out.mkdir(parents=True, exist_ok=True)
    (out / "pids.json").unlink(missing_ok=True)  # a previous run's: never kill by stale pids
    res = Outcome(clock, service, at, out=str(out))
    sec_tmp = Path(tempfile.mkdtemp(prefix="hopper-faults-"))  # 0700, deleted below: never in the repo
    try:
        sec = bus_security.init(sec_tmp / "bus")
        port = free_loopback_port()
        argv = [script_path("hopper"), "run", "--course", course, "--out", str(out), "--no-plots", "--keep-going",
                "--quiet", "--port", str(port), "--security-dir", str(sec.dir), "--timeout-s", str(run_timeout_s),
                *CLOCKS[clock], *extra]
        with (out / "run.stdout").open("wb") as so, (out / "run.stderr").open("wb") as se:
            proc = subprocess.Popen(argv, stdout=so, stderr=se, stdin=subprocess.DEVNULL)
        try:
            _kill_and_wait(res, proc, out, sec=sec, port=port, state=state, nth=nth, service=service,
                           up_timeout_s=up_timeout_s, run_timeout_s=run_timeout_s)
        finally:
            if proc.poll() is None:  # as Ctrl-C: hopper run stops its services (a SIGKILL would orphan them)
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10)
    finally:
        shutil.rmtree(sec_tmp, ignore_errors=True)
    return res


def _join(settings: ZenohSettings, proc: subprocess.Popen[bytes], out: Path, timeout_s: float) -> Service:
    """The bench's session on the run's bus, as soon as its router takes clients (before the arm)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise HopperError(f"hopper run ended (code {proc.returncode}) before its router was up: "
                              f"{_last_line((out / 'run.stderr').read_text(errors='replace'))}")
        svc = Service("faults_bench", settings)
        try:
            return svc.__enter__()
        except HopperError:
            if time.monotonic() > deadline:
                raise
        time.sleep(0.1)  # poll interval while hopper run starts its router


def _kill_and_wait(res: Outcome, proc: subprocess.Popen[bytes], out: Path, *, sec: bus_security.Security, port: int,
                   state: str, nth: int, service: str, up_timeout_s: float, run_timeout_s: float) -> None:
    watch = _Watch(state=state, nth=nth)
    settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), security=sec, user="viewer")
    with _join(settings, proc, out, up_timeout_s) as svc:
        svc.subscribe(t.CONTROLLER_EVENTS, watch.on_controller)
        svc.subscribe(t.BRIDGE_EVENTS, watch.on_bridge)
        pids = _wait_pids(out, proc, up_timeout_s)
        deadline = time.monotonic() + run_timeout_s
        while not watch.entered.wait(0.05):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise HopperError(f"the run never entered {state} {nth} time(s) (rc {proc.poll()}): "
                                  f"{_last_line((out / 'run.stderr').read_text(errors='replace'))}")
        if state == ARMED:
            time.sleep(nth * 1e-3)  # the fault's place in the run (ms after the arm), not a synchronisation
        kill_wall, kill_ns = time.time(), time.monotonic_ns()
        try:
            os.kill(pids[service], signal.SIGKILL)
        except ProcessLookupError:
            raise HopperError(f"{service} (pid {pids[service]}) had already exited before the kill") from None
        entry_ns = ([rx for rx, ev in watch.bridge if ev.kind == "armed"] if state == ARMED
                    else [rx for rx, _ in watch.transitions])[-1]
        res.details["kill_after_entry_ms"] = (kill_ns - entry_ns) * 1e-6
        try:
            proc.wait(run_timeout_s)
        except subprocess.TimeoutExpired:
            res.note = f"hopper run did not end within {run_timeout_s:.0f} s of the kill"
    res.rc = proc.poll()
    res.message = _last_line((out / "run.stderr").read_text(errors="replace"))
    res.names_service = service in res.message
    _analyse(res, out, watch, kill_wall, kill_ns)


def _analyse(res: Outcome, out: Path, watch: _Watch, kill_wall: float, kill_ns: int) -> None:
    lockstep = res.clock == "lockstep"
    res.time_base = "sim" if lockstep else "wall"
    if res.service in KILLED_BY_WATCHDOG:  # nothing commands the servos any more: only their own watchdog
        trips = sim_timeouts(out / "logs" / "sim.log", kill_wall)
        ids = {sid for _, sid, _, _ in trips}
        if len(ids) >= 2:  # both servos
            first = {sid: min((w, ms) for w, s, _, ms in trips if s == sid) for sid in ids}
            res.safe = "servo watchdog: damping (moteus mode TIMEOUT)"
            res.last_good_to_safe_ms = max(ms for _, ms in first.values())
            res.kill_to_safe_wall_ms = (max(w for w, _ in first.values()) - kill_wall) * 1e3
        else:
            res.safe = f"no servo watchdog timeout logged for both servos ({sorted(ids)})"
        return
    after = [(rx, ev) for rx, ev in watch.bridge if rx >= kill_ns and ev.kind in SAFE_KINDS]
    if res.service == "sim":  # the sim is the world: with it gone no torque acts on anything
        res.safe = "the sim (the world) is gone: no torque acts"
        if after:
            rx, ev = after[0]
            res.note = f"bridge {ev.kind} {(rx - kill_ns) * 1e-6:.0f} ms after the kill: {ev.reason}"
        return
    before = [(rx, ev) for rx, ev in watch.bridge if rx < kill_ns and ev.kind in ("safe_state", "recovered", "armed")]
    if before and before[-1][1].kind == "safe_state":  # a late command (real time, loaded box) had put it there
        after = before[-1:]
        res.note = "already in the safe state at the kill"
    if not after:
        res.safe = "no safe state, latch or stop from the bridge after the kill"
        return
    rx, ev = after[0]
    res.kill_to_safe_wall_ms = (rx - kill_ns) * 1e-6
    res.safe = f"bridge {ev.kind}" + (f" ({ev.safe_state})" if ev.kind != "shutdown" else " (servos stopped)") \
        + f": {ev.reason}"
    if res.service == "recorder":  # its log ends at its death: the commands were good until the stop
        res.note = "the log ends at the recorder's death; commands were fresh until the bridge's stop"
        return
    good = last_good_command_ns(out / "run.mcap", ev.stamp_ns)
    if good is not None:
        res.last_good_to_safe_ms = (ev.stamp_ns - good) * 1e-6


def table(outcomes: list[Outcome]) -> str:
    """The per-service table (markdown)."""
    rows = ["| clock | killed | at | last good cmd -> zero torque / damping (ms) | kill -> safe (wall ms) | "
            "safe state reached | <= 50 ms | hopper run says |", "|---|---|---|---|---|---|---|---|"]
    for o in outcomes:
        ok = o.meets_bound()
        fig = "n/a" if math.isnan(o.last_good_to_safe_ms) else f"{o.last_good_to_safe_ms:.1f} ({o.time_base})"
        wall = "n/a" if math.isnan(o.kill_to_safe_wall_ms) else f"{o.kill_to_safe_wall_ms:.0f}"
        safe = o.safe + (f"; {o.note}" if o.note else "")
        rows.append(f"| {o.clock} | {o.service} | {o.at} | {fig} | {wall} | {safe} | "
                    f"{'n/a' if ok is None else 'yes' if ok else 'NO'} | {o.message} |")
    return "\n".join(rows)


@dataclass
class Runaway:
    """An injected runaway (``control.fault_flip_torque``: the controller's torque negated) and the guard."""

    clock: str
    armed_to_trip_s: float = math.nan  # the bridge's arm (the loop's first possible torque) to the guard's latch
    reason: str = ""  # the guard's trip
    safe_after: bool = False  # a safe-state entry followed the latch ...
    stayed_latched: bool = False  # ... and no arm or recovery until the end of the run
    message: str = ""
    rc: int | None = None
    out: str = ""


def runaway_run(clock: str, out: Path, *, course: str = "course0", extra: tuple[str, ...] = (),
                run_timeout_s: float = 180.0) -> Runaway:
    """``hopper run`` with the controller's torque sign flipped: when does the bridge's divergence guard latch, and does
    the bridge stay SAFE after it?  Read from run.mcap's bridge events (stamps on the bridge's clock)."""
    if clock not in CLOCKS:
        raise HopperError(f"unknown clock {clock!r}: one of {list(CLOCKS)}")
    out.mkdir(parents=True, exist_ok=True)
    res = Runaway(clock, out=str(out))
    argv = [script_path("hopper"), "run", "--course", course, "--out", str(out), "--no-plots", "--keep-going",
            "--quiet", "--timeout-s", str(run_timeout_s), *CLOCKS[clock], "--set", "control.fault_flip_torque=true",
            *extra]
    with (out / "run.stdout").open("wb") as so, (out / "run.stderr").open("wb") as se:
        proc = subprocess.run(argv, stdout=so, stderr=se, stdin=subprocess.DEVNULL, timeout=run_timeout_s + 120.0,
                              check=False)
    res.rc = proc.returncode
    res.message = _last_line((out / "run.stderr").read_text(errors="replace"))
    events: list[m.SafetyEvent] = []
    with contextlib.suppress(HopperError, OSError):
        events = [r.msg for r in read_log(out / "run.mcap", keys=[t.BRIDGE_EVENTS.key()])]
    armed = next((e for e in events if e.kind == "armed"), None)
    trip = next((e for e in events if e.kind == "latched" and "divergence guard" in e.reason), None)
    if armed is None or trip is None:
        return res
    res.armed_to_trip_s = (trip.stamp_ns - armed.stamp_ns) * 1e-9
    res.reason = trip.reason
    later = [e for e in events if e.stamp_ns >= trip.stamp_ns and e is not trip]
    before = [e.kind for e in events if e.stamp_ns <= trip.stamp_ns and e.kind in ("safe_state", "recovered")]
    res.safe_after = (before[-1:] == ["safe_state"]) or any(e.kind == "safe_state" for e in later)  # SAFE at or after
    res.stayed_latched = not any(e.kind in ("armed", "recovered") for e in later)
    return res
