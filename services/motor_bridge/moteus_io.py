"""The bridge's moteus side: :class:`ServoLink` (both servos behind one moteus transport: one cycle sends each its
command and returns both replies; a :class:`~.servo_transport.ServoTransport`), the frames it sends, the replies
it reads, and the dropped-frame counts of the CAN buses under the transport (chosen in :mod:`.transport`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from typing import Any

import can
import moteus

from services.motor_bridge.core import SERVO_NAMES, EncoderSource, ServoCommand, ServoReply
from services.motor_bridge.servo_transport import Bound, Commands, Replies
from services.motor_bridge.transport import make_transport
from shared.config import Servos
from shared.moteus_frames import fast_parse_message
from shared.stats import Windows
from shared.zenoh_config import ZenohSettings

log = logging.getLogger("hopper.motor_bridge")


def make_controllers(servos: Servos, encoders: EncoderSource, transport: moteus.Transport
                     ) -> dict[str, moteus.Controller]:
    """One ``moteus.Controller`` per servo; the query includes the encoder source's extra registers."""
    out = {}
    for name in SERVO_NAMES:
        qr = moteus.QueryResolution()
        # moteus' documented way to query registers QueryResolution has no field for (an instance attribute:
        # the class default stays empty)
        qr._extra = encoders.query_registers(name)
        out[name] = moteus.Controller(id=getattr(servos, name).id, query_resolution=qr, transport=transport)
    return out


def command_frame(controller: moteus.Controller, cmd: ServoCommand, watchdog_timeout_s: float) -> Any:
    """The library's frame for one servo command: a stop, or a position command with ``watchdog_timeout``."""
    if cmd.stop:
        frame = controller.make_stop(query=True)
    else:
        frame = controller.make_position(position=cmd.position_rev, velocity=cmd.velocity_rps,
                                         feedforward_torque=cmd.torque_nm, kp_scale=cmd.kp_scale,
                                         kd_scale=cmd.kd_scale, maximum_torque=cmd.max_torque_nm,
                                         watchdog_timeout=watchdog_timeout_s, query=True)
    frame.parse = fast_parse_message  # the reply parsed as moteus parses it, ~10x cheaper (shared/moteus_frames)
    return frame


def replies_by_name(results: Iterable[Any], ids: dict[str, int]) -> Replies | None:
    """The cycle's ``moteus.Result`` list per servo name; None if either servo did not answer."""
    by_id = {r.id: r.values for r in results}
    if any(ids[name] not in by_id for name in SERVO_NAMES):
        return None
    return {name: ServoReply.from_values(by_id[ids[name]]) for name in SERVO_NAMES}


def can_buses(transport: Any) -> list[Any]:
    """The python-can buses under a moteus transport that count dropped frames (shared/can_zenoh.py)."""
    inner = getattr(transport, "_transport", transport)  # PythonCan wraps a Transport; a plain one is itself
    devices = getattr(inner, "_devices", [])
    buses = [getattr(d, "_can", None) for d in devices] + list(devices)  # python-can buses, cycle devices
    return [b for b in buses if hasattr(b, "dropped_bad")]


def can_info(transport: Any) -> dict[str, float]:
    """``can_dropped_bad`` / ``can_dropped_rx`` summed over the transport's buses (none: no keys)."""
    out: dict[str, float] = {}
    for bus in can_buses(transport):
        out["can_dropped_bad"] = out.get("can_dropped_bad", 0.0) + bus.dropped_bad
        out["can_dropped_rx"] = out.get("can_dropped_rx", 0.0) + getattr(bus, "dropped_rx", 0)
    return out


class ServoLink:
    """Both servos on one moteus transport (closed by :meth:`close`); :meth:`cycle` times each cycle into the
    ``cycle`` phase of ``timings`` and counts the cycles that got an answer."""

    def __init__(self, servos: Servos, encoders: EncoderSource, transport: moteus.Transport, timings: Windows) -> None:
        self.servos, self.transport, self.timings = servos, transport, timings
        self.ids = {name: getattr(servos, name).id for name in SERVO_NAMES}
        self.controllers = make_controllers(servos, encoders, transport)
        self.cycles = 0

    async def cycle(self, commands: Commands, bound: Bound) -> Replies | None:
        """One transport cycle for both servos, awaited through ``bound`` (which raises TimeoutError when the
        answer is too late); None if either servo did not answer."""
        t0 = time.perf_counter_ns()
        frames = [command_frame(self.controllers[name], commands[name], self.servos.watchdog_timeout_s)
                  for name in SERVO_NAMES]
        try:
            results = await bound(self.transport.cycle(frames))
        except TimeoutError:
            return None
        except (can.CanError, OSError, RuntimeError) as exc:  # RuntimeError: moteus' fdcanusb/serial errors
            log.warning("CAN cycle failed: %s", exc)
            return None
        self.cycles += 1
        self.timings.add("cycle", time.perf_counter_ns() - t0)
        return replies_by_name(results, self.ids)

    def info(self) -> dict[str, float]:
        """Cycles answered, and the frames the CAN buses under the transport dropped (``can_dropped_*``)."""
        return {"cycles": float(self.cycles), **can_info(self.transport)}

    def dropped_bad(self) -> int:
        return sum(b.dropped_bad for b in can_buses(self.transport))

    def close(self) -> None:
        self.transport.close()


def open_link(servos: Servos, encoders: EncoderSource, zenoh: ZenohSettings, transport_args: Any,
              timings: Windows) -> ServoLink:
    """Both servos over the moteus transport that ``servos.interface`` / the transport flags name."""
    return ServoLink(servos, encoders, make_transport(servos, zenoh, transport_args), timings)
