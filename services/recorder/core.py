"""Recorder core: turn received samples into MCAP records (no clock, no network).

Every payload is recorded, whether or not it decodes: the stamp and sequence number are read
leniently from the msgpack envelope (``stamp_ns``, ``seq``).  A payload without a usable stamp is
stored with ``publish_time`` = receive time and counted as unstamped.

A write that fails (``OSError``: a full disk, ENOSPC) stops the recording, never the recorder: the error is kept
in :attr:`Recorder.failure` (one line), what was written stays in the file (``hopper log repair`` makes it whole),
and every later sample is counted as ``dropped_unwritten``.
"""

from __future__ import annotations

import errno
import threading
from typing import Any, Protocol

import msgpack

_U64 = 1 << 64
_ENVELOPE_SCAN = 8  # map entries read at most, looking for stamp_ns and seq


class RecordSink(Protocol):
    """Where records go (``shared.mcap_io.McapLogWriter``)."""

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> None: ...


def _uint(value: Any) -> int | None:
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < _U64:
        return value
    return None


def envelope_stamp(payload: bytes) -> tuple[int, int] | None:
    """``(stamp_ns, seq)`` of a hopper message payload, or None if it has no usable stamp.

    Lenient and cheap: only the map's leading entries are read (the envelope puts ``type``, ``v``,
    ``stamp_ns`` and ``seq`` first); the rest of the message is not looked at, so bad messages are
    recorded too.
    """
    found: dict[Any, Any] = {}
    try:
        unpacker = msgpack.Unpacker(raw=False, strict_map_key=False)
        unpacker.feed(payload)
        for _ in range(min(unpacker.read_map_header(), _ENVELOPE_SCAN)):
            key = unpacker.unpack()
            found[key if isinstance(key, str) else None] = unpacker.unpack()
            if "stamp_ns" in found and "seq" in found:
                break
    except Exception:  # not msgpack, not a map, truncated...: recorded unstamped
        return None
    stamp = _uint(found.get("stamp_ns"))
    if stamp is None:
        return None
    return stamp, _uint(found.get("seq")) or 0


class Recorder:
    """Writes each sample to a sink and keeps counts for the status queryable (thread-safe)."""

    def __init__(self, sink: RecordSink) -> None:
        self._sink = sink
        self._lock = threading.Lock()
        self.recorded = 0
        self.unstamped = 0
        self.payload_bytes = 0
        self.keys: set[str] = set()
        self.failure = ""  # the write error that stopped the recording ("" while it runs)
        self.dropped_unwritten = 0

    def fail(self, exc: OSError, doing: str) -> bool:
        """Note a write error; True the first time (the caller logs :attr:`failure` once)."""
        with self._lock:
            if self.failure:
                return False
            name = errno.errorcode.get(exc.errno or 0, "error")
            self.failure = (f"{doing} failed ({name}: {exc.strerror or exc}): recording stopped, the "
                            f"{self.recorded} messages written so far are kept")
            return True

    def record(self, key: str, payload: bytes, rx_ns: int) -> bool:
        """Record one payload received at ``rx_ns`` (ns, the log's time base) on ``key``; False once a write
        failed (see :attr:`failure`; the first failing call returns False too)."""
        if self.failure:
            with self._lock:
                self.dropped_unwritten += 1
            return False
        stamp = envelope_stamp(payload)
        if stamp is None:
            publish_ns, seq = rx_ns, 0
        else:
            publish_ns, seq = stamp
        try:
            self._sink.write(key, payload, rx_ns, publish_ns, seq)
        except OSError as exc:
            self.fail(exc, "writing the log")
            with self._lock:
                self.dropped_unwritten += 1
            return False
        with self._lock:
            self.recorded += 1
            self.unstamped += stamp is None
            self.payload_bytes += len(payload)
            self.keys.add(key)
        return True

    def info(self) -> dict[str, float]:
        """Counters for ``hopper status``: recorded, unstamped, bytes, keys; write_failed and dropped_unwritten."""
        with self._lock:
            return {"recorded": float(self.recorded), "unstamped": float(self.unstamped),
                    "payload_bytes": float(self.payload_bytes), "keys": float(len(self.keys)),
                    "write_failed": float(bool(self.failure)), "dropped_unwritten": float(self.dropped_unwritten)}
