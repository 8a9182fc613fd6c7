"""Helpers shared by the log tools (``hopper plot``, ``replay``, ``export``, ``foxglove``).

- JSON views of bus messages for Foxglove: :func:`json_schema` (a jsonschema per message type, generated
  from the dataclasses in :mod:`shared.messages`) and :func:`to_json_dict` (NaN/inf -> ``null``,
  bytes -> base64, as JSON cannot carry them).
- Key bookkeeping: :func:`split_key` finds the registry topic and robot namespace of a recorded key,
  :func:`retarget_key` moves a key into another namespace, :func:`log_keys` lists a log's keys.
- :class:`SceneBuilder`: Foxglove 3D scene of the course and the leg on its boom.
"""

from __future__ import annotations

import base64
import dataclasses
import math
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from foxglove import messages as fm
from mcap.exceptions import McapError
from mcap.reader import make_reader

from shared import messages as m
from shared import topics as t
from shared.config import Geometry
from shared.errors import HopperError
from shared.kinematics import RigKinematics

SCHEMA_PREFIX = "hopper."


# ----------------------------------------------------------------------------------- JSON schemas
def _field_schema(tp: Any, nan_ok: bool) -> dict[str, Any]:
    """jsonschema of one dataclass field annotation (the kinds :mod:`shared.messages` allows)."""
    origin = get_origin(tp)
    if tp is float:
        return {"type": ["number", "null"]} if nan_ok else {"type": "number"}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is str:
        return {"type": "string"}
    if tp is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    if origin is tuple:
        return {"type": "array", "items": _field_schema(get_args(tp)[0], nan_ok)}
    if origin is dict:
        return {"type": "object", "additionalProperties": _field_schema(get_args(tp)[1], nan_ok)}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _object_schema(tp)
    raise TypeError(f"no jsonschema for field type {tp!r}")  # pragma: no cover - messages.py forbids it


def _object_schema(cls: type) -> dict[str, Any]:
    hints = get_type_hints(cls)
    props = {f.name: _field_schema(hints[f.name], bool(f.metadata.get("nan"))) for f in dataclasses.fields(cls)}
    return {"type": "object", "properties": props, "required": list(props), "additionalProperties": False}


def schema_name(cls: type[m.Message]) -> str:
    """The schema name a message type gets in exported logs and on the Foxglove server."""
    return f"{SCHEMA_PREFIX}{cls.__name__}"


def json_schema(cls: type[m.Message]) -> dict[str, Any]:
    """A jsonschema (draft 2020-12) for the JSON form (:func:`to_json_dict`) of a message type."""
    body = _object_schema(cls)
    body["properties"] = {"type": {"type": "string", "const": cls.__name__},
                          "v": {"type": "integer", "const": m.SCHEMA_VERSION}, **body["properties"]}
    body["required"] = list(body["properties"])
    doc = (cls.__doc__ or "").strip().split("\n\n")[0]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": schema_name(cls),
            "description": " ".join(doc.split()), **body}


def _jsonable(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, bytes):
        return base64.b64encode(value).decode("ascii")
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


def to_json_dict(msg: m.Message) -> dict[str, Any]:
    """The message as a JSON-ready dict matching :func:`json_schema` (NaN/inf -> None, bytes -> base64)."""
    out: dict[str, Any] = _jsonable(m.to_dict(msg))
    return out


# ----------------------------------------------------------------------------------- keys
def split_key(key: str) -> tuple[t.Topic, str | None] | None:
    """``(topic, namespace)`` of a concrete bus key, or None when the registry does not know it."""
    topic = t.topic_for_key(key)
    if topic is not None:
        return topic, None
    parts = key.split("/")
    if len(parts) > 2:
        topic = t.topic_for_key(key, parts[1])
        if topic is not None:
            return topic, parts[1]
    return None


def retarget_key(key: str, from_ns: str | None, to_ns: str | None) -> str:
    """``key`` (recorded under namespace ``from_ns``) as it reads under namespace ``to_ns``."""
    old = f"{t.PREFIX}/{from_ns}/" if from_ns else f"{t.PREFIX}/"
    new = f"{t.PREFIX}/{to_ns}/" if to_ns else f"{t.PREFIX}/"
    return new + key[len(old):]


def log_keys(path: str | Path) -> list[str]:
    """The keys (MCAP channel topics) of a log, from its summary; raises HopperError for an unreadable file."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, OSError, ValueError, EOFError) as exc:
        raise HopperError(f"{p}: cannot read log ({type(exc).__name__}: {exc}); try 'hopper log repair'") from None
    if summary is None:
        raise HopperError(f"{p}: the log has no summary; try 'hopper log repair'")
    return sorted({ch.topic for ch in summary.channels.values()})


# ----------------------------------------------------------------------------------- Foxglove 3D scene
SCENE_TOPIC = "hopper/viz/scene"
SCENE_FRAME = "parkour"
_GROUND_MARGIN_M = 0.3
_GROUND_THICKNESS_M = 0.01
_COURSE_DEPTH_M = 0.3
_LEG_THICKNESS_M = 0.02
_BOOM_THICKNESS_M = 0.015


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _box(cx: float, cz: float, sx: float, sz: float, rgba: tuple[float, float, float, float]) -> fm.CubePrimitive:
    return fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=cx, y=0.0, z=cz),
                                         orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                            size=fm.Vector3(x=sx, y=_COURSE_DEPTH_M, z=sz),
                            color=fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))


def _p(x: float, y: float, z: float) -> fm.Point3:
    return fm.Point3(x=x, y=y, z=z)


@dataclasses.dataclass(frozen=True)
class _LegPoints:
    stamp_ns: int
    hip_x_m: float
    hip_z_m: float
    knee_x_m: float
    knee_z_m: float
    foot_x_m: float
    foot_z_m: float
    contact: bool


class SceneBuilder:
    """Foxglove ``SceneUpdate``s of the course and of the leg on its boom, in the unrolled parkour frame.

    x runs along the course, z up; the boom reaches from the hip towards the mast (-y), drawn with
    its real length and pivot height so its pitch reads at a glance.

    :param geometry: robot geometry (boom length and pivot height, m).
    :param rate_hz: at most this many leg updates per second of message time (decimates 500 Hz estimates).
    """

    def __init__(self, geometry: Geometry, rate_hz: float) -> None:
        self._boom_m = geometry.boom_to_hip_m
        self._pivot_z_m = geometry.pitch_axis_height_m
        self._kin = RigKinematics.from_config(geometry)
        self._period_ns = int(1e9 / rate_hz)
        self._next_ns: int | None = None

    def course(self, spec: m.CourseSpec) -> fm.SceneUpdate:
        """Ground, obstacles (grey boxes) and restricted areas (red strips) of a course."""
        lo, hi = spec.start_x_m - _GROUND_MARGIN_M, spec.goal_x_m + _GROUND_MARGIN_M
        cubes = [_box((lo + hi) / 2.0, -_GROUND_THICKNESS_M / 2.0, hi - lo, _GROUND_THICKNESS_M, (0.8, 0.8, 0.8, 1.0))]
        cubes += [_box(o.x_m, o.height_m / 2.0, o.width_m, o.height_m, (0.45, 0.45, 0.45, 1.0)) for o in spec.obstacles]
        cubes += [_box(r.x_m, 0.001, 2.0 * r.half_width_m, 0.002, (0.9, 0.2, 0.2, 0.5)) for r in spec.restricted]
        goal = fm.LinePrimitive(points=[_p(spec.goal_x_m, 0.0, 0.0), _p(spec.goal_x_m, 0.0, 0.5)], thickness=0.01,
                                color=fm.Color(r=0.1, g=0.7, b=0.1, a=1.0))
        entity = fm.SceneEntity(timestamp=_stamp(spec.stamp_ns), frame_id=SCENE_FRAME, id="course", cubes=cubes,
                                lines=[goal])
        return fm.SceneUpdate(entities=[entity])

    def joints(self, js: m.JointState) -> fm.SceneUpdate | None:
        """The leg from a joint state (a log without estimates, e.g. an imported real run), by the rig's
        kinematics; None when too soon after the last drawn or the state lacks a value."""
        values = (js.pitch_pos_rad, js.yaw_pos_rad, js.hip_pos_rad, js.knee_pos_rad)
        if not all(math.isfinite(v) for v in values) or (self._next_ns is not None and js.stamp_ns < self._next_ns):
            return None
        pose = self._kin.cylinder_pose(*values)
        return self._leg(_LegPoints(js.stamp_ns, pose.hip_x_m, pose.hip_z_m, pose.knee_x_m, pose.knee_z_m,
                                    pose.foot_x_m, pose.foot_z_m, pose.foot_z_m <= 0.005))

    def leg(self, foot: m.FootState) -> fm.SceneUpdate | None:
        """Thigh, shank and boom of one estimate, or None when it is too soon after the last one drawn."""
        if not foot.valid or (self._next_ns is not None and foot.stamp_ns < self._next_ns):
            return None
        return self._leg(_LegPoints(foot.stamp_ns, foot.hip_x_m, foot.hip_z_m, foot.knee_x_m, foot.knee_z_m,
                                    foot.foot_x_m, foot.foot_z_m, foot.contact))

    def _leg(self, foot: _LegPoints) -> fm.SceneUpdate:
        self._next_ns = foot.stamp_ns + self._period_ns
        dz = self._pivot_z_m - foot.hip_z_m
        reach = math.sqrt(max(self._boom_m**2 - dz * dz, 0.0))
        leg = fm.LinePrimitive(points=[_p(foot.hip_x_m, 0.0, foot.hip_z_m), _p(foot.knee_x_m, 0.0, foot.knee_z_m),
                                       _p(foot.foot_x_m, 0.0, foot.foot_z_m)],
                               thickness=_LEG_THICKNESS_M, color=fm.Color(r=0.1, g=0.4, b=0.9, a=1.0))
        boom = fm.LinePrimitive(points=[_p(foot.hip_x_m, 0.0, foot.hip_z_m), _p(foot.hip_x_m, -reach, self._pivot_z_m)],
                                thickness=_BOOM_THICKNESS_M, color=fm.Color(r=0.3, g=0.3, b=0.3, a=1.0))
        colour = (0.9, 0.3, 0.1) if foot.contact else (0.1, 0.7, 0.2)
        tip = fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=foot.foot_x_m, y=0.0, z=foot.foot_z_m),
                                              orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                 size=fm.Vector3(x=0.03, y=0.03, z=0.03),
                                 color=fm.Color(r=colour[0], g=colour[1], b=colour[2], a=1.0))
        entity = fm.SceneEntity(timestamp=_stamp(foot.stamp_ns), frame_id=SCENE_FRAME, id="leg", lines=[leg, boom],
                                spheres=[tip])
        return fm.SceneUpdate(entities=[entity])
