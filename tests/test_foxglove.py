"""``hopper foxglove``: a plain WebSocket client on loopback, speaking the Foxglove WS protocol."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import zenoh
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from hopper_cli.foxglove_server import FoxgloveServer, is_loopback_host
from hopper_cli.logtools import SCENE_TOPIC, SceneBuilder, json_schema, to_json_dict
from shared import messages as m
from shared import topics as t
from shared.config import load_robot
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings

SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
MESSAGE_DATA = 0x01
TIMEOUT_S = 10.0


def _joint(seq: int) -> m.JointState:
    return m.JointState(stamp_ns=1000 + seq, seq=seq, hip_pos_rad=0.1 * seq, hip_vel_radps=float("nan"),
                        hip_tau_nm=0.0, knee_pos_rad=-2.0, knee_vel_radps=0.0, knee_tau_nm=0.0, pitch_pos_rad=0.0,
                        yaw_pos_rad=0.0, pitch_vel_radps=0.0, yaw_vel_radps=0.0, hip_mode=10, knee_mode=10,
                        hip_fault=0, knee_fault=0)


def _foot(seq: int) -> m.FootState:
    return m.FootState(stamp_ns=10**9 * seq, seq=seq, valid=True, foot_x_m=0.1, foot_z_m=0.0, hip_x_m=0.1,
                       hip_z_m=0.2, knee_x_m=0.0, knee_z_m=0.1, vx_mps=0.0, vz_mps=0.0, foot_speed_mps=0.0, r_m=0.14,
                       theta_rad=2.0, contact=True, contact_source="torque", hip_pos_rad=1.2, knee_pos_rad=-2.1,
                       hip_vel_radps=0.0, knee_vel_radps=0.0, hip_tau_nm=0.0, knee_tau_nm=0.0, yaw_pos_rad=0.0)


@pytest.fixture
def server(router: ZenohSettings) -> Iterator[FoxgloveServer]:
    with FoxgloveServer(router, port=0, scene=SceneBuilder(load_robot().geometry, 30.0)) as srv:
        yield srv


@pytest.fixture
def client(server: FoxgloveServer) -> Iterator[ClientConnection]:
    with connect(f"ws://127.0.0.1:{server.port}", subprotocols=[SUBPROTOCOL], open_timeout=TIMEOUT_S) as ws:
        yield ws


def _channels(ws: ClientConnection, want: set[str]) -> dict[str, dict[str, Any]]:
    """Read control messages until every topic in ``want`` was advertised; topic -> channel."""
    found: dict[str, dict[str, Any]] = {}
    deadline = time.monotonic() + TIMEOUT_S
    while not want <= set(found):
        frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "advertise":
                found.update({c["topic"]: c for c in msg["channels"]})
    return found


def _next_data(ws: ClientConnection, sub_id: int, publish: Callable[[], None]) -> bytes:
    """Publish (again) until a data frame of subscription ``sub_id`` arrives; its payload."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        publish()
        try:
            frame = ws.recv(timeout=0.1)
        except TimeoutError:
            continue
        if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA and struct.unpack_from("<I", frame, 1)[0] == sub_id:
            return frame[1 + 4 + 8:]
    pytest.fail(f"no message on subscription {sub_id} within {TIMEOUT_S} s")


def _subscribe(ws: ClientConnection, sub_id: int, channel: dict[str, Any]) -> None:
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": channel["id"]}]}))


def test_bus_message_reaches_a_websocket_client_as_schema_json(router: ZenohSettings, server: FoxgloveServer,
                                                               client: ClientConnection,
                                                               wait_until: Callable[..., Any]) -> None:
    info = json.loads(client.recv(timeout=TIMEOUT_S))
    assert info["op"] == "serverInfo" and info["name"] == "hopper"
    ch = _channels(client, {t.JOINT_STATE.key()})[t.JOINT_STATE.key()]
    assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == ("json", "jsonschema", "hopper.JointState")
    assert json.loads(ch["schema"]) == json_schema(m.JointState)
    with Service("fox-test-pub", router) as pub_svc:
        pub = pub_svc.publisher(t.JOINT_STATE)
        sent: list[m.JointState] = []

        def received() -> float:
            pub.put(_joint(0))
            return server.service.status().received.get("joint_state", 0.0)

        wait_until(received, timeout=TIMEOUT_S, what="the server receiving joint states")
        assert server.service.status().info["forwarded"] == 0  # nobody subscribed: no JSON work
        _subscribe(client, 1, ch)

        def publish() -> None:
            sent.append(_joint(len(sent)))
            pub.put(sent[-1])

        got = json.loads(_next_data(client, 1, publish))
    assert got in [to_json_dict(s) for s in sent]
    assert got["hip_vel_radps"] is None and got["type"] == "JointState"


def test_bad_payload_is_dropped_and_counted_and_the_stream_goes_on(router: ZenohSettings, server: FoxgloveServer,
                                                                    client: ClientConnection,
                                                                    wait_until: Callable[..., Any]) -> None:
    ch = _channels(client, {t.JOINT_STATE.key()})[t.JOINT_STATE.key()]
    _subscribe(client, 2, ch)
    with Service("fox-test-bad", router) as pub_svc:
        raw = pub_svc.session.declare_publisher(t.JOINT_STATE.key(), congestion_control=zenoh.CongestionControl.BLOCK)
        pub = pub_svc.publisher(t.JOINT_STATE)

        def publish() -> None:
            raw.put(b"\x92 garbage")
            raw.put(m.encode(_foot(1)))  # valid msgpack, wrong type for this key
            pub.put(_joint(5))

        got = json.loads(_next_data(client, 2, publish))
    assert got["seq"] == 5
    # the raw puts go at the default priority, the good one at the topic's REAL_TIME: it may overtake them
    # (seen in CI: the good message arrived with nothing counted yet)
    wait_until(lambda: server.service.counters.dropped_bad >= 2, what="both bad payloads counted")
    assert server.service.counters.dropped_bad >= 2


def test_scene_of_course_and_leg(router: ZenohSettings, server: FoxgloveServer, client: ClientConnection) -> None:
    ch = _channels(client, {SCENE_TOPIC})[SCENE_TOPIC]
    assert (ch["schemaName"], ch["encoding"]) == ("foxglove.SceneUpdate", "protobuf")
    _subscribe(client, 3, ch)
    with Service("fox-test-scene", router) as pub_svc:
        pub = pub_svc.publisher(t.FOOT_STATE)
        seq = iter(range(1, 10**6))
        payload = _next_data(client, 3, lambda: pub.put(_foot(next(seq))))
    assert b"leg" in payload and b"parkour" in payload  # entity id and frame id in the protobuf


def test_cli_refuses_a_remote_host_without_opt_in() -> None:
    proc = subprocess.run([sys.executable, "-m", "hopper_cli.main", "foxglove", "--host", "0.0.0.0"], check=False,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--allow-remote" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("host", "loopback"), [("127.0.0.1", True), ("127.3.4.5", True), ("::1", True),
                                                ("localhost", True), ("0.0.0.0", False), ("192.0.2.2", False),
                                                ("example.org", False)])
def test_loopback_hosts(host: str, loopback: bool) -> None:
    assert is_loopback_host(host) is loopback


def test_cli_serves_until_sigterm(router_endpoint: str, free_port: int, spawn: Any,
                                  wait_until: Callable[..., Any]) -> None:
    proc = spawn("hopper", "foxglove", "--connect", router_endpoint, "--port", str(free_port), "--no-scene")

    def server_info() -> dict[str, Any] | None:
        assert proc.poll() is None, proc.stderr()
        try:
            with connect(f"ws://127.0.0.1:{free_port}", subprotocols=[SUBPROTOCOL], open_timeout=1.0) as ws:
                return dict(json.loads(ws.recv(timeout=2.0)))
        except OSError:
            return None

    assert wait_until(server_info, timeout=30.0, interval=0.1, what="the Foxglove server")["op"] == "serverInfo"
    assert proc.stop() == 0
    assert f"ws://127.0.0.1:{free_port}" in proc.stderr()


def test_a_late_viewer_gets_the_course_of_the_run(router: ZenohSettings) -> None:
    """The course (from a run's log, or the bus) is re-sent while estimates flow: a viewer that connects after the
    planner published its CourseSpec still sees it (issue 17: 852 scene updates, none with the course)."""
    from shared.config import course_to_spec, load_course, resolve_course_path

    course = load_course(resolve_course_path("course0"))
    with FoxgloveServer(router, port=0, scene=SceneBuilder(load_robot().geometry, 30.0),
                        course=course_to_spec(course)) as srv, \
            connect(f"ws://127.0.0.1:{srv.port}", subprotocols=[SUBPROTOCOL], open_timeout=TIMEOUT_S) as ws:
        ch = _channels(ws, {SCENE_TOPIC})[SCENE_TOPIC]
        _subscribe(ws, 4, ch)
        with Service("fox-test-course", router) as pub_svc:
            pub = pub_svc.publisher(t.FOOT_STATE)
            seq = iter(range(1, 10**6))
            deadline = time.monotonic() + TIMEOUT_S
            payload = b""
            while b"course" not in payload and time.monotonic() < deadline:
                payload = _next_data(ws, 4, lambda: pub.put(_foot(next(seq))))
    assert b"course" in payload


def test_the_scene_moves_a_box_where_the_tracker_sees_it(router: ZenohSettings) -> None:
    """A changing world (issue 18): the scene's boxes follow the tracker (the sim's view only until a tracker
    speaks); noise below 5 mm redraws nothing."""
    from shared.config import course_to_spec, load_course, resolve_course_path

    course = course_to_spec(load_course(resolve_course_path("course0")))

    def view(source: str, x: float) -> m.ObstaclePoses:
        return m.ObstaclePoses(stamp_ns=0, seq=0, source=source, poses=(m.ObstaclePose(0, x, 0.2, 0.1),))

    with FoxgloveServer(router, port=0, scene=SceneBuilder(load_robot().geometry, 30.0), course=course) as srv:
        srv._log_scene(view("sim", 0.702))
        assert srv._course is not None and srv._course.obstacles[0].x_m == 0.7  # within 5 mm
        srv._log_scene(view("sim", 0.9))
        assert srv._course.obstacles[0].x_m == 0.9
        srv._log_scene(view("tracker", 1.0))
        srv._log_scene(view("sim", 1.2))  # a tracker spoke: the sim's view no longer moves the scene
        assert srv._course.obstacles[0].x_m == 1.0
