"""Codec benchmark (prints figures; not a test).  Run: ``.venv/bin/python bench/codec.py``.

Per message type on the control path, µs per message for

* ``reference``: the plain msgpack + Python validation codec (``m.reference_encode`` / ``m.reference_decode``,
  the codec before msgspec; same bytes, same accept/reject decisions);
* ``fast``: the msgspec codec behind ``m.encode`` / ``m.decode``;
* ``msgspec floor``: a bare msgspec typed Struct decode of the same bytes (no dataclass built): what the
  codec could at best cost here.

All in the same run, interleaved per round, CPU time of this thread (``time.thread_time``), best of
``--rounds`` rounds, so other processes on the box shift the figures less than wall time would.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import msgspec

from shared import messages as m


def samples() -> dict[str, m.Message]:
    """One realistic message of each hot type (floats with full mantissas, as the loop publishes)."""
    tgt = m.JointTarget(q_des_rad=0.8123456789, qd_des_radps=-0.0123456789, kp_nm_per_rad=25.123,
                        kd_nms_per_rad=0.2512, tau_ff_nm=-1.234567)
    return {
        "FootState": m.FootState(
            stamp_ns=1_234_567_890_123, seq=22201, valid=True, foot_x_m=0.2561234, foot_z_m=0.0012345,
            hip_x_m=0.2612345, hip_z_m=0.3512345, knee_x_m=0.3012345, knee_z_m=0.1712345, vx_mps=1.2345678,
            vz_mps=-0.4567891, foot_speed_mps=1.3123456, r_m=0.3498765, theta_rad=1.5612345, contact=True,
            contact_source="torque", hip_pos_rad=0.6123456, knee_pos_rad=-1.2123456, hip_vel_radps=0.1234567,
            knee_vel_radps=-0.2345678, hip_tau_nm=1.2345678, knee_tau_nm=-3.4567891, yaw_pos_rad=0.0123456),
        "JointState": m.JointState(1_234_567_890_123, 22201, 0.6123456, 0.1234567, 1.2345678, -1.2123456, -0.2345678,
                                   -3.4567891, 0.2612345, 0.0123456, 0.0012345, 0.1234567, 10, 10, 0, 0),
        "JointCommand": m.JointCommand(stamp_ns=1_234_567_890_123, seq=22201, hip=tgt, knee=tgt, state="STAGING",
                                       jump=3, source_seq=22200),
        "CanFrame": m.CanFrame(stamp_ns=1_234_567_890_123, seq=22201, sender="bridge", arbitration_id=0x8001,
                               data=bytes.fromhex("01000a0d200000003f0d23cdcc4c3f0d250000803f0d27cdcc4c3d11001f01130d"),
                               is_extended_id=True, is_fd=True, bitrate_switch=True),
    }


def per_call_us(fn: Callable[[], Any], n: int) -> float:
    for _ in range(min(200, n)):
        fn()
    t0 = time.thread_time()
    for _ in range(n):
        fn()
    return (time.thread_time() - t0) / n * 1e6


def struct_floor(cls: type[m.Message]) -> msgspec.msgpack.Decoder[Any]:
    """A bare msgspec Struct decoder for ``cls``'s wire map (plain types, no bounds, no dataclass)."""
    plain: dict[str, Any] = {"float": float, "int": int, "bool": bool, "str": str, "bytes": bytes}
    fields: list[Any] = [("v", int)] + [(s.name, plain.get(s.kind, Any)) for s in m._specs(cls)]
    st = msgspec.defstruct(f"Floor{cls.__name__}", fields, tag_field="type", tag=cls.__name__)
    return msgspec.msgpack.Decoder(st)


def measure(msg: m.Message, n: int, rounds: int) -> dict[str, float]:
    """Best µs per call of each codec path on ``msg`` (paths interleaved per round)."""
    cls = type(msg)
    wire = m.encode(msg)
    assert wire == m.reference_encode(msg) and m.decode(wire, cls) == msg == m.reference_decode(wire, cls)
    floor = struct_floor(cls)
    fns: dict[str, Callable[[], Any]] = {
        "enc_ref": lambda: m.reference_encode(msg),
        "enc_fast": lambda: m.encode(msg),
        "dec_ref": lambda: m.reference_decode(wire, cls),
        "dec_fast": lambda: m.decode(wire, cls),
        "floor": lambda: floor.decode(wire),
    }
    best = {k: float("inf") for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            best[k] = min(best[k], per_call_us(fn, n))
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5000, help="calls per measurement (default 5000)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds; the best one is reported (default 5)")
    args = ap.parse_args(argv)
    print(f"codec cost, µs per message (thread CPU time, best of {args.rounds} rounds x {args.n} calls)")
    print(f"{'message':<13}{'bytes':>6}  {'enc ref':>8}{'enc fast':>9}{'x':>6}   "
          f"{'dec ref':>8}{'dec fast':>9}{'x':>6}{'msgspec floor':>15}")
    for name, msg in samples().items():
        wire = m.encode(msg)
        best = measure(msg, args.n, args.rounds)
        print(f"{name:<13}{len(wire):>6}  {best['enc_ref']:>8.2f}{best['enc_fast']:>9.2f}"
              f"{best['enc_ref'] / best['enc_fast']:>6.1f}   {best['dec_ref']:>8.2f}{best['dec_fast']:>9.2f}"
              f"{best['dec_ref'] / best['dec_fast']:>6.1f}{best['floor']:>15.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
