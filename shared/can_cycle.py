"""One bus message per moteus cycle: the CAN link between the motor bridge and the simulated servos.

``hopper_zenoh`` (shared/can_zenoh.py) carries each CAN frame as its own zenoh message, so one
``transport.cycle`` for two servos is four messages through the router, each woken up separately.  Here
the bridge's whole cycle goes as one :class:`~shared.messages.CanCycle` on ``topics.CAN_CYCLE`` and the
servos' replies come back as one :class:`~shared.messages.CanCycle` carrying the request's ``cycle``
number.  The frames inside stay real moteus frames (arbitration id, payload padded to a CAN-FD length as
``moteus.PythonCan`` pads it, flags), and both messages land in MCAP logs like every other topic.

* Bridge side: :class:`ZenohCycleDevice`, a ``moteus.transport_device.TransportDevice``;
  ``moteus.Transport(ZenohCycleDevice(settings, "can0"))`` is a transport like any other.
* Servo side: :class:`CycleServerBus`, a python-can bus for the simulator.  ``recv()`` hands out the
  frames of each received cycle one by one (and the frames of an optional inner bus, e.g. the per-frame
  ``hopper_zenoh`` link, so the simulator answers either link); the replies ``send()`` gets for a cycle's
  frames go back in one message once the cycle's last frame has been answered.

Malformed messages are dropped, counted and logged (at most one line a second), never raised.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import select
import time
from collections.abc import Sequence
from typing import Any

import can
import zenoh
from moteus.transport_device import Frame, TransportDevice

from shared import messages as m
from shared import topics as t
from shared.can_zenoh import can_message, frame_fields
from shared.errors import DecodeError
from shared.pipe_queue import PipeQueue
from shared.zenoh_config import ZenohSettings, open_session

log = logging.getLogger("hopper.can_cycle")

BAD_LOG_INTERVAL_S = 1.0
MAX_FRAMES_PER_CYCLE = 64  # far above a leg's 2 servos; a cycle with more is refused
REPLY_REQUIRED = 0x8000  # moteus arbitration-id bit: the servo answers this frame


class _Link:
    """The zenoh side shared by both ends: one session, a publisher and an inline subscriber on CAN_CYCLE."""

    def __init__(self, settings: ZenohSettings, channel: str, sender: str, role: str) -> None:
        self.sender = sender
        self.dropped_bad = 0
        self._bad_log_next = 0.0
        self._seq = 0
        self.session = open_session(settings, role)
        key = t.CAN_CYCLE.key(settings.namespace, channel=channel)
        self._pub = self.session.declare_publisher(
            key, encoding="application/msgpack", congestion_control=zenoh.CongestionControl.BLOCK,
            priority=getattr(zenoh.Priority, t.CAN_CYCLE.priority), express=t.CAN_CYCLE.express,
            allowed_destination=zenoh.Locality.REMOTE)
        self._sub: Any = None
        self.key = key

    def listen(self, handler: Any) -> None:
        """``handler(CanCycle)`` on zenoh's receive thread for every valid cycle from another sender."""

        def _on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = m.decode(sample.payload.to_bytes(), m.CanCycle)
                if len(msg.frames) > MAX_FRAMES_PER_CYCLE:
                    raise DecodeError("frames", f"more than {MAX_FRAMES_PER_CYCLE} frames in one cycle")
            except DecodeError as exc:
                self.bad(str(exc))
                return
            if msg.sender != self.sender:
                handler(msg)

        self._sub = self.session.declare_subscriber(self.key, zenoh.handlers.Callback(_on_sample, indirect=False),
                                                    allowed_origin=zenoh.Locality.REMOTE)

    def bad(self, error: str) -> None:
        self.dropped_bad += 1
        now = time.monotonic()
        if now >= self._bad_log_next:
            log.warning("%s: dropped bad CAN cycle (%d so far): %s", self.key, self.dropped_bad, error)
            self._bad_log_next = now + BAD_LOG_INTERVAL_S

    def put(self, cycle: int, frames: Sequence[m.CanFrameData]) -> None:
        self._pub.put(m.encode(m.CanCycle(stamp_ns=time.monotonic_ns(), seq=self._seq, sender=self.sender,
                                          cycle=cycle, frames=tuple(frames))))
        self._seq += 1

    def close(self) -> None:
        for obj in (self._sub, self._pub):
            if obj is not None:
                with contextlib.suppress(zenoh.ZError):
                    obj.undeclare()
        self.session.close()


# ------------------------------------------------------------------------------------------ bridge side
class ZenohCycleDevice(TransportDevice):
    """A moteus transport device that sends each ``transport.cycle`` as one :class:`~shared.messages.CanCycle`.

    ``transaction`` publishes every request frame in one message and waits (on the asyncio loop, no
    polling) for the reply message with the same ``cycle``; each reply frame goes to the first request
    whose moteus reply filter takes it, as ``moteus.PythonCan`` does.  A frame no request takes, and the
    frames of a reply that comes too late for its cycle (counted in :attr:`late`), go to the receive
    queue (``Transport.read``).  Like every moteus transport it has no reply timeout of its own: wrap
    calls in ``asyncio.wait_for``.

    :param settings: how to join the bus (the bridge's own zenoh settings: same endpoints and credentials).
    :param channel: CAN channel name (one key chunk), as ``servos.channel``.
    :param sender: this end's name in the messages (replies from the same name are ignored).
    :param role: the zenoh role the session logs in as on a secure bus.
    """

    def __init__(self, settings: ZenohSettings, channel: str = "can0", *, sender: str = "motor_bridge",
                 role: str = "motor_bridge", padding_hex: str = "50") -> None:
        super().__init__(padding_hex=padding_hex)
        self._padding = bytes.fromhex(padding_hex)
        self._channel = channel
        self.sent = 0
        self.replies = 0
        self.late = 0
        self._cycle = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiting: tuple[int, asyncio.Future[m.CanCycle]] | None = None
        self._tasks: set[asyncio.Future[None]] = set()
        self._link = _Link(settings, channel, sender, role)
        self._link.listen(self._on_cycle)

    def __repr__(self) -> str:
        return f"ZenohCycleDevice({self._channel!r})"

    @property
    def dropped_bad(self) -> int:
        return self._link.dropped_bad

    def empty_bus_tx_safe(self) -> bool:
        return True

    def close(self) -> None:
        self._link.close()

    # ------------------------------------------------------------------------------------ wire
    def _wire(self, frame: Frame) -> m.CanFrameData:
        size = self._round_up_dlc(len(frame.data))
        return m.CanFrameData(arbitration_id=frame.arbitration_id,
                              data=bytes(frame.data) + self._padding * (size - len(frame.data)),
                              is_extended_id=frame.is_extended_id, is_fd=frame.is_fd,
                              bitrate_switch=frame.bitrate_switch)

    def _frame(self, f: m.CanFrameData) -> Frame:
        return Frame(arbitration_id=f.arbitration_id, data=f.data, dlc=len(f.data), is_extended_id=f.is_extended_id,
                     is_fd=f.is_fd, bitrate_switch=f.bitrate_switch, channel=self)

    def _on_cycle(self, msg: m.CanCycle) -> None:
        """zenoh receive thread: hand the message to the asyncio loop."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._deliver, msg)

    def _deliver(self, msg: m.CanCycle) -> None:
        """asyncio loop: the reply of the waiting cycle resolves it; anything else is unsolicited."""
        waiting = self._waiting
        if waiting is not None and waiting[0] == msg.cycle and not waiting[1].done():
            waiting[1].set_result(msg)
            return
        self.late += 1
        self._unsolicited(msg.frames)

    def _unsolicited(self, frames: Sequence[m.CanFrameData]) -> None:
        for f in frames:
            task = asyncio.ensure_future(self._handle_received_frame(self._frame(f)))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    # ------------------------------------------------------------------------------------ moteus API
    async def send_frame(self, frame: Frame) -> None:
        """One frame without waiting for an answer (``Transport.write``)."""
        self._loop = asyncio.get_running_loop()
        self._cycle += 1
        self._link.put(self._cycle, [self._wire(frame)])
        self.sent += 1

    async def receive_frame(self) -> Frame:
        self._loop = asyncio.get_running_loop()
        return await super().receive_frame()

    async def transaction(self, requests: list[TransportDevice.Request], **kwargs: Any) -> None:
        """Send every request's frame in one message; fill each request's ``responses`` from the reply."""
        if any(r.child_device is not None for r in requests):
            raise ValueError("ZenohCycleDevice has no child devices")
        frames = [self._wire(r.frame) for r in requests if r.frame is not None]
        if len(frames) > MAX_FRAMES_PER_CYCLE:
            raise ValueError(f"{len(frames)} frames in one cycle (at most {MAX_FRAMES_PER_CYCLE})")
        loop = self._loop = asyncio.get_running_loop()
        pending = [r for r in requests if r.frame_filter is not None]
        self._cycle += 1
        cycle = self._cycle
        try:
            while True:
                fut: asyncio.Future[m.CanCycle] = loop.create_future()
                self._waiting = (cycle, fut)
                if frames:
                    self._link.put(cycle, frames)
                    self.sent += 1
                    frames = []
                if not pending:
                    return
                reply = await fut
                self.replies += 1
                rest = []
                for f in reply.frames:
                    frame = self._frame(f)
                    taker = next((r for r in pending if r.frame_filter is not None and r.frame_filter(frame)), None)
                    if taker is None:
                        rest.append(f)
                    else:
                        taker.responses.append(frame)
                        pending.remove(taker)
                self._unsolicited(rest)
                if not pending:  # else a servo did not answer: wait on, as python-can would, until cancelled
                    return
        finally:
            self._waiting = None


# ------------------------------------------------------------------------------------------ servo side
class CycleServerBus(can.BusABC):
    """The servos' end of the cycle link, as a python-can bus (for the simulator's frame loop).

    ``recv()`` returns the frames of each received cycle in order, then frames of ``inner`` (if given);
    ``send()`` of a reply while a cycle is being answered collects it, and the collected replies go out as
    one message as soon as every frame of the cycle that asks for a reply (arbitration-id bit 0x8000) got
    one -- or, if some got none (an unknown servo, a bad frame), at the next ``recv()``.  Replies to
    frames of ``inner`` go back on ``inner``.

    :param settings: how to join the bus (the simulator's own zenoh settings).
    :param inner: another bus served by the same loop (e.g. the per-frame ``hopper_zenoh`` link); closed with this.
    """

    def __init__(self, channel: str, settings: ZenohSettings, inner: can.BusABC | None = None, *,
                 sender: str = "sim", role: str = "sim", rx_queue_size: int = 256, **kwargs: Any) -> None:
        self.channel = channel
        self.channel_info = f"CAN cycle link {channel}" + (f" + {inner.channel_info}" if inner is not None else "")
        self._can_protocol = can.CanProtocol.CAN_FD
        self.inner = inner
        self.cycles = 0
        self._rx: PipeQueue[m.CanCycle] = PipeQueue(rx_queue_size)
        self._closed = False
        self._serving: m.CanCycle | None = None  # the cycle whose frames are being answered
        self._frames: collections.deque[can.Message] = collections.deque()
        self._replies: list[m.CanFrameData] = []
        self._expected = 0
        self._from_inner = False
        self._link = _Link(settings, channel, sender, role)
        self._link.listen(self._on_cycle)
        super().__init__(channel, **kwargs)

    @property
    def dropped_bad(self) -> int:
        return self._link.dropped_bad

    @property
    def dropped_rx(self) -> int:
        """Cycles dropped because the receive queue was full."""
        return self._rx.dropped

    def _on_cycle(self, msg: m.CanCycle) -> None:
        """zenoh receive thread: queue the cycle (its pipe byte wakes the sim's select)."""
        self._rx.put(msg)

    def _flush(self) -> None:
        """Send the collected replies of the cycle being served (nothing if it asked for none)."""
        if self._serving is not None and self._replies:
            self._link.put(self._serving.cycle, self._replies)
        self._serving, self._replies, self._expected = None, [], 0

    def _next_cycle(self) -> bool:
        """Start serving the next received cycle that holds frames; False if none is queued."""
        while True:
            msg = self._rx.get()
            if msg is None:
                return False
            self.cycles += 1
            if msg.frames:  # an empty cycle asks nothing
                break
        self._serving, self._replies = msg, []
        self._expected = sum(1 for f in msg.frames if f.arbitration_id & REPLY_REQUIRED)
        self._frames.extend(can_message(f, self.channel, is_rx=True) for f in msg.frames)
        return True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("CAN cycle link: bus is shut down")
        if not self._frames and self._serving is not None:
            self._flush()  # some frame of the last cycle got no reply
        if not self._frames and not self._next_cycle():
            fds = [self._rx.fileno()] + ([self.inner.fileno()] if self.inner is not None else [])
            ready, _, _ = select.select(fds, [], [], timeout)
            if not (self._rx.fileno() in ready and self._next_cycle()):
                msg = self.inner.recv(0.0) if self.inner is not None and self.inner.fileno() in ready else None
                self._from_inner = msg is not None
                return msg, False
        self._from_inner = False
        return self._frames.popleft(), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed:
            raise can.CanOperationError("CAN cycle link: bus is shut down")
        if self._from_inner and self.inner is not None:
            self.inner.send(msg, timeout)
            return
        if self._serving is None:
            raise can.CanOperationError("CAN cycle link: a reply with no cycle to answer")
        self._replies.append(m.CanFrameData(**frame_fields(msg)))
        if not self._frames and len(self._replies) >= self._expected:
            self._flush()

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._rx.close()
        self._link.close()
        self._rx.close_fds()
        if self.inner is not None:
            self.inner.shutdown()
        super().shutdown()
