"""A simulated fdcanusb on a pseudo-terminal: the hardware rehearsal's CAN adapter.

``moteus.Fdcanusb(path)`` (``moteus.FdcanusbDevice``) talks to an fdcanusb over a serial line, one text
line per frame.  This module is the device end of that line, so the bridge runs moteus' real fdcanusb
code, unmodified, against the simulated servos::

    host -> device   can send <arb hex> <data hex> [flags] [ *<crc8>]     e.g. "can send 8009 01000a... BF *3C"
    device -> host   OK [ *<crc8>]                                       (the frame went out on the bus)
    device -> host   rcv <arb hex> <data hex> E B F [ *<crc8>]           (a frame came in; E extended, B BRS, F FD)
    device -> host   ERR <reason> [ *<crc8>]                             (a line it could not act on)

A pseudo-terminal is not a USB fdcanusb, so moteus treats it as a UART link: it appends the CRC-8
checksum (`` *XX``) to each line and requires one on every line it receives.  The device answers with a
checksum whenever the request carried one, computed by moteus' own fdcanusb helpers.

:class:`FdcanusbPtyBus` is a python-can bus, so the simulator's shell (``services/sim/main.py``) serves it
exactly like its ``hopper_zenoh`` bus: ``recv()`` yields the frames the host sent (each acknowledged with
``OK`` as it is read), ``send()`` writes a ``rcv`` line.  The pty's device path is published as a symlink
(``--fdcanusb-pty LINK``) that the bridge opens as ``servos.channel`` with ``servos.interface = "fdcanusb"``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import errno
import logging
import os
import select
import tty
from pathlib import Path
from typing import Any

import can
from can.util import dlc2len, len2dlc
from moteus.fdcanusb_device import _append_checksum, _strip_and_validate_checksum

from shared.errors import ConfigError

log = logging.getLogger("hopper.sim.fdcanusb")
PADDING = 0x50  # the moteus multiplex NOP; CAN-FD frames are padded to a valid length with it
MAX_LINE = 512  # bytes; a longer line without a newline is garbage (moteus' own limit)
READ_CHUNK = 8192


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fdcanusb-pty", default=None, metavar="LINK", type=Path,
                        help="hardware rehearsal: serve the servos as a simulated fdcanusb on a pseudo-terminal and "
                             "symlink LINK to its device (the bridge opens it with servos.interface = fdcanusb)")


def open_bus(args: argparse.Namespace) -> FdcanusbPtyBus | None:
    """The pty bus if ``--fdcanusb-pty`` was given, else None."""
    link = getattr(args, "fdcanusb_pty", None)
    return None if link is None else FdcanusbPtyBus(link=link)


def _line(text: bytes, checksum: bool) -> bytes:
    return (_append_checksum(text) if checksum else text) + b"\n"


def parse_send(line: bytes) -> can.Message:
    """``can send <arb> <hex> [flags]`` (checksum already stripped) -> the frame.

    :raises ValueError: not a valid send command.
    """
    fields = line.split()
    if fields[:2] != [b"can", b"send"] or len(fields) < 4:
        raise ValueError(f"unknown command {line[:40]!r}")
    arb = int(fields[2], 16)
    data = bytes.fromhex(fields[3].decode("ascii"))
    flags = b"".join(fields[4:])
    if len(data) > 64:
        raise ValueError(f"{len(data)} data bytes is too long")
    return can.Message(arbitration_id=arb, data=data, is_extended_id=arb > 0x7FF, is_fd=b"F" in flags,
                       bitrate_switch=b"B" in flags)


def format_rcv(msg: can.Message, checksum: bool) -> bytes:
    """A received frame as the fdcanusb prints it (data padded to a CAN-FD length with the NOP byte)."""
    data = bytes(msg.data)
    if msg.is_fd:
        data += bytes([PADDING]) * (dlc2len(len2dlc(len(data))) - len(data))
    flags = (" E" if msg.is_extended_id else "") + (" B" if msg.bitrate_switch else "") + (" F" if msg.is_fd else "")
    return _line(f"rcv {msg.arbitration_id:x} {data.hex().upper()}{flags}".encode("latin1"), checksum)


class FdcanusbPtyBus(can.BusABC):
    """The device end of a simulated fdcanusb (see the module docstring).

    :param link: path of a symlink to the pty's device (replaced if it exists; removed at shutdown).
    """

    def __init__(self, channel: Any = None, can_filters: Any = None, *, link: Path | None = None,
                 **kwargs: Any) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: a serial line carries bytes as they are
        os.set_blocking(self._master, False)
        self.device = os.ttyname(self._slave)
        self.link = link
        if link is not None:
            try:
                with contextlib.suppress(FileNotFoundError):
                    link.unlink()
                link.parent.mkdir(parents=True, exist_ok=True)
                link.symlink_to(self.device)
            except OSError as exc:
                self._close_fds()
                raise ConfigError("--fdcanusb-pty", f"cannot create the link: {exc}", str(link), source="cli") from None
        self.channel_info = f"simulated fdcanusb on {self.device}"
        self._can_protocol = can.CanProtocol.CAN_FD
        self._buf = b""
        self._rx: collections.deque[can.Message] = collections.deque()
        self._checksum = False  # answer with checksums once the host sends them
        self._closed = False
        self.counts = {"lines": 0, "frames": 0, "replies": 0, "errors": 0, "dropped_tx": 0}
        super().__init__(channel=self.device, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------------------------ host -> device
    def _write(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except BlockingIOError:  # the host stopped reading: a real adapter drops too
            self.counts["dropped_tx"] += 1
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            self.counts["dropped_tx"] += 1

    def _handle_line(self, raw: bytes) -> bytes:
        """One host line: queue its frame; the answer line (OK or ERR) to write back."""
        self.counts["lines"] += 1
        line, had_checksum, valid = _strip_and_validate_checksum(raw.strip())
        checksum = had_checksum or self._checksum
        if had_checksum and not valid:
            self.counts["errors"] += 1
            return _line(b"ERR checksum mismatch", True)
        self._checksum = self._checksum or had_checksum
        try:
            msg = parse_send(line)
        except ValueError as exc:
            self.counts["errors"] += 1
            return _line(f"ERR {exc}".encode("latin1", "replace"), checksum)
        self.counts["frames"] += 1
        self._rx.append(msg)
        return _line(b"OK", checksum)

    def _drain(self, timeout: float | None) -> None:
        """Read what the host wrote (waiting at most ``timeout``) and turn full lines into frames."""
        ready, _, _ = select.select([self._master], [], [], timeout)
        if not ready:
            return
        try:
            chunk = os.read(self._master, READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # EIO: no process has the pty open right now
            if exc.errno != errno.EIO:
                raise
            return
        self._buf += chunk
        answers = []
        while True:
            ends = [i for i in (self._buf.find(b"\n"), self._buf.find(b"\r")) if i >= 0]
            if not ends:
                if len(self._buf) > MAX_LINE:
                    self._buf = b""
                break
            cut = min(ends)
            raw, self._buf = self._buf[:cut], self._buf[cut + 1:]
            if raw.strip():
                answers.append(self._handle_line(raw))
        if answers:  # one write for the lines of one read, as the host sends a cycle's frames in one go
            self._write(b"".join(answers))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("simulated fdcanusb: shut down")
        if not self._rx:
            self._drain(timeout)
        return (self._rx.popleft() if self._rx else None), False

    # ------------------------------------------------------------------------------------ device -> host
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """A frame from a servo: one ``rcv`` line to the host."""
        if self._closed:
            raise can.CanOperationError("simulated fdcanusb: shut down")
        self.counts["replies"] += 1
        self._write(format_rcv(msg, self._checksum))

    def fileno(self) -> int:
        return self._master

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.link is not None:
            with contextlib.suppress(OSError):
                if self.link.is_symlink() and os.readlink(self.link) == self.device:
                    self.link.unlink()
        self._close_fds()
        super().shutdown()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
