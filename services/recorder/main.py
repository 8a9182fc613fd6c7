"""``hopper-recorder`` / ``hopper record -o FILE.mcap``: record every ``hopper/**`` message to MCAP.

One channel per key (message encoding ``msgpack``), log_time = receive time (CLOCK_MONOTONIC ns),
publish_time = the message stamp, zstd chunks.  The file is flushed every ``--flush-interval``
seconds, so a SIGKILL loses at most that much; SIGTERM/SIGINT write a complete indexed file.

A full disk (any write error) is reported in one line; the recorder stays on the bus (its status says
``write_failed``, and counts what it could not write), keeps what it wrote, and exits 1 at the end with one line
naming the file to repair (``hopper log repair``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import zenoh

from services.recorder.core import Recorder
from shared import run_info
from shared import topics as t
from shared.errors import ConfigError, HopperError
from shared.mcap_io import McapLogWriter
from shared.runtime import Service, setup_logging
from shared.service_cli import add_log_level_arg, add_robot_args, run_main
from shared.zenoh_config import add_zenoh_args, settings_from_args

MAX_FLUSH_INTERVAL_S = 1.0


def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", default=None, metavar="FILE.mcap",
                        help="output file (default runs/<date>-<time>.mcap)")
    parser.add_argument("--flush-interval", type=float, default=0.5, metavar="S",
                        help=f"seconds between flushes, at most {MAX_FLUSH_INTERVAL_S} (default %(default)s)")
    parser.add_argument("--key", default=None, metavar="KEYEXPR",
                        help="key expression to record (default hopper/** or hopper/<namespace>/**)")
    parser.add_argument("--describe", default=None, metavar="FILE.json",
                        help="write this run description (shared/run_info.py: robot, course, versions) into the "
                             "log's MCAP metadata and attachments first")
    add_log_level_arg(parser)
    add_robot_args(parser)  # the robot file's [realtime.recorder] scheduling (applied by run_main)
    add_zenoh_args(parser)


def output_path(arg: str | None) -> Path:
    """The output file: ``arg``, or a new timestamped file under ``runs/``; its folder must exist."""
    if arg is None:
        path = Path("runs") / time.strftime("%Y%m%d-%H%M%S.mcap")
        path.parent.mkdir(exist_ok=True)
        return path
    path = Path(arg)
    if not path.parent.is_dir():
        raise ConfigError("--output", "folder does not exist", str(path), source="cli")
    if path.is_dir():
        raise ConfigError("--output", "is a folder, not a file", str(path), source="cli")
    return path


def _key_expr(arg: str | None, namespace: str | None) -> str:
    key = arg or t.all_keys(namespace)
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError as exc:
        raise ConfigError("--key", f"not a valid key expression ({exc})", key, source="cli") from None
    return key


def run(args: argparse.Namespace) -> int:
    log = setup_logging("recorder", args.log_level)
    if not 0.0 < args.flush_interval <= MAX_FLUSH_INTERVAL_S:
        raise ConfigError("--flush-interval", f"must be in (0, {MAX_FLUSH_INTERVAL_S}] s", args.flush_interval,
                          source="cli")
    settings = settings_from_args(args)
    key = _key_expr(args.key, settings.namespace)
    path = output_path(args.output)
    try:
        writer = McapLogWriter(path, flush_interval_s=args.flush_interval)
    except OSError as exc:
        raise ConfigError("--output", f"cannot open: {exc.strerror}", str(path), source="cli") from None
    if args.describe:
        try:
            run_info.apply_description(writer, args.describe)
        except ConfigError:
            writer.close()
            path.unlink(missing_ok=True)
            raise
    recorder = Recorder(writer)

    def report(svc: Service) -> None:
        log.error("%s: %s", path, recorder.failure)
        svc.counters.last_error = recorder.failure

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and not recorder.record(
                str(sample.key_expr), sample.payload.to_bytes(), time.monotonic_ns()) and not reported:
            reported.append(True)
            report(svc)

    reported: list[bool] = []
    try:
        # exit order: the session closes (no more samples) before the writer writes summary and index
        with Service("recorder", settings, info=recorder.info) as svc:
            svc.install_signal_handlers()
            svc.subscribe_raw(key, on_sample)
            log.info("recording %s to %s", key, path)
            while not svc.wait(args.flush_interval):
                if recorder.failure:
                    continue
                try:
                    writer.flush()
                except OSError as exc:
                    if recorder.fail(exc, "flushing the log") and not reported:
                        reported.append(True)
                        report(svc)
    except HopperError:
        _close(writer, recorder)
        if recorder.recorded == 0:  # never got on the bus: leave no empty log behind
            path.unlink(missing_ok=True)
        raise
    _close(writer, recorder)
    if recorder.failure:
        raise HopperError(f"{path}: {recorder.failure}; {recorder.dropped_unwritten} not written "
                          f"(make the file whole with: hopper log repair {path} -o ELSEWHERE.mcap)")
    log.info("wrote %d messages on %d keys to %s", recorder.recorded, len(recorder.keys), path)
    return 0


def _close(writer: McapLogWriter, recorder: Recorder) -> None:
    """Finish the file; on a write error (a full disk) leave it as written: it repairs."""
    try:
        writer.close()
    except OSError as exc:
        recorder.fail(exc, "finishing the log")
        writer.abandon()


def main(argv: list[str] | None = None) -> int:
    return run_main("hopper-recorder", build_parser, run, argv, description=__doc__)
