"""The command line of ``hopper-sim``: the common service flags with a course, the time mode, the CAN channel, a
flat floor, and the hardware rehearsal's simulated fdcanusb."""

from __future__ import annotations

import argparse

from services.sim import fdcanusb_pty
from shared.lockstep import add_time_mode_arg
from shared.service_cli import add_common_args


def build_parser(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser, course=True)
    add_time_mode_arg(parser, "lockstep", "lockstep: advance one period per tick of frames (default); realtime: "
                                          "wall clock")
    parser.add_argument("--channel", default=None, help="CAN channel (default servos.channel)")
    parser.add_argument("--flat", action="store_true", help="no obstacles (ignore --course)")
    parser.add_argument("--scenario", default=None, metavar="NAME_OR_TOML",
                        help="move the course's boxes over the run as this scenario file says (config/scenarios/; "
                             "shared/scenario.py)")
    fdcanusb_pty.add_args(parser)
