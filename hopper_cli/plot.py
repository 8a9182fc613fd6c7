"""``hopper plot RUN.mcap [-o DIR] [--course FILE]``: the poster's figures from any log.

Writes three PNGs into ``DIR`` (default: the log's folder):

- ``trajectory.png``: planned vs measured foot trajectory on the unrolled cylinder, with the obstacles,
  the restricted areas, the planned contacts and the measured touchdowns;
- ``torques.png``: commanded torque per joint, with the controller states shaded;
- ``foot_xz.png``: foot x and z against time.

Works on simulated logs and on logs imported from the real robot's CSVs (JointState + JointCommand with
state labels + Plan + CourseSpec, no FootState: the foot then comes from the boom kinematics).
Times are message stamps in seconds from the first joint sample; ordering between plans and landings
uses the recorder's log time (one clock for every message).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle
from matplotlib.transforms import blended_transform_factory

from hopper_cli.logtools import log_keys, split_key
from shared import kinematics as kin
from shared import messages as m
from shared import run_info
from shared import topics as t
from shared.config import (
    Course,
    PlannerModel,
    RobotConfig,
    load_course,
    load_robot,
    resolve_course_path,
    resolve_robot_path,
)
from shared.errors import HopperError
from shared.flight import FlightModel
from shared.landings import contact_touchdowns, label_touchdowns, landings
from shared.mcap_io import read_log
from shared.messages import HOLD_LABEL
from shared.messages import ControllerState as State

FIGURES = ("trajectory.png", "torques.png", "foot_xz.png")
WANTED = (t.JOINT_STATE, t.FOOT_STATE, t.JOINT_COMMAND, t.SIM_TRUTH, t.PLAN, t.COURSE, t.CONTROLLER_EVENTS,
          t.OBSTACLE_MOVED)
STATE_COLOURS = {State.STAGING: "tab:blue", State.EXERTION: "tab:red", State.FLIGHT: "tab:green",
                 State.TOUCHDOWN: "tab:orange", State.REPOSITION: "tab:purple", HOLD_LABEL: "tab:gray"}
SPARE_COLOURS = ("tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
ARC_POINTS = 60
ARC_MISMATCH_WARN_M = 0.02
CLOCK_SLACK_S = 1.0
SAME_CLOCK_FRACTION = 0.9


# ----------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class Track:
    """A foot position track: time [s], x and z [m] in the parkour frame."""

    t_s: np.ndarray
    x_m: np.ndarray
    z_m: np.ndarray
    source: str


@dataclass(frozen=True)
class Commands:
    """Commanded torques [Nm] per joint at the time [s] of the state they answer, with the state labels."""

    t_s: np.ndarray
    hip_nm: np.ndarray
    knee_nm: np.ndarray
    states: list[str]
    log_ns: np.ndarray


@dataclass(frozen=True)
class Touchdown:
    """A measured landing: time [s], foot position [m] and the recorder log time [ns] (for plan lookup)."""

    t_s: float
    x_m: float
    z_m: float
    log_ns: int


@dataclass(frozen=True)
class CourseView:
    """What the figure needs of a course: obstacles ``(front_m, back_m, height_m)``, restricted ``(lo_m, hi_m)``."""

    name: str
    start_x_m: float
    goal_x_m: float
    obstacles: list[tuple[float, float, float]]
    restricted: list[tuple[float, float]]
    moved_from: list[tuple[float, float, float]] = field(default_factory=list)  # where moved boxes stood before

    def with_moves(self, moves: list[m.ObstacleMove]) -> CourseView:
        """The view after a changing world's box moves (logged in order): boxes where they ended, and where each moved
        box stood at first."""
        obst = list(self.obstacles)
        first: dict[int, tuple[float, float, float]] = {}
        for mv in moves:
            if 0 <= mv.box < len(obst):
                front, back, height = obst[mv.box]
                first.setdefault(mv.box, (front, back, height))
                half = (back - front) / 2.0
                obst[mv.box] = (mv.x_m - half, mv.x_m + half, height)
        return dataclasses.replace(self, obstacles=obst, moved_from=[first[b] for b in sorted(first)])


@dataclass(frozen=True)
class PlannedJump:
    """One jump of the plan in force when it ran (``index`` is the global jump number, 0-based).

    ``jump.x_takeoff_m``/``z_takeoff_m`` is the contact it leaves from, ``x_land_m``/``z_land_m`` the next one.
    """

    index: int
    jump: m.PlanJump


@dataclass
class RunData:
    """Everything the figures draw, extracted from one log."""

    name: str
    foot: Track
    truth: Track | None
    commands: Commands | None
    measured_tau: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    course: CourseView | None
    planned: list[PlannedJump]
    touchdowns: list[Touchdown]
    n_plans: int = 0
    warnings: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class PlotResult:
    """Files written, the landing errors against the plan (measured - planned x and z, m) and data warnings."""

    files: list[Path]
    errors_x_m: list[float]
    errors_z_m: list[float]
    n_touchdowns: int
    n_planned: int
    warnings: list[str]

    @property
    def rms_x_m(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.errors_x_m)))) if self.errors_x_m else float("nan")

    @property
    def max_x_m(self) -> float:
        return float(np.max(np.abs(self.errors_x_m))) if self.errors_x_m else float("nan")


@dataclass
class _Stamped:
    """Messages of one type with their recorder log times [ns]."""

    msgs: list[Any] = field(default_factory=list)
    log_ns: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class _TimeBase:
    """Puts every stream on the joint samples' clock: t = (stamp - t0) in s.

    A stream stamped by another clock (the controller stamps with its own monotonic clock, the sim with sim
    time) is mapped through the recorder's log time instead, which every message shares.
    """

    t0_ns: int
    ref_log_ns: np.ndarray
    ref_t_s: np.ndarray

    @classmethod
    def of(cls, ref: _Stamped) -> _TimeBase:
        order = np.argsort(np.asarray(ref.log_ns, dtype=np.int64), kind="stable")
        stamps = np.asarray([msg.stamp_ns for msg in ref.msgs], dtype=np.int64)
        t0 = int(stamps.min())
        return cls(t0, np.asarray(ref.log_ns, dtype=np.float64)[order], (stamps[order] - t0) * 1e-9)

    def times(self, stamps_ns: Sequence[int], log_ns: Sequence[int]) -> np.ndarray:
        """Times [s] of messages with these stamps and log times."""
        t = (np.asarray(stamps_ns, dtype=np.int64) - self.t0_ns) * 1e-9
        lo, hi = self.ref_t_s.min() - CLOCK_SLACK_S, self.ref_t_s.max() + CLOCK_SLACK_S
        if t.size == 0 or np.mean((t >= lo) & (t <= hi)) >= SAME_CLOCK_FRACTION:
            return t
        return np.interp(np.asarray(log_ns, dtype=np.float64), self.ref_log_ns, self.ref_t_s)


def _collect(path: Path) -> dict[type, _Stamped]:
    wanted = {tp.msg for tp in WANTED}
    keys = [k for k in log_keys(path) if (s := split_key(k)) is not None and s[0] in WANTED]
    out: dict[type, _Stamped] = {}
    if not keys:
        return out
    for rec in read_log(path, keys):
        if rec.msg is not None and type(rec.msg) in wanted:
            bucket = out.setdefault(type(rec.msg), _Stamped())
            bucket.msgs.append(rec.msg)
            bucket.log_ns.append(rec.log_time_ns)
    return out


def _course_view(src: Course | m.CourseSpec) -> CourseView:
    obstacles = [(o.x_m - o.width_m / 2.0, o.x_m + o.width_m / 2.0, o.height_m) for o in src.obstacles]
    restricted = [(r.x_m - r.half_width_m, r.x_m + r.half_width_m) for r in src.restricted]
    return CourseView(src.name, src.start_x_m, src.goal_x_m, obstacles, restricted)


def _track(bucket: _Stamped, base: _TimeBase, keep: Any, xz: Any, source: str) -> Track:
    """A time-sorted track of the messages ``keep`` accepts, positions from ``xz(msgs) -> (xs, zs)``."""
    pairs = [(msg, ln) for msg, ln in zip(bucket.msgs, bucket.log_ns) if keep(msg)]
    ts = base.times([msg.stamp_ns for msg, _ in pairs], [ln for _, ln in pairs])
    order = np.argsort(ts, kind="stable")
    xs, zs = xz([msg for msg, _ in pairs])
    return Track(ts[order], np.asarray(xs, dtype=np.float64)[order], np.asarray(zs, dtype=np.float64)[order], source)


def _foot_track(data: dict[type, _Stamped], robot: RobotConfig, base: _TimeBase) -> Track:
    feet = data.get(m.FootState, _Stamped())
    if any(f.valid for f in feet.msgs):
        return _track(feet, base, lambda f: f.valid, lambda fs: ([f.foot_x_m for f in fs], [f.foot_z_m for f in fs]),
                      "estimator")
    rig = kin.RigKinematics.from_config(robot.geometry)

    def fk(joints: list[m.JointState]) -> tuple[list[float], list[float]]:
        poses = [rig.cylinder_pose(j.pitch_pos_rad, j.yaw_pos_rad, j.hip_pos_rad, j.knee_pos_rad) for j in joints]
        return [p.foot_x_m for p in poses], [p.foot_z_m for p in poses]

    return _track(data.get(m.JointState, _Stamped()), base, lambda j: True, fk, "joint kinematics")


def _truth_track(data: dict[type, _Stamped], base: _TimeBase) -> Track | None:
    truths = data.get(m.SimTruth)
    if truths is None:
        return None
    return _track(truths, base, lambda s: True, lambda ss: ([s.foot_x_m for s in ss], [s.foot_z_m for s in ss]),
                  "sim truth")


def _joint_lookup(data: dict[type, _Stamped]) -> dict[int, tuple[int, float, float, float, float]]:
    """seq -> (stamp_ns, q_hip, q_knee, qd_hip, qd_knee); estimates override raw joint states."""
    table: dict[int, tuple[int, float, float, float, float]] = {}
    for tp in (m.JointState, m.FootState):
        for s in data.get(tp, _Stamped()).msgs:
            table[s.seq] = (s.stamp_ns, s.hip_pos_rad, s.knee_pos_rad, s.hip_vel_radps, s.knee_vel_radps)
    return table


def _is_pure_torque(c: m.JointCommand) -> bool:
    return all(j.kp_nm_per_rad == 0.0 and j.kd_nms_per_rad == 0.0 for j in (c.hip, c.knee))


def _commands(data: dict[type, _Stamped], base: _TimeBase, warnings: list[str]) -> Commands | None:
    """Commanded torques at the time of the joint state each command answers (``source_seq``); a pure-torque
    command without one is placed by its log time."""
    bucket = data.get(m.JointCommand)
    if bucket is None:
        return None
    states = _joint_lookup(data)
    rows: list[tuple[float, float, float, str, int]] = []
    unmatched = 0
    for c, log_ns in zip(bucket.msgs, bucket.log_ns):
        s = states.get(c.source_seq)
        if s is not None:
            stamp, qh, qk, qdh, qdk = s
            rows.append(((stamp - base.t0_ns) * 1e-9, c.hip.torque_nm(qh, qdh), c.knee.torque_nm(qk, qdk),
                         c.state.upper(), log_ns))
        elif _is_pure_torque(c):
            rows.append((float(np.interp(log_ns, base.ref_log_ns, base.ref_t_s)), c.hip.tau_ff_nm,
                         c.knee.tau_ff_nm, c.state.upper(), log_ns))
        else:
            unmatched += 1
    if unmatched:
        warnings.append(f"{unmatched} PD commands had no matching joint state (source_seq) and were left out")
    if not rows:
        return None
    rows.sort(key=lambda r: r[0])
    return Commands(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
                    [r[3] for r in rows], np.array([r[4] for r in rows]))


def _measured_tau(data: dict[type, _Stamped], base: _TimeBase) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    joints = data.get(m.JointState)
    if joints is None:
        return None
    ts = base.times([j.stamp_ns for j in joints.msgs], joints.log_ns)
    order = np.argsort(ts, kind="stable")
    return (ts[order], np.array([j.hip_tau_nm for j in joints.msgs])[order],
            np.array([j.knee_tau_nm for j in joints.msgs])[order])


def _touchdown_times(data: dict[type, _Stamped], commands: Commands | None,
                     base: _TimeBase) -> list[tuple[float, int]]:
    """(time [s], log time [ns]) of each measured landing (FLIGHT -> TOUCHDOWN): the commands' state labels (timed
    by the state they answer), else the controller's transition events, else the estimator's contact edges."""
    if commands is not None:
        return [(float(commands.t_s[i]), int(commands.log_ns[i])) for i in label_touchdowns(commands.states)]
    events = data.get(m.ControllerEvent, _Stamped())
    landed = landings(zip(events.msgs, events.log_ns), event=lambda p: p[0])
    if landed:
        ts = base.times([e.stamp_ns for e, _ in landed], [ln for _, ln in landed])
        return sorted((float(tt), ln) for tt, (_, ln) in zip(ts, landed))
    feet = data.get(m.FootState, _Stamped())
    edges = contact_touchdowns(sorted(zip(feet.msgs, feet.log_ns), key=lambda p: p[0].stamp_ns))
    return [((f.stamp_ns - base.t0_ns) * 1e-9, ln) for f, ln in edges]


def _touchdowns(times: list[tuple[float, int]], foot: Track) -> list[Touchdown]:
    if foot.t_s.size == 0:
        return []
    return [Touchdown(ts, float(np.interp(ts, foot.t_s, foot.x_m)), float(np.interp(ts, foot.t_s, foot.z_m)), ln)
            for ts, ln in times]


def _plans_in_force(plans: _Stamped, touchdowns: Sequence[Touchdown]) -> list[PlannedJump]:
    """For each global jump j, the jump of the latest plan holding j that arrived before landing j."""
    order = sorted(range(len(plans.msgs)), key=lambda i: plans.log_ns[i])
    usable = [(plans.msgs[i], plans.log_ns[i]) for i in order if plans.msgs[i].jumps]
    if not usable:
        return []
    n_total = max(p.first_jump + len(p.jumps) for p, _ in usable)
    out: list[PlannedJump] = []
    for j in range(n_total):
        deadline = touchdowns[j].log_ns if j < len(touchdowns) else math.inf
        holders = [(p, ln) for p, ln in usable if p.first_jump <= j < p.first_jump + len(p.jumps)]
        if not holders:
            continue
        plan = ([p for p, ln in holders if ln <= deadline] or [p for p, _ in holders])[-1]
        out.append(PlannedJump(j, plan.jumps[j - plan.first_jump]))
    return out


def load_run(path: str | Path, robot: RobotConfig, course: Course | None = None) -> RunData:
    """Extract the figures' data from a log (raises HopperError when it holds no joint data)."""
    p = Path(path)
    if not p.is_file():
        raise HopperError(f"{p}: no such log file")
    data = _collect(p)
    ref = data.get(m.JointState) or data.get(m.FootState)
    if ref is None:
        raise HopperError(f"{p}: the log holds no JointState or FootState messages; nothing to plot")
    base = _TimeBase.of(ref)
    warnings: list[str] = []
    foot = _foot_track(data, robot, base)
    if foot.t_s.size == 0:
        raise HopperError(f"{p}: no valid foot estimate and no joint states; nothing to plot")
    commands = _commands(data, base, warnings)
    touchdowns = _touchdowns(_touchdown_times(data, commands, base), foot)
    specs = data.get(m.CourseSpec, _Stamped()).msgs
    view = _course_view(course) if course is not None else (_course_view(specs[-1]) if specs else None)
    if view is not None:
        view = view.with_moves(data.get(m.ObstacleMove, _Stamped()).msgs)
    plans = data.get(m.Plan, _Stamped())
    return RunData(name=view.name if view else p.stem, foot=foot, truth=_truth_track(data, base), commands=commands,
                   measured_tau=_measured_tau(data, base), course=view,
                   planned=_plans_in_force(plans, touchdowns), touchdowns=touchdowns, n_plans=len(plans.msgs),
                   warnings=warnings)


# ----------------------------------------------------------------------------------- geometry of the plan
def ballistic_arc(jump: m.PlanJump, pm: PlannerModel, n: int = ARC_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Planned foot flight (:class:`~shared.flight.FlightModel`), t in [0, t_s]."""
    return FlightModel.from_config(pm).arc(jump.x_takeoff_m, jump.z_takeoff_m, math.radians(jump.theta_deg),
                                           jump.v_mps, np.linspace(0.0, jump.t_s, n))


def landing_errors(run: RunData) -> tuple[list[float], list[float]]:
    """Measured touchdown k minus planned landing k, in x and z (m), for the jumps both have."""
    pairs = list(zip(run.touchdowns, run.planned))
    return ([td.x_m - pj.jump.x_land_m for td, pj in pairs], [td.z_m - pj.jump.z_land_m for td, pj in pairs])


# ----------------------------------------------------------------------------------- drawing
def _state_colours(states: Iterable[str]) -> dict[str, str]:
    colours = dict(STATE_COLOURS)
    spare = iter(SPARE_COLOURS * 4)
    for s in states:
        if s not in colours:
            colours[s] = next(spare, "tab:gray")
    return colours


def _segments(commands: Commands) -> list[tuple[float, float, str]]:
    """Contiguous runs of one state: (t_start, t_end, state)."""
    segs: list[tuple[float, float, str]] = []
    start = 0
    n = len(commands.states)
    for i in range(1, n + 1):
        if i == n or commands.states[i] != commands.states[start]:
            end = float(commands.t_s[i]) if i < n else float(commands.t_s[-1])
            segs.append((float(commands.t_s[start]), end, commands.states[start]))
            start = i
    return segs


def _shade_states(axes: Sequence[Any], commands: Commands | None) -> list[Patch]:
    """Shade the controller states behind each axis; returns legend handles."""
    if commands is None or not commands.states:
        return []
    colours = _state_colours(commands.states)
    segs = _segments(commands)
    for ax in axes:
        for t_a, t_b, s in segs:
            ax.axvspan(t_a, t_b, color=colours[s], alpha=0.13, lw=0)
    seen = list(dict.fromkeys(s for _, _, s in segs))
    return [Patch(facecolor=colours[s], alpha=0.3, label=s.lower()) for s in seen]


def _draw_course(ax: Any, course: CourseView) -> None:
    for i, (front, back, height) in enumerate(course.obstacles):
        ax.add_patch(Rectangle((front, 0.0), back - front, height, facecolor="0.55", edgecolor="0.2", lw=0.8,
                               zorder=1, label="obstacle" if i == 0 else None))
    for i, (front, back, height) in enumerate(course.moved_from):
        ax.add_patch(Rectangle((front, 0.0), back - front, height, fill=False, edgecolor="0.4", ls="--", lw=0.8,
                               zorder=1, label="box before it moved" if i == 0 else None))
    for i, (lo, hi) in enumerate(course.restricted):
        ax.axvspan(lo, hi, facecolor="tab:red", alpha=0.10, hatch="//", edgecolor="tab:red", lw=0, zorder=0,
                   label="restricted area (no landing)" if i == 0 else None)
    ax.axvline(course.goal_x_m, color="tab:green", ls=":", lw=1.2, label="goal")


def _trajectory_figure(run: RunData, pm: PlannerModel, errors_x: list[float]) -> Figure:
    fig = Figure(figsize=(16, 6), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    x_lo, x_hi = float(np.min(run.foot.x_m)), float(np.max(run.foot.x_m))
    if run.course is not None:
        _draw_course(ax, run.course)
        x_lo, x_hi = min(x_lo, run.course.start_x_m), max(x_hi, run.course.goal_x_m)
    ax.axhline(0.0, color="0.2", lw=1.0, zorder=1)
    ax.plot(run.foot.x_m, run.foot.z_m, color="tab:blue", lw=1.3, zorder=3,
            label=f"measured foot ({run.foot.source})")
    for k, pj in enumerate(run.planned):
        xs, zs = ballistic_arc(pj.jump, pm)
        ax.plot([pj.jump.x_takeoff_m, xs[0]], [pj.jump.z_takeoff_m, zs[0]], color="tab:orange", lw=1.0, ls=":",
                zorder=2)
        ax.plot(xs, zs, color="tab:orange", lw=1.8, ls="--", zorder=2,
                label="planned ballistic arcs" if k == 0 else None)
    if run.planned:
        cx = [run.planned[0].jump.x_takeoff_m] + [pj.jump.x_land_m for pj in run.planned]
        cz = [run.planned[0].jump.z_takeoff_m] + [pj.jump.z_land_m for pj in run.planned]
        ax.scatter(cx, cz, s=70, facecolors="none", edgecolors="tab:orange", lw=1.8, zorder=4, label="planned contacts")
        row = blended_transform_factory(ax.transData, ax.transAxes)
        for k, x in enumerate(cx[1:], start=1):
            ax.text(x, 0.015, str(k), transform=row, ha="center", fontsize=9, color="tab:orange", weight="bold")
    if run.touchdowns:
        ax.scatter([td.x_m for td in run.touchdowns], [td.z_m for td in run.touchdowns], marker="v", s=55,
                   color="tab:blue", edgecolors="navy", zorder=5, label="measured touchdowns")
    z_hi = max(float(np.max(run.foot.z_m)), max((h for _, _, h in run.course.obstacles), default=0.0)
               if run.course else 0.0)
    ax.set_xlim(x_lo - 0.15, x_hi + 0.15)
    ax.set_ylim(min(-0.1, float(np.min(run.foot.z_m)) - 0.05), z_hi + 0.12)
    ax.set_xlabel("x along the unrolled cylinder [m]")
    ax.set_ylabel("foot height z [m]")
    ax.set_title(f"{run.name}: planned vs measured foot trajectory", fontsize=13)
    ax.grid(alpha=0.3)
    fig.legend(loc="outside lower center", ncol=8, fontsize=9, frameon=False)
    ax.text(0.995, 0.97, _summary_text(run, errors_x), transform=ax.transAxes, ha="right", va="top", fontsize=10,
            bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.9})
    return fig


def _summary_text(run: RunData, errors_x: list[float]) -> str:
    lines = [f"jumps: {len(run.touchdowns)} touchdowns measured / {len(run.planned)} planned"]
    if errors_x:
        err = np.abs(errors_x)
        lines.append(f"landing error x: RMS {100 * np.sqrt(np.mean(err ** 2)):.1f} cm, max {100 * err.max():.1f} cm")
    if run.n_plans > 1:
        lines.append(f"{run.n_plans} plans (replanned during the run)")
    return "\n".join(lines)


def _torque_figure(run: RunData, torque_limit_nm: float) -> Figure:
    fig = Figure(figsize=(15, 7), dpi=110, layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    handles = _shade_states(axes, run.commands)
    for i, (ax, joint) in enumerate(zip(axes, ("hip", "knee"))):
        if run.measured_tau is not None:
            ts, tau = run.measured_tau[0], run.measured_tau[1 + i]
            ok = np.isfinite(tau)
            if ok.any():
                ax.plot(ts[ok], tau[ok], color="tab:cyan", lw=1.6, zorder=2, label="measured")
        if run.commands is not None:
            ax.plot(run.commands.t_s, run.commands.hip_nm if i == 0 else run.commands.knee_nm, color="black",
                    lw=0.9, zorder=3, label="commanded")
        for sign in (1, -1):
            ax.axhline(sign * torque_limit_nm, color="tab:red", ls="--", lw=0.9,
                       label=f"driver limit ±{torque_limit_nm:g} Nm" if sign == 1 else None)
        ax.set_ylabel(f"{joint} torque [Nm]")
        ax.grid(alpha=0.3)
    fig.legend(handles=axes[0].get_legend_handles_labels()[0] + handles, loc="outside lower center", ncol=9,
               fontsize=9, frameon=False)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(f"{run.name}: joint torques (commanded τ = τ_ff + kp(q* − q) + kd(q̇* − q̇)), states shaded",
                      fontsize=12)
    if run.commands is None:
        axes[0].text(0.5, 0.5, "no JointCommand in this log", transform=axes[0].transAxes, ha="center")
    return fig


def _foot_figure(run: RunData) -> Figure:
    fig = Figure(figsize=(15, 7), dpi=110, layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    handles = _shade_states(axes, run.commands)
    for ax, attr, label in ((axes[0], "x_m", "foot x [m]"), (axes[1], "z_m", "foot z [m]")):
        if run.truth is not None:
            ax.plot(run.truth.t_s, getattr(run.truth, attr), color="0.5", lw=0.9, label="sim truth")
        ax.plot(run.foot.t_s, getattr(run.foot, attr), color="tab:blue", lw=1.2, label=f"measured ({run.foot.source})")
        if run.touchdowns:
            ax.scatter([td.t_s for td in run.touchdowns], [getattr(td, attr) for td in run.touchdowns], marker="v",
                       s=40, color="tab:blue", edgecolors="navy", zorder=5, label="touchdowns")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for k, pj in enumerate(run.planned):
        axes[0].axhline(pj.jump.x_land_m, color="tab:orange", ls=":", lw=0.9,
                        label="planned landings" if k == 0 else None)
        axes[1].axhline(pj.jump.z_land_m, color="tab:orange", ls=":", lw=0.9)
    fig.legend(handles=axes[0].get_legend_handles_labels()[0] + handles, loc="outside lower center", ncol=10,
               fontsize=9, frameon=False)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(f"{run.name}: foot position against time (parkour frame), states shaded", fontsize=12)
    return fig


def _check_arcs(run: RunData, pm: PlannerModel) -> None:
    for pj in run.planned:
        xs, zs = ballistic_arc(pj.jump, pm, 2)
        miss = math.hypot(xs[-1] - pj.jump.x_land_m, zs[-1] - pj.jump.z_land_m)
        if miss > ARC_MISMATCH_WARN_M:
            run.warnings.append(f"planned jump {pj.index + 1}: the arc with g = {pm.g_mps2:g} m/s² ends {miss:.3f} m "
                                f"from its planned landing (does the robot config match the planner's?)")
            return


def plot_log(path: str | Path, out_dir: str | Path | None = None, course: Course | None = None,
             robot: RobotConfig | None = None) -> PlotResult:
    """Draw the three figures of a log into ``out_dir`` (default: the log's folder).  The robot and course default
    to the ones the run recorded in its log (:mod:`shared.run_info`), else the thesis robot and the log's
    CourseSpec."""
    logged_robot = robot or run_info.robot_from_log(path)
    course = course or run_info.course_from_log(path)
    robot = logged_robot or load_robot()
    run = load_run(path, robot, course)
    if logged_robot is None:
        run.warnings.append(f"the log carries no robot config: drawn with {robot.name} (pass --robot)")
    out = Path(out_dir) if out_dir is not None else Path(path).resolve().parent
    out.mkdir(parents=True, exist_ok=True)
    _check_arcs(run, robot.planner)
    errors_x, errors_z = landing_errors(run)
    figures = (_trajectory_figure(run, robot.planner, errors_x), _torque_figure(run, robot.servos.torque_limit_nm),
               _foot_figure(run))
    files = []
    for name, fig in zip(FIGURES, figures):
        fig.savefig(out / name)
        files.append(out / name)
    return PlotResult(files, errors_x, errors_z, len(run.touchdowns), len(run.planned), run.warnings)


def make_plots(log: str | Path, out_dir: str | Path, *, course_path: str | Path | None = None,
               robot: RobotConfig | None = None) -> PlotResult:
    """The figures of a run (what ``hopper run`` calls, with its robot): ``course_path`` is a course name or TOML
    path."""
    course = load_course(resolve_course_path(course_path)) if course_path is not None else None
    return plot_log(log, out_dir, course, robot)


# ----------------------------------------------------------------------------------- CLI
def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="RUN.mcap", help="the log to plot")
    parser.add_argument("-o", "--out", type=Path, default=None, metavar="DIR",
                        help="output folder for the PNGs (default: the log's folder)")
    parser.add_argument("--course", default=None, metavar="FILE",
                        help="course TOML (name or path) to draw instead of the one the log carries")
    parser.add_argument("--robot", default=None,
                        help="robot config name or TOML path (default: the one the log carries, else thesis_leg_v2)")


def run(args: argparse.Namespace) -> int:
    robot = load_robot(resolve_robot_path(args.robot)) if args.robot else None
    course = load_course(resolve_course_path(args.course)) if args.course else None
    result = plot_log(args.log, args.out, course, robot)
    for w in result.warnings:
        print(f"hopper plot: warning: {w}", file=sys.stderr)
    for f in result.files:
        print(f)
    line = f"touchdowns {result.n_touchdowns}, planned jumps {result.n_planned}"
    if result.errors_x_m:
        line += f", landing error x RMS {100 * result.rms_x_m:.1f} cm max {100 * result.max_x_m:.1f} cm"
    print(line)
    return 0
