"""``hopper export --foxglove``: JSON channels with jsonschema schemas, scene, times kept, bad input."""

from __future__ import annotations

import base64
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from hopper_cli import export
from hopper_cli.logtools import SCENE_TOPIC, SceneBuilder, json_schema
from shared import messages as m
from shared import topics as t
from shared.config import load_robot
from shared.mcap_io import McapLogWriter

GEOMETRY = load_robot().geometry
N_FEET = 100  # 0.2 s at 500 Hz
STAMP0 = 5 * 10**9


def _validate(value: Any, schema: dict[str, Any], path: str = "$") -> None:
    """The jsonschema subset json_schema() emits: type (or list), const, properties, required, items, maps."""
    types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
    py = {"number": (int, float), "integer": (int,), "boolean": (bool,), "string": (str,), "array": (list,),
          "object": (dict,), "null": (type(None),)}
    ok = any(isinstance(value, py[tp]) and not (tp in ("number", "integer") and isinstance(value, bool))
             for tp in types)
    assert ok, f"{path}: {value!r} is not {types}"
    if "const" in schema:
        assert value == schema["const"], path
    if isinstance(value, dict) and "properties" in schema:
        assert set(value) == set(schema["required"]) == set(schema["properties"]), path
        for k, v in value.items():
            _validate(v, schema["properties"][k], f"{path}.{k}")
    elif isinstance(value, dict) and "additionalProperties" in schema:
        for k, v in value.items():
            _validate(v, schema["additionalProperties"], f"{path}.{k}")
    if isinstance(value, list):
        for i, v in enumerate(value):
            _validate(v, schema["items"], f"{path}[{i}]")


def _foot(i: int) -> m.FootState:
    x = 0.01 * i
    return m.FootState(stamp_ns=STAMP0 + i * 2_000_000, seq=i, valid=True, foot_x_m=x, foot_z_m=0.0, hip_x_m=x,
                       hip_z_m=0.2, knee_x_m=x - 0.1, knee_z_m=0.1, vx_mps=0.5, vz_mps=0.0, foot_speed_mps=0.5,
                       r_m=0.14, theta_rad=2.0, contact=i % 2 == 0, contact_source="torque", hip_pos_rad=1.2,
                       knee_pos_rad=-2.1, hip_vel_radps=0.0, knee_vel_radps=0.0, hip_tau_nm=0.1, knee_tau_nm=0.2,
                       yaw_pos_rad=0.0)


JOINT = m.JointState(stamp_ns=STAMP0, seq=0, hip_pos_rad=1.0, hip_vel_radps=float("nan"), hip_tau_nm=0.0,
                     knee_pos_rad=-2.0, knee_vel_radps=float("inf"), knee_tau_nm=0.0, pitch_pos_rad=0.0,
                     yaw_pos_rad=0.0, pitch_vel_radps=0.0, yaw_vel_radps=0.0, hip_mode=10, knee_mode=10, hip_fault=0,
                     knee_fault=0)
FRAME = m.CanFrame(stamp_ns=STAMP0, seq=3, sender="bridge", arbitration_id=0x8001, data=bytes(range(20)),
                   is_extended_id=True, is_fd=True, bitrate_switch=True)
COURSE = m.CourseSpec(stamp_ns=STAMP0, seq=0, name="c", start_x_m=0.0, goal_x_m=1.4, n_jumps=3, edge_margin_m=0.03,
                      clearance_margin_m=0.05, obstacles=(m.ObstacleSpec(0.7, 0.2, 0.1),),
                      restricted=(m.AreaSpec(0.3, 0.05),))
EVENT = m.ControllerEvent(stamp_ns=STAMP0 + 7, seq=0, event="transition", from_state="FLIGHT", to_state="TOUCHDOWN",
                          jump=1, values={"tau_hip": 1.5, "r": 0.16})


@pytest.fixture
def src_log(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    with McapLogWriter(path) as w:
        w.write_msg(t.COURSE.key(), COURSE, log_time_ns=STAMP0 - 10)
        w.write_msg(t.JOINT_STATE.key(), JOINT, log_time_ns=STAMP0 + 1)
        w.write_msg(t.CAN_FRAMES.key(channel="can0"), FRAME, log_time_ns=STAMP0 + 2)
        w.write_msg(t.CONTROLLER_EVENTS.key(), EVENT, log_time_ns=STAMP0 + 3)
        w.write(t.JOINT_STATE.key(), b"\xc1 not msgpack", STAMP0 + 4, STAMP0 + 4, 99)
        for i in range(N_FEET):
            w.write_msg(t.FOOT_STATE.key(), _foot(i), log_time_ns=STAMP0 + 10 + i * 2_000_000)
    return path


def _read(path: Path) -> list[tuple[Any, Any, Any]]:
    with path.open("rb") as f:
        return list(make_reader(f).iter_messages(log_time_order=True))


def test_every_channel_is_json_with_a_valid_jsonschema(src_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "fox.mcap"
    result = export.export_foxglove(src_log, out)
    assert (result.messages, result.skipped, result.scene_updates) == (4 + N_FEET, 1, 0)
    records = _read(out)
    assert len(records) == 4 + N_FEET
    seen = set()
    for schema, channel, message in records:
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        body = json.loads(message.data, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
        assert schema.name == f"hopper.{body['type']}"
        _validate(body, json.loads(schema.data))
        seen.add(channel.topic)
    assert seen == {t.COURSE.key(), t.JOINT_STATE.key(), t.CAN_FRAMES.key(channel="can0"), t.CONTROLLER_EVENTS.key(),
                    t.FOOT_STATE.key()}


def test_values_times_and_sequences_survive(src_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "fox.mcap"
    export.export_foxglove(src_log, out)
    by_topic: dict[str, list[Any]] = {}
    for _, channel, message in _read(out):
        by_topic.setdefault(channel.topic, []).append(message)
    joint = json.loads(by_topic[t.JOINT_STATE.key()][0].data)
    assert (joint["hip_vel_radps"], joint["knee_vel_radps"], joint["hip_pos_rad"]) == (None, None, 1.0)
    frame_msg = by_topic[t.CAN_FRAMES.key(channel="can0")][0]
    assert base64.b64decode(json.loads(frame_msg.data)["data"]) == FRAME.data
    assert (frame_msg.log_time, frame_msg.publish_time, frame_msg.sequence) == (STAMP0 + 2, STAMP0, 3)
    assert m.from_dict(json.loads(by_topic[t.CONTROLLER_EVENTS.key()][0].data)) == EVENT
    feet = by_topic[t.FOOT_STATE.key()]
    assert [f.sequence for f in feet] == list(range(N_FEET))
    assert m.from_dict(json.loads(feet[42].data)) == _foot(42)


def test_scene_is_decimated_and_has_the_course(src_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "fox.mcap"
    rate_hz = 50.0
    result = export.export_foxglove(src_log, out, SceneBuilder(GEOMETRY, rate_hz))
    scene = [(s, msg) for s, ch, msg in _read(out) if ch.topic == SCENE_TOPIC]
    span_s = (N_FEET - 1) * 0.002
    assert len(scene) == result.scene_updates == 1 + math.floor(span_s * rate_hz) + 1
    assert all(s.name == "foxglove.SceneUpdate" and s.encoding == "protobuf" for s, _ in scene)
    assert scene[0][1].log_time == STAMP0 - 10  # the course, drawn when its message came


def test_schema_marks_nan_fields_nullable_and_bytes_base64() -> None:
    js = json_schema(m.JointState)["properties"]
    assert js["hip_vel_radps"]["type"] == ["number", "null"]
    assert js["hip_mode"]["type"] == "integer"
    assert json_schema(m.CanFrame)["properties"]["data"] == {"type": "string", "contentEncoding": "base64"}
    plan = json_schema(m.Plan)["properties"]["jumps"]
    assert plan["type"] == "array" and "x_land_m" in plan["items"]["properties"]
    assert json_schema(m.Plan)["properties"]["start_x_m"] == {"type": "number"}


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hopper_cli.main", "export", *args], check=False,
                          capture_output=True, text=True, timeout=60)


def test_cli_exports(src_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "fox.mcap"
    proc = _cli("--foxglove", str(src_log), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert f"{out}: {4 + N_FEET} messages on 5 JSON channels" in proc.stdout
    assert sum(1 for _, ch, _ in _read(out) if ch.topic == SCENE_TOPIC) > 1


@pytest.mark.parametrize("case", ["missing", "same_file", "no_format", "bad_rate"])
def test_cli_bad_input_exits_2_with_one_line(case: str, src_log: Path, tmp_path: Path) -> None:
    args = {"missing": ["--foxglove", str(tmp_path / "nope.mcap"), "-o", str(tmp_path / "o.mcap")],
            "same_file": ["--foxglove", str(src_log), "-o", str(src_log)],
            "no_format": [str(src_log), "-o", str(tmp_path / "o.mcap")],
            "bad_rate": ["--foxglove", str(src_log), "-o", str(tmp_path / "o.mcap"), "--scene-rate", "0"]}[case]
    proc = _cli(*args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    if case == "same_file":
        assert src_log.stat().st_size > 0 and len(_read(src_log)) == 5 + N_FEET
