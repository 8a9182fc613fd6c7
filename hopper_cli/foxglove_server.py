"""``hopper foxglove [--host 127.0.0.1] [--port 8765]``: the live bus (or a replay on it) in the Foxglove app.

Subscribes to every ``hopper/**`` key and serves it through the foxglove-sdk WebSocket server (bound to
loopback unless ``--allow-remote``): one JSON channel per key with a jsonschema schema per message type
(the same as ``hopper export --foxglove``), plus a 3D scene of the course and the leg on its boom on
``hopper/viz/scene``.  Open it in Foxglove with "Open connection" -> ``ws://127.0.0.1:8765``.
Payloads that do not decode are dropped, counted (status queryable) and logged, never raised.
"""

from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import json
import logging
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import foxglove
import zenoh
from foxglove.channels import SceneUpdateChannel

from hopper_cli.logtools import SCENE_TOPIC, SceneBuilder, json_schema, schema_name, split_key, to_json_dict
from shared import messages as m
from shared import run_info
from shared import topics as t
from shared.config import course_to_spec, load_course, load_robot, resolve_course_path, resolve_robot_path
from shared.errors import DecodeError, HopperError
from shared.runtime import Service, setup_logging
from shared.service_cli import add_log_level_arg
from shared.zenoh_config import ZenohSettings, add_zenoh_args, settings_from_args

log = logging.getLogger("hopper.foxglove")
DEFAULT_PORT = 8765
DEFAULT_SCENE_RATE_HZ = 30.0
SERVER_NAME = "hopper"
COURSE_REPEAT_S = 1.0  # the course is re-sent this often (wall s) while estimates flow
SCENE_MOVE_M = 0.005  # a box moved further than this (m) is redrawn
_BAD_LOG_PERIOD_S = 1.0


def _schema(cls: type[m.Message]) -> foxglove.Schema:
    return foxglove.Schema(name=schema_name(cls), encoding="jsonschema", data=json.dumps(json_schema(cls)).encode())


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class FoxgloveServer:
    """Bus -> Foxglove bridge: a :class:`~shared.runtime.Service` plus a foxglove-sdk WebSocket server.

    :param settings: how to join the bus.
    :param host: interface the WebSocket server binds to.
    :param port: WebSocket port (0 = any free port; see :attr:`port`).
    :param scene: builds the 3D scene from FootState/CourseSpec (None = no scene channel).
    """

    def __init__(self, settings: ZenohSettings, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 scene: SceneBuilder | None = None, course: m.CourseSpec | None = None) -> None:
        self.service = Service("foxglove", settings, info=self._info)
        self._host, self._port = host, port
        self._scene = scene
        # the course, re-sent every COURSE_REPEAT_S with the leg: a viewer that connects late still sees it
        self._course = course
        self._course_next = 0.0
        self._tracked = False  # a tracker's box poses came: they move the scene's boxes (else the sim's)
        self._ctx = foxglove.Context()
        self._lock = threading.Lock()
        self._channels: dict[str, foxglove.Channel] = {}
        self._scene_channel: SceneUpdateChannel | None = None
        self._server: Any = None
        self._forwarded = 0
        self._bad_log_next = 0.0

    @property
    def port(self) -> int:
        """The port the WebSocket server listens on."""
        if self._server is None:
            raise HopperError("the Foxglove server is not running")
        return int(self._server.port)

    def _info(self) -> dict[str, float]:
        return {"channels": float(len(self._channels)), "forwarded": float(self._forwarded)}

    def __enter__(self) -> FoxgloveServer:
        self.service.__enter__()
        try:
            self._server = foxglove.start_server(name=SERVER_NAME, host=self._host, port=self._port,
                                                 context=self._ctx)
        except (RuntimeError, OSError) as exc:
            self.service.close()
            raise HopperError(f"cannot serve Foxglove on {self._host}:{self._port}: {exc}") from None
        ns = self.service.ns
        for topic in t.ALL:
            if topic.msg is not None and topic.kind not in ("query", "liveliness") and "{" not in topic.suffix:
                self._channel(topic.key(ns), topic.msg)
        if self._scene is not None:
            self._scene_channel = SceneUpdateChannel(SCENE_TOPIC, context=self._ctx)
        self.service.subscribe_raw(t.all_keys(ns), self._on_sample)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Leave the bus (no more forwarding), then stop the WebSocket server (idempotent)."""
        self.service.close()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def _channel(self, key: str, cls: type[m.Message]) -> foxglove.Channel:
        with self._lock:
            ch = self._channels.get(key)
            if ch is None:
                ch = foxglove.Channel(key, schema=_schema(cls), message_encoding="json", context=self._ctx)
                self._channels[key] = ch
            return ch

    def _bad(self, error: str) -> None:
        self.service.counters.bad(error)
        now = time.monotonic()
        if now >= self._bad_log_next:
            log.warning("dropped bad message (%d so far): %s", self.service.counters.dropped_bad, error)
            self._bad_log_next = now + _BAD_LOG_PERIOD_S

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        found = split_key(key)
        if found is None or found[0].msg is None:
            return
        topic = found[0]
        try:
            msg = m.decode(sample.payload.to_bytes(), topic.msg)
        except DecodeError as exc:
            self._bad(f"{key}: {exc}")
            return
        self.service.counters.rx(topic.name)
        channel = self._channel(key, type(msg))
        if channel.has_sinks():  # no JSON work while no client subscribed to this topic
            channel.log(json.dumps(to_json_dict(msg), separators=(",", ":"), allow_nan=False))
            self._forwarded += 1
        self._log_scene(msg)

    def _log_scene(self, msg: m.Message) -> None:
        if self._scene is None or self._scene_channel is None:
            return
        if isinstance(msg, m.CourseSpec):
            self._course = msg
            self._course_next = 0.0
        elif isinstance(msg, m.ObstaclePoses) and self._course is not None:
            self._move_boxes(msg)
        elif isinstance(msg, m.FootState):
            update = self._scene.leg(msg)
            if update is not None:
                self._scene_channel.log(update)
        now = time.monotonic()
        if self._course is not None and now >= self._course_next:
            self._scene_channel.log(self._scene.course(self._course))
            self._course_next = now + COURSE_REPEAT_S


    def _move_boxes(self, view: m.ObstaclePoses) -> None:
        """A changing world: the scene's boxes where the tracker sees them (the sim's view until a tracker speaks)."""
        if view.source == "tracker":
            self._tracked = True
        elif self._tracked:
            return
        assert self._course is not None
        obst = list(self._course.obstacles)
        moved = False
        for p in view.poses:
            if 0 <= p.box < len(obst) and abs(obst[p.box].x_m - p.x_m) > SCENE_MOVE_M:
                obst[p.box] = dataclasses.replace(obst[p.box], x_m=p.x_m)
                moved = True
        if moved:
            self._course = dataclasses.replace(self._course, obstacles=tuple(obst))
            self._course_next = 0.0  # drawn at once


# ----------------------------------------------------------------------------------- CLI
def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1",
                        help="interface to bind the WebSocket server (default %(default)s)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="WebSocket port (default %(default)s)")
    parser.add_argument("--allow-remote", action="store_true", help="allow a --host that is not loopback")
    parser.add_argument("--no-scene", action="store_true", help="do not publish the 3D scene of course and leg")
    parser.add_argument("--scene-rate", type=float, default=DEFAULT_SCENE_RATE_HZ, metavar="HZ",
                        help="leg scene updates per second of message time (default %(default)s)")
    parser.add_argument("--log", type=Path, default=None, metavar="RUN.mcap",
                        help="take the scene's course and robot from this run's log (also while it is written)")
    parser.add_argument("--course", default=None,
                        help="course name or TOML path to draw (default: the --log's, else the bus's CourseSpec)")
    parser.add_argument("--robot", default=None,
                        help="robot config for the scene's geometry (default: the --log's, else thesis_leg_v2)")
    add_log_level_arg(parser)
    add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    if not is_loopback_host(args.host) and not args.allow_remote:
        raise HopperError(f"--host {args.host} is not loopback; pass --allow-remote to serve other machines")
    if not 0 <= args.port <= 65535:
        raise HopperError(f"--port must be 0..65535 (got {args.port})")
    if args.scene_rate <= 0:
        raise HopperError(f"--scene-rate must be > 0 (got {args.scene_rate})")
    setup_logging("foxglove", args.log_level)
    robot = load_robot(resolve_robot_path(args.robot)) if args.robot else None
    course = load_course(resolve_course_path(args.course)) if args.course else None
    if args.log is not None:
        if not args.log.is_file():
            raise HopperError(f"--log {args.log}: no such file")
        robot = robot or run_info.robot_from_log(args.log)
        course = course or run_info.course_from_log(args.log)
    scene = None if args.no_scene else SceneBuilder((robot or load_robot()).geometry, args.scene_rate)
    server = FoxgloveServer(settings_from_args(args), args.host, args.port, scene,
                            course_to_spec(course) if course is not None else None)
    server.service.install_signal_handlers()  # before the server answers: a SIGTERM right after start is clean too
    with server:
        log.info("serving the bus to Foxglove on ws://%s:%d", args.host, server.port)
        server.service.wait()
    return 0
