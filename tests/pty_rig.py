"""Test helper: simulated servos behind a simulated fdcanusb (pseudo-terminal), served from a thread.

``with PtyRig(robot) as rig:`` gives ``rig.link`` (the device path to hand to ``moteus.Fdcanusb`` or to
``servos.channel`` with ``servos.interface = "fdcanusb"``) and ``rig.core`` (the :class:`SimCore`, e.g. to
inject a fault).  In lockstep the sim advances one period each time every servo got a frame.
"""

from __future__ import annotations

import threading
from pathlib import Path
from types import TracebackType

import can

from services.sim.core import SimCore
from services.sim.fdcanusb_pty import FdcanusbPtyBus
from shared.config import Course, RobotConfig


class PtyRig:
    def __init__(self, robot: RobotConfig, link: Path, course: Course | None = None, step: bool = True) -> None:
        self.core = SimCore(robot, course)
        self.bus = FdcanusbPtyBus(link=link)
        self.link = link
        self.step = step
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="pty-rig", daemon=True)

    def _serve(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            with self.lock:
                try:
                    reply = self.core.handle_frame(msg.arbitration_id, bytes(msg.data))
                except ValueError:
                    continue
                if reply is not None:
                    self.bus.send(can.Message(arbitration_id=reply.arbitration_id, data=reply.data,
                                              is_extended_id=True, is_fd=True, bitrate_switch=True))
                if self.step and self.core.all_commanded:
                    self.core.step()

    def __enter__(self) -> PtyRig:
        self._thread.start()
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()
