"""The hardware rehearsal: the bridge's hardware path (realtime, moteus.Fdcanusb) against simulated servos on a
pty, in process; and what ``hopper run --hardware`` accepts and refuses."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import poll_until
from pty_rig import PtyRig

from hopper_cli import hardware
from services.motor_bridge.core import make_encoder_source
from services.motor_bridge.main import BridgeService
from shared import messages as m
from shared import topics
from shared.config import load_robot, resolve_robot_path
from shared.errors import ConfigError
from shared.runtime import Service
from shared.service_cli import apply_overrides
from shared.zenoh_config import ZenohSettings

SIM_TUNED = load_robot(resolve_robot_path("sim_tuned"))
THESIS = load_robot(resolve_robot_path("thesis_leg_v2"))


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[PtyRig]:
    with PtyRig(SIM_TUNED, tmp_path / "fdcanusb") as r:
        yield r


def test_bridge_hardware_path_runs_through_moteus_fdcanusb(router: ZenohSettings, rig: PtyRig) -> None:
    plan = hardware.plan(rig.link.parent, rehearsal=True, transport=None)
    robot = apply_overrides(SIM_TUNED, plan.overrides)
    assert robot.servos.interface == "fdcanusb" and Path(robot.servos.channel) == rig.link.resolve()
    states: list[m.JointState] = []
    events: list[m.SafetyEvent] = []
    with Service("probe", router) as probe:
        probe.subscribe(topics.JOINT_STATE, states.append)
        probe.subscribe(topics.BRIDGE_EVENTS, events.append)
        with BridgeService(robot, router, make_encoder_source("aux", robot.servos), time_mode="realtime",
                           controller="nobody") as bridge:
            thread = threading.Thread(target=lambda: asyncio.run(bridge.run()), daemon=True)
            thread.start()
            try:
                poll_until(lambda: len(states) >= 20, 30.0, what="20 joint states through the simulated fdcanusb")
            finally:
                bridge.svc.stop_event.set()
                thread.join(10.0)
        poll_until(lambda: any(e.kind == "shutdown" for e in events), 10.0, what="the shutdown event")
    assert not thread.is_alive()
    kinds = [e.kind for e in events]
    assert kinds[0] == "ready" and "realtime" in events[0].reason
    last = states[-1]
    assert last.hip_mode == last.knee_mode == 0  # no controller: the bridge holds both servos stopped
    assert all(math.isfinite(v) for v in (last.hip_pos_rad, last.knee_pos_rad, last.pitch_pos_rad, last.yaw_pos_rad))
    assert rig.bus.counts["frames"] >= 40 and rig.bus.counts["errors"] == 0


def test_hardware_refuses_the_sim_link_and_sim_settings() -> None:
    with pytest.raises(ConfigError, match=r"servos.interface.*simulator's CAN link"):
        hardware.check(THESIS, [], rehearsal=False)
    fd = apply_overrides(THESIS, hardware.transport_overrides("fdcanusb:/dev/ttyACM0"))
    assert fd.servos.interface == "fdcanusb" and fd.servos.channel == "/dev/ttyACM0"
    hardware.check(fd, [], rehearsal=False)
    with pytest.raises(ConfigError, match=r"sim\.gravity_mps2"):
        hardware.check(fd, ["sim.gravity_mps2=4.5"], rehearsal=False)
    hardware.check(THESIS, ["sim.gravity_mps2=4.5"], rehearsal=True)
    with pytest.raises(ConfigError, match="--transport"):
        hardware.transport_overrides("=x")
    with pytest.raises(ConfigError, match="--transport"):
        hardware.plan(Path("/tmp"), rehearsal=True, transport="socketcan:can0")
    assert hardware.default_robot(True) == "thesis_leg_v2" and hardware.default_robot(False) == "sim_rt"


def test_hopper_run_hardware_without_a_transport_exits_2_with_one_line(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "hopper_cli.main", "run", "--hardware", "--out", str(tmp_path)],
                          check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "servos.interface" in proc.stderr and "--transport" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "hopper_cli.main", "run", "--transport", "socketcan:can0",
                           "--out", str(tmp_path)], check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "needs --hardware" in proc.stderr
