"""Every message type on the bus, and its strict msgpack codec.

A message is a frozen dataclass deriving from :class:`Message`.  On the wire it is one msgpack map::

    {"type": "<ClassName>", "v": <schema version>, "stamp_ns": <monotonic ns>, "seq": <n>, <fields>...}

:func:`decode` is strict: an unknown type, a wrong schema version, a missing or extra field, a wrong
type, an over-long array or NaN/inf in a field that does not allow it raises
:class:`~shared.errors.DecodeError` naming the field, and never anything else.

Field annotations drive the codec.  Allowed: ``float``, ``int``, ``bool``, ``str``, ``bytes``,
``tuple[float, ...]``, ``tuple[<Message part>, ...]`` (nested :class:`Part` dataclasses) and
``dict[str, float]``.  ``field(metadata=NAN_OK)`` allows NaN/inf in a float field (raw sensor
readings may be NaN; consumers decide what that means).  A field added later is given a default: it may be
missing on the wire (older logs decode with the default), so the schema version stays.

:func:`encode` / :func:`decode` run on msgspec (typed msgpack in C, ~5x less CPU per message; bench/codec.py).
:func:`reference_encode` / :func:`reference_decode` are the plain msgpack + Python validation path they
replaced: the same bytes and the same accept/reject decisions (tests/test_messages.py checks both ways).
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Annotated, Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import msgpack
import msgspec

from shared.errors import DecodeError

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 1 << 20
MAX_ARRAY_LEN = 4096
MAX_STR_LEN = 65536
NAN_OK: dict[str, Any] = {"nan": True}

M = TypeVar("M", bound="Message")


@dataclass(frozen=True, slots=True)
class Part:
    """A nested record inside a message (no envelope of its own)."""


@dataclass(frozen=True, slots=True)
class Message:
    """Base of every bus message: ``stamp_ns`` is CLOCK_MONOTONIC (or sim time) in ns, ``seq`` counts per publisher."""

    stamp_ns: int
    seq: int


# ----------------------------------------------------------------------------------- bridge / sim
@dataclass(frozen=True, slots=True)
class JointState(Message):
    """One motor-bridge tick: leg joints (joint side, after the gear stage) and boom encoders.

    Boom angles follow the thesis logging convention: ``pitch_pos_rad`` + = hip up, zeroed at the start
    pose; ``yaw_pos_rad`` + = direction of travel, zeroed at the start.
    """

    hip_pos_rad: float = field(metadata=NAN_OK)
    hip_vel_radps: float = field(metadata=NAN_OK)
    hip_tau_nm: float = field(metadata=NAN_OK)
    knee_pos_rad: float = field(metadata=NAN_OK)
    knee_vel_radps: float = field(metadata=NAN_OK)
    knee_tau_nm: float = field(metadata=NAN_OK)
    pitch_pos_rad: float = field(metadata=NAN_OK)
    yaw_pos_rad: float = field(metadata=NAN_OK)
    pitch_vel_radps: float = field(metadata=NAN_OK)
    yaw_vel_radps: float = field(metadata=NAN_OK)
    hip_mode: int
    knee_mode: int
    hip_fault: int
    knee_fault: int


@dataclass(frozen=True, slots=True)
class JointTarget(Part):
    """PD target and feedforward for one joint: tau = kp (q_des - q) + kd (qd_des - qd) + tau_ff."""

    q_des_rad: float
    qd_des_radps: float
    kp_nm_per_rad: float
    kd_nms_per_rad: float
    tau_ff_nm: float

    def torque_nm(self, q_rad: float, qd_radps: float) -> float:
        """The torque (Nm) this target gives at joint angle ``q_rad`` and velocity ``qd_radps``."""
        return self.kp_nm_per_rad * (self.q_des_rad - q_rad) + self.kd_nms_per_rad * (self.qd_des_radps - qd_radps) \
            + self.tau_ff_nm


@dataclass(frozen=True, slots=True)
class JointCommand(Message):
    """Controller output for both joints. ``source_seq`` is the seq of the estimate it answers."""

    hip: JointTarget
    knee: JointTarget
    state: str
    jump: int
    source_seq: int
    # the controller process's identity (a random id made at its start): the bridge's arm holds for this session
    # only, so a restarted or second controller needs a new arm ("" = none given, from older logs)
    session: str = ""


@dataclass(frozen=True, slots=True)
class ArmRequest(Message):
    """The operator arms the motor bridge (``disarm`` False) or latches its safe state (``disarm`` True).

    ``controller_session``: the controller session the arm is for ("" = the one whose commands the bridge has now,
    or the next one to command).  ``operator``: who asks (a tool name), ``reason``: why, for the log.  A request
    re-sent until the bridge answers keeps the ``stamp_ns`` of its first sending: (operator, stamp_ns) names the
    request, and the bridge honours each at most once (a late repeat never re-arms it after a latch; stamp 0 =
    unstamped, in-process tools).
    """

    operator: str
    controller_session: str
    reason: str
    disarm: bool = False


@dataclass(frozen=True, slots=True)
class SafetyEvent(Message):
    """Bridge (or sim) safety/lifecycle event: ``kind`` in ready, armed, arm_refused, latched, safe_state, fault,
    clamp, recovered, shutdown (``latched``: the bridge disarmed itself and holds its safe state until a new arm)."""

    source: str
    kind: str
    reason: str
    safe_state: str
    hip_mode: int
    knee_mode: int


@dataclass(frozen=True, slots=True)
class SimTruth(Message):
    """Simulator ground truth, in the parkour frame (x along the unrolled circle, z up; the foot point is at
    z = 0 on the floor).  ``contact``: the foot touches floor or obstacle.  ``pitch_rad`` / ``yaw_rad``: the
    boom angles in the thesis logging convention, i.e. what perfect boom encoders read (pitch + = hip up,
    zero at ``geometry.pitch_zero_deg``; yaw + = direction of travel, zero at ``geometry.yaw_zero_deg``)."""

    sim_time_s: float
    foot_x_m: float
    foot_z_m: float
    hip_z_m: float
    contact: bool
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class SimTick(Message):
    """Lockstep clock: published by the sim after it advanced to ``tick``."""

    tick: int
    sim_time_ns: int


@dataclass(frozen=True, slots=True)
class SimControl(Message):
    """A control request to the simulator (tests, operators).

    ``command``: ``inject_fault`` (servo ``servo_id`` enters moteus mode FAULT with fault code ``value``;
    a STOPPED command clears it, as on a real moteus), ``pause`` / ``resume`` (stop / restart the
    simulated clock; frames are still answered).  Unknown commands are counted and ignored.
    """

    command: str
    servo_id: int
    value: float


@dataclass(frozen=True, slots=True)
class CanFrame(Message):
    """One CAN(-FD) frame carried between processes over zenoh (the ``hopper_zenoh`` python-can interface)."""

    sender: str
    arbitration_id: int
    data: bytes
    is_extended_id: bool
    is_fd: bool
    bitrate_switch: bool


@dataclass(frozen=True, slots=True)
class CanFrameData(Part):
    """One CAN(-FD) frame inside a :class:`CanCycle` (a real moteus frame: id, payload, flags)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool
    is_fd: bool
    bitrate_switch: bool


@dataclass(frozen=True, slots=True)
class CanCycle(Message):
    """Every frame of one moteus ``transport.cycle`` in one bus message (shared/can_cycle.py): the bridge's
    requests, or the servos' replies to them.  ``cycle`` numbers the request; a reply carries the ``cycle`` of
    the request it answers."""

    sender: str
    cycle: int
    frames: tuple[CanFrameData, ...]


# ----------------------------------------------------------------------------------- estimator
@dataclass(frozen=True, slots=True)
class FootState(Message):
    """Estimator output, one per JointState, with the input's stamp and seq.

    Position in the parkour frame; polar leg state (r, theta) as the controller uses it
    (theta = arccos(-b / r), 90 deg = foot under the hip).  The raw joint values ride along so the
    controller needs this one input only.
    """

    valid: bool
    foot_x_m: float
    foot_z_m: float
    hip_x_m: float
    hip_z_m: float
    knee_x_m: float
    knee_z_m: float
    vx_mps: float
    vz_mps: float
    foot_speed_mps: float
    r_m: float
    theta_rad: float
    contact: bool
    contact_source: str
    hip_pos_rad: float
    knee_pos_rad: float
    hip_vel_radps: float
    knee_vel_radps: float
    hip_tau_nm: float
    knee_tau_nm: float
    yaw_pos_rad: float


# ----------------------------------------------------------------------------------- planner
@dataclass(frozen=True, slots=True)
class PlanJump(Part):
    """One planned jump: flight time, launch speed and angle (above horizontal); ``x/z_takeoff_m`` is the
    contact point the jump leaves from (the previous landing), ``x/z_land_m`` the next contact;
    ``surface`` the planner's landing segment index; ``staging_theta_deg`` = 180 - theta."""

    t_s: float
    v_mps: float
    theta_deg: float
    x_takeoff_m: float
    z_takeoff_m: float
    x_land_m: float
    z_land_m: float
    surface: int
    surface_height_m: float
    staging_theta_deg: float


@dataclass(frozen=True, slots=True)
class Plan(Message):
    """A plan for the (rest of the) course. ``first_jump`` is the global index of ``jumps[0]``."""

    plan_id: int
    course_name: str
    status: str
    objective_s: float
    bound_s: float
    gap: float
    solve_time_s: float
    start_x_m: float
    start_z_m: float
    first_jump: int
    jumps: tuple[PlanJump, ...]
    message: str
    request_id: int = -1  # the ReplanRequest this plan answers (-1: a plan of the course from its start)
    backflip: bool = False  # the last jump is a backflip (control.backflip of the planning robot; False: older logs)
    # issue 18: the revision of the obstacle poses planned with (0: the course file's; each tracked move adds one).
    # A plan re-answering a request after the world changed carries a higher revision (the controller adopts it
    # before the launch), and ``message`` says what changed
    world_rev: int = 0


@dataclass(frozen=True, slots=True)
class ObstacleSpec(Part):
    x_m: float
    height_m: float
    width_m: float


@dataclass(frozen=True, slots=True)
class AreaSpec(Part):
    x_m: float
    half_width_m: float


@dataclass(frozen=True, slots=True)
class CourseSpec(Message):
    """A course on the bus (live course updates). ``n_jumps`` 0 = let the planner choose."""

    name: str
    start_x_m: float
    goal_x_m: float
    n_jumps: int
    edge_margin_m: float
    clearance_margin_m: float
    obstacles: tuple[ObstacleSpec, ...]
    restricted: tuple[AreaSpec, ...]
    # issue 18: the start's height (m) or box (-1: by height), and laps of lap_m (m) described once
    start_z_m: float = 0.0
    start_box: int = -1
    laps: int = 1
    lap_m: float = 7.2


@dataclass(frozen=True, slots=True)
class ObstaclePose(Part):
    """Where one box of the course is: ``box`` indexes the course's obstacles (the physical box, once per circle);
    its centre at parkour x ``x_m`` (m), its size as measured (m)."""

    box: int
    x_m: float
    height_m: float
    width_m: float


@dataclass(frozen=True, slots=True)
class ObstaclePoses(Message):
    """The boxes as one observer sees them, all at once (``stamp_ns``: when they were seen, sim time in a sim run).

    ``source`` names the observer: ``sim`` (ground truth, what the sim shows), ``tracker`` (the course's live source,
    as MPPC's Vicon stream: noisy and late)."""

    source: str
    poses: tuple[ObstaclePose, ...]


@dataclass(frozen=True, slots=True)
class ObstacleMove(Message):
    """Move box ``box`` of the course to parkour x ``x_m`` (m) at ``speed_mps`` (0: at once): a hand on the box
    (``hopper course move``) or a scenario step; the sim carries it out."""

    box: int
    x_m: float
    speed_mps: float
    reason: str


@dataclass(frozen=True, slots=True)
class ReplanRequest(Message):
    """Ask the planner for the rest of the course from a measured landing."""

    request_id: int
    x_m: float
    z_m: float
    next_jump: int
    world_rev: int = 0  # the tracked world's revision of the plan the asker flies (issue 18; 0: older logs)


# ----------------------------------------------------------------------------------- controller
class ControllerState(StrEnum):
    """The controller's states (ROBOT_FACTS §6; the poster's "absorption" is TOUCHDOWN); a command or event in the
    safe posture carries :data:`HOLD_LABEL` instead."""

    STAGING = "STAGING"
    EXERTION = "EXERTION"
    FLIGHT = "FLIGHT"
    TOUCHDOWN = "TOUCHDOWN"
    REPOSITION = "REPOSITION"


HOLD_LABEL = "HOLD"


class ControllerEventName(StrEnum):
    """``ControllerEvent.event``: what happened (``detail`` says why or which rule, where it applies)."""

    TRANSITION = "transition"  # detail: the touchdown rule on entry to TOUCHDOWN, the speed's source on EXERTION
    HOLD = "hold"  # detail: the reason (stop, invalid, stale, no_plan, numeric)
    RESUME = "resume"
    STOP = "stop"
    TORQUE_CLIP = "torque_clip"
    PLAN_ADOPTED = "plan_adopted"
    PLAN_IGNORED = "plan_ignored"
    PLAN_REJECTED = "plan_rejected"
    REPLAN_REQUEST = "replan_request"
    REPLAN_TIMEOUT = "replan_timeout"
    TAKEOFF_DRIFT = "takeoff_drift"
    RESUME_REFUSED = "resume_refused"  # a fresh core's foot is at no take-off of its first plan; detail: why
    STATE = "state"  # the answer to a state query; detail: the hold reason ('' while running)


@dataclass(frozen=True, slots=True)
class ControllerEvent(Message):
    """A state transition or notable controller event (:class:`ControllerEventName`), with the values that triggered
    it and a ``detail`` word (the hold reason, the touchdown rule, the launch speed's source)."""

    event: str
    from_state: str
    to_state: str
    jump: int
    values: dict[str, float]
    detail: str = ""


@dataclass(frozen=True, slots=True)
class StopRequest(Message):
    reason: str


# ----------------------------------------------------------------------------------- runtime
@dataclass(frozen=True, slots=True)
class ServiceStatus(Message):
    """Answer of every service's status queryable."""

    service: str
    uptime_s: float
    received: dict[str, float]
    published: dict[str, float]
    dropped_bad: int
    last_error: str
    info: dict[str, float]


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (JointState, JointCommand, SafetyEvent, SimTruth, SimTick, SimControl, CanFrame, FootState, Plan,
                CourseSpec, ReplanRequest, ControllerEvent, StopRequest, ServiceStatus, ArmRequest, CanCycle,
                ObstaclePoses, ObstacleMove)
}


# ----------------------------------------------------------------------------------- codec
@dataclass(frozen=True)
class _Spec:
    name: str
    kind: str  # float|int|bool|str|bytes|floats|parts|fdict|part
    nan_ok: bool
    part: type | None
    optional: bool = False  # has a default: may be missing on the wire


_SPECS: dict[type, tuple[_Spec, ...]] = {}


def _specs(cls: type) -> tuple[_Spec, ...]:
    cached = _SPECS.get(cls)
    if cached is not None:
        return cached
    hints = get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        origin = get_origin(tp)
        part: type | None = None
        if tp in (float, int, bool, str, bytes):
            kind = tp.__name__
        elif origin is tuple and get_args(tp)[0] is float:
            kind = "floats"
        elif origin is tuple:
            kind, part = "parts", get_args(tp)[0]
        elif origin is dict:
            kind = "fdict"
        elif isinstance(tp, type) and issubclass(tp, Part):
            kind, part = "part", tp
        else:  # pragma: no cover - a programming error in this module
            raise TypeError(f"unsupported message field type {tp!r} in {cls.__name__}.{f.name}")
        optional = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        out.append(_Spec(f.name, kind, bool(f.metadata.get("nan")), part, optional))
    _SPECS[cls] = tuple(out)
    return _SPECS[cls]


def _to_plain(obj: Any) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for s in _specs(type(obj)):
        v = getattr(obj, s.name)
        if s.kind == "part":
            v = _to_plain(v)
        elif s.kind == "parts":
            v = [_to_plain(p) for p in v]
        elif s.kind == "floats":
            v = list(v)
        d[s.name] = v
    return d


def to_dict(msg: Message) -> dict[str, Any]:
    """The message as a plain dict with its envelope (``type``, ``v``), as it goes on the wire."""
    d = {"type": type(msg).__name__, "v": SCHEMA_VERSION}
    d.update(_to_plain(msg))
    return d


def reference_encode(msg: Message) -> bytes:
    """The plain msgpack encoder (the codec before msgspec): same bytes as :func:`encode`, slower.

    Kept as the measured baseline (bench/codec.py) and the fallback for values msgspec does not encode.
    """
    return msgpack.packb(to_dict(msg), use_bin_type=True)


def _float(v: Any, path: str, nan_ok: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (float, int)):
        raise DecodeError(path, f"expected a number, got {type(v).__name__}")
    f = float(v)
    if not nan_ok and not math.isfinite(f):
        raise DecodeError(path, f"must be finite, got {f}")
    return f


def _from_plain(cls: type, d: Any, path: str, skip: tuple[str, ...] = ()) -> Any:
    if not isinstance(d, dict):
        raise DecodeError(path or "<payload>", f"expected a map, got {type(d).__name__}")
    specs = _specs(cls)
    if len(d) != len(specs) + len(skip):
        _unknown_field(d, {s.name for s in specs}, path, skip)
    kwargs: dict[str, Any] = {}
    for s in specs:
        try:
            v = d[s.name]
        except KeyError:
            if s.optional:
                continue
            raise DecodeError(f"{path}{s.name}", "missing field") from None
        kind = s.kind
        tv = type(v)
        # fast path for well-typed scalars; anything unusual takes the checked path in _field
        if _plain_ok(kind, tv, v, s.nan_ok):
            kwargs[s.name] = v
        else:
            kwargs[s.name] = _field(s, v, f"{path}{s.name}")
    if len(kwargs) + len(skip) != len(d):  # an optional field missing and an unknown one in its place
        _unknown_field(d, {s.name for s in specs}, path, skip)
    return cls(**kwargs)


def _unknown_field(d: dict[Any, Any], names: set[str], path: str, skip: tuple[str, ...]) -> None:
    for k in d:
        if k not in names and k not in skip:
            raise DecodeError(f"{path}{k}" if isinstance(k, str) else f"{path}<key>", "unexpected field")


def _plain_ok(kind: str, tv: type, v: Any, nan_ok: bool) -> bool:
    if kind == "float":
        return tv is float and (nan_ok or v - v == 0.0)
    if kind == "int":
        return tv is int and -(1 << 63) <= v < (1 << 64)
    if kind == "bool":
        return tv is bool
    return kind == "str" and tv is str and len(v) <= MAX_STR_LEN


def _field(s: _Spec, v: Any, p: str) -> Any:
    """Checked conversion of one field value (raises DecodeError naming ``p``)."""
    if s.kind == "float":
        return _float(v, p, s.nan_ok)
    if s.kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise DecodeError(p, f"expected an integer, got {type(v).__name__}")
        if not -(1 << 63) <= v < (1 << 64):
            raise DecodeError(p, "integer out of range")
        return v
    if s.kind == "bool":
        if not isinstance(v, bool):
            raise DecodeError(p, f"expected a bool, got {type(v).__name__}")
        return v
    if s.kind == "str":
        if not isinstance(v, str):
            raise DecodeError(p, f"expected a string, got {type(v).__name__}")
        if len(v) > MAX_STR_LEN:
            raise DecodeError(p, f"string longer than {MAX_STR_LEN}")
        return v
    if s.kind == "bytes":
        if not isinstance(v, bytes):
            raise DecodeError(p, f"expected bytes, got {type(v).__name__}")
        return v
    if s.kind in ("floats", "parts"):
        if not isinstance(v, (list, tuple)):
            raise DecodeError(p, f"expected an array, got {type(v).__name__}")
        if len(v) > MAX_ARRAY_LEN:
            raise DecodeError(p, f"array longer than {MAX_ARRAY_LEN}")
        if s.kind == "floats":
            return tuple(_float(x, f"{p}[{i}]", s.nan_ok) for i, x in enumerate(v))
        return tuple(_from_plain(s.part, x, f"{p}[{i}].") for i, x in enumerate(v))  # type: ignore[arg-type]
    if s.kind == "fdict":
        if not isinstance(v, dict):
            raise DecodeError(p, f"expected a map, got {type(v).__name__}")
        if len(v) > MAX_ARRAY_LEN:
            raise DecodeError(p, f"map larger than {MAX_ARRAY_LEN}")
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise DecodeError(f"{p}.<key>", f"expected string keys, got {type(k).__name__}")
            out[k] = _float(x, f"{p}.{k}", s.nan_ok)
        return out
    return _from_plain(s.part, v, f"{p}.")  # type: ignore[arg-type]


def from_dict(d: Any, expected: type[M] | None = None) -> Any:
    """Strictly rebuild a message from its plain-dict form (see :func:`to_dict`)."""
    if not isinstance(d, dict):
        raise DecodeError("<payload>", f"expected a map, got {type(d).__name__}")
    name = d.get("type")
    if not isinstance(name, str):
        raise DecodeError("type", "missing or not a string")
    cls = MESSAGE_TYPES.get(name)
    if cls is None:
        raise DecodeError("type", f"unknown message type {name[:64]!r}")
    if expected is not None and cls is not expected:
        raise DecodeError("type", f"expected {expected.__name__}, got {name}")
    ver = d.get("v")
    if isinstance(ver, bool) or not isinstance(ver, int):
        raise DecodeError("v", "missing or not an integer")
    if ver != SCHEMA_VERSION:
        raise DecodeError("v", f"unsupported schema version {ver} (this build speaks {SCHEMA_VERSION})")
    return _from_plain(cls, d, "", skip=("type", "v"))


def reference_decode(payload: bytes | bytearray | memoryview, expected: type[M] | None = None) -> Any:
    """The plain msgpack + Python validation decoder (the codec before msgspec).

    Accepts and rejects what :func:`decode` does; kept as the measured baseline (bench/codec.py) and as
    the source of :func:`decode`'s error messages (it names the field at fault).
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError("<payload>", f"larger than {MAX_PAYLOAD_BYTES} bytes")
    try:
        d = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False,
                            max_array_len=MAX_ARRAY_LEN, max_map_len=MAX_ARRAY_LEN,
                            max_str_len=MAX_STR_LEN, max_bin_len=MAX_PAYLOAD_BYTES, max_ext_len=0)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, TypeError) as exc:
        raise DecodeError("<payload>", f"not valid msgpack: {type(exc).__name__}: {str(exc)[:100]}") from None
    except Exception as exc:  # msgpack raises a few undocumented types on hostile input
        raise DecodeError("<payload>", f"not valid msgpack: {type(exc).__name__}") from None
    try:
        return from_dict(d, expected)
    except DecodeError:
        raise
    except (TypeError, ValueError, RecursionError) as exc:
        raise DecodeError("<payload>", f"malformed: {type(exc).__name__}") from None



# ----------------------------------------------------------------------------------- fast codec (msgspec)
# Same wire bytes, same accept/reject decisions as the reference path above, ~10x less CPU per message
# (bench/codec.py).  Per message class two typed msgspec decoders are built from the same field specs:
#  * a *checker*: a msgspec Struct mirror of the class (the "type" tag, "v" == SCHEMA_VERSION, every field
#    with its bounds: finite floats unless NAN_OK, string / array / map lengths) with unknown fields
#    forbidden at every level -- it validates the whole payload in C;
#  * a *builder*: msgspec's decoder for the frozen dataclass itself, which builds the message in C.
# A payload the checker rejects is decoded again by reference_decode, which raises the DecodeError naming
# the field (bad messages are rare; their error text stays what it always was).
# Payloads above _FAST_MAX_BYTES take the reference path whole: only such a payload can hold a string over
# MAX_STR_LEN bytes or a map of more than MAX_ARRAY_LEN (duplicate) keys, which msgpack's limits reject.
_FAST_MAX_BYTES = 8192
_FINITE = msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)  # NaN and +-inf fail both bounds
_STR = Annotated[str, msgspec.Meta(max_length=MAX_STR_LEN)]
_ANNOTATED: Any = Annotated  # the wire types are built at run time (mypy checks static annotations only)
_TUPLE: Any = tuple
_DICT: Any = dict
_MAX_LEN = msgspec.Meta(max_length=MAX_ARRAY_LEN)


@dataclass(frozen=True)
class _Codec:
    checker: msgspec.msgpack.Decoder[Any]
    builder: msgspec.msgpack.Decoder[Any]
    prefix: bytes  # map header for the fields + 2, then "type": <name>, "v": SCHEMA_VERSION
    skip: int  # length of the map header msgspec writes for the dataclass's own fields


_CODECS: dict[type, _Codec] = {}
_MIRRORS: dict[type, type] = {}
_BUILDERS: dict[type, msgspec.msgpack.Decoder[Any]] = {}  # mirror type -> builder of its message class
_ANY: list[msgspec.msgpack.Decoder[Any]] = []  # [checker of any message type], built on first use


def _float_type(nan_ok: bool) -> Any:
    return float if nan_ok else Annotated[float, _FINITE]


def _wire_type(s: _Spec) -> Any:
    """The msgspec type (with bounds) that checks one field as the reference path does."""
    if s.kind == "float":
        return _float_type(s.nan_ok)
    if s.kind in ("int", "bool", "bytes"):
        return {"int": int, "bool": bool, "bytes": bytes}[s.kind]
    if s.kind == "str":
        return _STR
    if s.kind == "floats":
        return _ANNOTATED[_TUPLE[_float_type(s.nan_ok), ...], _MAX_LEN]
    if s.kind == "parts":
        return _ANNOTATED[_TUPLE[_mirror(s.part), ...], _MAX_LEN]  # type: ignore[arg-type]
    if s.kind == "fdict":
        return _ANNOTATED[_DICT[_STR, _float_type(s.nan_ok)], _MAX_LEN]
    return _mirror(s.part)  # type: ignore[arg-type]


def _mirror(cls: type) -> type:
    """The strict msgspec Struct that checks ``cls``'s wire map (tagged with "type" for messages)."""
    cached = _MIRRORS.get(cls)
    if cached is not None:
        return cached
    fields: list[Any] = []
    kw: dict[str, Any] = {"forbid_unknown_fields": True, "frozen": True}
    if issubclass(cls, Message):
        fields.append(("v", Literal[SCHEMA_VERSION]))  # type: ignore[valid-type]
        kw.update(tag_field="type", tag=cls.__name__)
    defaults = {f.name: f for f in dataclasses.fields(cls)}
    for s in _specs(cls):
        f = defaults[s.name]
        if not s.optional:
            fields.append((s.name, _wire_type(s)))
        elif f.default is not dataclasses.MISSING:
            fields.append((s.name, _wire_type(s), f.default))
        else:
            fields.append((s.name, _wire_type(s), msgspec.field(default_factory=f.default_factory)))  # type: ignore[arg-type]
    mirror = msgspec.defstruct(f"_Wire{cls.__name__}", fields, **kw)
    _MIRRORS[cls] = mirror
    return mirror


def _map_header(n: int) -> bytes:
    return msgpack.packb(dict.fromkeys(range(n)))[: 1 if n < 16 else 3 if n < 65536 else 5]


def _codec(cls: type) -> _Codec:
    c = _CODECS.get(cls)
    if c is None:
        if cls not in MESSAGE_TYPES.values():
            raise TypeError(f"{cls.__name__} is not a registered message type (MESSAGE_TYPES)")
        n = len(dataclasses.fields(cls))
        prefix = _map_header(n + 2) + msgpack.packb("type") + msgpack.packb(cls.__name__) + msgpack.packb("v") + \
            msgpack.packb(SCHEMA_VERSION)
        builder: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(cls)
        c = _Codec(msgspec.msgpack.Decoder(_mirror(cls)), builder, prefix, len(_map_header(n)))
        _BUILDERS[_mirror(cls)] = builder
        _CODECS[cls] = c
    return c


def _enc_hook(obj: Any) -> Any:
    """Float / int subclasses msgspec does not take (numpy.float64) go as plain numbers, as msgpack packs them."""
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, int):
        return int(obj)
    raise TypeError(f"cannot encode a {type(obj).__name__} in a message")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


def encode(msg: Message) -> bytes:
    """Serialise a message to msgpack bytes (the same bytes as :func:`reference_encode`)."""
    c = _codec(type(msg))
    return c.prefix + _ENCODER.encode(msg)[c.skip:]


def _any_checker() -> msgspec.msgpack.Decoder[Any]:
    if not _ANY:
        mirrors = tuple(_mirror(cls) for cls in MESSAGE_TYPES.values())
        for cls in MESSAGE_TYPES.values():
            _codec(cls)
        _ANY.append(msgspec.msgpack.Decoder(Union[mirrors]))  # type: ignore[valid-type]  # noqa: UP007
    return _ANY[0]


def warm_up() -> None:
    """Build every message type's codec now (at start-up), not on its first message: building one costs ~1-5 ms,
    which inside a real-time loop (the first status query, the first plan) is a missed tick."""
    _any_checker()


def _msgspec_field(exc: Exception) -> str:
    """The field a msgspec error names (``$.hip.kp_nm_per_rad`` -> ``hip.kp_nm_per_rad``)."""
    text = str(exc)
    path = text.rsplit(" - at `$", 1)[1].rstrip("`") if " - at `$" in text else ""
    path = path.lstrip(".")
    missing = re.search(r"(?:missing required field|unknown field) `([^`]*)`", text)
    if missing:
        path = f"{path}.{missing.group(1)}" if path else missing.group(1)
    return path or "<payload>"


def decode(payload: bytes | bytearray | memoryview, expected: type[M] | None = None) -> Any:
    """Decode msgpack bytes into a message; raises only :class:`DecodeError` on bad input.

    Strict: an unknown type, a wrong schema version, a missing or extra field, a wrong type, an over-long
    string / array / map or NaN/inf in a field that does not allow it raises a DecodeError naming the field.

    :param expected: if given, the message must be of this type.
    """
    if len(payload) > _FAST_MAX_BYTES:
        return reference_decode(payload, expected)
    try:
        if expected is not None:
            c = _CODECS.get(expected) or _codec(expected)
            c.checker.decode(payload)
            return c.builder.decode(payload)
        checked = _any_checker().decode(payload)
        return _BUILDERS[type(checked)].decode(payload)
    except (msgspec.MsgspecError, RecursionError) as exc:
        first = exc
    reference_decode(payload, expected)  # raises the DecodeError naming the field
    raise DecodeError(_msgspec_field(first), str(first).split(" - at `", 1)[0][:200])
