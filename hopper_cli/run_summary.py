"""Per-jump summary of a run log (planned vs measured landings, flight times, peak torques).

Pure: it reads :class:`~shared.mcap_io.LogRecord` streams, so it works on any log, simulated or imported.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

from shared import messages as m
from shared import topics as t
from shared.landings import JumpBook
from shared.mcap_io import LogRecord
from shared.messages import ControllerEventName as Ev
from shared.messages import ControllerState as State

# a touchdown further than this from the planned surface height is off the planned surface (m): half the smallest
# height step of the courses (0.1 m), so a landing on the wrong surface is always caught, while the foot's sink
# into the floor at impact is not (real runs: -0.026...-0.005 m, ROBOT_FACTS §11; the sim's soft contact: to -0.035)
SURFACE_TOL_M = 0.05


@dataclass
class JumpSummary:
    jump: int
    x_planned: float
    z_planned: float
    x_measured: float = math.nan
    z_measured: float = math.nan
    error_m: float = math.nan
    surface_planned: int = -1
    flight_time_s: float = math.nan
    planned_flight_time_s: float = math.nan
    peak_tau_hip_nm: float = 0.0
    peak_tau_knee_nm: float = 0.0
    on_planned_surface: bool = False


@dataclass
class LoopTiming:
    """One loop's deadline accounting at the end of a run (``shared.realtime.DeadlineStats.info``)."""

    service: str
    loop: str
    ticks: int
    missed: int
    p50_ms: float = math.nan
    p99_ms: float = math.nan
    max_ms: float = math.nan


def loop_timings(statuses: dict[str, dict[str, float]]) -> list[LoopTiming]:
    """Every ``[<prefix>]deadline_ticks`` group of every service's status info; a service that reports only the
    older ``missed_ticks`` counter gives a loop without percentiles."""
    out = []
    for service in sorted(statuses):
        info = statuses[service]
        prefixes = sorted(k[: -len("deadline_ticks")] for k in info if k.endswith("deadline_ticks"))
        for p in prefixes:
            out.append(LoopTiming(service, p.rstrip("_") or "loop", round(info[p + "deadline_ticks"]),
                                  round(info.get(p + "deadline_missed", 0.0)),
                                  info.get(p + "lateness_p50_ms", math.nan), info.get(p + "lateness_p99_ms", math.nan),
                                  info.get(p + "lateness_max_ms", math.nan)))
        if not prefixes and "missed_ticks" in info:
            out.append(LoopTiming(service, "tick", round(info.get("cycles", 0.0)), round(info["missed_ticks"])))
    return out


@dataclass
class RunSummary:
    reached_goal: bool = False
    jumps: list[JumpSummary] = field(default_factory=list)
    solver_status: str = ""
    plan_objective_s: float = math.nan
    plan_bound_s: float = math.nan
    plan_gap: float = math.nan
    n_planned: int = 0
    n_replans: int = 0
    n_certified_replans: int = 0  # replans whose bound proved them optimal (quick, or republished certificate)
    rms_error_m: float = math.nan
    max_error_m: float = math.nan
    total_flight_time_s: float = math.nan
    duration_s: float = math.nan
    sequence_gaps: dict[str, int] = field(default_factory=dict)
    failure: str = ""
    services: dict[str, dict[str, float]] = field(default_factory=dict)  # each service's status info at the end
    safety_events: dict[str, int] = field(default_factory=dict)  # logged SafetyEvents by kind
    safe_state_events: int = 0  # logged SafetyEvents of kind safe_state (the bridge fell back to its safe state)
    loops: list[LoopTiming] = field(default_factory=list)  # each loop's deadline accounting, from its status
    missed_ticks: int = 0  # over every loop that reports deadlines
    loop_p50_ms: float = math.nan  # lateness p50 / p99 (ms) of the loop with the worst p99
    loop_p99_ms: float = math.nan
    loop_p99_of: str = ""  # that loop ("service/loop")
    no_status: list[str] = field(default_factory=list)  # services started but silent at the end (figures unknown)
    obstacle_moves: list[str] = field(default_factory=list)  # a changing world: each box move the sim began
    world_rev: int = 0  # the tracked world's last revision a plan was made with

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        return _nan_to_none(d)

    def add_statuses(self, statuses: dict[str, dict[str, float]], started: Iterable[str] = ()) -> None:
        """The services' status info at the end of the run: deadline figures per loop, missed ticks in total."""
        self.services = statuses
        self.loops = loop_timings(statuses)
        self.missed_ticks = sum(lt.missed for lt in self.loops)
        timed = [lt for lt in self.loops if math.isfinite(lt.p99_ms)]
        worst = max(timed, key=lambda lt: lt.p99_ms) if timed else None  # the loop with the worst p99
        self.loop_p50_ms = worst.p50_ms if worst else math.nan
        self.loop_p99_ms = worst.p99_ms if worst else math.nan
        self.loop_p99_of = f"{worst.service}/{worst.loop}" if worst else ""
        self.no_status = sorted(set(started) - set(statuses))

    def timing_lines(self) -> list[str]:
        """The end-of-run report of every loop (one line each) and of the services that did not answer."""
        lines = []
        for lt in self.loops:
            pct = (f", lateness p50 {lt.p50_ms:.3f} ms, p99 {lt.p99_ms:.3f} ms, max {lt.max_ms:.3f} ms"
                   if math.isfinite(lt.p99_ms) else "")
            lines.append(f"loop {lt.service}/{lt.loop}: {lt.ticks} ticks, {lt.missed} missed{pct}")
        if self.no_status:
            lines.append(f"no status at the end from: {', '.join(self.no_status)} (their figures are not in this "
                         "report)")
        return lines

    def clean(self) -> bool:
        """No safe-state event and no missed tick (and every loop reported)."""
        return self.safe_state_events == 0 and self.missed_ticks == 0

    def realtime_words(self) -> str:
        """``0 safe-state events, 0 missed ticks, loop p50 ... p99 ...`` for the last line."""
        missed = f"{self.missed_ticks} missed ticks" if self.loops else "missed ticks not reported"
        words = f"{self.safe_state_events} safe-state events, {missed}"
        if math.isfinite(self.loop_p99_ms):
            words += f", loop p50 {self.loop_p50_ms:.2f} ms, p99 {self.loop_p99_ms:.2f} ms ({self.loop_p99_of})"
        return words


def final_line(s: RunSummary, wall_s: float, summary_path: str, log_path: str) -> tuple[str, bool]:
    """``hopper run``'s last line and whether it is a failure (printed on stderr, exit 1).  A run with any
    safe-state event or missed tick says so here, also when it reached the goal."""
    rt = s.realtime_words()
    if s.failure:
        return f"hopper run: FAILED: {s.failure}; {rt} (log: {log_path}, {wall_s:.1f} s)", True
    head = "" if s.clean() else f"NOT CLEAN ({s.safe_state_events} safe-state events, {s.missed_ticks} missed ticks): "
    return (f"{head}reached goal: {s.reached_goal}; landing error RMS {100 * s.rms_error_m:.1f} cm, "
            f"max {100 * s.max_error_m:.1f} cm; {rt}; wall {wall_s:.1f} s; summary {summary_path}"), False


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_to_none(v) for v in obj]
    return obj


def _command_torque(cmd: m.JointCommand, q: tuple[float, float], qd: tuple[float, float]) -> tuple[float, float]:
    return cmd.hip.torque_nm(q[0], qd[0]), cmd.knee.torque_nm(q[1], qd[1])


def summarize(records: Iterable[LogRecord], goal_x_m: float | None = None, goal_tol_m: float = 0.05,
              surface_tol_m: float = SURFACE_TOL_M) -> RunSummary:
    """Build the summary from a log's records (in log-time order)."""
    s = RunSummary()
    plan: m.Plan | None = None
    book = JumpBook()  # which plan each jump was launched on, lift-offs and landings (shared/landings.py)
    last_foot: m.FootState | None = None
    foot_by_stamp: dict[int, m.FootState] = {}
    jumps: dict[int, JumpSummary] = {}
    touchdowns: dict[int, int] = {}  # event stamp -> jump index, for a touchdown whose FootState is not logged yet
    last_seq: dict[str, int] = {}
    first_ns = last_ns = None
    active: int | None = None
    for rec in records:
        first_ns = rec.log_time_ns if first_ns is None else first_ns
        last_ns = rec.log_time_ns
        msg = rec.msg
        if msg is None:
            continue
        topic = t.topic_for_key(rec.key)
        # CAN keys carry two streams (the bridge's requests and the servos' replies): no one sequence to check
        if topic is not None and topic.kind in ("state", "command") and topic.name not in ("can_frames", "can_cycle"):
            prev = last_seq.get(rec.key)
            if prev is not None and msg.seq != prev + 1:
                s.sequence_gaps[rec.key] = s.sequence_gaps.get(rec.key, 0) + 1
            last_seq[rec.key] = msg.seq
        if isinstance(msg, m.Plan) and (plan is None or (msg.status != "infeasible" and msg.jumps)):
            if plan is None:
                s.solver_status, s.plan_objective_s = msg.status, msg.objective_s
                s.plan_bound_s, s.plan_gap, s.n_planned = msg.bound_s, msg.gap, msg.first_jump + len(msg.jumps)
            elif _same_jumps(msg, plan):
                s.n_certified_replans += int(msg.status == "optimal" and plan.status != "optimal")
            else:
                s.n_replans += 1
                s.n_certified_replans += int(msg.status == "optimal")
                s.n_planned = msg.first_jump + len(msg.jumps)  # a replan may change the number of jumps
            plan = msg
        if isinstance(msg, m.Plan):
            s.world_rev = max(s.world_rev, msg.world_rev)
            for k in book.on_plan(msg):  # launched before its plan was logged
                _launch(jumps, k, msg)
        elif isinstance(msg, m.FootState):
            last_foot = msg
            foot_by_stamp[msg.stamp_ns] = msg
            if len(foot_by_stamp) > 64:
                foot_by_stamp.pop(next(iter(foot_by_stamp)))
            if msg.stamp_ns in touchdowns:  # logged after the event it caused
                _landed(jumps.get(touchdowns.pop(msg.stamp_ns)), msg, surface_tol_m)
        elif isinstance(msg, m.JointCommand) and active in jumps and last_foot is not None:
            js = jumps[active]
            th, tk = _command_torque(msg, (last_foot.hip_pos_rad, last_foot.knee_pos_rad),
                                     (last_foot.hip_vel_radps, last_foot.knee_vel_radps))
            js.peak_tau_hip_nm = max(js.peak_tau_hip_nm, abs(th))
            js.peak_tau_knee_nm = max(js.peak_tau_knee_nm, abs(tk))
        elif isinstance(msg, m.SafetyEvent):
            s.safety_events[msg.kind] = s.safety_events.get(msg.kind, 0) + 1
        elif isinstance(msg, m.ObstacleMove) and topic is t.OBSTACLE_MOVED:
            s.obstacle_moves.append(f"t = {msg.stamp_ns * 1e-9:.3f} s: box {msg.box} to {msg.x_m:.3f} m ({msg.reason})")
        elif isinstance(msg, m.ControllerEvent):
            landing = book.on_event(msg)
            if msg.event == Ev.TRANSITION and msg.to_state == State.EXERTION:
                launch_plan = book.plan_of(msg.jump)  # the adopted plan (else the last logged), once it is logged
                if launch_plan is not None:
                    _launch(jumps, msg.jump, launch_plan)
                active = msg.jump
            elif landing is not None:
                js_opt = jumps.get(landing.k)
                if js_opt is not None and math.isfinite(landing.flight_time_s):
                    js_opt.flight_time_s = landing.flight_time_s
                # the estimate the controller saw the landing in (the event carries its stamp); the recorder may
                # log the event before that estimate
                foot = foot_by_stamp.get(msg.stamp_ns)
                if foot is not None:
                    _landed(js_opt, foot, surface_tol_m)
                else:
                    touchdowns[msg.stamp_ns] = landing.k
                    _landed(js_opt, last_foot, surface_tol_m)  # until that estimate comes (none: the log ended)
    s.jumps = [jumps[k] for k in sorted(jumps)]
    if book.n_jumps is not None:  # the jumps of the plan the controller flew last (not of a plan it ignored)
        s.n_planned = book.n_jumps
    s.safe_state_events = s.safety_events.get("safe_state", 0)
    errors = [j.error_m for j in s.jumps if math.isfinite(j.error_m)]
    if errors:
        s.rms_error_m = math.sqrt(sum(e * e for e in errors) / len(errors))
        s.max_error_m = max(abs(e) for e in errors)
    flights = [j.flight_time_s for j in s.jumps if math.isfinite(j.flight_time_s)]
    s.total_flight_time_s = sum(flights) if flights else math.nan
    if first_ns is not None and last_ns is not None:
        s.duration_s = (last_ns - first_ns) * 1e-9
    if goal_x_m is not None and s.jumps and s.n_planned:
        last = s.jumps[-1]
        s.reached_goal = (len(s.jumps) == s.n_planned and math.isfinite(last.x_measured)
                          and abs(last.x_measured - goal_x_m) <= goal_tol_m)
    return s


def _launch(jumps: dict[int, JumpSummary], k: int, plan: m.Plan) -> None:
    """Jump index ``k`` was launched on ``plan``: its planned landing (nothing if the plan does not hold it)."""
    idx = k - plan.first_jump
    if 0 <= idx < len(plan.jumps) and k not in jumps:
        pj = plan.jumps[idx]
        jumps[k] = JumpSummary(jump=k + 1, x_planned=pj.x_land_m, z_planned=pj.z_land_m, surface_planned=pj.surface,
                               planned_flight_time_s=pj.t_s)


def _landed(js: JumpSummary | None, foot: m.FootState | None, surface_tol_m: float) -> None:
    """Fill a jump's measured landing from the estimate of its touchdown."""
    if js is None or foot is None:
        return
    js.x_measured, js.z_measured = foot.foot_x_m, foot.foot_z_m
    js.error_m = foot.foot_x_m - js.x_planned
    js.on_planned_surface = abs(foot.foot_z_m - js.z_planned) <= surface_tol_m


def _same_jumps(a: m.Plan, b: m.Plan) -> bool:
    """``a`` republishes ``b``'s jumps (the planner's certificate for a quick replan)."""
    return a.first_jump == b.first_jump and len(a.jumps) == len(b.jumps) and all(
        x.x_land_m == y.x_land_m and x.v_mps == y.v_mps for x, y in zip(a.jumps, b.jumps))
