"""``hopper-estimator``: the estimator service, a thin shell around :class:`EstimatorCore`.

Bus work only: every ``JOINT_STATE`` sample (FIFO, in arrival order) gives one ``FOOT_STATE`` with the
same ``stamp_ns`` and ``seq``; ``PLAN`` messages (and one ``PLAN_QUERY`` at start-up) set the per-jump
contact thresholds.  Bad payloads are dropped and counted by the runtime; duplicate, out-of-order,
missing, non-finite and stale samples are counted by the core and flagged ``valid=False``.  The
status queryable's ``info`` carries those counts plus ``input_stale`` (1 while no sample arrived for
``estimator.input_staleness_s``) and ``stale_periods``.  Nothing is published while the input is
stale: the next sample after a gap comes out invalid.

``--time-mode realtime`` (the default) accounts each estimate against a deadline of one control period (its
latency from the joint state's arrival to the published estimate, in the status); ``lockstep`` (on the sim's
clock, as ``hopper run`` starts it) keeps no deadlines: there the loop waits for every stage, so wall-clock
latency is no miss.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from types import TracebackType

from services.estimator.core import EstimatorCore
from shared import messages as m
from shared import topics
from shared.config import RobotConfig
from shared.lockstep import add_time_mode_arg
from shared.plan_query import fetch_plan
from shared.realtime import DeadlineStats
from shared.runtime import Publisher, Service, setup_logging
from shared.service_cli import add_common_args, load_common, run_main
from shared.zenoh_config import ZenohSettings


class EstimatorService:
    """The estimator process: owns the session and the core.  Use as a context manager."""

    def __init__(self, robot: RobotConfig, settings: ZenohSettings, *, deadlines: bool = True) -> None:
        self.core = EstimatorCore(robot)
        self.staleness_s = robot.estimator.input_staleness_s
        # its liveliness token once it subscribes: a lockstep bridge that sees it counts on it hearing the next state
        self.svc = Service("estimator", settings, info=self._info, announce=False)
        # each estimate within one control period (real time only: in lockstep the loop waits for every stage)
        self.deadlines = DeadlineStats(1.0 / robot.control.rate_hz) if deadlines else None
        if self.deadlines is not None:
            self.svc.track(self.deadlines)
        self._lock = threading.Lock()
        self._rx_ns = 0
        self._stale = False
        self._stale_periods = 0
        self._pub: Publisher[m.FootState] | None = None

    def __enter__(self) -> EstimatorService:
        svc = self.svc.__enter__()
        try:
            self._pub = svc.publisher(topics.FOOT_STATE)
            svc.subscribe(topics.PLAN, self._on_plan)
            svc.subscribe(topics.JOINT_STATE, self._on_state)
            svc.announce()
            fetch_plan(svc, self._on_plan)  # once: no planner, no reply, no wait
        except BaseException:
            svc.close()
            raise
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.svc.stop_event.set()
        self.svc.close()

    # bus callbacks ---------------------------------------------------------------------------
    def _on_state(self, js: m.JointState) -> None:
        t0 = time.monotonic_ns()
        with self._lock:
            est = self.core.step(js)
            self._rx_ns = time.monotonic_ns()
        assert self._pub is not None
        self._pub.put(est)
        if self.deadlines is not None:
            self.deadlines.since(t0)  # a tick per joint state: its latency to the published estimate

    def _on_plan(self, plan: m.Plan) -> None:
        with self._lock:
            self.core.set_plan(plan)
        self.svc.log.info("plan %d: %d jumps from jump %d", plan.plan_id, len(plan.jumps), plan.first_jump)

    def _info(self) -> dict[str, float]:
        with self._lock:
            info = {k: float(v) for k, v in self.core.counts.items()}
            info["plan_jumps"] = float(len(self.core.thresholds))
        info["input_stale"] = float(self._stale)
        info["stale_periods"] = float(self._stale_periods)
        return info

    # main loop -------------------------------------------------------------------------------
    def check_stale(self) -> bool:
        """Update the stale flag from the time since the last sample arrived; True while stale."""
        with self._lock:
            rx = self._rx_ns
        stale = rx != 0 and time.monotonic_ns() - rx > self.staleness_s * 1e9
        if stale and not self._stale:
            self._stale_periods += 1
            self.svc.log.warning("input stale: no joint state for more than %.3f s", self.staleness_s)
        elif self._stale and not stale:
            self.svc.log.info("input resumed")
        self._stale = stale
        return stale

    def run_until_stopped(self) -> None:
        while not self.svc.wait(self.staleness_s):
            self.check_stale()


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    add_time_mode_arg(parser, "realtime", "realtime: account each estimate against one control period (default); "
                                          "lockstep: the sim's clock, no deadlines")


def run(args: argparse.Namespace) -> int:
    setup_logging("estimator", args.log_level)
    common = load_common(args)
    with EstimatorService(common.robot, common.zenoh, deadlines=args.time_mode == "realtime") as service:
        service.svc.install_signal_handlers()
        service.run_until_stopped()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-estimator", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
