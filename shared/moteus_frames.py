"""Fast, exact parsing of moteus multiplex frames: register writes, replies and reads.

``moteus.protocol.parse_registers`` (a generator of dataclasses over a stream object) costs ~45-140 us of CPU per
frame; a 2-servo cycle parses four frames (the two requests in the simulated servos, the two replies in the bridge),
the largest CPU cost of a tick.  The frames the bridge and the servos exchange hold only register writes
(requests), replies, reads and NOP padding: :func:`fast_parse` walks exactly those, by the same multiplex rules as
``moteus.multiplex.parse_frame``, with one struct unpack per block, and scales values with moteus' own
``scale_register`` (a float register whose scaling is the identity is taken as is).  On anything else, or anything
malformed, it returns None and the caller uses moteus' parser: results are always moteus'.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from moteus import multiplex as mp
from moteus.protocol import Result, parse_message, scale_register

_MAX_BLOCK = 64  # registers per block handled here (a leg's frames hold < 16); longer blocks go to moteus
_BLOCK = [struct.Struct(f"<{n}{c}") for c in "bhif" for n in range(_MAX_BLOCK + 1)]  # [type * 65 + count]
_SIZES = (1, 2, 4, 4)
_NOP = 0x50
_IDENTITY: dict[int, bool] = {}
_PROBES = (1.5, -2.25, 1e-3, 123456.789, 1e30, -1e30, 0.0)


@dataclass(frozen=True, slots=True)
class Parsed:
    """A frame's register writes and replies ({register: scaled value}) and reads ([(register, resolution)]), as
    ``parse_registers`` gives ``command``, ``response`` and ``query``."""

    writes: dict[int, Any]
    replies: dict[int, Any]
    query: list[tuple[int, int]]


def _float_identity(reg: int) -> bool:
    """scale_register(reg, F32, v) is v for every probe (then it is v * 1.0 or v: the identity)."""
    known = _IDENTITY.get(reg)
    if known is None:
        known = _IDENTITY[reg] = all(type(r := scale_register(reg, mp.F32, v)) is float and r == v
                                     for v in _PROBES)
    return known


def _varuint(data: bytes, i: int) -> tuple[int, int] | None:
    result = shift = 0
    for k in range(5):
        if i + k >= len(data):
            return None
        b = data[i + k]
        result |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return result, i + k + 1
    return None


def fast_parse(data: bytes) -> Parsed | None:
    """``data``'s writes, replies and reads exactly as ``parse_registers(data)`` gives them; None when the frame
    holds anything else (errors, streams, unknown commands) or is malformed."""
    writes: dict[int, Any] = {}
    replies: dict[int, Any] = {}
    query: list[tuple[int, int]] = []
    i, n = 0, len(data)
    while i < n:
        cmd = data[i]
        i += 1
        if cmd == _NOP:
            continue
        upper = cmd & 0xF0
        if upper not in (mp.WRITE_BASE, mp.READ_BASE, mp.REPLY_BASE):
            return None
        res, length = (cmd >> 2) & 3, cmd & 3
        if length == 0:
            got = _varuint(data, i)
            if got is None:
                return None
            length, i = got
            if length == 0:
                continue
        got = _varuint(data, i)
        if got is None or length > _MAX_BLOCK:
            return None
        start, i = got
        if upper == mp.READ_BASE:
            query.extend((start + k, res) for k in range(length))
            continue
        end = i + length * _SIZES[res]
        if end > n:
            return None
        raw = _BLOCK[res * (_MAX_BLOCK + 1) + length].unpack_from(data, i)
        i = end
        out = writes if upper == mp.WRITE_BASE else replies
        for k, v in enumerate(raw):
            reg = start + k
            out[reg] = v if res == mp.F32 and _float_identity(reg) else scale_register(reg, res, v)
    return Parsed(writes, replies, query)


def fast_parse_message(message: Any) -> Result:
    """A drop-in for ``moteus.protocol.parse_message`` (a ``moteus.Command``'s ``parse``): the reply's Result."""
    parsed = fast_parse(bytes(message.data))
    if parsed is None:
        return parse_message(message)
    result = Result()
    result.id = (message.arbitration_id >> 8) & 0x7F
    result.values = parsed.replies
    return result
