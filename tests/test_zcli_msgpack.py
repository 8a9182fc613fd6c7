"""The zenoh-cli msgpack codec plugin (tools/zcli_msgpack): readable output for every hopper message.

zenoh-cli itself is not run here (its scout/network commands multicast); the plugin's functions and
its entry-point declaration are checked directly.
"""

from __future__ import annotations

import importlib.util
import json
import math
import tomllib
from pathlib import Path
from types import ModuleType

import msgpack
import pytest

from shared import messages as m

PLUGIN_DIR = Path(__file__).resolve().parents[1] / "tools" / "zcli_msgpack"


def _plugin() -> ModuleType:
    spec = importlib.util.spec_from_file_location("zcli_msgpack", PLUGIN_DIR / "zcli_msgpack.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PLUGIN = _plugin()


def test_entry_points_name_the_functions() -> None:
    meta = tomllib.loads((PLUGIN_DIR / "pyproject.toml").read_text())["project"]
    assert meta["entry-points"]["zenoh_cli.codecs.decoders"] == {"msgpack": "zcli_msgpack:decode_msgpack"}
    assert meta["entry-points"]["zenoh_cli.codecs.encoders"] == {"msgpack": "zcli_msgpack:encode_msgpack"}
    assert callable(PLUGIN.decode_msgpack) and callable(PLUGIN.encode_msgpack)


def test_decodes_hopper_messages_readably() -> None:
    frame = m.CanFrame(5, 6, "bridge", 0x8001, b"\x01\x02", True, True, False)
    out = json.loads(PLUGIN.decode_msgpack("hopper/can/can0", m.encode(frame)))
    assert out["type"] == "CanFrame" and out["data"] == "0102" and out["stamp_ns"] == 5
    cmd = m.JointCommand(1, 2, m.JointTarget(0.1, 0, 3, 0.3, 0), m.JointTarget(0.2, 0, 3, 0.3, 0), "flight", 4, 9)
    out = json.loads(PLUGIN.decode_msgpack("hopper/controller/command", m.encode(cmd)))
    assert out["hip"]["q_des_rad"] == 0.1 and out["state"] == "flight"


def test_nan_and_odd_payloads_do_not_fail() -> None:
    js = json.loads(PLUGIN.decode_msgpack("k", msgpack.packb({"x": float("nan"), 1: [b"\xff"]})))
    assert math.isnan(js["x"]) and js["1"] == ["ff"]
    assert json.loads(PLUGIN.decode_msgpack("k", b"\xc1\xc1")) == {"undecodable": "c1c1"}
    assert json.loads(PLUGIN.decode_msgpack("k", msgpack.packb(msgpack.ExtType(3, b"ab")))) == {
        "ext": 3, "data": "6162"}


@pytest.mark.parametrize("text", ['{"type": "StopRequest", "v": 1, "stamp_ns": 1, "seq": 2, "reason": "cli"}',
                                  "[1, 2.5, null]"])
def test_encoder_round_trips(text: str) -> None:
    wire = PLUGIN.encode_msgpack("k", text)
    assert json.loads(PLUGIN.decode_msgpack("k", wire)) == json.loads(text)
    if "StopRequest" in text:
        assert m.decode(wire, m.StopRequest).reason == "cli"  # publishable onto the bus
