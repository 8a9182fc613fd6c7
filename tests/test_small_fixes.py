"""Issue 17's smaller breakages: status replies under each service's own key, echo typos, the default
``hopper up`` set (a lockstep sim that advances)."""

from __future__ import annotations

import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hopper_cli.echo import resolve_key
from hopper_cli.main import main as hopper
from hopper_cli.up import DEFAULT_SERVICES
from shared import messages as m
from shared.errors import ConfigError
from shared.runtime import Service, query_status
from shared.zenoh_config import ZenohSettings, open_session


def test_wildcard_status_get_returns_every_service_with_default_consolidation(router: ZenohSettings) -> None:
    """zenoh-cli's ``get -s 'hopper/status/**'`` uses the default consolidation, which keeps one reply per key."""
    names = ["alpha", "beta", "gamma"]
    services = [Service(n, router).__enter__() for n in names]
    try:
        with open_session(router) as session:
            replies = list(session.get("hopper/status/**", timeout=2.0))  # default target and consolidation
            keys = sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
            got = sorted(m.decode(r.ok.payload.to_bytes(), m.ServiceStatus).service for r in replies if r.ok)
            assert {st.service for st in query_status(session, timeout=2.0)} >= set(names)
    finally:
        for svc in services:
            svc.close()
    assert set(names) <= set(got) and len(got) == len(set(got))  # the fixture's router answers too
    assert keys == sorted(f"hopper/status/{n}" for n in got)


def test_echo_typo_is_a_clear_error_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ConfigError, match="did you mean foot_state"):
        resolve_key("foot-state", None)
    with pytest.raises(ConfigError, match="matches no hopper topic"):
        resolve_key("hopper/estimator/foot_stat", None)
    assert resolve_key("foot_state", None) == "hopper/estimator/foot_state"
    assert resolve_key("hopper/**", None) == "hopper/**"
    assert hopper(["echo", "foot-state", "--timeout", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "foot-state" in err and "foot_state" in err and "Traceback" not in err


def test_default_up_set_runs_a_lockstep_sim_that_advances(tmp_path: Path, spawn: Any, free_port: int,
                                                          wait_until: Callable[..., Any]) -> None:
    assert "motor_bridge" in DEFAULT_SERVICES and "sim" in DEFAULT_SERVICES
    ep = f"tcp/127.0.0.1:{free_port}"
    up = spawn("hopper", "up", "--connect", ep, "-o", str(tmp_path / "up.mcap"), "--log-dir", str(tmp_path / "logs"),
               "--timeout", "120", "--insecure")  # an open bus, so that this test can look at it
    wait_until(lambda: "alive" in up.stdout() or up.poll() is not None, timeout=150.0, what="hopper up")
    assert up.poll() is None, up.stderr()

    def sim_tick() -> float:
        with open_session(ZenohSettings(connect=(ep,))) as s:
            return next((st.info.get("tick", 0.0) for st in query_status(s, timeout=1.0) if st.service == "sim"), 0.0)

    assert sim_tick() < 50  # a disarmed bridge holds the lockstep clock (the operator's go comes first)
    assert hopper(["arm", "--connect", ep, "--insecure", "--timeout-s", "90", "--reason", "test"]) == 0
    wait_until(lambda: sim_tick() >= 50, timeout=60.0, what="the lockstep sim to advance 50 ticks")
    up.signal(signal.SIGINT)
    assert up.wait(60.0) == 0, up.stderr()


