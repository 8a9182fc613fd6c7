"""``hopper run --hardware`` (and ``--rehearsal``): which robot file, which transport, what is refused.

* ``--hardware`` runs the real servos on the wall clock.  The robot file defaults to the thesis rig's
  (``thesis_leg_v2``), not the sim-tuned one; its transport comes from ``--transport`` or the robot file's
  ``servos.interface`` / ``servos.channel`` (see ``services/motor_bridge/transport.py``).  Sim-only settings
  are refused: the simulator's CAN link ``hopper_zenoh`` and ``--set sim.*`` overrides.
* ``--rehearsal`` (implies ``--hardware``) is the same path with simulated servos behind it: the simulator
  serves them as a simulated fdcanusb on a pseudo-terminal (``hopper-sim --fdcanusb-pty``), and the bridge
  opens that device with moteus' own fdcanusb transport, exactly as it opens a real fdcanusb.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from shared.config import SIM_ROBOT_NAME, RobotConfig
from shared.errors import ConfigError

HARDWARE_ROBOT = "thesis_leg_v2"
SIM_LINK = "hopper_zenoh"  # the simulator's python-can interface (shared/can_zenoh.py)
SIM_LINKS = (SIM_LINK, "hopper_zenoh_cycle")  # and its one-message-per-cycle variant (shared/can_cycle.py)
PTY_LINK_NAME = "fdcanusb"  # the rehearsal's device symlink, in the run's output folder


def default_robot(hardware: bool) -> str:
    """The robot file when ``--robot`` is not given: the thesis rig on hardware, the sim's robot (both clocks) in
    the sim."""
    return HARDWARE_ROBOT if hardware else SIM_ROBOT_NAME


def transport_overrides(spec: str) -> list[str]:
    """``--transport INTERFACE[:CHANNEL]`` as robot overrides, e.g. ``fdcanusb:/dev/ttyACM0``, ``socketcan:can0``,
    ``pi3hat``, ``auto``."""
    interface, _, channel = spec.partition(":")
    if not interface or any(c in interface for c in "= "):
        raise ConfigError("--transport", "must look like INTERFACE[:CHANNEL], e.g. fdcanusb:/dev/ttyACM0", spec,
                          source="cli")
    return [f"servos.interface={interface}", f"servos.channel={channel}"]


@dataclass(frozen=True)
class HardwarePlan:
    """What a hardware run adds: robot overrides for every service, extra arguments per service."""

    overrides: list[str] = field(default_factory=list)
    extra_args: dict[str, list[str]] = field(default_factory=dict)
    pty_link: Path | None = None


def plan(out: Path, *, rehearsal: bool, transport: str | None) -> HardwarePlan:
    """The overrides and arguments of a hardware run (``rehearsal``: through the simulated fdcanusb)."""
    if rehearsal:
        if transport:
            raise ConfigError("--transport", "a rehearsal uses its simulated fdcanusb; drop --transport", transport,
                              source="cli")
        link = (out / PTY_LINK_NAME).resolve()
        return HardwarePlan(overrides=["servos.interface=fdcanusb", f"servos.channel={link}"],
                            extra_args={"sim": ["--fdcanusb-pty", str(link)]}, pty_link=link)
    return HardwarePlan(overrides=transport_overrides(transport) if transport else [])


def check(robot: RobotConfig, overrides: list[str], *, rehearsal: bool) -> None:
    """Refuse sim-only settings on hardware (raises ConfigError naming the setting)."""
    if rehearsal:
        return
    if robot.servos.interface in SIM_LINKS:
        raise ConfigError("servos.interface", f"{robot.servos.interface!r} is the simulator's CAN link; on the rig "
                          "choose the servos' transport with --transport fdcanusb[:PATH] | pi3hat | socketcan:can0 | "
                          "auto (or set it in the robot file), or rehearse with --rehearsal", robot.servos.interface)
    if robot.control.fault_flip_torque:
        raise ConfigError("control.fault_flip_torque", "fault injection (a runaway loop) never runs on the rig", True)
    sim_sets = [o for o in overrides if o.strip().startswith("sim.")]
    if sim_sets:
        raise ConfigError("--set", "sim.* settings have no effect on hardware", sim_sets[0], source="cli")
