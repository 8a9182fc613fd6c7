"""The bridge's moteus transport, chosen the way moteus' own tools choose it.

The robot file names the transport in ``servos.interface`` (with ``servos.channel``)::

    interface     channel                       what moteus builds
    ---------     -------                       ------------------
    auto          (ignored)                     every interface moteus detects (``get_singleton_transport``, as
                                                ``moteus_tool`` does with no transport flag)
    fdcanusb      device path ("" = detect)     ``moteus.FdcanusbDevice`` (the fdcanusb / USB-serial line protocol)
    pi3hat        pi3hat cfg ("" = bus_id:ids)  the ``moteus-pi3hat`` plugin's ``Pi3HatRouter`` (install that package
                                                on the Raspberry Pi; its cfg is ``BUS=ID,ID;BUS=ID``)
    hopper_zenoh  CAN channel                   ``moteus.PythonCan`` on the simulator's CAN-over-zenoh link
    hopper_zenoh_cycle  CAN channel             the simulator's link with one bus message per moteus cycle
                                                (``shared.can_cycle.ZenohCycleDevice``; the frames stay moteus frames)
    <any other>   CAN channel                   ``moteus.PythonCan(interface=..., channel=...)``: any python-can
                                                interface (socketcan, pcan, kvaser, gs_usb, slcan, ...)

The bridge also takes moteus' own transport flags (:func:`add_args` = ``moteus.make_transport_args``:
``--fdcanusb PATH``, ``--can-iface IFACE --can-chan CHAN``, ``--force-transport NAME``, ``--can-debug FILE``,
``--can-disable-brs`` and whatever a transport plugin adds, e.g. ``--pi3hat-cfg``); any of them set replaces
the robot file's choice.  Both paths end in moteus' transport factories: the robot file is turned into the
same argument namespace the flags fill.

:data:`DEVICES` is the selection point for transports that are not moteus factories (the simulator's link):
``name -> builder(servos, zenoh) -> moteus.Transport``.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from typing import Any

import moteus
from moteus import transport_factory

from shared.can_cycle import ZenohCycleDevice
from shared.config import Servos
from shared.errors import ConfigError, HopperError
from shared.zenoh_config import ZenohSettings

log = logging.getLogger("hopper.motor_bridge.transport")

AUTO = "auto"
SIM_LINK = "hopper_zenoh"  # the simulator's python-can interface (shared/can_zenoh.py)
SIM_CYCLE_LINK = "hopper_zenoh_cycle"  # the simulator's link with one bus message per moteus cycle
MOTEUS_KINDS = ("fdcanusb", "pi3hat")  # servos.interface values that name a moteus transport factory
PI3HAT_PACKAGE = "moteus-pi3hat"

Builder = Callable[[Servos, ZenohSettings], moteus.Transport]


def _sim_link(servos: Servos, zenoh: ZenohSettings) -> moteus.Transport:
    """``moteus.PythonCan`` on the simulator's ``hopper_zenoh`` CAN segment (joins this process's router)."""
    if not zenoh.connect:
        raise ConfigError("--connect", "the hopper_zenoh CAN link needs a router endpoint", [], source="cli")
    return _python_can(servos.interface, servos.channel, zenoh_connect=",".join(zenoh.connect),
                       sender="motor_bridge", namespace=zenoh.namespace,
                       zenoh_security=str(zenoh.security.dir) if zenoh.security else None)


def _sim_cycle_link(servos: Servos, zenoh: ZenohSettings) -> moteus.Transport:
    """The simulator's CAN link with one bus message per moteus cycle (shared/can_cycle.py)."""
    if not zenoh.connect and not zenoh.listen:
        raise ConfigError("--connect", f"the {SIM_CYCLE_LINK} CAN link needs a zenoh endpoint", [], source="cli")
    try:
        return moteus.Transport(ZenohCycleDevice(zenoh, servos.channel))
    except HopperError as exc:
        raise HopperError(f"cannot open the {SIM_CYCLE_LINK} CAN link on channel {servos.channel!r}: {exc}") from None


# transports built here rather than by a moteus factory: name -> builder.  Other helpers add theirs here.
DEVICES: dict[str, Builder] = {SIM_LINK: _sim_link, SIM_CYCLE_LINK: _sim_cycle_link}


def add_args(parser: argparse.ArgumentParser) -> None:
    """moteus' own transport flags, as ``moteus_tool`` has them (they replace ``servos.interface``/``channel``)."""
    group = parser.add_argument_group("moteus transport (replaces servos.interface / servos.channel when given)")
    moteus.make_transport_args(group)  # type: ignore[arg-type]


def flags_given(args: argparse.Namespace | None) -> bool:
    """True if any moteus transport flag was set on the command line."""
    if args is None or not hasattr(args, "force_transport"):
        return False
    return bool(args.force_transport) or any(f.is_args_set(args) for f in transport_factory.get_transport_factories())


def describe(servos: Servos, args: argparse.Namespace | None = None) -> str:
    """One line: which transport the bridge will open."""
    if flags_given(args):
        assert args is not None
        set_flags = {k: v for k, v in vars(args).items() if k in _flag_names() and v not in (None, False, [])}
        return "moteus transport from flags " + ", ".join(f"{k}={v}" for k, v in sorted(set_flags.items()))
    if servos.interface == AUTO:
        return "moteus transport auto-detected (servos.interface = auto)"
    return f"servos.interface {servos.interface!r} channel {servos.channel!r}"


def _flag_names() -> set[str]:
    parser = argparse.ArgumentParser(add_help=False)
    moteus.make_transport_args(parser)
    return {a.dest for a in parser._actions}


def _defaults() -> argparse.Namespace:
    """moteus' transport argument namespace with nothing set."""
    parser = argparse.ArgumentParser(add_help=False)
    moteus.make_transport_args(parser)
    return parser.parse_args([])


def robot_file_args(servos: Servos) -> argparse.Namespace:
    """``servos.interface`` / ``servos.channel`` as the moteus transport flags that choose the same transport."""
    ns = _defaults()
    kind, channel = servos.interface, servos.channel
    if kind == AUTO:
        return ns
    ns.force_transport = "pythoncan"
    if kind == "fdcanusb":
        ns.force_transport = "fdcanusb"
        ns.fdcanusb = [channel] if channel else None
    elif kind == "pi3hat":
        ns.force_transport = "pi3hat"
        if not hasattr(ns, "pi3hat_cfg"):
            raise HopperError(f"servos.interface 'pi3hat' needs the {PI3HAT_PACKAGE} package "
                              f"(pip install {PI3HAT_PACKAGE}, on the Raspberry Pi with the pi3hat)")
        ns.pi3hat_cfg = channel or f"{servos.bus_id}={servos.hip.id},{servos.knee.id}"
    else:
        ns.can_iface = kind
        ns.can_chan = [channel] if channel else None
    return ns


def _python_can(interface: str, channel: str, **kwargs: Any) -> moteus.Transport:
    try:
        return moteus.PythonCan(interface=interface, channel=channel, **kwargs)
    except Exception as exc:  # python-can raises assorted types: CanError, OSError, ValueError, ImportError
        raise HopperError(f"cannot open CAN interface {interface!r} channel {channel!r}: "
                          f"{type(exc).__name__}: {exc}") from None


def _from_factories(args: argparse.Namespace, what: str) -> moteus.Transport:
    """moteus' factory selection for ``args`` (``get_singleton_transport`` without its process-wide cache, so a
    closed transport is never handed out again)."""
    factories = sorted(transport_factory.get_transport_factories(), key=lambda f: f.PRIORITY)
    names = [f.name for f in factories]
    if args.force_transport:
        if args.force_transport not in names:
            extra = f" (install {PI3HAT_PACKAGE} for pi3hat)" if args.force_transport == "pi3hat" else ""
            raise HopperError(f"{what}: moteus has no transport {args.force_transport!r}; it has {names}{extra}")
        factories = [f for f in factories if f.name == args.force_transport]
    elif any(f.is_args_set(args) for f in factories):
        factories = [f for f in factories if f.is_args_set(args)]
    devices: list[Any] = []
    errors: list[str] = []
    for factory in factories:
        try:
            devices.extend(factory(args))
        except Exception as exc:  # a factory raises whatever its hardware layer raises
            errors.append(f"{factory.name}: {type(exc).__name__}: {exc}")
    if not devices:
        raise HopperError(f"{what}: no moteus transport could be opened ({'; '.join(errors) or 'nothing found'})")
    return moteus.Transport(devices)


def make_transport(servos: Servos, zenoh: ZenohSettings, args: argparse.Namespace | None = None) -> moteus.Transport:
    """The moteus transport for the moteus flags in ``args`` if any is set, else for ``servos.interface``.

    :raises HopperError: the transport cannot be opened (the message names the interface and the reason).
    """
    if flags_given(args):
        assert args is not None
        return _from_factories(args, "moteus transport flags")
    builder = DEVICES.get(servos.interface)
    if builder is not None:
        return builder(servos, zenoh)
    what = f"servos.interface {servos.interface!r} channel {servos.channel!r}"
    if servos.interface == AUTO:
        return _from_factories(_defaults(), what)
    if servos.interface in MOTEUS_KINDS:
        return _from_factories(robot_file_args(servos), what)
    return _python_can(servos.interface, servos.channel)
