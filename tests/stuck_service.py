"""A service process whose subscriber callback never returns, as one blocked in a put on a stalled bus would
(tests/test_shutdown.py): ``python tests/stuck_service.py --connect ENDPOINT``.

It logs ``callback entered`` when the first StopRequest arrives and then blocks in the callback for good; SIGTERM
must still end the process, cleanly (exit code 0), within hopper's grace.
"""

from __future__ import annotations

import argparse
import sys
import threading

from shared import topics as t
from shared.runtime import Service, setup_logging
from shared.service_cli import run_main
from shared.zenoh_config import add_zenoh_args, settings_from_args


def run(args: argparse.Namespace) -> int:
    log = setup_logging("stuck", "INFO")
    never = threading.Event()

    def on_stop(msg: object) -> None:
        log.info("callback entered")
        never.wait()  # never set: this zenoh callback thread never returns

    with Service("stuck", settings_from_args(args)) as svc:
        svc.install_signal_handlers()
        svc.subscribe(t.STOP, on_stop)
        svc.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("stuck-service", add_zenoh_args, run, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
