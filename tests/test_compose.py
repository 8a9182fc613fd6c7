"""compose.yaml (no docker here): every command is a console script of this package whose arguments parse,
and every service connects to the endpoint the router listens on."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from hopper_cli.procs import SCRIPTS
from shared.security import DEFAULT_TLS_HOSTS, Security
from shared.zenoh_config import ZenohSettings

REPO = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((REPO / "compose.yaml").read_text(encoding="utf-8"))
SERVICES: dict[str, dict[str, Any]] = COMPOSE["services"]
PYPROJECT_SCRIPTS: dict[str, str] = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def _flag(command: list[str], flag: str) -> list[str]:
    return [command[i + 1] for i, a in enumerate(command[:-1]) if a == flag]


def _router_listen() -> str:
    (listen,) = _flag(SERVICES["router"]["command"], "--listen")
    return listen


def test_one_service_per_process_plus_router() -> None:
    assert set(SERVICES) == set(SCRIPTS)  # the names double as liveliness names (hopper up uses the same)
    for name, svc in SERVICES.items():
        assert isinstance(svc["command"], list) and svc["command"], name
        assert svc["command"][0] == SCRIPTS[name], name


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_command_is_a_console_script_of_this_package(name: str) -> None:
    script = SERVICES[name]["command"][0]
    assert script in PYPROJECT_SCRIPTS, f"{script} is not in [project.scripts]"
    installed = {ep.name: ep.value for ep in importlib.metadata.distribution("hopper").entry_points
                 if ep.group == "console_scripts"}
    assert installed.get(script) == PYPROJECT_SCRIPTS[script], "reinstall: pip install -e ."


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_command_arguments_parse(name: str) -> None:
    """The entry point resolves and accepts the compose arguments (skipped while the service is unwritten)."""
    command = SERVICES[name]["command"]
    module_name, _, func = PYPROJECT_SCRIPTS[command[0]].partition(":")
    if importlib.util.find_spec(module_name) is None:
        pytest.skip(f"{module_name} is not written yet")
    module = importlib.import_module(module_name)
    assert callable(getattr(module, func))
    build = getattr(module, "build_parser", None)
    if build is None:
        pytest.skip(f"{module_name} has no build_parser(parser) to check the arguments with")
    parser = argparse.ArgumentParser(prog=command[0], exit_on_error=False)
    built = build(parser)
    args = (built or parser).parse_args(command[1:])
    assert args is not None


def test_endpoints_agree() -> None:
    listen = _router_listen()
    proto, _, addr = listen.partition("/")
    host, _, port = addr.rpartition(":")
    assert proto == "tls" and host == "0.0.0.0" and port.isdigit()  # between containers: TLS (docs/security.md)
    sec = Security(Path("/run/secrets"))
    ZenohSettings(mode="router", connect=(), listen=(listen,), security=sec, user="router")  # a valid router config
    expected = f"tls/router:{port}"
    for name, svc in SERVICES.items():
        if name == "router":
            continue
        assert _flag(svc["command"], "--connect") == [expected], name
        assert "--listen" not in svc["command"] and "--mode" not in svc["command"], name
        assert "router" in svc.get("depends_on", []), name
        ZenohSettings(connect=(expected,), security=sec, user=name)
    assert "router" in DEFAULT_TLS_HOSTS  # the name the services dial is in the router's certificate


def test_each_service_gets_only_its_own_credentials() -> None:
    """Every container logs in as its own role with its own password; only the router holds the dictionary."""
    files = {name: spec["file"] for name, spec in COMPOSE["secrets"].items()}
    assert all(f.startswith("${HOPPER_SECURITY_DIR:?") for f in files.values())  # from outside the repo
    for name, svc in SERVICES.items():
        env = svc["environment"]
        assert env["HOPPER_SECURITY_DIR"] == "/run/secrets" and env["HOPPER_ZENOH_USER"] == name, name
        targets = {s["target"]: files[s["source"]].rsplit("/", 1)[1] for s in svc["secrets"]}
        assert all(target == f for target, f in targets.items()), name  # as hopper security init names them
        want = {f"{name}.password", "ca.pem"} | ({"router.users", "router.key", "router.pem"} if name == "router"
                                                  else set())
        assert set(targets) == want, name



def test_nothing_scouts_or_uses_host_network() -> None:
    for name, svc in SERVICES.items():
        assert not any("scout" in a or "multicast" in a or "udp/" in a for a in svc["command"]), name
        assert svc.get("network_mode") != "host", name
        assert "ZENOH_CONFIG" not in str(svc.get("environment", "")), name
