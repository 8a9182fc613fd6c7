"""The sim's end of the servo link: the bus it answers the bridge's moteus frames on, and the bad frames its buses
dropped.  A ``hopper_zenoh`` python-can bus (sender ``sim``) wrapped in a :class:`~shared.can_cycle.CycleServerBus`
answers either a message per frame or one per moteus cycle; ``--fdcanusb-pty`` (hardware rehearsal) serves the
servos as a simulated fdcanusb on a pseudo-terminal instead (:mod:`.fdcanusb_pty`)."""

from __future__ import annotations

import argparse

import can

from services.sim import fdcanusb_pty
from shared.can_cycle import CycleServerBus
from shared.errors import ConfigError
from shared.zenoh_config import ZenohSettings


def open_servo_bus(args: argparse.Namespace, channel: str, zenoh: ZenohSettings) -> can.BusABC:
    """The bus the simulated servos answer on (shut it down after use)."""
    if not zenoh.connect:
        raise ConfigError("--connect", "the sim's CAN link needs a router endpoint to connect to", [], source="cli")
    pty_bus = fdcanusb_pty.open_bus(args)  # hardware rehearsal: the servos behind a simulated fdcanusb
    if pty_bus is not None:
        return pty_bus
    security = str(zenoh.security.dir) if zenoh.security else None
    try:
        bus = can.Bus(interface="hopper_zenoh", channel=channel, zenoh_connect=zenoh.connect[0], sender="sim",
                      namespace=zenoh.namespace, zenoh_security=security)
    except can.CanError as exc:
        raise ConfigError("--connect", f"cannot open the CAN link: {exc}", zenoh.connect[0], source="cli") from None
    return CycleServerBus(channel, zenoh, inner=bus)  # answer the bridge on either link


def can_drops(bus: can.BusABC) -> int:
    """Bad CAN messages a bus dropped, with those of the bus it serves too (``CycleServerBus.inner``)."""
    inner = getattr(bus, "inner", None)
    return int(getattr(bus, "dropped_bad", 0)) + (can_drops(inner) if inner is not None else 0)
