"""``hopper replay-estimator RUN.mcap [--robot R] -o foot.csv``: the estimator core over a log.

Reads the log's ``JOINT_STATE`` and ``PLAN`` messages in log-time order (a plan sets the per-jump contact
thresholds from then on) and writes one CSV row per input sample::

    stamp_ns,foot_x,foot_z,hip_z,contact

(m; contact 0/1).  A summary (samples, invalid, take-offs, touchdowns, final foot x) goes to stdout.
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from services.estimator.core import EstimatorCore
from shared import topics
from shared.config import RobotConfig, load_robot, resolve_robot_path
from shared.mcap_io import read_log
from shared.messages import FootState, JointState, Plan
from shared.service_cli import apply_overrides

HEADER = ("stamp_ns", "foot_x", "foot_z", "hip_z", "contact")


@dataclass
class ReplayResult:
    """Every estimate, plus the foot state at each touchdown the core detected."""

    estimates: list[FootState] = field(default_factory=list)
    touchdowns: list[FootState] = field(default_factory=list)
    takeoffs: list[FootState] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)


def iter_estimates(core: EstimatorCore, log: str | Path, namespace: str | None = None) -> Iterator[FootState]:
    """Feed a log's plans and joint states through ``core``; yields one estimate per joint state."""
    state_key, plan_key = topics.JOINT_STATE.key(namespace), topics.PLAN.key(namespace)
    for rec in read_log(log, [state_key, plan_key]):
        if isinstance(rec.msg, Plan):
            core.set_plan(rec.msg)
        elif isinstance(rec.msg, JointState):
            yield core.step(rec.msg)


def replay(robot: RobotConfig, log: str | Path, namespace: str | None = None) -> ReplayResult:
    """Run the core over a whole log."""
    core = EstimatorCore(robot)
    out = ReplayResult()
    for est in iter_estimates(core, log, namespace):
        out.estimates.append(est)
        if core.info.touchdown:
            out.touchdowns.append(est)
        if core.info.takeoff:
            out.takeoffs.append(est)
    out.counts = dict(core.counts)
    return out


def write_csv(estimates: list[FootState], path: str | Path) -> None:
    with Path(path).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for e in estimates:
            w.writerow((e.stamp_ns, f"{e.foot_x_m:.9f}", f"{e.foot_z_m:.9f}", f"{e.hip_z_m:.9f}", int(e.contact)))


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="RUN.mcap", help="log with JointState (and Plan) messages")
    parser.add_argument("--robot", default="thesis_leg_v2", help="robot config name or TOML path")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override a robot config field, e.g. estimator.velocity_window=7 (repeatable)")
    parser.add_argument("--namespace", default=None, help="robot namespace of the topics")
    parser.add_argument("-o", "--output", required=True, help="output CSV file")


def run(args: argparse.Namespace) -> int:
    robot = apply_overrides(load_robot(resolve_robot_path(args.robot)), args.overrides)
    result = replay(robot, args.log, args.namespace)
    write_csv(result.estimates, args.output)
    c = result.counts
    final = f"{result.estimates[-1].foot_x_m:.4f} m" if result.estimates else "-"
    print(f"wrote {args.output}: {c['samples']} samples ({c['invalid']} invalid), {c['takeoffs']} take-offs, "
          f"{c['touchdowns']} touchdowns, final foot x {final}")
    return 0
