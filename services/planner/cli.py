"""``hopper plan COURSE.toml [--robot PATH] [--jumps N] [--plot out.png] [--json]``.

Prints a per-jump table (t, v, θ, landing x and z, surface) with the objective, bound and gap, or with ``--json``
one JSON object. Bad arguments or a bad course give one line on stderr and exit code 2; an infeasible course
prints its report and exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from services.planner.core import Plan, PlanOptions, plan
from shared.config import (
    SIM_ROBOT_NAME,
    Course,
    RobotConfig,
    load_course,
    load_robot,
    resolve_course_path,
    resolve_robot_path,
)
from shared.errors import ConfigError, HopperError


class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise _ArgError(message)


def build_parser(p: argparse.ArgumentParser) -> None:
    """The ``hopper plan`` arguments (used by the ``hopper`` dispatcher and :func:`run_cli`)."""
    p.add_argument("course", help="course TOML file or name under config/courses")
    p.add_argument("--robot", default=SIM_ROBOT_NAME,
                   help="robot TOML file or name under config/robots (default %(default)s, as `hopper run`)")
    p.add_argument("--jumps", type=int, default=None, help="plan exactly N jumps (default: the course's)")
    p.add_argument("--start", type=float, nargs=2, default=None, metavar=("X_M", "Z_M"),
                   help="plan from this point (m) instead of the course's start: on the floor (Z 0) or on a box top "
                        "(Z its height); a start inside a restricted area is planned out of it")
    p.add_argument("--plot", default=None, help="write a PNG of the course and the foot and knee arcs")
    p.add_argument("--json", action="store_true", help="print the plan as one JSON object")
    p.add_argument("--work", type=int, default=None,
                   help="work budget of the bound, in arc bounds computed (default: the robot's "
                        "planner.bound_work_arcs); work, not time, so the status does not depend on the machine's load")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hopper plan", description="Plan a course: certified minimum-time jumps.")
    build_parser(p)
    return p


def table(p: Plan, robot: str = "") -> str:
    """Human-readable plan: one row per jump, then objective, bound, gap and status."""
    rows = [f"course {p.course_name}: {p.n_jumps} jumps from x={p.start_x_m:.4f} m, z={p.start_z_m:.3f} m"
            + (f"  (robot {robot})" if robot else ""),
            f"{'#':>3} {'t [s]':>9} {'v [m/s]':>9} {'θ [deg]':>9} {'x [m]':>9} {'z [m]':>7} {'surface':>8}"]
    for k, j in enumerate(p.jumps, 1):
        rows.append(f"{k:>3} {j.t_s:9.5f} {j.v_mps:9.5f} {j.theta_deg:9.4f} {j.x_land_m:9.4f} {j.z_land_m:7.3f} "
                    f"{j.surface:>8}")
    rows.append(f"objective {p.objective_s:.7f} s  bound {p.bound_s:.7f} s  gap {p.gap:.2e}  status {p.status}  "
                f"({p.solve_time_s:.2f} s)")
    if p.message:
        rows.append(p.message)
    return "\n".join(rows)


def as_json(p: Plan, robot: str = "") -> str:
    """The CLI's JSON object: status, objective, bound, gap, solve_time_s and the jumps (``x/z_takeoff``: the
    contact point each jump leaves from; ``x0/z0_foot``: the foot's ballistic start; ``x/z_land``: the landing)."""
    d = p.to_dict()
    out = {"robot": robot, "status": p.status, "objective": d["objective_s"], "bound": d["bound_s"], "gap": d["gap"],
           "solve_time_s": p.solve_time_s, "message": p.message, "n_jumps": p.n_jumps,
           "jumps": [{"t": j.t_s, "v": j.v_mps, "theta_deg": j.theta_deg, "x_takeoff": j.x_takeoff_m,
                      "z_takeoff": j.z_takeoff_m, "x0_foot": j.x0_foot_m, "z0_foot": j.z0_foot_m,
                      "x_land": j.x_land_m, "z_land": j.z_land_m, "surface": j.surface} for j in p.jumps]}
    return json.dumps(out)


def _load(args: argparse.Namespace) -> tuple[Course, RobotConfig]:
    robot = load_robot(resolve_robot_path(args.robot))
    course = load_course(resolve_course_path(args.course))
    if args.jumps is not None and args.jumps < 1:
        raise ConfigError("--jumps", "must be >= 1", args.jumps, source="cli")
    if args.work is None:
        args.work = robot.planner.bound_work_arcs
    if args.work <= 0:
        raise ConfigError("--work", "must be > 0", args.work, source="cli")
    return course, robot


def run(args: argparse.Namespace) -> int:
    """Plan and print; 0 ok, 1 infeasible (config errors raise ConfigError: the dispatcher exits 2)."""
    course, robot = _load(args)
    result = plan(course, robot, start=None if args.start is None else (args.start[0], args.start[1]),
                  options=PlanOptions(n_jumps=args.jumps, bound_work=args.work))
    if args.plot:  # an infeasible plan draws the course alone (its report names the blocker)
        from services.planner.plot import plot_plan
        plot_plan(course, robot, result, args.plot)
    print(as_json(result, robot.name) if args.json else table(result, robot.name))
    return 1 if result.status == "infeasible" else 0


def run_cli(argv: Sequence[str]) -> int:
    """Entry point of ``hopper plan``; returns the process exit code (0 ok, 1 infeasible, 2 usage/config)."""
    try:
        return run(_parser().parse_args(list(argv)))
    except (_ArgError, ConfigError, OSError, HopperError) as e:
        print(f"hopper plan: {e}", file=sys.stderr)
        return 2
