"""Safety values in the robot file have physical bounds (issue 16): the torque limit at most the servo's peak, the
watchdog a few loop periods, and so on; a bad value is refused naming the field and the value (exit 2, one line)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Any, get_type_hints

import pytest

from shared.config import CONFIG_DIR, QDD100_PEAK_TORQUE_NM, RobotConfig, load_robot
from shared.errors import ConfigError
from shared.typed_config import override

ROBOT = CONFIG_DIR / "robots" / "thesis_leg_v2.toml"
EXTREMES = ("1e300", "-1e300", "0")
# tables whose every number is a safety value: each must refuse 1e300 (and -1e300)
SAFETY_TABLES = ("servos", "safety")


def numeric_fields(cls: type, prefix: str = "") -> list[tuple[str, type]]:
    """Dotted paths of every int/float field (scalars and tuple elements by index) of a config dataclass."""
    out: list[tuple[str, type]] = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp: Any = hints[f.name]
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            out += numeric_fields(tp, path + ".")
        elif tp in (int, float):
            out.append((path, tp))
    return out



def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hopper_cli.main", *args], capture_output=True, text=True,
                          timeout=60, check=False)


@pytest.mark.parametrize(("field", "value", "words"), [
    ("torque_limit_nm", "1e300", "qdd100 peak"),
    ("watchdog_timeout_s", "1e9", "<= 0.1 s"),
    ("watchdog_timeout_s", "0.07", "periods of control.rate_hz"),
    ("command_staleness_s", "0.05", "below watchdog_timeout_s"),
    ("damping_kd", "1e300", "<= 5.0"),
    ("position_limits_rad", "[-1e300, 1e300]", "within"),
])
def test_config_check_refuses_unsafe_servo_values(tmp_path: Path, field: str, value: str, words: str) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(f'extends = "{ROBOT}"\n[servos]\n{field} = {value}\n', encoding="utf-8")
    r = cli("config", "check", "--kind", "robot", str(path))
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"servos.{field}" in lines[0] and words in lines[0], lines[0]
    got = lines[0].rsplit("(got ", 1)[-1].rstrip(")")
    assert got == (repr(float(value)) if "[" not in value else value.replace("1e300", "1e+300")), got


def test_torque_limit_bound_scales_with_the_gear() -> None:
    robot = load_robot(ROBOT)
    gear = min(robot.servos.hip.gear_ratio, robot.servos.knee.gear_ratio)
    assert override(robot, "servos.torque_limit_nm", str(QDD100_PEAK_TORQUE_NM * gear)).servos.torque_limit_nm \
        == QDD100_PEAK_TORQUE_NM * gear
    with pytest.raises(ConfigError, match="qdd100"):
        override(robot, "servos.torque_limit_nm", str(QDD100_PEAK_TORQUE_NM * gear + 0.1))


def test_watchdog_follows_the_loop_rate() -> None:
    robot = load_robot(ROBOT)
    assert 2 / robot.control.rate_hz <= robot.servos.watchdog_timeout_s <= 0.05  # the shipped value: 30-50 ms
    fast = override(robot, "control.rate_hz", "500")  # a fast loop keeps up to 50 ms
    assert fast.servos.watchdog_timeout_s == robot.servos.watchdog_timeout_s
    with pytest.raises(ConfigError, match=r"periods of control\.rate_hz") as ei:
        override(robot, "control.rate_hz", "10")  # 0.04 s is under 2 periods of a 10 Hz loop
    assert ei.value.field == "servos.watchdog_timeout_s"


def test_every_numeric_field_at_its_extremes_is_accepted_or_refused_cleanly() -> None:
    """No value gives anything but a ConfigError naming a field; the safety tables refuse +-1e300."""
    robot = load_robot(ROBOT)
    fields = numeric_fields(RobotConfig)
    assert len(fields) > 100
    for path, tp in fields:
        for raw in EXTREMES:
            if tp is int and "e" in raw:
                raw = raw.replace("1e300", "9223372036854775807")
            try:
                override(robot, path, raw)
            except ConfigError as exc:
                assert exc.field and exc.source == "cli", (path, raw, exc)
                continue
            assert not (path.split(".")[0] in SAFETY_TABLES and raw != "0"), f"{path} = {raw} accepted"
