"""MCAP logs: the one writer, reader and repair tool every service, tool and test uses.

Each zenoh key is one MCAP channel (topic = the key) with message encoding ``msgpack`` and no
schema (msgpack is self-describing).  ``log_time`` is the receive time and ``publish_time`` the
message stamp.  Chunks are zstd-compressed and flushed periodically, so a SIGKILLed writer loses at
most one flush interval; :func:`repair` turns such a truncated file into a valid indexed one.
"""

from __future__ import annotations

import contextlib
import struct
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Attachment, Metadata
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

from shared import messages as m
from shared.errors import DecodeError, HopperError

LIBRARY = "hopper"


@dataclass(frozen=True, slots=True)
class LogRecord:
    """One logged message; ``msg`` is the decoded message, or None when the payload does not decode."""

    key: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    payload: bytes
    msg: Any


class McapLogWriter:
    """Thread-safe MCAP writer, one channel per key.

    :param path: output file (created or truncated).
    :param flush_interval_s: close the open chunk and flush the file at least this often.
    :param chunk_size: chunk size in bytes before an automatic chunk close.
    """

    def __init__(self, path: str | Path, flush_interval_s: float = 0.5, chunk_size: int = 256 * 1024,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self._lock = threading.Lock()
        self._file: IO[bytes] | None = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="", library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._next_flush = time.monotonic() + flush_interval_s
        self.count = 0

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_file", None) is not None:
            warnings.warn(f"McapLogWriter({self.path}) was not closed; finishing it now", ResourceWarning,
                          stacklevel=1)
            self.close()

    def _channel(self, key: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            ch = self._writer.register_channel(key, MessageEncoding.MessagePack, 0, {"zenoh_key": key})
            self._channels[key] = ch
        return ch

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> None:
        """Append one raw payload on channel ``key``."""
        with self._lock:
            if self._file is None:
                raise HopperError(f"log {self.path} is closed")
            self._writer.add_message(self._channel(key), log_time=log_time_ns, data=payload,
                                     publish_time=publish_time_ns, sequence=sequence & 0xFFFFFFFF)
            self.count += 1
            if time.monotonic() >= self._next_flush:
                self._flush_locked()

    def write_msg(self, key: str, msg: m.Message, log_time_ns: int | None = None) -> None:
        """Append a message; ``log_time_ns`` defaults to the message stamp."""
        self.write(key, m.encode(msg), msg.stamp_ns if log_time_ns is None else log_time_ns, msg.stamp_ns, msg.seq)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """An MCAP metadata record (``name`` -> string map), e.g. what ran: robot, course, code version."""
        with self._lock:
            if self._file is None:
                raise HopperError(f"log {self.path} is closed")
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/json",
                       log_time_ns: int = 0) -> None:
        """An MCAP attachment (a file carried in the log), e.g. the effective robot config as JSON."""
        with self._lock:
            if self._file is None:
                raise HopperError(f"log {self.path} is closed")
            self._writer.add_attachment(log_time_ns, log_time_ns, name, media_type, data)

    def _flush_locked(self) -> None:
        assert self._file is not None
        self._writer.flush()
        self._file.flush()
        self._next_flush = time.monotonic() + self.flush_interval_s

    def flush(self) -> None:
        """Close the open chunk and push it to the OS (a SIGKILL after this loses nothing written so far)."""
        with self._lock:
            if self._file is not None:
                self._flush_locked()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        with self._lock:
            if self._file is None:
                return
            self._writer.finish()
            self._file.close()
            self._file = None

    def abandon(self) -> None:
        """Close the file as it is, without summary or footer (after a write error; ``repair`` reads it)."""
        with self._lock:
            f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):  # its buffered tail is lost; what reached the disk stays
                f.close()


def _decode(payload: bytes) -> Any:
    try:
        return m.decode(payload)
    except DecodeError:
        return None


def _iter_raw(path: Path, keys: Iterable[str] | None) -> Iterator[tuple[Any, Any]]:
    topics = list(keys) if keys is not None else None
    with path.open("rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            yield channel, message


def read_log(path: str | Path, keys: Iterable[str] | None = None, decode: bool = True) -> Iterator[LogRecord]:
    """Every message of a log in log-time order, optionally only on ``keys``.

    Raises :class:`HopperError` for a file that is not a complete MCAP (use :func:`repair`).
    """
    p = Path(path)
    try:
        for channel, message in _iter_raw(p, keys):
            yield LogRecord(channel.topic, message.log_time, message.publish_time, message.sequence,
                            message.data, _decode(message.data) if decode else None)
    except (McapError, OSError, ValueError, EOFError, struct.error) as exc:
        raise HopperError(f"{p}: cannot read log ({type(exc).__name__}: {exc}); try 'hopper log repair'") from None


def read_messages(path: str | Path, key: str) -> list[Any]:
    """The decoded messages of one key (undecodable payloads skipped)."""
    return [r.msg for r in read_log(path, [key]) if r.msg is not None]


def _extras(path: Path) -> tuple[dict[str, dict[str, str]], dict[str, Attachment]]:
    """Metadata and attachment records in file order, also from a truncated file (what came before the cut)."""
    meta: dict[str, dict[str, str]] = {}
    attachments: dict[str, Attachment] = {}
    try:
        with path.open("rb") as f:
            for record in StreamReader(f, emit_chunks=True).records:  # chunks stay compressed, skipped
                if isinstance(record, Metadata):
                    meta[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    attachments[record.name] = record
    except (McapError, OSError, ValueError, EOFError, struct.error):
        pass  # a truncated tail
    return meta, attachments


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The log's MCAP metadata records, name -> string map (empty for logs that carry none)."""
    return _extras(Path(path))[0]


def read_attachments(path: str | Path) -> dict[str, bytes]:
    """The log's MCAP attachments, name -> data."""
    return {name: bytes(a.data) for name, a in _extras(Path(path))[1].items()}


def repair(src: str | Path, dst: str | Path) -> int:
    """Copy every complete record of a (possibly truncated) MCAP into a valid indexed file.

    :returns: the number of messages recovered.
    """
    count = 0
    channels: dict[int, int] = {}
    schemas: dict[int, int] = {}
    with Path(src).open("rb") as f, Path(dst).open("wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY)
        try:
            for schema, ch, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                if ch.id not in channels:
                    channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                         schemas.get(ch.schema_id, 0), dict(ch.metadata))
                w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
                count += 1
        except (McapError, EOFError, ValueError, struct.error):
            pass  # the truncated tail: everything complete before it was copied
        meta, attachments = _extras(Path(src))  # what ran: kept in the repaired file
        for name, data in meta.items():
            w.add_metadata(name, data)
        for name, a in attachments.items():
            w.add_attachment(a.create_time, a.log_time, name, a.media_type, a.data)
        w.finish()
    return count
