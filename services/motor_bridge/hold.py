"""``python -m services.motor_bridge.hold``: a stand-in controller that answers every joint state with one
fixed joint command (bring-up, bridge tests and benchmarks).

Each ``JOINT_STATE`` gets a ``JOINT_COMMAND`` with ``source_seq`` = that state's seq and ``stamp_ns`` =
CLOCK_MONOTONIC at sending.  Targets per joint: ``--hip Q QD KP KD TAU_FF`` (rad, rad/s, Nm/rad, Nms/rad,
Nm), likewise ``--knee``.  It joins the bus under ``--name`` (default ``controller``), so the bridge
watches its liveliness token as it would the real controller's; its commands carry a session id of their own.
With ``--arm`` it also plays the operator and arms the bridge each time the bridge reports ``ready``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import uuid

from shared import messages as m
from shared import topics
from shared.arming import ArmWatch, arm_bridge
from shared.errors import ConfigError, HopperError
from shared.runtime import Service, setup_logging
from shared.service_cli import add_log_level_arg, run_main
from shared.zenoh_config import add_zenoh_args, settings_from_args

TARGET_FIELDS = ("Q", "QD", "KP", "KD", "TAU_FF")


def _target(values: list[float], flag: str) -> m.JointTarget:
    q, qd, kp, kd, ff = values
    if kp < 0 or kd < 0:
        raise ConfigError(flag, "gains must be >= 0", values, source="cli")
    return m.JointTarget(q_des_rad=q, qd_des_radps=qd, kp_nm_per_rad=kp, kd_nms_per_rad=kd, tau_ff_nm=ff)


def build_parser(parser: argparse.ArgumentParser) -> None:
    for joint in ("hip", "knee"):
        parser.add_argument(f"--{joint}", nargs=5, type=float, default=[0.0] * 5, metavar=TARGET_FIELDS,
                            help=f"{joint} target (default all 0: no torque)")
    parser.add_argument("--name", default="controller", help="service name on the bus (default %(default)s)")
    parser.add_argument("--arm", action="store_true", help="arm the bridge whenever it reports ready (tests)")
    add_log_level_arg(parser)
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.name, args.log_level)
    hip, knee = _target(args.hip, "--hip"), _target(args.knee, "--knee")
    session = uuid.uuid4().hex
    with Service(args.name, settings_from_args(args)) as svc:
        svc.install_signal_handlers()
        pub = svc.publisher(topics.JOINT_COMMAND)

        def answer(state: m.JointState) -> None:
            pub.put(m.JointCommand(stamp_ns=time.monotonic_ns(), seq=pub.next_seq(), hip=hip, knee=knee,
                                   state="hold", jump=0, source_seq=state.seq, session=session))

        svc.subscribe(topics.JOINT_STATE, answer)
        if args.arm:
            watch = ArmWatch()
            svc.subscribe(topics.BRIDGE_EVENTS, watch.on_event)
            ready = threading.Event()
            svc.subscribe(topics.BRIDGE_EVENTS, lambda ev: ready.set() if ev.kind == "ready" else None)
            while not svc.stop_event.is_set():
                if ready.wait(0.1):
                    ready.clear()
                    try:
                        arm_bridge(svc, watch, "hold --arm", controller_session=session, operator=args.name)
                    except HopperError as exc:
                        svc.log.warning("arming failed: %s", exc)
        svc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("hold", build_parser, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
