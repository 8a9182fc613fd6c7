"""Faults end safe, fast (issue 16): when the bridge or the router dies, nothing commands the servos any more and
only their own watchdog ends the torque; it is set with every command, so it trips within 50 ms of the last frame.
A killed router is named by ``hopper run`` (it was reported as whichever liveliness token went first)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import moteus
import pytest
from moteus.protocol import Mode

from services.motor_bridge.core import ServoCommand
from services.motor_bridge.moteus_io import command_frame
from services.sim.servos import ServoParams, SimServo, decode_request
from shared.config import CONFIG_DIR, load_robot

BIN = Path(sys.executable).parent
LAST_GOOD_TO_SAFE_S = 0.05  # issue 16: zero torque or damping within 50 ms of the last good command


@pytest.mark.parametrize("robot_file", ["thesis_leg_v2", "sim_tuned"])
def test_servo_watchdog_damps_within_50_ms_of_the_bridges_last_frame(robot_file: str) -> None:
    """The bridge's own frame (moteus_io.command_frame, with servos.watchdog_timeout_s) into a simulated moteus: it
    holds the commanded torque until the watchdog, then damps (mode TIMEOUT); checked on the sim's 2 ms ticks,
    the clock of both clock modes' servos (lockstep: sim time; realtime: the sim runs on the wall clock)."""
    robot = load_robot(CONFIG_DIR / "robots" / f"{robot_file}.toml")
    sim = robot.sim
    servo = SimServo(ServoParams(kp_nm_per_rev=sim.servo_kp_nm_per_rev, kd_nms_per_rev=sim.servo_kd_nms_per_rev,
                                 max_torque_nm=robot.servos.torque_limit_nm, default_timeout_s=sim.servo_watchdog_s,
                                 stall_torque_nm=sim.servo_stall_torque_nm,
                                 no_load_speed_rps=sim.servo_no_load_speed_rps))
    ctl = moteus.Controller(id=robot.servos.hip.id, transport=object())
    cmd = command_frame(ctl, ServoCommand(stop=False, torque_nm=-5.19, max_torque_nm=10.0),
                        robot.servos.watchdog_timeout_s)
    arb = cmd.destination | (0x8000 if cmd.reply_required else 0) | (cmd.source << 8) | (cmd.can_prefix << 16)
    req = decode_request(arb, bytes(cmd.data), frozenset({robot.servos.hip.id}))
    assert req is not None
    t_last = 10.0
    servo.write(req.writes, t_last, 0.0)  # the last good command: hip -5.19 Nm, as in the run
    period = 1.0 / sim.rate_hz
    k = 0
    while servo.mode != Mode.TIMEOUT:
        k += 1
        tau = servo.torque_nm(0.0, 0.0, t_last + k * period)  # the leg at rest: damping gives 0 Nm
        assert k * period <= LAST_GOOD_TO_SAFE_S, f"torque {tau} Nm still on {k * period * 1e3:.0f} ms after"
    assert k * period <= LAST_GOOD_TO_SAFE_S and servo.torque_nm(0.0, 0.0, t_last + (k + 1) * period) == 0.0
    assert servo.torque_nm(0.0, 1.0, t_last + (k + 2) * period) == pytest.approx(-sim.servo_kd_nms_per_rev)
    print(f"{robot_file}: damping {k * period * 1e3:.0f} ms after the last frame "
          f"(watchdog {robot.servos.watchdog_timeout_s * 1e3:.0f} ms)")


def _start_run(out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([str(BIN / "hopper"), "run", "--course", "course0", "--out", str(out), "--no-plots",
                             "--keep-going", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_killed_router_is_named_by_hopper_run(tmp_path: Path, wait_until: Callable[..., Any]) -> None:
    proc = _start_run(tmp_path)
    try:
        pids_file = tmp_path / "pids.json"
        pids = wait_until(lambda: pids_file.exists() and json.loads(pids_file.read_text()), timeout=120.0,
                          what="the stack to come up (pids.json)")
        wait_until(lambda: (tmp_path / "run.mcap").stat().st_size > 100_000, timeout=60.0, what="the run logging")
        os.kill(pids["router"], signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 1 and "Traceback" not in err, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("hopper run: FAILED:") and "the router died" in last and "code -9" in last, last
