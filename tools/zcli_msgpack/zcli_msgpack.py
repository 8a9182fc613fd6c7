"""msgpack codecs for zenoh-cli: hopper payloads print as one JSON line, JSON input publishes as msgpack.

Standalone on purpose (only msgpack): zenoh-cli may live in another environment than hopper.
Bytes print as hex; NaN/inf print as the JSON5 tokens ``NaN``/``Infinity``; a payload that is not
msgpack prints as ``{"undecodable": "<hex>"}`` instead of failing the CLI.
"""

from __future__ import annotations

import json
from typing import Any

import msgpack


def _plain(obj: Any) -> Any:
    """JSON-able form: string keys, bytes as hex, ext types as {ext, data}."""
    if isinstance(obj, msgpack.ExtType):  # a namedtuple: test before tuple
        return {"ext": obj.code, "data": obj.data.hex()}
    if isinstance(obj, dict):
        return {k if isinstance(k, str) else repr(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    return obj


def decode_msgpack(key: str, value: bytes) -> str:
    """zenoh-cli decoder: msgpack bytes -> JSON text (``key`` is unused)."""
    try:
        obj = msgpack.unpackb(value, raw=False, strict_map_key=False, use_list=True)
    except Exception:  # never take the CLI down on a foreign payload
        return json.dumps({"undecodable": bytes(value).hex()})
    return json.dumps(_plain(obj))


def encode_msgpack(key: str, value: str) -> bytes:
    """zenoh-cli encoder: JSON text -> msgpack bytes (``key`` is unused)."""
    return msgpack.packb(json.loads(value), use_bin_type=True)
