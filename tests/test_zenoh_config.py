"""No zenoh config the project builds can scout by multicast/gossip or default to a non-loopback endpoint."""

from __future__ import annotations

import argparse
import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.errors import ConfigError
from shared.zenoh_config import (
    DEFAULT_ENDPOINT,
    ZenohSettings,
    add_zenoh_args,
    config_dict,
    is_loopback,
    make_config,
    scouting_off,
    settings_from_args,
)

HOSTS = st.sampled_from(["127.0.0.1", "127.0.0.2", "localhost", "[::1]", "0.0.0.0", "192.0.2.2", "router", ""])
PORTS = st.integers(min_value=0, max_value=70000).map(str) | st.just("") | st.text(max_size=5)
PROTOS = st.sampled_from(["tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "serial", ""])
ENDPOINTS = st.builds(lambda p, h, port, sep: f"{p}/{h}{sep}{port}", PROTOS, HOSTS, PORTS, st.sampled_from([":", ""]))
EXTRA_PATHS = st.sampled_from([
    "scouting/multicast/enabled", "/scouting/multicast/enabled", "//scouting/gossip/enabled",
    "scouting/multicast/address", "Scouting/multicast/enabled", "scouting", "", "/", "mode", "connect/endpoints",
    "listen/endpoints", "/listen/endpoints", "transport/unicast/lowlatency", "timestamping/enabled",
    "transport/link/tx/queue/size/real_time", "adminspace/enabled", "no/such/key",
])
EXTRA_VALUES = st.sampled_from(["true", "false", "16", '"peer"', '["udp/224.0.0.224:7446"]', '["tcp/0.0.0.0:7447"]',
                                '{"multicast": {"enabled": true}}', "{", ""])


def _assert_safe(cfg_json: dict[str, object] | None, settings_: ZenohSettings) -> None:
    cfg = make_config(settings_)
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("scouting/gossip/enabled") == "false"
    assert json.loads(cfg.get_json("mode")) == settings_.mode
    assert json.loads(cfg.get_json("connect/endpoints")) == list(settings_.connect)
    assert json.loads(cfg.get_json("listen/endpoints")) == list(settings_.listen)
    if cfg_json is not None:
        scouting = cfg_json["scouting"]
        assert isinstance(scouting, dict)
        assert scouting["multicast"] == {"enabled": False} and scouting["gossip"] == {"enabled": False}


@settings(max_examples=400, deadline=None)
@given(mode=st.sampled_from(["client", "peer", "router", "bogus"]),
       connect=st.lists(ENDPOINTS, max_size=3), listen=st.lists(ENDPOINTS, max_size=3),
       extra=st.lists(st.tuples(EXTRA_PATHS, EXTRA_VALUES), max_size=3),
       namespace=st.none() | st.sampled_from(["leg1", "", "a/b", "*", "ok"]))
def test_no_built_config_scouts(mode: str, connect: list[str], listen: list[str],
                                extra: list[tuple[str, str]], namespace: str | None) -> None:
    """Whatever the inputs, either a ConfigError or a config with both scouting kinds off and the asked endpoints."""
    try:
        s = ZenohSettings(mode=mode, connect=tuple(connect), listen=tuple(listen),  # type: ignore[arg-type]
                          namespace=namespace, extra=tuple(extra))
        _assert_safe(config_dict(s), s)
    except ConfigError as exc:
        assert exc.field.startswith("zenoh.")


@pytest.mark.parametrize("path", ["scouting/multicast/enabled", "/scouting/multicast/enabled",
                                  "//scouting/gossip/enabled", "scouting", "mode", "/connect/endpoints",
                                  "listen/endpoints"])
def test_extras_cannot_touch_scouting_mode_or_endpoints(path: str) -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.extra"):
        make_config(ZenohSettings(extra=((path, "true"),)))


def test_harmless_extra_is_applied() -> None:
    cfg = make_config(ZenohSettings(extra=(("transport/unicast/lowlatency", "true"),)))
    assert cfg.get_json("transport/unicast/lowlatency") == "true"


def test_unknown_extra_key_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="rejected by zenoh"):
        make_config(ZenohSettings(extra=(("no/such/key", "1"),)))


@pytest.mark.parametrize("ep", ["udp/224.0.0.224:7446", "tcp/127.0.0.1", "127.0.0.1:7447", "tcp/", "serial/ttyS0"])
def test_bad_endpoints_rejected(ep: str) -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.connect"):
        ZenohSettings(connect=(ep,))


def test_every_default_is_loopback() -> None:
    defaults = [ZenohSettings(), ZenohSettings.client(), ZenohSettings.router(), ZenohSettings(mode="peer"),
                ZenohSettings.client(17000), ZenohSettings.router(17000)]
    for s in defaults:
        for ep in (*s.connect, *s.listen):
            assert is_loopback(ep), ep
        _assert_safe(None, s)
    assert is_loopback(DEFAULT_ENDPOINT)


@pytest.mark.parametrize("mode", ["client", "peer", "router"])
def test_cli_defaults_are_loopback(mode: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HOPPER_ZENOH_CONNECT", raising=False)
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser, default_mode=mode)  # type: ignore[arg-type]
    s = settings_from_args(parser.parse_args([]))
    assert s.mode == mode
    assert s.connect or s.listen
    for ep in (*s.connect, *s.listen):
        assert is_loopback(ep), ep
    _assert_safe(config_dict(s), s)


def test_cli_endpoint_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOPPER_ZENOH_CONNECT", "tcp/127.0.0.1:17001")
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    assert settings_from_args(parser.parse_args([])).connect == ("tcp/127.0.0.1:17001",)
    s = settings_from_args(parser.parse_args(["--connect", "tcp/127.0.0.1:17002", "--namespace", "leg2"]))
    assert s.connect == ("tcp/127.0.0.1:17002",) and s.namespace == "leg2"


@pytest.mark.parametrize(("ep", "loop"), [("tcp/127.0.0.1:1", True), ("tcp/localhost:1", True), ("tcp/[::1]:1", True),
                                          ("tcp/0.0.0.0:1", False), ("tcp/192.0.2.2:1", False),
                                          ("tcp/router:7447", False), ("unixsock-stream//tmp/z.sock", True)])
def test_is_loopback(ep: str, loop: bool) -> None:
    assert is_loopback(ep) is loop


def test_a_tool_changed_config_is_opened_with_scouting_off() -> None:
    """``open_config`` (a benchmark's mTLS variant of a built config): whatever the dict says, no multicast and no
    gossip; the rest of it, scouting delay included, kept."""
    built = config_dict(ZenohSettings(mode="router", connect=(), listen=("tcp/127.0.0.1:7447",)))
    changed = {**built, "scouting": {"delay": 0, "multicast": {"enabled": True, "address": "224.0.0.224:7446"},
                                     "gossip": {"enabled": True}}}
    out = scouting_off(changed)
    assert out["scouting"] == {"delay": 0, "multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert {k: v for k, v in out.items() if k != "scouting"} == {k: v for k, v in built.items() if k != "scouting"}
    assert changed["scouting"]["multicast"]["enabled"] is True  # the caller's dict is not changed
