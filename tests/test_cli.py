"""The ``hopper`` CLI: every subcommand and console script has --help; user errors exit 2 with one line and no
traceback; ``up``, ``status`` and ``echo`` work against a real router."""

from __future__ import annotations

import importlib
import importlib.util
import signal
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hopper_cli.main import COMMANDS
from hopper_cli.main import main as hopper_main
from shared import messages as m
from shared import topics as t
from shared.errors import HopperError
from shared.mcap_io import read_log
from shared.runtime import Service, alive_services, query_status
from shared.security import Security
from shared.zenoh_config import ZenohSettings, open_session

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCRIPTS: dict[str, str] = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def _skip_unwritten(module: str) -> None:
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not written yet")


def _exit_code(fn: Callable[[], int]) -> int:
    try:
        return fn()
    except SystemExit as exc:  # argparse's --help and usage errors
        return int(exc.code or 0)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_subcommand_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    _skip_unwritten(COMMANDS[command][0])
    assert _exit_code(lambda: hopper_main([command, "--help"])) == 0
    assert f"usage: hopper {command}" in capsys.readouterr().out


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_console_script_help(script: str, capsys: pytest.CaptureFixture[str]) -> None:
    module, _, func = SCRIPTS[script].partition(":")
    _skip_unwritten(module)
    main = getattr(importlib.import_module(module), func)
    assert _exit_code(lambda: main(["--help"])) == 0
    assert "usage:" in capsys.readouterr().out


def test_top_level_help_as_a_process() -> None:
    res = subprocess.run([str(BIN / "hopper"), "--help"], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0 and all(name in res.stdout for name in COMMANDS)
    res = subprocess.run([str(BIN / "hopper")], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 2


USER_ERRORS: list[tuple[str, list[str], str]] = [
    ("unknown-command", ["nosuch"], "unknown command"),
    ("unknown-flag", ["record", "--bogus-flag"], "unrecognized arguments"),
    ("record-bad-folder", ["record", "-o", "/nonexistent/dir/x.mcap"], "folder does not exist"),
    ("record-flush-interval", ["record", "--flush-interval", "5"], "--flush-interval"),
    ("record-bad-key", ["record", "--key", "a//b"], "--key"),
    ("echo-bad-key", ["echo", "a//b"], "KEY"),
    ("echo-count-zero", ["echo", "joint_state", "--count", "0"], "--count"),
    ("echo-no-router", ["echo", "hopper/**", "--connect", "tcp/127.0.0.1:1", "--timeout", "1"], "cannot open"),
    ("status-bad-endpoint", ["status", "--connect", "bogus"], "zenoh.connect"),
    ("status-no-router", ["status", "--connect", "tcp/127.0.0.1:1"], "cannot open"),
    ("up-unknown-service", ["up", "router", "nosuch"], "unknown service"),
    ("up-bad-args", ["up", "router", "--args", "planner=--x"], "--args"),
    ("log-missing-action", ["log"], "required"),
    ("log-repair-missing", ["log", "repair", "/nonexistent.mcap"], "no such file"),
    ("config-missing-file", ["config", "check", "/nonexistent.toml"], "cannot read"),
    ("router-udp", ["router", "--listen", "udp/127.0.0.1:7447"], "zenoh.listen"),
]


@pytest.mark.parametrize(("case", "argv", "needle"), USER_ERRORS, ids=[c[0] for c in USER_ERRORS])
def test_user_errors_exit_2_with_one_line(case: str, argv: list[str], needle: str) -> None:
    res = subprocess.run([str(BIN / "hopper"), *argv], capture_output=True, text=True, timeout=60, check=False,
                         stdin=subprocess.DEVNULL)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("hopper") and needle in lines[0] and "Traceback" not in res.stderr


def test_log_info_on_a_truncated_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    assert hopper_main(["log", "info", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hopper log repair" in err[0]


# ------------------------------------------------------------------------------------------ live commands
def _recorded(session: Any) -> float:
    return next((s.info.get("recorded", 0.0) for s in query_status(session) if s.service == "recorder"), -1.0)


def test_up_starts_waits_and_stops_on_sigint(tmp_path: Path, spawn: Any, free_port: int,
                                            wait_until: Callable[..., Any]) -> None:
    ep = f"tcp/127.0.0.1:{free_port}"
    out = tmp_path / "up.mcap"
    sec = tmp_path / "security"  # hopper up makes the bus credentials there (the default is ~/.config/hopper)
    up = spawn("hopper", "up", "router", "recorder", "--connect", ep, "-o", str(out), "--log-dir",
               str(tmp_path / "logs"), "--timeout", "60", "--security-dir", str(sec))
    wait_until(lambda: "alive" in up.stdout() or up.poll() is not None, timeout=90.0, what="hopper up")
    assert up.poll() is None, up.stderr()
    assert "made bus credentials" in up.stdout()
    with pytest.raises(HopperError):  # a secure bus by default: no login, no session
        open_session(ZenohSettings(connect=(ep,), security=None))
    with Service("probe", ZenohSettings(connect=(ep,), security=Security(sec))) as probe, \
            Service("sim", ZenohSettings(connect=(ep,), security=Security(sec))) as sim:  # only the sim ticks
        wait_until(lambda: {"router", "recorder"} <= alive_services(probe.session), timeout=20.0,
                   what="the router's and the recorder's liveliness tokens")
        pub = sim.publisher(t.SIM_TICK)
        wait_until(pub.has_subscribers, timeout=20.0, what="the recorder's subscription")
        pub.put(m.SimTick(1, 0, 1, 2_000_000))
        wait_until(lambda: _recorded(probe.session) >= 1, timeout=20.0, what="the tick recorded")
    up.signal(signal.SIGINT)
    assert up.wait(30.0) == 0, up.stderr()
    assert "all stopped" in up.stdout()
    assert [r.msg for r in read_log(out)] == [m.SimTick(1, 0, 1, 2_000_000)]
    assert (tmp_path / "logs" / "recorder.log").exists()


def test_up_reports_a_service_that_dies(tmp_path: Path, spawn: Any, free_port: int) -> None:
    up = spawn("hopper", "up", "router", "recorder", "--connect", f"tcp/127.0.0.1:{free_port}",
               "-o", str(tmp_path / "missing" / "x.mcap"), "--log-dir", str(tmp_path / "logs"), "--timeout", "60",
               "--security-dir", str(tmp_path / "security"))
    assert up.wait(90.0) == 2
    lines = up.stderr().strip().splitlines()
    assert len(lines) == 1 and "recorder exited with code 2" in lines[0], up.stderr()
    assert "folder does not exist" in lines[0], lines[0]  # the reason itself, on the terminal (issue 17)
    assert "folder does not exist" in (tmp_path / "logs" / "recorder.log").read_text()


def test_echo_prints_decoded_and_undecodable(router: ZenohSettings, spawn: Any,
                                             wait_until: Callable[..., Any]) -> None:
    echo = spawn("hopper", "echo", "sim_tick", "--count", "3", "--timeout", "60", "--connect", router.connect[0])
    with Service("ticker", router) as svc:
        pub = svc.publisher(t.SIM_TICK)
        wait_until(lambda: pub.has_subscribers() or echo.poll() is not None, timeout=60.0, what="echo's subscription")
        pub.put(m.SimTick(10, 0, 7, 14_000_000))
        pub.put_raw(b"\x00junk")
        pub.put(m.SimTick(11, 1, 8, 16_000_000))
        assert echo.wait(30.0) == 0, echo.stderr()
    lines = echo.stdout().strip().splitlines()
    assert len(lines) == 3
    assert lines[0].startswith(t.SIM_TICK.key() + " {") and '"tick": 7' in lines[0]
    assert "!undecodable" in lines[1] and '"tick": 8' in lines[2]


def test_echo_timeout_without_count_reached_exits_1(router: ZenohSettings, capsys: pytest.CaptureFixture[str]) -> None:
    assert hopper_main(["echo", "hopper/nothing/**", "--count", "1", "--timeout", "0.3",
                        "--connect", router.connect[0]]) == 1
    assert "got 0 of 1" in capsys.readouterr().err
