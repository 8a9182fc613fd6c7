"""Kill -9 each service of a ``hopper run`` mid-flight, in both clock modes, and print how fast the servos reach zero
torque or damping (issue 16: within 50 ms of the last good command) and what ``hopper run`` says.

    nice -n 19 timeout 3000 .venv/bin/python bench/faults.py                       # every service, both clocks
    nice -n 19 timeout 900 .venv/bin/python bench/faults.py --clock realtime --service motor_bridge router
    .venv/bin/python bench/faults.py --at FLIGHT:1 --json faults.json
    nice -n 19 timeout 900 .venv/bin/python bench/faults.py --runaway 3 --clock realtime   # the guard, 3 runs

Lockstep runs ``hopper run --course course0``; real time ``hopper run --realtime --robot sim_rt --course course0``.
The measurement itself is :mod:`hopper_cli.faults` (how each figure is read, and what 50 ms means in lockstep).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from hopper_cli.faults import CLOCKS, SERVICES, Outcome, kill_run, runaway_run, table
from shared.errors import HopperError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--service", nargs="+", choices=SERVICES, default=list(SERVICES), help="services to kill")
    p.add_argument("--clock", nargs="+", choices=list(CLOCKS), default=list(CLOCKS), help="clock modes")
    p.add_argument("--at", default="EXERTION:2", metavar="STATE[:N]",
                   help="kill at the N-th entry into this controller state (default %(default)s: the push of jump 2), "
                        "or ARMED[:MS]: MS ms after the bridge's arm")
    p.add_argument("--course", default="course0", help="course (default %(default)s)")
    p.add_argument("--out", type=Path, default=None, help="keep each run's folder here (default: a temp folder)")
    p.add_argument("--json", type=Path, default=None, help="also write the outcomes as JSON")
    p.add_argument("--runaway", type=int, default=0, metavar="N",
                   help="instead: N runs per clock with the controller's torque sign flipped "
                        "(control.fault_flip_torque): the arm to the divergence guard's latch, SAFE + latched after it")
    args = p.parse_args(argv)
    root = args.out or Path(tempfile.mkdtemp(prefix="hopper-faults-runs-"))
    if args.runaway:
        return _runaways(args, root)
    outcomes: list[Outcome] = []
    for clock in args.clock:
        for i, service in enumerate(args.service):
            t0 = time.monotonic()
            print(f"[{clock}] kill -9 {service} at {args.at} ...", file=sys.stderr, flush=True)
            try:
                o = kill_run(service, clock, root / f"{clock}-{i}-{service}", at=args.at, course=args.course)
            except HopperError as exc:
                o = Outcome(clock, service, args.at, safe=f"not measured: {exc}")
            outcomes.append(o)
            print(f"[{clock}] {service}: {o.last_good_to_safe_ms:.1f} ms ({o.time_base}), {o.safe}; "
                  f"{o.message} ({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
    print(table(outcomes))
    if args.json:
        args.json.write_text(json.dumps([o.to_json() for o in outcomes], indent=2))
    print(f"runs in {root}", file=sys.stderr)
    return 0 if all(o.meets_bound() is not False for o in outcomes) else 1


def _runaways(args: argparse.Namespace, root: Path) -> int:
    print("| clock | run | arm -> guard latch (s) | trip | SAFE after | stayed latched | hopper run says |")
    print("|---|---|---|---|---|---|---|")
    ok = True
    for clock in args.clock:
        for i in range(args.runaway):
            r = runaway_run(clock, root / f"runaway-{clock}-{i}", course=args.course)
            ok = ok and r.armed_to_trip_s <= 0.5 and r.safe_after and r.stayed_latched
            print(f"| {clock} | {i + 1} | {r.armed_to_trip_s:.3f} | {r.reason} | {r.safe_after} | {r.stayed_latched} | "
                  f"{r.message} |", flush=True)
    print(f"runs in {root}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
