"""Helpers shared by the log tools (``hopper plot``, ``replay``, ``export``, ``foxglove``).

- JSON views of bus messages for Foxglove: :func:`json_schema` (a jsonschema per message type, generated
  from the dataclasses in :mod:`shared.messages`) and :func:`to_json_dict` (NaN/inf -> ``null``,
  bytes -> base64, as JSON cannot carry them).
- Key bookkeeping: :func:`split_key` finds the registry topic and robot namespace of a recorded key,
  :func:`retarget_key` moves a key into another namespace.
"""

from __future__ import annotations

import base64
import dataclasses
import math
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from mcap.exceptions import McapError
from mcap.reader import make_reader

from shared import messages as m
from shared import topics as t
from shared.errors import HopperError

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
