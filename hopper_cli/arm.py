"""``hopper arm``: arm the motor bridge (or ``--disarm`` it), the operator's explicit go.

The bridge starts disarmed and moves the servos only once armed; it disarms itself (latches its safe state) when
the controller restarts, when a command comes from another controller session, when its safe state flips too often
or when its divergence guard trips (``[safety]`` of the robot config).  Each time, it needs a new arm.

``hopper arm`` waits for the bridge's answer (a ``SafetyEvent`` ``armed`` or ``arm_refused``), re-sending the
request every ``shared.arming.RESEND_S`` until ``--timeout-s``; exit 0 when armed, 2 when refused or unanswered.
``hopper run`` arms the same way after its own checks (the bridge ready, the plan adopted).
"""

from __future__ import annotations

import argparse

from shared import topics
from shared.arming import ArmWatch, arm_bridge
from shared.runtime import Service, setup_logging
from shared.zenoh_config import add_zenoh_args, settings_from_args


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--disarm", action="store_true", help="latch the bridge's safe state instead")
    parser.add_argument("--reason", default="operator", help="why (logged by the bridge)")
    parser.add_argument("--session", default="", metavar="ID",
                        help="the controller session to arm for (default: the one commanding now)")
    parser.add_argument("--timeout-s", type=float, default=10.0, help="wait this long for the bridge (s)")
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    setup_logging("arm", "WARNING")
    watch = ArmWatch()
    with Service("arm", settings_from_args(args)) as svc:
        svc.subscribe(topics.BRIDGE_EVENTS, watch.on_event)
        ev = arm_bridge(svc, watch, args.reason, timeout_s=args.timeout_s, disarm=args.disarm,
                        controller_session=args.session)
    print(f"{ev.kind}: {ev.reason}")
    return 0
