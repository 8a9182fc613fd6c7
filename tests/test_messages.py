"""Wire schemas: every message type round-trips; malformed payloads raise DecodeError and nothing else."""

from __future__ import annotations

import dataclasses
import math
import random
from typing import Any, get_args, get_origin, get_type_hints

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import messages as m
from shared.errors import DecodeError

TYPES = sorted(m.MESSAGE_TYPES.items())
FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
INT64 = st.integers(min_value=-(1 << 63), max_value=(1 << 63) - 1)


def _field_strategy(tp: Any, nan_ok: bool) -> st.SearchStrategy[Any]:
    """A hypothesis strategy for one message field, from its annotation."""
    origin = get_origin(tp)
    if tp is float:
        return st.floats(width=64) if nan_ok else FINITE
    if tp is int:
        return INT64
    if tp is bool:
        return st.booleans()
    if tp is str:
        return st.text(max_size=40)
    if tp is bytes:
        return st.binary(max_size=64)
    if origin is tuple and get_args(tp)[0] is float:
        return st.lists(FINITE, max_size=8).map(tuple)
    if origin is tuple:
        return st.lists(message_strategy(get_args(tp)[0]), max_size=4).map(tuple)
    if origin is dict:
        return st.dictionaries(st.text(max_size=12), FINITE, max_size=5)
    return message_strategy(tp)


def message_strategy(cls: type) -> st.SearchStrategy[Any]:
    """Any valid instance of a message (or nested part) class."""
    hints = get_type_hints(cls)
    fields = {f.name: _field_strategy(hints[f.name], bool(f.metadata.get("nan"))) for f in dataclasses.fields(cls)}
    return st.fixed_dictionaries(fields).map(lambda kw: cls(**kw))


def example(cls: type) -> Any:
    """A deterministic valid instance: zeros, short strings, one nested part per array."""
    hints = get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        origin = get_origin(tp)
        if tp is float:
            kwargs[f.name] = 0.5
        elif tp is int:
            kwargs[f.name] = 3
        elif tp is bool:
            kwargs[f.name] = True
        elif tp is str:
            kwargs[f.name] = "x"
        elif tp is bytes:
            kwargs[f.name] = b"\x01\x02"
        elif origin is tuple and get_args(tp)[0] is float:
            kwargs[f.name] = (1.0, 2.0)
        elif origin is tuple:
            kwargs[f.name] = (example(get_args(tp)[0]),)
        elif origin is dict:
            kwargs[f.name] = {"a": 1.0}
        else:
            kwargs[f.name] = example(tp)
    return cls(**kwargs)


def _has_nan(obj: Any) -> bool:
    if isinstance(obj, float):
        return math.isnan(obj)
    if dataclasses.is_dataclass(obj):
        return any(_has_nan(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    if isinstance(obj, (tuple, list)):
        return any(_has_nan(x) for x in obj)
    if isinstance(obj, dict):
        return any(_has_nan(x) for x in obj.values())
    return False


# ------------------------------------------------------------------------------------------ round trip
@pytest.mark.parametrize(("name", "cls"), TYPES, ids=[n for n, _ in TYPES])
def test_example_round_trips(name: str, cls: type[m.Message]) -> None:
    msg = example(cls)
    wire = m.encode(msg)
    back = m.decode(wire, cls)
    assert back == msg
    assert type(back) is cls
    assert m.decode(wire) == msg
    raw = msgpack.unpackb(wire)
    assert raw["type"] == name and raw["v"] == m.SCHEMA_VERSION
    assert {"stamp_ns", "seq"} <= set(raw)
    assert m.from_dict(m.to_dict(msg), cls) == msg


@pytest.mark.parametrize(("name", "cls"), TYPES, ids=[n for n, _ in TYPES])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_instances_round_trip(name: str, cls: type[m.Message], data: st.DataObject) -> None:
    msg = data.draw(message_strategy(cls))
    wire = m.encode(msg)
    back = m.decode(wire, cls)
    assert m.encode(back) == wire  # byte-identical (also for NaN-allowed fields)
    if not _has_nan(msg):
        assert back == msg


def test_nan_allowed_only_where_declared() -> None:
    js = dataclasses.replace(example(m.JointState), hip_pos_rad=float("nan"), knee_vel_radps=float("inf"))
    back = m.decode(m.encode(js), m.JointState)
    assert math.isnan(back.hip_pos_rad) and back.knee_vel_radps == math.inf


def test_integer_range_limits_decode() -> None:
    for tick in (-(1 << 63), (1 << 64) - 1):
        assert m.decode(m.encode(dataclasses.replace(example(m.SimTick), tick=tick)), m.SimTick).tick == tick


def test_a_field_with_a_default_may_be_missing_but_not_mistyped() -> None:
    """Plan.request_id came later: an older log's Plan (no such key) decodes with -1; a wrong type still fails."""
    plan = dataclasses.replace(example(m.Plan), request_id=5)
    old = m.to_dict(plan)
    del old["request_id"]
    assert m.decode(msgpack.packb(old, use_bin_type=True), m.Plan) == dataclasses.replace(plan, request_id=-1)
    assert m.decode(m.encode(plan), m.Plan).request_id == 5
    with pytest.raises(DecodeError) as ei:
        m.decode(msgpack.packb({**old, "request_id": "5"}, use_bin_type=True), m.Plan)
    assert ei.value.field == "request_id"
    required = m.to_dict(plan)
    del required["plan_id"]
    with pytest.raises(DecodeError) as ei:
        m.decode(msgpack.packb(required, use_bin_type=True), m.Plan)
    assert ei.value.field == "plan_id"


def test_expected_type_mismatch_is_decode_error() -> None:
    with pytest.raises(DecodeError) as ei:
        m.decode(m.encode(example(m.StopRequest)), m.JointState)
    assert ei.value.field == "type"


# ------------------------------------------------------------------------------------------ malformed corpus
def _wire(cls: type[m.Message], **changes: Any) -> dict[str, Any]:
    d = m.to_dict(example(cls))
    d.update(changes)
    return d


def _without(cls: type[m.Message], name: str) -> dict[str, Any]:
    d = m.to_dict(example(cls))
    del d[name]
    return d


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _malformed() -> list[tuple[str, bytes, str | None]]:
    """(case id, payload, field the error must name or None)."""
    cases: list[tuple[str, bytes, str | None]] = []
    rng = random.Random(1234)
    for name, cls in TYPES:
        wire = m.encode(example(cls))
        for cut in (1, len(wire) // 2, len(wire) - 1):
            cases.append((f"truncated-{name}-{cut}", wire[:cut], "<payload>"))
        first = dataclasses.fields(cls)[2].name  # first field after stamp_ns, seq
        cases.append((f"missing-{name}-{first}", _pack(_without(cls, first)), first))
        cases.append((f"missing-{name}-stamp", _pack(_without(cls, "stamp_ns")), "stamp_ns"))
        cases.append((f"extra-{name}", _pack(_wire(cls, bogus=1)), "bogus"))
        cases.append((f"wrongtype-{name}-seq", _pack(_wire(cls, seq="7")), "seq"))
        cases.append((f"wrongtype-{name}-{first}", _pack(_wire(cls, **{first: {"nested": [1]}})), first))
        cases.append((f"oldversion-{name}", _pack(_wire(cls, v=m.SCHEMA_VERSION + 1)), "v"))
    for i in range(20):
        cases.append((f"random-{i}", bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200))), None))
    cases += [
        ("empty", b"", "<payload>"),
        ("nil", _pack(None), "<payload>"),
        ("int", _pack(5), "<payload>"),
        ("list", _pack([1, 2, 3]), "<payload>"),
        ("str", _pack("JointState"), "<payload>"),
        ("unknown-type", _pack(_wire(m.StopRequest, type="Bogus")), "type"),
        ("type-not-str", _pack(_wire(m.StopRequest, type=7)), "type"),
        ("no-type", _pack({"v": 1, "stamp_ns": 1, "seq": 1}), "type"),
        ("version-bool", _pack(_wire(m.StopRequest, v=True)), "v"),
        ("version-missing", _pack({k: v for k, v in _wire(m.StopRequest).items() if k != "v"}), "v"),
        ("trailing-bytes", m.encode(example(m.StopRequest)) + b"\x00", "<payload>"),
        ("huge-array-top", _pack(list(range(100_000))), "<payload>"),
        ("huge-jumps", _pack(_wire(m.Plan, jumps=[m.to_dict(example(m.Plan))["jumps"][0]] * 5000)), "<payload>"),
        ("huge-string", _pack(_wire(m.StopRequest, reason="x" * 100_000)), "<payload>"),
        ("huge-bytes", _pack(_wire(m.CanFrame, data=b"\0" * (2 << 20))), "<payload>"),
        ("huge-map", _pack(_wire(m.ControllerEvent, values={f"k{i}": 1.0 for i in range(5000)})), "<payload>"),
        ("deep-nesting", b"\x91" * 5000 + b"\xc0", "<payload>"),
        ("ext-type", _pack(msgpack.ExtType(5, b"abc")), "<payload>"),
        ("nan-simtruth", _pack(_wire(m.SimTruth, foot_x_m=float("nan"))), "foot_x_m"),
        ("inf-simtruth", _pack(_wire(m.SimTruth, foot_z_m=float("-inf"))), "foot_z_m"),
        ("nan-nested", _pack(_wire(m.JointCommand, hip=dict(m.to_dict(example(m.JointCommand))["hip"],
                                                                 kp_nm_per_rad=float("nan")))), "hip.kp_nm_per_rad"),
        ("nan-in-dict", _pack(_wire(m.ControllerEvent, values={"r": float("inf")})), "values.r"),
        ("bool-for-int", _pack(_wire(m.SimTick, tick=True)), "tick"),
        ("int-for-bool", _pack(_wire(m.SimTruth, contact=1)), "contact"),
        ("str-for-bytes", _pack(_wire(m.CanFrame, data="0102")), "data"),
        ("bytes-for-str", _pack(_wire(m.StopRequest, reason=b"x")), "reason"),
        ("float-for-int", _pack(_wire(m.SimTick, tick=1.5)), "tick"),
        ("list-for-part", _pack(_wire(m.JointCommand, hip=[1, 2, 3, 4, 5])), "hip"),
        ("part-missing-field", _pack(_wire(m.JointCommand, hip={"q_des_rad": 0.0})), "hip.qd_des_radps"),
        ("part-extra-field", _pack(_wire(m.JointCommand, hip=dict(m.to_dict(example(m.JointCommand))["hip"],
                                                                      z=1.0))), "hip.z"),
        ("jumps-not-array", _pack(_wire(m.Plan, jumps={"a": 1})), "jumps"),
        ("jump-not-map", _pack(_wire(m.Plan, jumps=[1.0])), "jumps[0]"),
        ("dict-int-key", _pack(_wire(m.ControllerEvent, values={1: 1.0})), "values.<key>"),
        ("dict-str-value", _pack(_wire(m.ServiceStatus, received={"a": "b"})), "received.a"),
        ("unhashable-key", b"\x81\x91\x01\x01", "<payload>"),
        ("non-str-top-key", _pack({1: 2, "type": "StopRequest"}), "v"),
    ]
    return cases


MALFORMED = _malformed()


def test_corpus_is_large() -> None:
    assert len(MALFORMED) >= 50
    assert len({c[0] for c in MALFORMED}) == len(MALFORMED)


@pytest.mark.parametrize(("case", "payload", "field"), MALFORMED, ids=[c[0] for c in MALFORMED])
def test_malformed_raises_decode_error_naming_field(case: str, payload: bytes, field: str | None) -> None:
    with pytest.raises(DecodeError) as ei:
        m.decode(payload)
    if field is not None:
        named = ei.value.field
        assert named == field or named.startswith((f"{field}.", f"{field}[")), str(ei.value)
        assert field in str(ei.value)


# ------------------------------------------------------------------------------------------ fuzzing
def _decode_or_typed_error(payload: bytes) -> None:
    _same_outcome(payload)  # and the fast codec decides as the reference codec does (below)
    try:
        msg = m.decode(payload)
    except DecodeError:
        return
    assert isinstance(msg, m.Message)  # the rare valid payload must be a real message


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_random_bytes_only_raise_decode_error(payload: bytes) -> None:
    _decode_or_typed_error(payload)


MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | INT64 | st.floats() | st.text(max_size=10) | st.binary(max_size=10),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8) | INT64, kids, max_size=4),
    max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(name=st.sampled_from([n for n, _ in TYPES]), data=st.data())
def test_envelopes_with_junk_fields_only_raise_decode_error(name: str, data: st.DataObject) -> None:
    d = m.to_dict(example(m.MESSAGE_TYPES[name]))
    keys = sorted(d)
    for key in data.draw(st.lists(st.sampled_from(keys), max_size=3, unique=True)):
        d[key] = data.draw(MSGPACK_VALUES)
    if data.draw(st.booleans()):  # and maybe one key missing
        del d[data.draw(st.sampled_from(keys))]
    if data.draw(st.booleans()):
        d[data.draw(st.text(max_size=8))] = data.draw(MSGPACK_VALUES)
    _decode_or_typed_error(_pack(d))


@settings(max_examples=300, deadline=None)
@given(name=st.sampled_from([n for n, _ in TYPES]), data=st.data())
def test_bit_flipped_payloads_only_raise_decode_error(name: str, data: st.DataObject) -> None:
    wire = bytearray(m.encode(example(m.MESSAGE_TYPES[name])))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(wire) - 1))
        wire[i] = data.draw(st.integers(0, 255))
    _decode_or_typed_error(bytes(wire))


# ----------------------------------------------------------------------------------------- fast codec = reference codec
def _outcome(fn: Any, payload: bytes) -> tuple[str, Any]:
    try:
        return "ok", fn(payload)
    except DecodeError as exc:
        return "error", exc.field


def _same_outcome(payload: bytes) -> None:
    """The msgspec codec accepts exactly what the reference codec accepts, builds the same message (same
    bytes again) and names the same field when it rejects."""
    new, ref = _outcome(m.decode, payload), _outcome(m.reference_decode, payload)
    assert new[0] == ref[0], (new, ref)
    if new[0] == "ok":
        assert type(new[1]) is type(ref[1])
        assert m.encode(new[1]) == m.reference_encode(ref[1])
    else:
        assert new[1] == ref[1]


@pytest.mark.parametrize(("name", "cls"), TYPES, ids=[n for n, _ in TYPES])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_encode_gives_the_reference_bytes(name: str, cls: type[m.Message], data: st.DataObject) -> None:
    msg = data.draw(message_strategy(cls))
    assert m.encode(msg) == m.reference_encode(msg) == msgpack.packb(m.to_dict(msg), use_bin_type=True)


def test_encode_takes_float_subclasses_as_plain_msgpack_does() -> None:
    class F(float):
        pass

    msg = dataclasses.replace(example(m.SimTruth), foot_x_m=F(0.25))
    assert m.encode(msg) == m.reference_encode(msg)
    assert m.decode(m.encode(msg), m.SimTruth).foot_x_m == 0.25
    with pytest.raises(TypeError):
        m.encode(dataclasses.replace(example(m.SimTruth), foot_x_m=object()))  # type: ignore[arg-type]


@pytest.mark.parametrize(("case", "payload", "field"), MALFORMED, ids=[c[0] for c in MALFORMED])
def test_malformed_corpus_same_as_reference(case: str, payload: bytes, field: str | None) -> None:
    _same_outcome(payload)


def test_edge_values_same_as_reference() -> None:
    """Ints where floats go, floats where ints go, duplicate keys, keys in another order, float32."""
    st_wire = _wire(m.SimTruth)
    for payload in (
        _pack(_wire(m.SimTruth, foot_x_m=3)),  # int for float: accepted as 3.0
        _pack(_wire(m.SimTruth, foot_x_m=(1 << 64) - 1)),
        _pack(_wire(m.SimTick, tick=1.0)),  # float for int: rejected
        _pack(_wire(m.SimTick, tick=-(1 << 63))),
        _pack(dict(reversed(list(st_wire.items())))),  # another key order
        msgpack.packb(st_wire, use_single_float=True),  # float32 on the wire
        _pack(_wire(m.JointState, hip_pos_rad=float("nan"))),
        _pack(_wire(m.ControllerEvent, values={"a": 1, "b": float("-inf")})),
        _pack(_wire(m.ControllerEvent, values={})),
        _pack(_wire(m.Plan, jumps=[])),
        _pack(_wire(m.StopRequest, reason="x" * m.MAX_STR_LEN)),
        _pack(_wire(m.StopRequest, reason="x" * (m.MAX_STR_LEN + 1))),
        _pack(_wire(m.StopRequest, reason="\u00e9" * 40)),
        _pack(_wire(m.StopRequest, reason="\u00e9" * (m.MAX_STR_LEN // 2 + 1))),  # too many bytes, few enough chars
        _pack({**_wire(m.StopRequest), **{f"k{i}": 1 for i in range(20)}}),
        b"\x86\xa4type\xabStopRequest\xa1v\x01\xa8stamp_ns\x01\xa3seq\x02\xa6reason\xa1x\xa3seq\x05",  # dup key
        b"\x85\xa4type\xabStopRequest\xa1v\x01\xa8stamp_ns\x01\xa3seq\x02\xa6reason\xa2\xff\xfe",  # bad utf-8
    ):
        _same_outcome(payload)


def test_unknown_field_in_place_of_a_missing_optional_one_is_rejected() -> None:
    """Same key count as a full Plan, but ``request_id`` (has a default) is missing and ``bogus`` is there."""
    d = m.to_dict(example(m.Plan))
    del d["request_id"]
    d["bogus"] = 1
    for decode in (m.decode, m.reference_decode):
        with pytest.raises(DecodeError) as ei:
            decode(_pack(d))
        assert ei.value.field == "bogus"


def test_warm_up_builds_every_codec_before_the_first_message() -> None:
    """Codecs are built at start-up (Service.__enter__), not on a type's first message inside the loop."""
    m._CODECS.clear()
    m._ANY.clear()
    m.warm_up()
    assert set(m._CODECS) == set(m.MESSAGE_TYPES.values())
    assert m._ANY
