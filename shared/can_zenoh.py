"""``hopper_zenoh``: a python-can interface that carries CAN(-FD) frames between processes over zenoh.

Registered as a python-can plugin (``[project.entry-points."can.interface"]`` in pyproject.toml)::

    bus = can.Bus(interface="hopper_zenoh", channel="can0", zenoh_connect="tcp/127.0.0.1:7447", sender="bridge")

Every frame sent is published as a :class:`~shared.messages.CanFrame` on
``topics.CAN_FRAMES.key(ns, channel=channel)`` (so frames also land in MCAP logs); every valid frame
on that key whose ``sender`` differs from this bus's is received.  Extended ids, ``is_fd``,
``bitrate_switch`` and up to 64 data bytes are preserved.  Malformed payloads are dropped and
counted (:attr:`ZenohCanBus.dropped_bad`), never raised.

The bus exposes :meth:`ZenohCanBus.fileno` (a pipe that holds one byte per queued frame), so a
``can.Notifier`` with an asyncio loop -- as used by ``moteus.PythonCan`` -- reads frames from the
event loop itself instead of a polling thread.  The zenoh session is a client session opened
through :mod:`shared.zenoh_config` (loopback router, no scouting).
"""

from __future__ import annotations

import itertools
import logging
import os
import select
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import zenoh

from shared import messages as m
from shared import topics as t
from shared.errors import DecodeError, HopperError
from shared.pipe_queue import PipeQueue
from shared.security import Security
from shared.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings, open_session

log = logging.getLogger("hopper.can_zenoh")

MAX_CLASSIC_DLEN = 8
MAX_FD_DLEN = 64
MAX_STD_ID = 0x7FF
MAX_EXT_ID = 0x1FFFFFFF
DEFAULT_RX_QUEUE = 4096  # frames; well below the 64 KiB pipe capacity, so the pipe never fills
_BAD_CHANNEL_CHARS = set("/*$?#")
_bus_ids = itertools.count()


def _endpoints(zenoh_connect: str | Sequence[str]) -> tuple[str, ...]:
    if isinstance(zenoh_connect, str):
        return tuple(e.strip() for e in zenoh_connect.split(",") if e.strip())
    return tuple(zenoh_connect)


def can_message(f: m.CanFrame | m.CanFrameData, channel: str, is_rx: bool) -> can.Message:
    """A frame off the bus as python-can's message (stamped with the wall clock, as python-can's own buses do)."""
    return can.Message(timestamp=time.time(), arbitration_id=f.arbitration_id, is_extended_id=f.is_extended_id,
                       is_fd=f.is_fd, bitrate_switch=f.bitrate_switch, data=f.data, channel=channel, is_rx=is_rx)


def frame_fields(msg: can.Message) -> dict[str, Any]:
    """The fields of python-can's message that :class:`~shared.messages.CanFrame` and ``CanFrameData`` carry."""
    return {"arbitration_id": msg.arbitration_id, "data": bytes(msg.data), "is_extended_id": msg.is_extended_id,
            "is_fd": msg.is_fd, "bitrate_switch": msg.bitrate_switch}


def _check_frame(msg: can.Message) -> None:
    """Raise ``ValueError`` for a frame this link cannot carry faithfully."""
    if msg.is_remote_frame or msg.is_error_frame:
        raise ValueError("remote and error frames are not carried")
    limit = MAX_EXT_ID if msg.is_extended_id else MAX_STD_ID
    if not 0 <= msg.arbitration_id <= limit:
        raise ValueError(f"arbitration id {msg.arbitration_id:#x} out of range")
    if len(msg.data) > (MAX_FD_DLEN if msg.is_fd else MAX_CLASSIC_DLEN):
        raise ValueError(f"{len(msg.data)} data bytes is too long for {'CAN-FD' if msg.is_fd else 'classic CAN'}")


class ZenohCanBus(can.BusABC):
    """A CAN bus segment shared by every ``hopper_zenoh`` bus on the same channel and zenoh router.

    :param channel: CAN channel name (one zenoh key chunk, e.g. ``can0``).
    :param zenoh_connect: router endpoint(s), e.g. ``tcp/127.0.0.1:7447`` (comma-separated or a list).
    :param sender: this bus's name on the segment; frames with the same sender are not received back.
        Must be unique per bus (default: derived from the pid).
    :param namespace: robot namespace of the topic key (``hopper/<ns>/can/<channel>``).
    :param receive_own_messages: also receive the frames this bus sends.
    :param rx_queue_size: received frames held before new ones are dropped (counted in ``dropped_rx``).
    :param zenoh_security: bus credentials folder (default ``$HOPPER_SECURITY_DIR``); the session logs in
        as ``$HOPPER_ZENOH_USER``, else as the role named by ``sender``.
    :raises can.CanInitializationError: bad channel or endpoint, or the router is unreachable.
    """

    def __init__(self, channel: Any = "can0", can_filters: Any = None, *,
                 zenoh_connect: str | Sequence[str] = DEFAULT_ENDPOINT, sender: str | None = None,
                 namespace: str | None = None, receive_own_messages: bool = False,
                 rx_queue_size: int = DEFAULT_RX_QUEUE, zenoh_security: str | None = None, **kwargs: Any) -> None:
        channel = str(channel)
        if not channel or _BAD_CHANNEL_CHARS & set(channel):
            raise can.CanInitializationError(f"hopper_zenoh: channel must be one key chunk, got {channel!r}")
        self.channel = channel
        self.channel_info = f"hopper_zenoh {channel}"
        self._can_protocol = can.CanProtocol.CAN_FD
        self.sender = sender or f"pid{os.getpid()}-{next(_bus_ids)}"
        self.receive_own_messages = receive_own_messages
        self.sent = 0
        self.received = 0
        self.dropped_bad = 0
        self._seq = 0
        self._rx: PipeQueue[can.Message] = PipeQueue(rx_queue_size)
        self._closed = False
        try:
            settings = ZenohSettings(mode="client", connect=_endpoints(zenoh_connect), namespace=namespace)
            if zenoh_security:
                settings = replace(settings, security=Security(Path(zenoh_security)))
            self._session = open_session(settings, self.sender)
        except (HopperError, zenoh.ZError) as exc:
            self._rx.close_fds()
            raise can.CanInitializationError(f"hopper_zenoh: cannot join the bus: {exc}") from None
        key = t.CAN_FRAMES.key(namespace, channel=channel)
        # Own frames stay out of this session's subscriber unless asked for (saves a decode per frame sent).
        where = zenoh.Locality.ANY if receive_own_messages else zenoh.Locality.REMOTE
        self._pub = self._session.declare_publisher(
            key, encoding="application/msgpack", congestion_control=zenoh.CongestionControl.BLOCK,
            priority=getattr(zenoh.Priority, t.CAN_FRAMES.priority), express=t.CAN_FRAMES.express,
            allowed_destination=where)
        self._sub = self._session.declare_subscriber(key, zenoh.handlers.Callback(self._on_sample, indirect=False),
                                                     allowed_origin=where)
        super().__init__(channel, can_filters=can_filters, **kwargs)  # last: marks the bus as open

    # ------------------------------------------------------------------------------------ rx
    def _on_sample(self, sample: zenoh.Sample) -> None:
        """zenoh network thread: decode, filter by sender, queue and signal the pipe."""
        try:
            frame = m.decode(sample.payload.to_bytes(), m.CanFrame)
            msg = self._to_message(frame)
        except (DecodeError, ValueError) as exc:
            self.dropped_bad += 1
            if self.dropped_bad == 1 or self.dropped_bad % 1000 == 0:
                log.warning("%s: dropped bad frame (%d so far): %s", self.channel_info, self.dropped_bad, exc)
            return
        if frame.sender == self.sender and not self.receive_own_messages:
            return
        if self._rx.put(msg):
            self.received += 1

    def _to_message(self, frame: m.CanFrame) -> can.Message:
        msg = can_message(frame, self.channel, is_rx=frame.sender != self.sender)
        _check_frame(msg)
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("hopper_zenoh: bus is shut down")
        if not self._rx:
            ready, _, _ = select.select([self._rx.fileno()], [], [], timeout)
            if not ready:
                return None, False
        return self._rx.get(), False

    @property
    def dropped_rx(self) -> int:
        """Frames dropped because the receive queue was full."""
        return self._rx.dropped

    def fileno(self) -> int:
        """Readable while received frames are queued (one byte per frame)."""
        return self._rx.fileno()

    # ------------------------------------------------------------------------------------ tx
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Publish one frame on the segment.

        :raises can.CanOperationError: the bus is shut down or the frame cannot be carried.
        """
        if self._closed:
            raise can.CanOperationError("hopper_zenoh: bus is shut down")
        try:
            _check_frame(msg)
        except ValueError as exc:
            raise can.CanOperationError(f"hopper_zenoh: {exc}") from None
        frame = m.CanFrame(stamp_ns=time.monotonic_ns(), seq=self._seq, sender=self.sender, **frame_fields(msg))
        self._seq += 1
        self._pub.put(m.encode(frame))
        self.sent += 1

    # ------------------------------------------------------------------------------------ lifecycle
    def shutdown(self) -> None:
        """Leave the segment and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._rx.close()
        for obj in (self._sub, self._pub):
            try:
                obj.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare failed: %s", exc)
        self._session.close()
        self._rx.close_fds()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        """Never auto-detected: a segment needs an explicit router endpoint."""
        return []
