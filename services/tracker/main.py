"""``hopper-tracker``: the obstacle tracker, the course's live source (issue 18; on MPPC's rig a Vicon stream).

In a sim run it observes what the sim shows (``SIM_OBSTACLES``) and publishes each view on ``OBSTACLES`` after
``tracker.latency_s``, with ``tracker.noise_m`` of seeded noise on each box's x (:mod:`.core`).  The planner plans
from the boxes it publishes.  A rig with a real tracker replaces this process by one that publishes the same message.
"""

from __future__ import annotations

import argparse
import sys

from services.tracker.core import TrackerCore
from shared import messages as m
from shared import topics as t
from shared.runtime import Service, setup_logging
from shared.service_cli import add_common_args, load_common, run_main


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)


def run(args: argparse.Namespace) -> int:
    common = load_common(args)
    setup_logging("tracker", args.log_level)
    core = TrackerCore(common.robot.tracker)

    def info() -> dict[str, float]:
        return {"queued": float(core.queued), "dropped_views": float(core.dropped),
                "latency_s": core.settings.latency_s, "noise_m": core.settings.noise_m}

    with Service("tracker", common.zenoh, info=info) as svc:
        svc.install_signal_handlers()
        pub = svc.publisher(t.OBSTACLES)

        def on_view(view: m.ObstaclePoses) -> None:
            for out in core.observe(view):
                pub.put(out)

        svc.subscribe(t.SIM_OBSTACLES, on_view)
        svc.log.info("ready: latency %.3f s, noise %.4f m, seed %d", core.settings.latency_s, core.settings.noise_m,
                     core.settings.seed)
        svc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-tracker", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
