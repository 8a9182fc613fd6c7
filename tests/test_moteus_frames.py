"""shared/moteus_frames.py: the fast multiplex parser gives exactly what moteus' parse_registers / parse_message give,
on the frames moteus' own builders make (requests), on the simulated servos' replies, and on garbage (where it
defers to moteus)."""

from __future__ import annotations

import math
import random

import moteus
from moteus.protocol import Register, parse_message, parse_registers

from services.sim.servos import encode_reply
from shared.moteus_frames import fast_parse, fast_parse_message

RES = (moteus.INT8, moteus.INT16, moteus.INT32, moteus.F32, moteus.IGNORE)


def _same(a: object, b: object) -> bool:
    """Equal, NaN equal to NaN (moteus writes NaN for 'no position')."""
    return repr(a) == repr(b)


def _check(blob: bytes) -> None:
    ref = parse_registers(blob)
    fast = fast_parse(blob)
    assert fast is not None, blob.hex()
    assert _same(fast.writes, {int(k): v for k, v in ref.command.items()}), blob.hex()
    assert _same(fast.replies, {int(k): v for k, v in ref.response.items()}), blob.hex()
    assert fast.query == [(int(r), int(res)) for r, res in ref.query], blob.hex()


def test_requests_from_moteus_builders_parse_as_moteus_parses_them() -> None:
    rng = random.Random(7)
    checked = 0
    for _ in range(300):
        qr = moteus.QueryResolution()
        for name in ("mode", "position", "velocity", "torque", "voltage", "temperature", "fault"):
            setattr(qr, name, rng.choice(RES))
        pr = moteus.PositionResolution()
        for name in ("position", "velocity", "feedforward_torque", "kp_scale", "kd_scale", "maximum_torque",
                     "stop_position", "watchdog_timeout"):
            setattr(pr, name, rng.choice(RES))
        c = moteus.Controller(id=1, transport=object(), query_resolution=qr, position_resolution=pr)

        def val() -> float | None:
            return rng.choice([None, math.nan, rng.uniform(-50, 50), rng.uniform(-1, 1), 0.0])

        frames = [c.make_position(position=val(), velocity=val(), feedforward_torque=val(), kp_scale=val(),
                                  kd_scale=val(), maximum_torque=val(), watchdog_timeout=val(),
                                  query=rng.random() < 0.8),
                  c.make_stop(query=rng.random() < 0.5), c.make_brake(query=True), c.make_query()]
        for f in frames:
            data = bytes(f.data)
            for blob in (data, data + bytes([0x50]) * rng.randrange(0, 8)):  # the transports' NOP padding
                _check(blob)
                checked += 1
    assert checked >= 2000


class _Msg:
    def __init__(self, arbitration_id: int, data: bytes) -> None:
        self.arbitration_id, self.data = arbitration_id, data


def test_servo_replies_parse_as_moteus_parses_them() -> None:
    """Replies (the simulated servos' encode_reply, moteus' WriteCombiner) for random queries and values, also as a
    Command's parse: the same Result id and values as moteus.protocol.parse_message."""
    rng = random.Random(3)
    regs = [int(r) for r in (Register.MODE, Register.POSITION, Register.VELOCITY, Register.TORQUE, Register.VOLTAGE,
                             Register.TEMPERATURE, Register.FAULT, Register.ENCODER_1_POSITION,
                             Register.ENCODER_1_VELOCITY, Register.ENCODER_2_POSITION)]
    for _ in range(1000):
        query = sorted((r, rng.choice(RES[:4])) for r in rng.sample(regs, rng.randrange(1, len(regs))))
        values = {r: rng.choice([rng.uniform(-100, 100), rng.randrange(-5, 20), 0.0]) for r in regs}
        values[int(Register.MODE)] = rng.randrange(0, 16)
        values[int(Register.FAULT)] = rng.randrange(0, 40)
        for r in (Register.POSITION, Register.VELOCITY):  # scaled writers take NaN
            if rng.random() < 0.1:
                values[int(r)] = math.nan
        blob = encode_reply(query, values)
        _check(blob)
        msg = _Msg((1 << 8) | 0x00, blob)
        a, b = fast_parse_message(msg), parse_message(msg)
        assert a.id == b.id == 1 and _same(a.values, b.values)


def test_garbage_and_other_subframes_are_left_to_moteus() -> None:
    """Truncated or random payloads and unknown commands: fast_parse returns None (moteus decides) or exactly what
    moteus gives; it never raises."""
    rng = random.Random(11)
    good = bytes(moteus.Controller(id=1, transport=object()).make_position(position=0.5, query=True).data)
    blobs = [good[:k] for k in range(len(good))] + [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
                                                   for _ in range(2000)]
    assert fast_parse(bytes([0x30, 0x01, 0x02])) is None  # a write error subframe: moteus' business
    accepted = 0
    for blob in blobs:
        if fast_parse(blob) is not None:
            _check(blob)
            accepted += 1
    assert accepted > 0
