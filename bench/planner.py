"""Planner benchmark (prints a table; not a test). Wall-clock figures depend on the machine's load: run it with
``nice -n 10`` and read the process CPU time beside the wall time; the statuses and objectives never depend on it
(the bound's budget counts work).

1. Cold starts (median of ``--repeats``, a fresh ``Planner`` each time: grid tables included) of courses 0, 1, the
   seed course and random courses (fixed seed): wall and CPU time, objective, bound, gap, status, bound work.
2. Replans from every landing of the seed plan moved by ±5 cm (and 0, ±2.5 cm), one ``Planner`` kept for the
   course (as the service does): the first answer (quick cached bound) and the certificate (the full bound,
   which the service runs right after the first answer; its latency counts from the request, both included).
3. Random MPPC-like horizons: a 2 m course with 2-3 boxes from a random start (floor or a box top), planned with
   MPPC's planner model (config/robots/mppc_model.toml) by a fresh ``Planner`` each (the course changes every
   replan in MPPC): first answer and certificate as in 2.

MPPC's replan (RA-L 2024, on its robot PC): solve median 12.3 ms, max 90 ms (21.6 / 222 ms in all).
Run: ``nice -n 10 .venv/bin/python bench/planner.py [--repeats 5] [--horizons 40]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from services.planner.core import Plan, Planner, PlanOptions, plan
from shared.config import (
    Course,
    Obstacle,
    RobotConfig,
    load_course,
    load_robot,
    resolve_course_path,
    resolve_robot_path,
)
from shared.errors import ConfigError

SEED = 20240611
PERTURB_M = (-0.05, -0.025, 0.0, 0.025, 0.05)
MPPC_MS = "MPPC solve: median 12.3 ms, max 90 ms"
QUICK = PlanOptions(quick_bound=True)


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
                        clearance_margin_m=0.05, n_jumps=n_jumps, obstacles=obst, lap_m=max(7.2, goal))
        course.validate()
        if np.isfinite(Planner(course, robot).grid.totals((0.0, 0.0), n_jumps)[n_jumps]):
            return course


def horizon(rng: np.random.Generator) -> tuple[Course, tuple[float, float]]:
    """An MPPC-like replanning instance: a 2 m horizon with 2-3 boxes (0.1-0.3 m high, some narrow), from a
    random start on the floor or on the first box's top (after a landing there)."""
    while True:
        x0 = float(rng.uniform(0.0, 5.0))
        k = int(rng.integers(2, 4))
        obst, last = [], x0 - 0.5
        for c in np.sort(rng.uniform(x0 - 0.1, x0 + 1.7, k)):
            w = float(rng.choice([0.021, 0.1, 0.2, 0.201]))
            if c - w / 2 < last + 0.1:
                continue
            obst.append(Obstacle(round(float(c), 3), float(rng.choice([0.1, 0.2, 0.3])), w))
            last = c + w / 2
        if len(obst) < 2:
            continue
        on_box = obst[0].width_m > 0.1 and obst[0].front_m < x0 < obst[0].back_m
        try:
            course = Course(name="horizon", start_x_m=x0, goal_x_m=x0 + 2.0, edge_margin_m=0.03,
                            clearance_margin_m=0.05, obstacles=obst, start_box=0 if on_box else None)
            course.validate()
        except ConfigError:
            continue
        return course, course.start_point()


def timed(fn: Callable[[], Plan]) -> tuple[float, float, Plan]:
    """Wall and process CPU time (s) of one call, and its result."""
    w, c = time.perf_counter(), time.process_time()
    p = fn()
    return time.perf_counter() - w, time.process_time() - c, p


def cold(course: Course, robot: RobotConfig, opts: PlanOptions, repeats: int) -> tuple[float, float, Plan]:
    """Median wall and CPU time (s) of ``repeats`` cold solves and the last plan."""
    runs = [timed(lambda: plan(course, robot, options=opts)) for _ in range(repeats)]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs), runs[-1][2]


def pct(ms: list[float]) -> str:
    a = np.array(ms)
    return f"p50 {np.percentile(a, 50):7.1f} ms  p99 {np.percentile(a, 99):7.1f} ms  max {a.max():7.1f} ms"


def report(label: str, first: list[float], cert: list[float], plans: list[Plan]) -> None:
    n = len(plans)
    ok = sum(p.status == "optimal" for p in plans)
    gaps = [p.gap for p in plans if p.status != "infeasible"]
    if not gaps:
        print(f"{label}: n={n}, nothing planned")
        return
    worst = max(gaps)
    print(f"{label}: n={n}, certified {ok}/{n}, worst gap {worst:.2e}")
    print(f"  first answer (wall): {pct(first)}")
    print(f"  certificate  (wall): {pct(cert)}    [{MPPC_MS}]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--work", type=int, default=300_000, help="bound work budget per solve (arc bounds)")
    ap.add_argument("--courses", type=int, default=3, help="cold-start courses to run: 3 = courses 0, 1 and the "
                    "seed course; up to 6 adds random 12/6, 20/10, 30/15")
    ap.add_argument("--horizons", type=int, default=40, help="random MPPC-like horizons")
    ap.add_argument("--perturb", type=float, nargs="+", default=list(PERTURB_M),
                    help="landing shifts (m) of the seed replans (default %(default)s)")
    ap.add_argument("--skip-cold", action="store_true", help="skip the cold-start table (the seed plan is still "
                    "solved once for the replans)")
    args = ap.parse_args()
    robot = load_robot()
    opts = PlanOptions(bound_work=args.work)
    rng = np.random.default_rng(SEED)
    courses = [load_course(resolve_course_path(n)) for n in ("course0", "course1", "seed_parkour")]
    courses += [random_course(rng, robot, n, k) for n, k in ((12, 6), (20, 10), (30, 15))[:max(args.courses - 3, 0)]]
    print(f"{'course':<16} {'N':>3} {'K':>3} {'wall s':>8} {'cpu s':>7} {'objective':>11} {'bound':>11} {'gap':>9}"
          f" {'work':>7}  status")
    seed_plan = None
    for c in courses[:max(args.courses, 3)]:
        if args.skip_cold and c.name != "seed_parkour":
            continue
        wall, cpu, p = cold(c, robot, opts, 1 if args.skip_cold else args.repeats)
        seed_plan = p if c.name == "seed_parkour" else seed_plan
        print(f"{c.name:<16} {p.n_jumps:>3} {len(c.obstacles):>3} {wall:8.3f} {cpu:7.3f} {p.objective_s:11.7f} "
              f"{p.bound_s:11.7f} {p.gap:9.2e} {p.bound_work:>7}  {p.status}")
    assert seed_plan is not None
    seed = load_course(resolve_course_path("seed_parkour"))
    w, c, _ = timed(lambda: plan(seed, robot, options=QUICK))
    planner = Planner(seed, robot, opts)
    planner.prepare_replanning()
    first, cert, plans = [], [], []
    for k, j in enumerate(seed_plan.jumps[:-1], 1):
        for dx in args.perturb:
            at = (j.x_land_m + dx, j.z_land_m)
            wq, _, _ = timed(lambda: planner.replan(at, k, QUICK))  # noqa: B023
            wf, _, full = timed(lambda: planner.replan(at, k, opts))  # noqa: B023
            first.append(1e3 * wq)
            cert.append(1e3 * (wq + wf))
            plans.append(full)
            print(f"  replan from landing {k} {dx:+.3f} m: first {1e3 * wq:.1f} ms, certificate {1e3 * (wq + wf):.1f} "
                  f"ms, {full.status}, gap {full.gap:.1e}, work {full.bound_work}", flush=True)
    report(f"seed replans, every landing moved by {', '.join(f'{d:+.3f}' for d in args.perturb)} m", first, cert,
           plans)
    mppc = load_robot(resolve_robot_path("mppc_model"))
    first, cert, plans = [], [], []
    for _ in range(args.horizons):
        course, start = horizon(rng)
        wq, _, quick = timed(lambda: Planner(course, mppc).plan(start, QUICK))  # noqa: B023
        if quick.status == "infeasible":
            continue
        wf, _, full = timed(lambda: Planner(course, mppc).plan(start, opts))  # noqa: B023
        first.append(1e3 * wq)
        cert.append(1e3 * (wq + wf))
        plans.append(full)
    report(f"random 2 m horizons, 2-3 boxes, MPPC model, a cold Planner each ({args.horizons} drawn)", first, cert,
           plans)
    print(f"(seed course quick plan, cold: {w:.3f} s wall, {c:.3f} s cpu)")


if __name__ == "__main__":
    main()
