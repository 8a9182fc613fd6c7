"""Bring-up tools against simulated servos behind a simulated fdcanusb: ``hopper servo check`` / ``watch``,
``hopper stop``."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
from conftest import poll_until
from pty_rig import PtyRig

from hopper_cli.main import main as hopper
from services.sim import model as mdl
from shared import messages as m
from shared import topics
from shared.config import load_robot, resolve_robot_path
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings

ROBOT = load_robot(resolve_robot_path("thesis_leg_v2"))


def check(link: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, list[str]]:
    rc = hopper(["servo", "check", "--fdcanusb", str(link), "--timeout", "0.5", *extra])
    out = capsys.readouterr().out.splitlines()
    return rc, out


def disagreements(out: list[str]) -> list[str]:
    return [ln for ln in out if ln.startswith("DISAGREES:")]


def test_check_agrees_with_the_robot_file_and_prints_the_table(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    with PtyRig(ROBOT, tmp_path / "fdcanusb", step=False):
        rc, out = check(tmp_path / "fdcanusb", capsys)
    assert rc == 0, out
    assert any(ln.startswith("hip") and " 9 " in ln and "yes" in ln and "STOPPED" in ln for ln in out), out
    assert any(ln.startswith("knee") and " 1 " in ln and "yes" in ln for ln in out), out
    foot = next(ln for ln in out if ln.startswith("foot:"))
    assert "z +0.0" in foot or "z -0.0" in foot, foot  # the start pose: the foot on the floor
    assert any(ln.startswith("boom: pitch_pos") for ln in out) and out[-1] == "all servos agree with the robot file"


def test_check_reports_a_wrong_servo_id(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig_robot = dataclasses.replace(ROBOT, servos=dataclasses.replace(
        ROBOT.servos, hip=dataclasses.replace(ROBOT.servos.hip, id=8)))  # the servo on the rig is set to id 8
    with PtyRig(rig_robot, tmp_path / "fdcanusb", step=False):
        rc, out = check(tmp_path / "fdcanusb", capsys)
    assert rc == 1
    lines = disagreements(out)
    assert len(lines) == 1, out
    assert "hip: no servo answers at id 9 (servos.hip.id)" in lines[0] and "id 8" in lines[0]


def test_check_reports_swapped_boom_encoders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s = ROBOT.servos
    swapped = dataclasses.replace(ROBOT, servos=dataclasses.replace(
        s, pitch_encoder=dataclasses.replace(s.pitch_encoder, aux=s.yaw_encoder.aux),
        yaw_encoder=dataclasses.replace(s.yaw_encoder, aux=s.pitch_encoder.aux)))
    rig = PtyRig(swapped, tmp_path / "fdcanusb", step=False)
    start = mdl.default_start_pose(ROBOT)  # foot on the floor, the boom turned 0.5 rad along the course
    rig.core.set_pose(dataclasses.replace(start, yaw_rad=start.yaw_rad + 0.5))
    with rig:
        rc, out = check(tmp_path / "fdcanusb", capsys)
    assert rc == 1
    lines = disagreements(out)
    assert len(lines) == 1, out
    assert "the pitch and yaw encoders are swapped" in lines[0]


def test_check_reports_an_injected_fault(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with PtyRig(ROBOT, tmp_path / "fdcanusb", step=False) as rig:
        with rig.lock:
            rig.core.inject_fault(ROBOT.servos.knee.id, 33)
        rc, out = check(tmp_path / "fdcanusb", capsys)
    assert rc == 1
    lines = disagreements(out)
    assert lines == ["DISAGREES: knee (id 1): mode 1 FAULT, fault 33 (motor driver)"], out


def test_check_does_not_clear_the_fault_it_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """check sends queries only: a fault stays latched for the operator to look at."""
    with PtyRig(ROBOT, tmp_path / "fdcanusb", step=False) as rig:
        with rig.lock:
            rig.core.inject_fault(ROBOT.servos.hip.id, 39)
        check(tmp_path / "fdcanusb", capsys)
        rc, out = check(tmp_path / "fdcanusb", capsys)
        mode = rig.core.servos[ROBOT.servos.hip.id].mode
    assert rc == 1 and mode == 1 and any("fault 39 (outside limit)" in ln for ln in disagreements(out))


def test_watch_prints_live_estimates_and_leaves_the_servos_stopped(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    with PtyRig(ROBOT, tmp_path / "fdcanusb") as rig:
        rc = hopper(["servo", "watch", "--fdcanusb", str(tmp_path / "fdcanusb"), "--count", "3", "--rate-hz", "50"])
        modes = [sv.mode for sv in rig.core.servos.values()]
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    rows = [ln for ln in out if ln.startswith("hip ")]
    assert len(rows) == 3 and all("foot x" in r and "NO ANSWER" not in r for r in rows), out
    z = float(rows[-1].split("z ")[1].split()[0])
    assert math.isfinite(z) and abs(z) < 0.03
    assert modes == [0, 0]


def test_stop_publishes_a_stop_request(router: ZenohSettings, capsys: pytest.CaptureFixture[str]) -> None:
    got: list[m.StopRequest] = []
    with Service("listener", router) as svc:
        svc.subscribe(topics.STOP, got.append)
        rc = hopper(["stop", "--connect", router.connect[0], "--reason", "test e-stop", "--repeat", "2"])
        poll_until(lambda: got, 5.0, what="the StopRequest")
    assert rc == 0, capsys.readouterr()
    assert got[0].reason == "test e-stop"


def test_stop_with_nobody_listening_says_so_and_exits_1(router: ZenohSettings,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    rc = hopper(["stop", "--connect", router.connect[0], "--timeout", "0.3"])
    assert rc == 1 and "nobody subscribes" in capsys.readouterr().out
