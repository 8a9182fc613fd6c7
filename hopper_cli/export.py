"""``hopper export --foxglove RUN.mcap -o out.mcap``: a copy of a log that Foxglove opens.

Foxglove does not read msgpack channels, so every channel is re-encoded as JSON with a jsonschema
schema per message type (generated from :mod:`shared.messages`; schema names ``hopper.<Type>``).
NaN/inf become ``null`` and bytes base64 (JSON carries neither).  Log and publish times and sequence
numbers are kept.  Unless ``--no-scene``, a 3D scene of the course and the leg on its boom is added on
``hopper/viz/scene`` (``foxglove.SceneUpdate``).  Payloads that do not decode are skipped and counted.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from foxglove import messages as fm
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from hopper_cli.logtools import SCENE_TOPIC, SceneBuilder, json_schema, schema_name, to_json_dict
from shared import messages as m
from shared import run_info
from shared import topics as t
from shared.config import course_to_spec, load_robot, resolve_robot_path
from shared.errors import HopperError
from shared.mcap_io import LIBRARY, read_log

DEFAULT_SCENE_RATE_HZ = 30.0


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote: messages copied, scene updates added, undecodable payloads skipped, JSON channels."""

    messages: int
    scene_updates: int
    skipped: int
    channels: int


class _JsonMcap:
    """An MCAP writer with one JSON channel per (key, message type) and one schema per type."""

    def __init__(self, f: IO[bytes]) -> None:
        self.writer = Writer(f, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}

    @property
    def n_json_channels(self) -> int:
        return sum(1 for key, _ in self._channels if key != SCENE_TOPIC)

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self.writer.register_schema(name, encoding, data)
            self._schemas[name] = sid
        return sid

    def channel(self, key: str, name: str, schema_encoding: str, data: bytes, message_encoding: str) -> int:
        ch = self._channels.get((key, name))
        if ch is None:
            ch = self.writer.register_channel(key, message_encoding, self._schema(name, schema_encoding, data),
                                              {"zenoh_key": key})
            self._channels[(key, name)] = ch
        return ch

    def json_channel(self, key: str, cls: type[m.Message]) -> int:
        name = schema_name(cls)
        ch = self._channels.get((key, name))
        if ch is None:
            ch = self.channel(key, name, SchemaEncoding.JSONSchema, json.dumps(json_schema(cls)).encode(),
                              MessageEncoding.JSON)
        return ch


def _json_bytes(msg: m.Message) -> bytes:
    return json.dumps(to_json_dict(msg), separators=(",", ":"), allow_nan=False).encode()


def export_foxglove(src: str | Path, dst: str | Path, scene: SceneBuilder | None = None) -> ExportResult:
    """Write ``dst``: ``src`` with JSON channels and jsonschema schemas, plus the 3D scene if ``scene``."""
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise HopperError(f"{src}: no such log file")
    if dst.resolve() == src.resolve():
        raise HopperError(f"{dst}: the output must not overwrite the input log")
    copied = skipped = updates = 0
    logged_course = run_info.course_from_log(src) if scene is not None else None  # what ran, from the log
    course_drawn = False
    joints_only = scene is not None and not _has_estimates(src)  # e.g. an imported real run: draw from joints
    with dst.open("wb") as f:
        out = _JsonMcap(f)
        for rec in read_log(src):
            if rec.msg is None:
                skipped += 1
                continue
            out.writer.add_message(out.json_channel(rec.key, type(rec.msg)), rec.log_time_ns, _json_bytes(rec.msg),
                                   rec.publish_time_ns, rec.sequence)
            copied += 1
            pending: list[fm.SceneUpdate | None] = []
            if logged_course is not None and not course_drawn and scene is not None:
                pending.append(scene.course(course_to_spec(logged_course, stamp_ns=rec.publish_time_ns)))
                course_drawn = True
            if joints_only and isinstance(rec.msg, m.JointState) and scene is not None:
                pending.append(scene.joints(rec.msg))
            elif not (logged_course is not None and isinstance(rec.msg, m.CourseSpec)):
                pending.append(_scene_update(scene, rec.msg))
            for update in pending:
                if update is None:
                    continue
                schema = update.get_schema()
                ch = out.channel(SCENE_TOPIC, schema.name, schema.encoding, schema.data, MessageEncoding.Protobuf)
                out.writer.add_message(ch, rec.log_time_ns, update.encode(), rec.publish_time_ns, updates)
                updates += 1
        out.writer.finish()
    return ExportResult(copied, updates, skipped, out.n_json_channels)


def _has_estimates(src: Path) -> bool:
    """True if the log has any FootState (the leg is drawn from estimates then, else from joint states)."""
    return any(True for _ in read_log(src, [t.FOOT_STATE.key()], decode=False))


def _scene_update(scene: SceneBuilder | None, msg: m.Message) -> fm.SceneUpdate | None:
    if scene is None:
        return None
    if isinstance(msg, m.CourseSpec):
        return scene.course(msg)
    if isinstance(msg, m.FootState):
        return scene.leg(msg)
    return None


# ----------------------------------------------------------------------------------- CLI
def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="RUN.mcap", help="the log to export")
    parser.add_argument("--foxglove", action="store_true", required=True,
                        help="JSON channels with jsonschema schemas, for the Foxglove app (the only format)")
    parser.add_argument("-o", "--out", type=Path, required=True, metavar="OUT.mcap", help="output file")
    parser.add_argument("--no-scene", action="store_true", help="leave out the 3D scene of course and leg")
    parser.add_argument("--scene-rate", type=float, default=DEFAULT_SCENE_RATE_HZ, metavar="HZ",
                        help="leg scene updates per second of log time (default %(default)s)")
    parser.add_argument("--robot", default=None,
                        help="robot config for the scene's geometry (default: the log's own, else thesis_leg_v2)")


def run(args: argparse.Namespace) -> int:
    if args.scene_rate <= 0:
        raise HopperError(f"--scene-rate must be > 0 (got {args.scene_rate})")
    robot = (load_robot(resolve_robot_path(args.robot)) if args.robot else
             run_info.robot_from_log(args.log) or load_robot()) if not args.no_scene else None
    scene = None if robot is None else SceneBuilder(robot.geometry, args.scene_rate)
    result = export_foxglove(args.log, args.out, scene)
    print(f"{args.out}: {result.messages} messages on {result.channels} JSON channels, "
          f"{result.scene_updates} scene updates, {result.skipped} undecodable skipped")
    return 0
