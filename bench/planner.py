"""Planner benchmark (prints a table; not a test).

Cold-start solve time (median of ``--repeats``, a fresh ``Planner`` each time: grid tables included) and gap
for courses 0, 1, 2 and random feasible courses of 12/6, 20/10 and 30/15 jumps/obstacles (fixed seed), then
replan time p50/p99 over every landing of the seed plan perturbed by 0, ±2.5 and ±5 cm, with one ``Planner``
kept for the course (as the service does): quick cached bound, and the budgeted certificate.
Run: ``nice -n 10 .venv/bin/python bench/planner.py [--repeats 5] [--work 300000]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from services.planner.core import Plan, Planner, PlanOptions, plan
from shared.config import Course, Obstacle, RobotConfig, load_course, load_robot, resolve_course_path

SEED = 20240611
PERTURB_M = (-0.05, -0.025, 0.0, 0.025, 0.05)


def random_course(rng: np.random.Generator, robot: RobotConfig, n_jumps: int, n_obst: int) -> Course:
    """A random course of ``n_obst`` boxes that some ``n_jumps``-jump chain can run (checked by the DP)."""
    while True:
        goal = round(0.6 * n_jumps, 2)
        centres = np.sort(rng.uniform(0.6, goal - 0.4, n_obst))
        obst, last = [], 0.3
        for c in centres:
            w = float(rng.uniform(0.1, 0.25))
            if c - w / 2 < last + 0.15:
                continue
            obst.append(Obstacle(round(float(c), 3), round(float(rng.uniform(0.05, 0.3)), 3), round(w, 3)))
            last = c + w / 2
        if len(obst) != n_obst:
            continue
        course = Course(name=f"random_{n_jumps}_{n_obst}", start_x_m=0.0, goal_x_m=goal, edge_margin_m=0.03,
                        clearance_margin_m=0.05, n_jumps=n_jumps, obstacles=obst)
        course.validate()
        if np.isfinite(Planner(course, robot).grid.totals((0.0, 0.0), n_jumps)[n_jumps]):
            return course


def cold(course: Course, robot: RobotConfig, opts: PlanOptions, repeats: int) -> tuple[float, Plan]:
    """Median wall time (s) of ``repeats`` cold solves and the last plan."""
    times, p = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        p = plan(course, robot, options=opts)
        times.append(time.perf_counter() - t0)
    assert p is not None
    return statistics.median(times), p


def replan_times(planner: Planner, seed: Plan, opts: PlanOptions) -> tuple[list[float], int, float]:
    """Wall times (s) of replans from every seed landing, perturbed; how many came back certified; worst gap."""
    times, certified, worst = [], 0, 0.0
    for k, j in enumerate(seed.jumps[:-1], 1):
        for dx in PERTURB_M:
            t0 = time.perf_counter()
            r = planner.replan((j.x_land_m + dx, j.z_land_m), k, opts)
            times.append(time.perf_counter() - t0)
            certified += r.status == "optimal"
            worst = max(worst, r.gap)
    return times, certified, worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--work", type=int, default=300_000, help="bound work budget per cold solve (arc bounds)")
    ap.add_argument("--replan-work", type=int, default=300_000, help="bound work budget per certified replan")
    ap.add_argument("--courses", type=int, default=6, help="how many of the cold-start courses to run (the seed "
                    "course, third, is always solved for the replans)")
    args = ap.parse_args()
    robot = load_robot()
    opts = PlanOptions(bound_work=args.work)
    rng = np.random.default_rng(SEED)
    courses = [load_course(resolve_course_path(n)) for n in ("course0", "course1", "seed_parkour")]
    courses += [random_course(rng, robot, n, k) for n, k in ((12, 6), (20, 10), (30, 15))]
    print(f"{'course':<16} {'N':>3} {'K':>3} {'median s':>9} {'objective':>11} {'bound':>11} {'gap':>9}  status")
    seed_plan = None
    for i, c in enumerate(courses):
        if i >= args.courses and c.name != "seed_parkour":
            continue
        med, p = cold(c, robot, opts, args.repeats)
        seed_plan = p if c.name == "seed_parkour" else seed_plan
        print(f"{c.name:<16} {p.n_jumps:>3} {len(c.obstacles):>3} {med:9.3f} {p.objective_s:11.7f} "
              f"{p.bound_s:11.7f} {p.gap:9.2e}  {p.status}")
    assert seed_plan is not None
    t0 = time.perf_counter()
    planner = Planner(load_course(resolve_course_path("seed_parkour")), robot)
    planner.prepare_replanning()
    print(f"seed Planner tables (grid, loosened grid, cell bound): {time.perf_counter() - t0:.3f} s, once per course")
    for label, o in (("quick cached bound", PlanOptions(quick_bound=True)),
                     (f"bound work {args.replan_work}", PlanOptions(bound_work=args.replan_work))):
        times, cert, worst = replan_times(planner, seed_plan, o)
        ms = np.array(times) * 1e3
        print(f"replan ({label}): n={ms.size} p50 {np.percentile(ms, 50):.1f} ms  p99 {np.percentile(ms, 99):.1f} ms"
              f"  max {ms.max():.1f} ms  certified {cert}/{ms.size}  worst gap {worst:.2e}")


if __name__ == "__main__":
    main()
