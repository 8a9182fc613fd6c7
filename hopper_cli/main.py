"""``hopper``: one command for the whole stack.  ``hopper <command> --help`` for each command."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from shared.errors import HopperError

# command -> (module, one-line help).  Each module has build_parser(parser) and run(args) -> int.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("hopper_cli.run", "plan and run a whole parkour course in simulation (or on hardware)"),
    "up": ("hopper_cli.up", "start a set of services as separate processes and wait for them"),
    "arm": ("hopper_cli.arm", "arm the motor bridge (it moves the servos only when armed), or --disarm it"),
    "status": ("hopper_cli.status", "liveliness and status of every service, as a table"),
    "echo": ("hopper_cli.echo", "print decoded messages of a key expression, live"),
    "record": ("services.recorder.main", "record every hopper/** message to an MCAP file"),
    "router": ("hopper_cli.router", "run the zenoh router (a Python session in router mode)"),
    "log": ("hopper_cli.log", "log file tools: 'hopper log repair FILE'"),
    "config": ("hopper_cli.config", "validate robot and course files: 'hopper config check FILE'"),
    "plan": ("services.planner.cli", "plan a course and print the jumps"),
    "import-csv": ("services.estimator.import_csv", "convert a thesis CSV run to an MCAP log"),
    "replay-estimator": ("services.estimator.replay", "run the estimator core over a log, write foot CSV"),
    "replay-controller": ("services.controller.replay", "replay a log's states through the controller core"),
    "replay": ("hopper_cli.replay", "republish a log onto zenoh at recorded timing"),
    "plot": ("hopper_cli.plot", "draw the poster's figures from a log"),
    "export": ("hopper_cli.export", "export a log, e.g. --foxglove for JSON channels"),
    "foxglove": ("hopper_cli.foxglove_server", "serve the live bus to Foxglove over WebSocket"),
    "security": ("hopper_cli.security", "bus credentials and access-control policy: 'hopper security init'"),
    "servo": ("hopper_cli.servo", "bring-up: 'hopper servo check' (servos vs robot file), 'hopper servo watch'"),
    "stop": ("hopper_cli.stop", "the e-stop: publish a StopRequest to the running stack"),
    "course": ("hopper_cli.course", "a changing world: 'hopper course move BOX X' moves a box in a live run"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one clear line (no usage dump, no traceback)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hopper", description=__doc__)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r} (choose from {', '.join(COMMANDS)})")
    module = importlib.import_module(COMMANDS[name][0])
    parser = _Parser(prog=f"hopper {name}", description=COMMANDS[name][1])
    module.build_parser(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except HopperError as exc:
        print(f"hopper {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of the command
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
