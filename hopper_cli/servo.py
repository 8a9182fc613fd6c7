"""``hopper servo check`` / ``hopper servo watch``: bring-up tools, safe with the motors unpowered or stopped.

Both open the servos' moteus transport the way the bridge does (``servos.interface`` / ``servos.channel`` of
the robot file, ``--transport INTERFACE[:CHANNEL]``, or moteus' own flags such as ``--fdcanusb PATH``) and
send nothing but queries (``check``) or stop commands with a query (``watch``).

``check`` prints, per servo of the robot file: whether it answers at its id, mode, fault, bus voltage,
temperature and joint position, then the boom encoders as wired in the robot file and the foot estimate.
Then one line per disagreement with the robot file:

- a servo that does not answer at its ``servos.<name>.id`` (and which ids do answer, from a scan of 1..127);
- a servo in FAULT or TIMEOUT, or reporting a fault code;
- a joint outside ``servos.position_limits_rad``;
- an encoder that gives no reading where the robot file wires it (servo, aux port);
- with the foot resting on the floor: a foot estimate off the floor, and whether swapping the pitch and yaw
  encoders (or flipping one's sign) would put it back -- i.e. the wiring is swapped or a sign is wrong.

Exit code 0 when nothing disagrees, 1 otherwise (2 for a bad argument or an unopenable transport).

``watch`` stops both servos and prints the live joint angles, boom angles and foot estimate a few times a
second, so that the leg can be moved by hand to check signs and zero offsets (Ctrl-C ends it).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field

import moteus
from moteus import multiplex as mp
from moteus.protocol import Mode, Register

from hopper_cli import hardware
from services.motor_bridge import transport as moteus_transport
from services.motor_bridge.core import SERVO_NAMES, ServoReply
from shared.config import EncoderSource, RobotConfig, load_robot, resolve_robot_path
from shared.errors import ConfigError
from shared.joint_units import JointUnits
from shared.kinematics import RigKinematics, leg_polar
from shared.service_cli import apply_overrides
from shared.zenoh_config import add_zenoh_args, settings_from_args

QUERY_TIMEOUT_S = 0.3  # one servo's query reply (a missing servo costs this)
SCAN_IDS = range(1, 128)
FLOOR_TOL_M = 0.03  # a foot resting on the floor is estimated within this of z = 0
AUX_REGS = {1: (Register.ENCODER_1_POSITION, Register.ENCODER_1_VELOCITY),
            2: (Register.ENCODER_2_POSITION, Register.ENCODER_2_VELOCITY)}
FAULTS = {32: "calibration", 33: "motor driver", 34: "over voltage", 35: "encoder", 36: "not configured",
          37: "pwm overrun", 38: "over temperature", 39: "outside limit", 40: "under voltage", 41: "config changed",
          42: "theta invalid", 43: "position invalid", 44: "driver enable", 46: "timing violation",
          48: "invalid limits"}


def build_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in (("check", "query each servo once and compare with the robot file"),
                       ("watch", "stop the servos and print joints, boom and foot estimate live")):
        p = sub.add_parser(name, help=text, description=text)
        p.add_argument("--robot", default=hardware.HARDWARE_ROBOT,
                       help="robot config name or TOML path (default %(default)s)")
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                       help="override a robot config field (repeatable)")
        p.add_argument("--transport", default=None, metavar="INTERFACE[:CHANNEL]",
                       help="the servos' transport, e.g. fdcanusb:/dev/ttyACM0, socketcan:can0, pi3hat, auto "
                            "(default: servos.interface/channel of the robot file)")
        p.add_argument("--timeout", type=float, default=QUERY_TIMEOUT_S, metavar="S",
                       help="wait this long for each servo's reply (default %(default)s s)")
        if name == "check":
            p.add_argument("--no-floor-check", action="store_true",
                           help="the foot is not resting on the floor: skip the encoder wiring check")
            p.add_argument("--no-scan", action="store_true", help="do not scan ids 1..127 for a missing servo")
        else:
            p.add_argument("--rate-hz", type=float, default=5.0, help="updates per second (default %(default)s)")
            p.add_argument("--count", type=int, default=0, help="stop after N updates (default: until Ctrl-C)")
        add_zenoh_args(p)
        moteus_transport.add_args(p)


# ------------------------------------------------------------------------------------------- reading
def query_resolution() -> moteus.QueryResolution:
    """The default query plus every aux encoder register (to find an encoder on an unexpected port)."""
    qr = moteus.QueryResolution()
    qr._extra = {int(r): mp.F32 for regs in AUX_REGS.values() for r in regs}  # moteus' documented extra query
    return qr


@dataclass
class Reading:
    """What one query round read: servo name -> reply (None: no answer)."""

    replies: dict[str, ServoReply | None]
    found_ids: list[int] = field(default_factory=list)  # ids answering a scan (only when one was missing)


async def _query(transport: moteus.Transport, servo_id: int, timeout_s: float, stop: bool = False
                 ) -> ServoReply | None:
    c = moteus.Controller(id=servo_id, transport=transport, query_resolution=query_resolution())
    try:
        results = await asyncio.wait_for(transport.cycle([c.make_stop(query=True) if stop else c.make_query()]),
                                         timeout_s)
    except (TimeoutError, RuntimeError, OSError):
        return None
    for r in results:
        if r.id == servo_id:
            return ServoReply.from_values(r.values)
    return None


async def _scan(transport: moteus.Transport, skip: set[int], timeout_s: float) -> list[int]:
    """Ids in 1..127 that answer a query: one batch (an fdcanusb returns what came within its timeout), else one
    id at a time."""
    ids = [i for i in SCAN_IDS if i not in skip]
    cs = [moteus.Controller(id=i, transport=transport) for i in ids]
    try:
        results = await asyncio.wait_for(transport.cycle([c.make_query() for c in cs]), max(1.0, timeout_s))
        return sorted({r.id for r in results})
    except (TimeoutError, RuntimeError, OSError):
        pass
    found = []
    for i in ids:
        if await _query(transport, i, min(timeout_s, 0.02)) is not None:
            found.append(i)
    return found


async def read_servos(robot: RobotConfig, transport: moteus.Transport, timeout_s: float, *, scan: bool,
                      stop: bool = False) -> Reading:
    replies = {name: await _query(transport, getattr(robot.servos, name).id, timeout_s, stop) for name in SERVO_NAMES}
    found: list[int] = []
    if scan and any(r is None for r in replies.values()):
        known = {getattr(robot.servos, n).id for n, r in replies.items() if r is not None}
        found = await _scan(transport, known, timeout_s)
    return Reading(replies, found)


# ------------------------------------------------------------------------------------------- interpreting
def _aux(reply: ServoReply | None, aux: int) -> float:
    if reply is None:
        return math.nan
    return reply.registers.get(int(AUX_REGS[aux][0]), math.nan)


def encoder_angle(enc: EncoderSource, reading: Reading) -> float:
    """A boom angle (rad, thesis logging convention) as the robot file wires and scales it; NaN if unread."""
    rev = _aux(reading.replies[enc.servo], enc.aux)
    return enc.sign * (2.0 * math.pi * rev - enc.zero_offset_rad)


def joints(robot: RobotConfig, reading: Reading) -> dict[str, float]:
    out = {}
    for name in SERVO_NAMES:
        r = reading.replies[name]
        out[name] = math.nan if r is None else JointUnits.from_config(getattr(robot.servos, name)).joint_rad(
            r.position_rev)
    return out


@dataclass(frozen=True)
class Estimate:
    hip_rad: float
    knee_rad: float
    pitch_rad: float
    yaw_rad: float
    foot_x_m: float
    foot_z_m: float
    r_m: float
    theta_deg: float


def estimate(robot: RobotConfig, reading: Reading, pitch_enc: EncoderSource | None = None,
             yaw_enc: EncoderSource | None = None) -> Estimate:
    """Joints, boom and foot as the robot file (or the given encoder wiring) reads them."""
    q = joints(robot, reading)
    pitch = encoder_angle(pitch_enc or robot.servos.pitch_encoder, reading)
    yaw = encoder_angle(yaw_enc or robot.servos.yaw_encoder, reading)
    nan = (math.nan,) * 4
    if all(math.isfinite(v) for v in (q["hip"], q["knee"], pitch, yaw)):
        pose = RigKinematics.from_config(robot.geometry).cylinder_pose(pitch, yaw, q["hip"], q["knee"])
        r, th = leg_polar(q["hip"], q["knee"], RigKinematics.from_config(robot.geometry).leg)
        fx, fz, rr, tt = pose.foot_x_m, pose.foot_z_m, r, math.degrees(th)
    else:
        fx, fz, rr, tt = nan
    return Estimate(q["hip"], q["knee"], pitch, yaw, fx, fz, rr, tt)


def _mode_name(mode: int) -> str:
    try:
        return Mode(mode).name
    except ValueError:
        return str(mode)


def disagreements(robot: RobotConfig, reading: Reading, *, floor_check: bool = True) -> list[str]:
    """One line per thing that disagrees with the robot file (empty: all agree)."""
    out: list[str] = []
    s = robot.servos
    answered = {n: r for n, r in reading.replies.items() if r is not None}
    for name in SERVO_NAMES:
        sid, r = getattr(s, name).id, reading.replies[name]
        if r is None:
            others = [i for i in reading.found_ids if i not in {getattr(s, n).id for n in SERVO_NAMES}]
            hint = f"; servos answering elsewhere: id {', '.join(map(str, others))}" if others else ""
            out.append(f"{name}: no servo answers at id {sid} (servos.{name}.id){hint}")
            continue
        if r.mode in (int(Mode.FAULT), int(Mode.TIMEOUT)) or (r.fault and r.mode != int(Mode.STOPPED)):
            why = f", fault {r.fault} ({FAULTS.get(r.fault, 'unknown')})" if r.fault else ""
            out.append(f"{name} (id {sid}): mode {r.mode} {_mode_name(r.mode)}{why}")
        elif r.fault:
            out.append(f"{name} (id {sid}): fault {r.fault} ({FAULTS.get(r.fault, 'unknown')}) in mode "
                       f"{_mode_name(r.mode)}")
    q = joints(robot, reading)
    lo, hi = s.position_limits_rad
    for name, v in q.items():
        if math.isfinite(v) and not lo <= v <= hi:
            out.append(f"{name}: joint at {v:+.3f} rad, outside servos.position_limits_rad [{lo}, {hi}]")
    for label, enc in (("pitch", s.pitch_encoder), ("yaw", s.yaw_encoder)):
        if enc.servo in answered and not math.isfinite(_aux(reading.replies[enc.servo], enc.aux)):
            out.append(f"{label} encoder: no reading on {enc.servo} aux{enc.aux} (servos.{label}_encoder)")
    if floor_check and not any(line.startswith(("pitch encoder", "yaw encoder")) for line in out):
        out += _wiring(robot, reading)
    return out


def _wiring(robot: RobotConfig, reading: Reading) -> list[str]:
    """With the foot on the floor the foot estimate is z ~ 0: if not, find the wiring that gives it."""
    est = estimate(robot, reading)
    if not math.isfinite(est.foot_z_m) or abs(est.foot_z_m) <= FLOOR_TOL_M:
        return []
    s = robot.servos
    pe, ye = s.pitch_encoder, s.yaw_encoder
    swapped_p = dataclasses.replace(pe, servo=ye.servo, aux=ye.aux)
    swapped_y = dataclasses.replace(ye, servo=pe.servo, aux=pe.aux)
    candidates = [
        ("the pitch and yaw encoders are swapped: pitch reads on "
         f"{ye.servo} aux{ye.aux} and yaw on {pe.servo} aux{pe.aux} (the robot file says pitch {pe.servo} "
         f"aux{pe.aux}, yaw {ye.servo} aux{ye.aux})", swapped_p, swapped_y),
        (f"the pitch encoder's sign is reversed (servos.pitch_encoder.sign = {pe.sign})",
         dataclasses.replace(pe, sign=-pe.sign, zero_offset_rad=-pe.zero_offset_rad), ye),
    ]
    for text, p, y in candidates:
        alt = estimate(robot, reading, p, y)
        if math.isfinite(alt.foot_z_m) and abs(alt.foot_z_m) <= FLOOR_TOL_M:
            return [f"boom encoders: foot estimated at z = {est.foot_z_m:+.3f} m with the foot on the floor; "
                    f"{text}"]
    return [f"boom encoders: foot estimated at z = {est.foot_z_m:+.3f} m with the foot on the floor (pitch "
            f"{est.pitch_rad:+.3f} rad): check pitch_encoder zero_offset_rad/sign, or run with --no-floor-check "
            "if the foot is not on the floor"]


def table(robot: RobotConfig, reading: Reading) -> str:
    q = joints(robot, reading)
    head = f"{'servo':6} {'id':>3} {'answers':7} {'mode':13} {'fault':>5} {'volt_V':>6} {'temp_C':>6} " \
           f"{'joint_rad':>9} {'aux1_rev':>9} {'aux2_rev':>9}"
    lines = [head]
    for name in SERVO_NAMES:
        sid, r = getattr(robot.servos, name).id, reading.replies[name]
        if r is None:
            lines.append(f"{name:6} {sid:>3} {'NO':7}")
            continue
        regs = r.registers
        lines.append(f"{name:6} {sid:>3} {'yes':7} {_mode_name(r.mode):13} {r.fault:>5} "
                     f"{regs.get(int(Register.VOLTAGE), math.nan):>6.1f} "
                     f"{regs.get(int(Register.TEMPERATURE), math.nan):>6.1f} {q[name]:>+9.4f} "
                     f"{_aux(r, 1):>+9.4f} {_aux(r, 2):>+9.4f}")
    est = estimate(robot, reading)
    s = robot.servos
    lines.append(f"boom: pitch_pos {est.pitch_rad:+.4f} rad ({s.pitch_encoder.servo} aux{s.pitch_encoder.aux}), "
                 f"yaw_pos {est.yaw_rad:+.4f} rad ({s.yaw_encoder.servo} aux{s.yaw_encoder.aux})")
    lines.append(f"foot: x {est.foot_x_m:+.3f} m, z {est.foot_z_m:+.3f} m; leg r {est.r_m:.3f} m, "
                 f"theta {est.theta_deg:.1f} deg")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------- CLI
def _robot(args: argparse.Namespace) -> RobotConfig:
    overrides = list(args.overrides)
    if args.transport:
        overrides += hardware.transport_overrides(args.transport)
    return apply_overrides(load_robot(resolve_robot_path(args.robot)), overrides)


async def _check(args: argparse.Namespace, robot: RobotConfig) -> int:
    t = moteus_transport.make_transport(robot.servos, settings_from_args(args), args)
    try:
        reading = await read_servos(robot, t, args.timeout, scan=not args.no_scan)
    finally:
        t.close()
    print(f"hopper servo check: robot {robot.name}, {moteus_transport.describe(robot.servos, args)}")
    print(table(robot, reading))
    problems = disagreements(robot, reading, floor_check=not args.no_floor_check)
    for line in problems:
        print(f"DISAGREES: {line}")
    print("all servos agree with the robot file" if not problems else f"{len(problems)} disagreement(s)")
    return 1 if problems else 0


async def _watch(args: argparse.Namespace, robot: RobotConfig) -> int:
    if not args.rate_hz > 0:
        raise ConfigError("--rate-hz", "must be > 0", args.rate_hz, source="cli")
    t = moteus_transport.make_transport(robot.servos, settings_from_args(args), args)
    tty = sys.stdout.isatty()
    print("hopper servo watch: both servos stopped; move the leg by hand (Ctrl-C ends)", flush=True)
    n = 0
    try:
        while not args.count or n < args.count:
            t0 = time.monotonic()
            reading = await read_servos(robot, t, args.timeout, scan=False, stop=True)
            est = estimate(robot, reading)
            missing = [name for name, r in reading.replies.items() if r is None]
            line = (f"hip {est.hip_rad:+.3f} knee {est.knee_rad:+.3f} rad | pitch {est.pitch_rad:+.3f} "
                    f"yaw {est.yaw_rad:+.3f} rad | foot x {est.foot_x_m:+.3f} z {est.foot_z_m:+.3f} m | "
                    f"r {est.r_m:.3f} m theta {est.theta_deg:5.1f} deg"
                    + (f" | NO ANSWER: {', '.join(missing)}" if missing else ""))
            print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            n += 1
            await asyncio.sleep(max(0.0, 1.0 / args.rate_hz - (time.monotonic() - t0)))
    finally:
        await read_servos(robot, t, args.timeout, scan=False, stop=True)  # leave them stopped
        t.close()
        if tty:
            print()
    return 0


def run(args: argparse.Namespace) -> int:
    if not args.timeout > 0:
        raise ConfigError("--timeout", "must be > 0", args.timeout, source="cli")
    robot = _robot(args)
    try:
        return asyncio.run(_check(args, robot) if args.action == "check" else _watch(args, robot))
    except KeyboardInterrupt:
        return 0 if args.action == "watch" else 130
