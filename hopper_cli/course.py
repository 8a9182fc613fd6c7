"""``hopper course``: the course's boxes in a live run (issue 18, a changing world).

- ``hopper course move BOX X``: a hand on box BOX (an index into the course's obstacles) moves it to parkour x X (m),
  at once or at ``--speed-mps``.  The sim carries it out (``OBSTACLE_MOVE``) and says so (``OBSTACLE_MOVED``); the
  tracker reports the box where it now stands and the planner replans around it.  Exit 0 once the sim confirmed.
- ``hopper course show``: where the boxes are, as the sim shows them and as the tracker reports them.

The stack must run with the tracker: ``hopper run --dynamic`` (or ``--scenario``).
"""

from __future__ import annotations

import argparse
import math
import queue
import time

from shared import messages as m
from shared import topics as t
from shared.errors import ConfigError
from shared.runtime import Service
from shared.zenoh_config import add_zenoh_args, settings_from_args

POLL_S = 0.02  # how often the sim's liveliness is re-checked while waiting
RESEND_S = 1.0  # an unconfirmed move request is sent again after this long (the sim's subscription may come late)


def build_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    mv = sub.add_parser("move", help="move a box of the live course (the sim carries it out)",
                        description="Move box BOX (0-based index into the course's obstacles) to parkour x X (m).")
    mv.add_argument("box", type=int, help="the box: index into the course's obstacles (0-based)")
    mv.add_argument("x_m", type=float, metavar="X", help="where its centre goes: parkour x (m)")
    mv.add_argument("--speed-mps", type=float, default=0.0, metavar="V",
                    help="slide there at V m/s (default 0: at once)")
    mv.add_argument("--reason", default="hopper course move", help="why (in the sim's log and the run's MCAP)")
    mv.add_argument("--timeout", type=float, default=3.0, metavar="S",
                    help="wait at most S seconds for the sim to confirm (default %(default)s)")
    add_zenoh_args(mv)
    show = sub.add_parser("show", help="where the boxes are: the sim's view and the tracker's")
    show.add_argument("--timeout", type=float, default=2.0, metavar="S",
                      help="wait at most S seconds for each view (default %(default)s)")
    add_zenoh_args(show)


def _check(args: argparse.Namespace) -> None:
    if not args.timeout > 0:
        raise ConfigError("--timeout", "must be > 0", args.timeout, source="cli")
    if args.action == "move":
        if args.box < 0:
            raise ConfigError("box", "must be >= 0 (an index into the course's obstacles)", args.box, source="cli")
        if not math.isfinite(args.x_m):
            raise ConfigError("X", "must be a finite parkour x (m)", args.x_m, source="cli")
        if not (math.isfinite(args.speed_mps) and args.speed_mps >= 0.0):
            raise ConfigError("--speed-mps", "must be >= 0", args.speed_mps, source="cli")


def move(svc: Service, box: int, x_m: float, *, speed_mps: float, reason: str, timeout_s: float
         ) -> m.ObstacleMove | None:
    """Ask the sim to move ``box`` once it is up; the sim's confirmation, or None if none came within ``timeout_s``.
    The request is sent again (the same message: the sim carries it out once) every ``RESEND_S`` until confirmed."""
    confirmed: queue.Queue[m.ObstacleMove] = svc.fifo(t.OBSTACLE_MOVED)
    pub = svc.publisher(t.OBSTACLE_MOVE)
    deadline = time.monotonic() + timeout_s
    while "sim" not in svc.alive(timeout=min(1.0, max(0.05, deadline - time.monotonic()))):
        if time.monotonic() >= deadline:
            return None
        time.sleep(POLL_S)
    ask = m.ObstacleMove(stamp_ns=time.monotonic_ns(), seq=pub.next_seq(), box=box, x_m=x_m, speed_mps=speed_mps,
                         reason=reason)
    while (left := deadline - time.monotonic()) > 0:
        pub.put(ask)
        resend = time.monotonic() + min(RESEND_S, left)
        while (wait := resend - time.monotonic()) > 0:
            try:
                ans = confirmed.get(timeout=wait)
            except queue.Empty:
                break
            if ans.box == box and abs(ans.x_m - x_m) < 1e-9:
                return ans
    return None


def _views(svc: Service, timeout_s: float) -> dict[str, m.ObstaclePoses | None]:
    latest = {"sim": svc.latest(t.SIM_OBSTACLES), "tracker": svc.latest(t.OBSTACLES)}
    return {name: lv.wait(timeout_s) for name, lv in latest.items()}


def run(args: argparse.Namespace) -> int:
    _check(args)
    settings = settings_from_args(args)
    with Service("course", settings) as svc:  # the operator role's session on a secure bus
        if args.action == "move":
            ans = move(svc, args.box, args.x_m, speed_mps=args.speed_mps, reason=args.reason, timeout_s=args.timeout)
            if ans is None:
                print(f"hopper course move: the sim did not confirm the move within {args.timeout:g} s (is "
                      f"`hopper run --dynamic` running on this --connect endpoint, and is box {args.box} one of its "
                      "course's?)", flush=True)
                return 1
            print(f"hopper course move: box {ans.box} moves to x = {ans.x_m:.3f} m at sim t = {ans.stamp_ns * 1e-9:.3f}"
                  f" s ({ans.reason})")
            return 0
        views = _views(svc, args.timeout)
    if all(v is None for v in views.values()):
        print(f"hopper course show: no box poses within {args.timeout:g} s (is the stack running with boxes?)")
        return 1
    print(f"{'box':>3}  {'sim x_m':>9}  {'tracker x_m':>11}  {'height_m':>8}  {'width_m':>7}")
    sim, trk = views["sim"], views["tracker"]
    rows = {p.box: p for p in (sim.poses if sim else ())}
    seen = {p.box: p for p in (trk.poses if trk else ())}
    for box in sorted(set(rows) | set(seen)):
        ref = rows.get(box) or seen[box]
        sx = f"{rows[box].x_m:9.4f}" if box in rows else f"{'-':>9}"
        tx = f"{seen[box].x_m:11.4f}" if box in seen else f"{'-':>11}"
        print(f"{box:>3}  {sx}  {tx}  {ref.height_m:8.3f}  {ref.width_m:7.3f}")
    return 0
