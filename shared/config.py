"""Typed robot and course configuration (TOML files under ``config/``).

Units are in the field names (``_m``, ``_deg``, ``_rad``, ``_s``, ``_hz``, ``_nm``, ``_kg``).  Load with
:func:`load_robot` and :func:`load_course`; both raise :class:`~shared.errors.ConfigError` naming the
file, the field and the value.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Literal

from shared.errors import ConfigError
from shared.messages import AreaSpec, CourseSpec, ObstacleSpec
from shared.realtime import ProcessSettings
from shared.typed_config import build, load_toml

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "config"
DEFAULT_ROBOT = CONFIG_DIR / "robots" / "thesis_leg_v2.toml"
DEFAULT_COURSE = CONFIG_DIR / "courses" / "seed_parkour.toml"
# the robot file the sim flies without --robot (hopper run in both clocks, hopper plan, the closed-loop tool): one
# robot for lockstep and real time (issue 14)
SIM_ROBOT_NAME = "sim_rt"


def _pos(unit: str) -> dict[str, object]:
    return {"gt": 0.0, "unit": unit}


def _within(lo: float, hi: float, unit: str = "", gt: bool = False) -> dict[str, object]:
    """Physical bounds of a safety value: ``lo <= v <= hi`` (``lo < v`` with ``gt``)."""
    return {"gt" if gt else "min": lo, "max": hi, "unit": unit}


# physical limits the safety values are checked against
QDD100_PEAK_TORQUE_NM = 16.0  # mjbots qdd100 beta 2 peak output torque (mjbots spec; the thesis URDF's effort 16 Nm)
QDD100_MAX_SPEED_RADPS = 50.0  # qdd100 no-load speed, 8.0 rev/s at the output (sim.servo_no_load_speed_rps, identified)
WATCHDOG_MIN_PERIODS = 2.0  # the moteus watchdog must outlast this many realtime loop periods (jitter) ...
WATCHDOG_MAX_PERIODS = 8.0  # ... and trip within this many (or WATCHDOG_FLOOR_S for a fast loop) ...
WATCHDOG_FLOOR_S = 0.05  # ... so a dead bridge leaves torque on for at most 50 ms (issue 16)


# --------------------------------------------------------------------------------------- robot
# fields of older robot files that are gone (typed_config tells a file that sets one why, not "unknown field")
LOCKSTEP_RETIRED = ("was retired: a lockstep wait ends on its answer or when the peer's liveliness token goes, not on "
                    "a wall-clock guess (remove it; the protocol's one table is [lockstep], shared/lockstep.py)")


@dataclass(frozen=True)
class Geometry:
    """Leg and boom geometry (ROBOT_FACTS §2-3)."""

    thigh_length_m: float = field(metadata=_pos("m"))
    shank_length_m: float = field(metadata=_pos("m"))
    pitch_axis_height_m: float = field(metadata=_pos("m"))
    boom_to_hip_m: float = field(metadata=_pos("m"))
    leg_plane_offset_m: float
    hip_tangential_offset_m: float
    pitch_zero_deg: float = field(metadata={"min": -90.0, "max": 90.0, "unit": "deg"})
    yaw_zero_deg: float = field(metadata={"min": -360.0, "max": 360.0, "unit": "deg"})
    parkour_length_per_turn_m: float = field(metadata=_pos("m"))
    pitch_limits_rad: tuple[float, float]
    # leg frame vs boom: extrinsic angles about (travel, outward along the boom, up), rad
    hip_mount_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def validate(self) -> None:
        lo, hi = self.pitch_limits_rad
        if lo >= hi:
            raise ConfigError("pitch_limits_rad", "lower limit must be below upper limit",
                              list(self.pitch_limits_rad))

    @property
    def parkour_radius_m(self) -> float:
        return self.parkour_length_per_turn_m / (2.0 * math.pi)


@dataclass(frozen=True)
class Link:
    mass_kg: float = field(metadata=_pos("kg"))
    com_m: tuple[float, float, float]
    inertia_kgm2: tuple[float, float, float] = field(metadata={"gt": 0.0})


@dataclass(frozen=True)
class Masses:
    """Masses and inertias (ROBOT_FACTS §4)."""

    exertion_mass_kg: float = field(metadata=_pos("kg"))
    hip_bracket: Link
    thigh: Link
    shank: Link
    foot_radius_m: float = field(metadata=_pos("m"))
    boom_mass_kg: float = field(metadata=_pos("kg"))


POSITION_LIMIT_MAX_RAD = 4.0 * math.pi  # joint position limits stay within two turns either way


@dataclass(frozen=True)
class Servo:
    id: int = field(metadata={"min": 1, "max": 127})
    gear_ratio: float = field(metadata=_within(0.0, 100.0, gt=True))
    sign: int = field(metadata={"min": -1, "max": 1})
    zero_offset_rad: float = field(default=0.0, metadata=_within(-1000.0, 1000.0, "rad"))

    def validate(self) -> None:
        if self.sign not in (-1, 1):
            raise ConfigError("sign", "must be 1 or -1", self.sign)


@dataclass(frozen=True)
class EncoderSource:
    """A boom encoder read as a moteus auxiliary encoder of one servo."""

    servo: Literal["hip", "knee"]
    aux: Literal[1, 2]
    sign: int = field(default=1, metadata={"min": -1, "max": 1})
    zero_offset_rad: float = field(default=0.0, metadata=_within(-1000.0, 1000.0, "rad"))

    def validate(self) -> None:
        if self.sign not in (-1, 1):
            raise ConfigError("sign", "must be 1 or -1", self.sign)


@dataclass(frozen=True)
class Servos:
    _retired: ClassVar[dict[str, str]] = {"lockstep_wait_s": LOCKSTEP_RETIRED,
                                          "lockstep_answer_wait_s": LOCKSTEP_RETIRED}
    interface: str
    channel: str
    bus_id: int = field(metadata=_within(0, 255))
    # at most the servo's peak (QDD100_PEAK_TORQUE_NM at the output shaft: times the gear ratio, joint side)
    torque_limit_nm: float = field(metadata=_pos("Nm"))
    position_limits_rad: tuple[float, float]
    # a few realtime loop periods (WATCHDOG_MIN_PERIODS..WATCHDOG_MAX_PERIODS of control.rate_hz), never over 0.1 s
    watchdog_timeout_s: float = field(metadata=_within(0.0, 0.1, "s", gt=True))
    command_staleness_s: float = field(metadata=_within(0.0, 0.1, "s", gt=True))  # below the watchdog
    call_timeout_s: float = field(metadata=_within(0.0, 1.0, "s", gt=True))
    safe_mode: Literal["damping", "stop"]
    damping_kd: float = field(metadata=_within(0.0, 5.0, "Nm s/rad"))
    hip: Servo
    knee: Servo
    pitch_encoder: EncoderSource
    yaw_encoder: EncoderSource
    # where the controller's joint PD runs: "bridge" evaluates it on the last measured state once per
    # tick and sends pure torque; "servo" sends the targets with kp_scale / kd_scale and the servo runs the PD at
    # its own rate on its own measurement (moteus position mode), independent of the loop's rate and latency
    pd_in: Literal["bridge", "servo"] = "bridge"
    # the servos' configured position-loop gains (moteus servo.pid_position.kp / kd, servo side), which the
    # kp_scale / kd_scale of pd_in = "servo" multiply; the sim's are sim.servo_kp_nm_per_rev / servo_kd_nms_per_rev
    pid_kp_nm_per_rev: float = field(default=50.0, metadata=_within(0.0, 1000.0, "Nm/rev", gt=True))
    pid_kd_nms_per_rev: float = field(default=1.0, metadata=_within(0.0, 50.0, "Nm s/rev", gt=True))

    def validate(self) -> None:
        if self.hip.id == self.knee.id:
            raise ConfigError("knee.id", "must differ from hip.id", self.knee.id)
        lo, hi = self.position_limits_rad
        if lo >= hi:
            raise ConfigError("position_limits_rad", "lower limit must be below upper limit",
                              list(self.position_limits_rad))
        if not (lo >= -POSITION_LIMIT_MAX_RAD and hi <= POSITION_LIMIT_MAX_RAD):
            raise ConfigError("position_limits_rad", f"must lie within +-{POSITION_LIMIT_MAX_RAD} rad",
                              list(self.position_limits_rad))
        gear = min(self.hip.gear_ratio, self.knee.gear_ratio)
        if self.torque_limit_nm > QDD100_PEAK_TORQUE_NM * gear:
            raise ConfigError("torque_limit_nm", f"must be <= the qdd100 peak {QDD100_PEAK_TORQUE_NM} Nm x the "
                              f"smallest gear ratio {gear} = {QDD100_PEAK_TORQUE_NM * gear} Nm (joint side)",
                              self.torque_limit_nm)
        if self.command_staleness_s >= self.watchdog_timeout_s:
            raise ConfigError("command_staleness_s", f"must be below watchdog_timeout_s ({self.watchdog_timeout_s} s):"
                              " the bridge's own safe state comes before the servo watchdog", self.command_staleness_s)


GAIN_KP_MAX = 500.0  # Nm/rad: 1 mrad of error already gives the 0.5 Nm a joint holds against friction
GAIN_KD_MAX = 10.0  # Nm s/rad: far beyond the ~0.5 that is stable with a 2 ms loop delay (sim_tuned.toml)


@dataclass(frozen=True)
class StateGains:
    """Joint PD gains (hip, knee) and polar target of one controller state."""

    kp: tuple[float, float]
    kd: tuple[float, float]
    r_m: float | None = None
    theta_deg: float | None = None

    def validate(self) -> None:
        for name, top in (("kp", GAIN_KP_MAX), ("kd", GAIN_KD_MAX)):
            for i, g in enumerate(getattr(self, name)):
                if g < 0:
                    raise ConfigError(f"{name}[{i}]", "gain must be >= 0", g)
                if g > top:
                    raise ConfigError(f"{name}[{i}]", f"gain must be <= {top}", g)


@dataclass(frozen=True)
class ClimbGains:
    """TOUCHDOWN's joint PD gains (hip, knee) after a climb: a landing at least ``min_rise_m`` above its take-off."""

    kp: tuple[float, float]
    kd: tuple[float, float]
    min_rise_m: float = field(default=0.05, metadata={"min": 0.0, "unit": "m"})

    def validate(self) -> None:
        StateGains(self.kp, self.kd).validate()


@dataclass(frozen=True)
class States:
    """Per-state gains and targets (ROBOT_FACTS §6). ``theta_deg`` unset means the plan's staging angle.

    ``touchdown_climb`` (optional) replaces TOUCHDOWN's gains after a climb onto a box: a climb lands near its apex,
    slowly, and a knee soft enough to absorb a drop carries too little weight there for the foot to grip."""

    staging: StateGains
    exertion: StateGains
    flight: StateGains
    touchdown: StateGains
    reposition: StateGains
    final_staging_theta_deg: float
    touchdown_climb: ClimbGains | None = None


def _check_enabled(enabled: bool, name: str, value: float) -> None:
    if enabled and not value > 0.0:
        raise ConfigError(name, "must be > 0 when enabled", value)


@dataclass(frozen=True)
class AlignTimeout:
    """REPOSITION -> STAGING also after the leg was settled (foot speed < align_speed_max_mps) this long outside
    the angle window (off in the thesis)."""

    enabled: bool = False
    timeout_s: float = field(default=0.0, metadata={"min": 0.0, "unit": "s"})

    def validate(self) -> None:
        _check_enabled(self.enabled, "timeout_s", self.timeout_s)


@dataclass(frozen=True)
class SettledTouchdown:
    """FLIGHT -> TOUCHDOWN also when the leg is compressed to r <= ``r_m`` with a still foot (foot speed <
    landed_speed_max_mps): a soft landing whose torque stays under the contact threshold (off in the thesis)."""

    enabled: bool = False
    r_m: float = field(default=0.0, metadata={"min": 0.0, "unit": "m"})

    def validate(self) -> None:
        _check_enabled(self.enabled, "r_m", self.r_m)


@dataclass(frozen=True)
class DescentTouchdown:
    """FLIGHT -> TOUCHDOWN also when the estimator's foot, once falling faster than ``speed_mps`` (parkour frame),
    stops falling (off in the thesis)."""

    enabled: bool = False
    speed_mps: float = field(default=0.0, metadata={"min": 0.0, "unit": "m/s"})

    def validate(self) -> None:
        _check_enabled(self.enabled, "speed_mps", self.speed_mps)


@dataclass(frozen=True)
class StandingLaunch:
    """STAGING -> EXERTION also needs the estimator's foot speed (parkour frame) below ``foot_speed_max_mps``;
    skipped when the input carries no foot velocity (off in the thesis)."""

    enabled: bool = False
    foot_speed_max_mps: float = field(default=0.0, metadata={"min": 0.0, "unit": "m/s"})

    def validate(self) -> None:
        _check_enabled(self.enabled, "foot_speed_max_mps", self.foot_speed_max_mps)


@dataclass(frozen=True)
class Triggers:
    """Transition thresholds (ROBOT_FACTS §6)."""

    launch_speed_max_mps: float = field(metadata={"min": 0.0})
    launch_r_min_m: float = field(metadata=_pos("m"))
    launch_r_max_m: float = field(metadata=_pos("m"))
    launch_theta_tol_deg: float = field(metadata={"min": 0.0})
    takeoff_r_m: float = field(metadata=_pos("m"))
    touchdown_r_max_m: float = field(metadata=_pos("m"))
    landed_speed_max_mps: float = field(metadata={"min": 0.0})
    landed_r_max_m: float = field(metadata=_pos("m"))
    align_speed_max_mps: float = field(metadata={"min": 0.0})
    align_theta_tol_deg: float = field(metadata={"min": 0.0})
    align_timeout: AlignTimeout = field(default_factory=AlignTimeout)
    settled_touchdown: SettledTouchdown = field(default_factory=SettledTouchdown)
    descent_touchdown: DescentTouchdown = field(default_factory=DescentTouchdown)
    standing_launch: StandingLaunch = field(default_factory=StandingLaunch)

    def validate(self) -> None:
        if self.launch_r_min_m > self.launch_r_max_m:
            raise ConfigError("launch_r_min_m", "must be <= launch_r_max_m", self.launch_r_min_m)


@dataclass(frozen=True)
class Contact:
    """Touchdown detection from joint torques (ROBOT_FACTS §7)."""

    threshold_nm: float = field(metadata=_pos("Nm"))
    climb_threshold_nm: float = field(metadata=_pos("Nm"))
    climb_height_m: float = field(metadata=_pos("m"))


def _check_ascending(name: str, seq: tuple[float, ...]) -> None:
    if any(b <= a for a, b in itertools.pairwise(seq)):
        raise ConfigError(name, "must be strictly ascending", seq)


@dataclass(frozen=True)
class ReplanDrift:
    """Replan mode: before a launch the foot must be within ``distance_m`` of the plan's take-off point, else the
    core asks for a plan from where it is, at most ``max_per_jump`` times per jump (off in the thesis)."""

    enabled: bool = False
    distance_m: float = field(default=0.0, metadata={"min": 0.0, "unit": "m"})
    max_per_jump: int = field(default=2, metadata={"min": 0})

    def validate(self) -> None:
        _check_enabled(self.enabled, "distance_m", self.distance_m)


@dataclass(frozen=True)
class LaunchTableConfig:
    """Identified launch table (``launch_model = "table"``): per planned launch angle ``theta_deg`` (ascending) the
    launch speed (m/s, ascending) each force of ``force_n`` (N, ascending) gives; ``v_dz_mps`` holds one such table
    per landing height ``dz_m`` (m above the take-off, ascending, without 0: that is ``v_mps``)."""

    theta_deg: tuple[float, ...] = ()
    force_n: tuple[float, ...] = ()
    v_mps: tuple[tuple[float, ...], ...] = ()
    dz_m: tuple[float, ...] = ()
    v_dz_mps: tuple[tuple[tuple[float, ...], ...], ...] = ()

    def check(self) -> None:
        """ConfigError unless the table is usable (called when the launch model is ``table``)."""
        th, f = self.theta_deg, self.force_n
        if len(th) < 1 or len(f) < 2:
            raise ConfigError("launch_table.force_n", "the table needs >= 1 angle and >= 2 forces", f)
        for name, seq in (("launch_table.theta_deg", th), ("launch_table.force_n", f)):
            _check_ascending(name, seq)
        dz, vdz = self.dz_m, self.v_dz_mps
        if any(b <= a for a, b in itertools.pairwise(dz)) or 0.0 in dz:
            raise ConfigError("launch_table.dz_m", "must be strictly ascending and leave out 0 (the base table)", dz)
        if len(vdz) != len(dz):
            raise ConfigError("launch_table.v_dz_mps", f"needs one table per launch_table.dz_m ({len(dz)})", vdz)
        for name, table in (("launch_table.v_mps", self.v_mps),
                            *((f"launch_table.v_dz_mps[{k}]", t) for k, t in enumerate(vdz))):
            if len(table) != len(th) or any(len(row) != len(f) for row in table):
                raise ConfigError(name, f"needs {len(th)} rows of {len(f)} speeds", table)
            for i, row in enumerate(table):
                _check_ascending(f"{name}[{i}]", row)


@dataclass(frozen=True)
class TargetSlew:
    """PD targets of STAGING, TOUCHDOWN and REPOSITION ramp from the joint angles at the state's entry at
    ``rate_radps`` per joint instead of stepping (off in the thesis)."""

    enabled: bool = False
    rate_radps: float = field(default=0.0, metadata={"min": 0.0, "unit": "rad/s"})

    def validate(self) -> None:
        _check_enabled(self.enabled, "rate_radps", self.rate_radps)


@dataclass(frozen=True)
class FlightPlacement:
    """Flight foot placement (off in the thesis): the hip arc (at planner.g_mps2) fitted to the last ``window_s``
    of estimates picks the flight leg angle, within +-``max_deg`` of states.flight.theta_deg, whose foot meets the
    planned landing; slewed at <= ``rate_degps`` from ``start_s`` after lift-off, frozen ``freeze_s`` before the
    predicted touchdown, fitted once the leg is within ``settle_deg`` of its flight angle, moved only after the
    apex with ``after_apex``."""

    enabled: bool = False
    max_deg: float = field(default=15.0, metadata={"min": 0.0, "max": 45.0, "unit": "deg"})
    rate_degps: float = field(default=100.0, metadata=_pos("deg/s"))
    start_s: float = field(default=0.04, metadata={"min": 0.0, "unit": "s"})
    window_s: float = field(default=0.04, metadata=_pos("s"))
    freeze_s: float = field(default=0.03, metadata={"min": 0.0, "unit": "s"})
    settle_deg: float = field(default=5.0, metadata=_pos("deg"))
    after_apex: bool = True


@dataclass(frozen=True)
class Control:
    _retired: ClassVar[dict[str, str]] = {"lockstep_plan_wait_s": LOCKSTEP_RETIRED}
    rate_hz: float = field(metadata={"gt": 0.0, "max": 10000.0, "unit": "Hz"})
    trigger: Literal["estimate", "rate"]
    feedback: Literal["thesis", "replan", "off"]
    backflip: bool
    input_staleness_s: float = field(metadata=_within(0.0, 1.0, "s", gt=True))
    replan_timeout_s: float = field(metadata=_within(0.0, 60.0, "s", gt=True))
    g_feedback_mps2: float = field(metadata=_pos("m/s^2"))
    replan_drift: ReplanDrift = field(default_factory=ReplanDrift)
    launch_model: Literal["energy", "table"] = "energy"  # exertion force: the thesis' m v^2 / (2 d), or launch_table
    launch_table: LaunchTableConfig = field(default_factory=LaunchTableConfig)
    target_slew: TargetSlew = field(default_factory=TargetSlew)
    placement: FlightPlacement = field(default_factory=FlightPlacement)
    # a fresh (restarted) controller flies its first plan from the jump whose take-off point the foot is within this
    # distance of (m), and holds if none (services/controller/resume.py)
    resume_tol_m: float = field(default=0.15, metadata=_within(0.0, 1.0, "m", gt=True))
    # fault injection (bench/faults.py runaway, issue 16): every command's torque negated at the state it answers
    fault_flip_torque: bool = False

    def validate(self) -> None:
        if self.launch_model == "table":
            self.launch_table.check()


@dataclass(frozen=True)
class Estimator:
    velocity_window: int = field(metadata={"min": 3, "max": 101})
    velocity_polyorder: int = field(metadata={"min": 1, "max": 5})
    input_staleness_s: float = field(metadata=_within(0.0, 1.0, "s", gt=True))

    def validate(self) -> None:
        if self.velocity_window % 2 == 0:
            raise ConfigError("velocity_window", "must be odd", self.velocity_window)
        if self.velocity_polyorder >= self.velocity_window:
            raise ConfigError("velocity_polyorder", "must be < velocity_window", self.velocity_polyorder)


@dataclass(frozen=True)
class PlannerModel:
    """Constants of the planning model (ROBOT_FACTS §10a) and the jump limits."""

    g_mps2: float = field(metadata=_pos("m/s^2"))
    takeoff_r_m: float = field(metadata=_pos("m"))
    flight_r_m: float = field(metadata=_pos("m"))
    flight_theta_deg: float
    knee_l1_m: float = field(metadata=_pos("m"))
    knee_l2_m: float = field(metadata=_pos("m"))
    t_min_s: float = field(metadata=_pos("s"))
    t_max_s: float = field(metadata=_pos("s"))
    v_min_mps: float = field(metadata=_pos("m/s"))
    v_max_mps: float = field(metadata=_pos("m/s"))
    theta_min_deg: float = field(metadata={"gt": 0.0, "max": 90.0})
    theta_max_deg: float = field(metadata={"gt": 0.0, "max": 90.0})
    # work budget of a plan's lower bound, in arc bounds computed (work, not time: the status never depends on load)
    bound_work_arcs: int = field(default=300_000, metadata={"min": 1, "max": 100_000_000})
    certify_replans: bool = True  # after a quick replan, prove its bound in the background and republish
    # the robot's own landing pad (m), added to the course's edge_margin_m for every landing: the course margin is
    # the user's minimum for the foot point; a real foot has a radius and moves after touchdown (the sim's foot
    # slides 1-4 cm while it absorbs and repositions), so a landing at the bare margin can slide off the edge
    landing_pad_m: float = field(default=0.0, metadata={"min": 0.0, "unit": "m"})
    # plans keep this much launch speed (m/s) below v_max_mps when a plan of the wanted jump count exists within it,
    # else they use the full range: a minimum-time plan puts its long jumps at v_max, and a landing a few mm short
    # then leaves the next jump no speed to make up for it (a replan adds a jump).  0 = always the full range
    v_reserve_mps: float = field(default=0.0, metadata={"min": 0.0, "unit": "m/s"})
    # room kept free ahead of every landing where the surface ends at a box edge, on top of edge margin and pad: the
    # foot slides forward after a touchdown (the boom carries the flight's speed), never back.  0 = symmetric margins
    landing_slide_m: float = field(default=0.0, metadata={"min": 0.0, "max": 0.5, "unit": "m"})
    # the speed reserve's twin for the launch angle (deg below theta_max_deg): a minimum-time plan puts the landing
    # before a tall box where the jump over it needs theta_max, and a landing 1.5 cm past it leaves no jump over the
    # box at all (the seed course in real time: "obstacle 5 cannot be passed" from x = 5.715 m).  0 = the full range
    theta_reserve_deg: float = field(default=0.0, metadata={"min": 0.0, "max": 45.0, "unit": "deg"})

    def validate(self) -> None:
        for lo, hi in (("t_min_s", "t_max_s"), ("v_min_mps", "v_max_mps"), ("theta_min_deg", "theta_max_deg")):
            if getattr(self, lo) > getattr(self, hi):
                raise ConfigError(lo, f"must be <= {hi} ({getattr(self, hi)})", getattr(self, lo))


@dataclass(frozen=True)
class Sim:
    _retired: ClassVar[dict[str, str]] = {"lockstep_stall_s": LOCKSTEP_RETIRED}
    rate_hz: float = field(metadata={"gt": 0.0, "max": 10000.0, "unit": "Hz"})
    substeps: int = field(metadata={"min": 1, "max": 100})
    boom_inertia_kgm2: float = field(metadata={"min": 0.0})
    counterweight_kg: float = field(metadata={"min": 0.0})
    counterweight_arm_m: float = field(metadata={"min": 0.0})
    friction: float = field(metadata={"min": 0.0})
    servo_watchdog_s: float = field(metadata=_within(0.0, 1.0, "s", gt=True))
    # *_per_s2 / *_per_s: MuJoCo's mass-normalised contact stiffness / damping (solref < 0)
    gravity_mps2: float = field(default=9.80665, metadata=_pos("m/s^2"))
    boom_com_m: float = field(default=0.2, metadata={"min": 0.0, "unit": "m"})
    counterbalance_nm: float = field(default=0.0, metadata={"min": 0.0, "unit": "Nm"})
    boom_damping_nms: tuple[float, float] = (0.0, 0.0)
    joint_damping_nms: tuple[float, float] = (0.0, 0.0)
    joint_frictionloss_nm: tuple[float, float] = (0.0, 0.0)
    armature_kgm2: tuple[float, float] = (0.0, 0.0)
    contact_stiffness_per_s2: float = field(default=2500.0, metadata=_pos("1/s^2"))
    contact_damping_per_s: float = field(default=10.0, metadata=_pos("1/s"))
    servo_kp_nm_per_rev: float = field(default=50.0, metadata={"min": 0.0, "unit": "Nm/rev"})
    servo_kd_nms_per_rev: float = field(default=1.0, metadata={"min": 0.0, "unit": "Nm s/rev"})
    servo_stall_torque_nm: float = field(default=1e6, metadata=_pos("Nm"))
    servo_no_load_speed_rps: float = field(default=1e6, metadata=_pos("rev/s"))
    start_theta_deg: float = field(default=115.0, metadata={"gt": 0.0, "max": 180.0, "unit": "deg"})
    obstacle_depth_m: float = field(default=0.4, metadata=_pos("m"))

    def validate(self) -> None:
        for name in ("boom_damping_nms", "joint_damping_nms", "joint_frictionloss_nm", "armature_kgm2"):
            for i, v in enumerate(getattr(self, name)):
                if v < 0:
                    raise ConfigError(f"{name}[{i}]", "must be >= 0", v)


@dataclass(frozen=True)
class Lockstep:
    """The lockstep protocol's one settings table (shared/lockstep.py).  In lockstep every wait (the bridge for the
    controller's answer, the controller for a plan, the sim for frames) ends on its answer, or when a peer it waits on
    leaves the bus (its liveliness token: at once for a killed process, after its zenoh lease for a hung one)."""

    # the last resort for a peer that is on the bus but never answers (a lost message, a bug): after this long (wall
    # s) without progress, and while no peer shows a plan-wait token, the wait ends, counted and logged as stuck
    stuck_s: float = field(default=600.0, metadata=_within(0.0, 3600.0, "s", gt=True))
    # a replan request without an answer is sent again this often (wall s; the planner drops duplicates)
    replan_resend_s: float = field(default=1.0, metadata=_within(0.0, 60.0, "s", gt=True))


@dataclass(frozen=True)
class Tracker:
    """The obstacle tracker (issue 18): the course's live source, like MPPC's Vicon stream.  In a sim run the sim
    shows its boxes at ``rate_hz`` and ``hopper-tracker`` republishes each view ``latency_s`` later with Gaussian
    noise of ``noise_m`` on x (seeded: the same run gives the same noise)."""

    rate_hz: float = field(default=100.0, metadata=_within(0.0, 1000.0, "Hz", gt=True))
    latency_s: float = field(default=0.02, metadata=_within(0.0, 1.0, "s"))
    noise_m: float = field(default=0.002, metadata=_within(0.0, 0.1, "m"))
    seed: int = field(default=0, metadata={"min": 0})
    # the planner takes a box as moved when the tracker puts it this far (m) from where it planned with it: the
    # tracker's noise never replans, a hand's move does
    deadband_m: float = field(default=0.01, metadata=_within(0.0, 1.0, "m", gt=True))


@dataclass(frozen=True)
class Realtime:
    """Scheduling of each service process (shared/realtime.py), applied by the service itself at start-up."""

    enabled: bool = True       # false: every process keeps the OS defaults
    in_lockstep: bool = False  # apply in lockstep too (there time waits for every process anyway)
    # the CPU wake-up latency (µs) every service and launcher asks the kernel for (PM QoS, /dev/cpu_dma_latency),
    # in both clocks: 0 = idle CPUs poll instead of halting; -1 = ask nothing (shared/realtime.hold_cpu_latency)
    cpu_latency_us: int = field(default=-1, metadata={"min": -1, "max": 10_000_000})
    router: ProcessSettings = field(default_factory=ProcessSettings)
    sim: ProcessSettings = field(default_factory=ProcessSettings)
    motor_bridge: ProcessSettings = field(default_factory=ProcessSettings)
    estimator: ProcessSettings = field(default_factory=ProcessSettings)
    controller: ProcessSettings = field(default_factory=ProcessSettings)
    planner: ProcessSettings = field(default_factory=ProcessSettings)
    recorder: ProcessSettings = field(default_factory=ProcessSettings)
    tracker: ProcessSettings = field(default_factory=ProcessSettings)  # off the control path: the OS defaults

    def for_service(self, service: str) -> ProcessSettings | None:
        """The settings of ``service`` (None for a process without a table: viewers, tools)."""
        value = getattr(self, service, None)
        return value if isinstance(value, ProcessSettings) else None


@dataclass(frozen=True)
class Safety:
    """Arming and the motor bridge's divergence guard (issue 16); defaulted so older robot files load.

    The bridge latches its safe state (a new arm is needed) on: a controller restart or a new controller session,
    ``max_safe_entries`` safe-state entries within ``safe_entry_window_s``, or the guard: a joint or boom speed over
    its limit for ``guard_persist_s``, or the foot further than ``plan_margin_m`` outside every plan's x range.
    """

    max_safe_entries: int = field(default=5, metadata={"min": 1, "max": 1000})
    safe_entry_window_s: float = field(default=10.0, metadata=_within(0.0, 3600.0, "s", gt=True))
    # over 0.1 s the thesis runs peak at 31 rad/s (hip, backflip), 0.88 m/s ahead, 0.10 m/s back (sim: 4, 0.76, 0.07)
    max_joint_speed_radps: float = field(default=45.0, metadata=_within(0.0, QDD100_MAX_SPEED_RADPS, "rad/s", gt=True))
    # boom speed along the course (m/s, parkour frame: yaw rate x parkour radius), forward and backward
    max_boom_speed_mps: float = field(default=2.5, metadata=_within(0.0, 10.0, "m/s", gt=True))
    max_reverse_speed_mps: float = field(default=0.4, metadata=_within(0.0, 10.0, "m/s", gt=True))
    guard_persist_s: float = field(default=0.1, metadata=_within(0.0, 0.25, "s"))
    plan_margin_m: float = field(default=0.5, metadata=_within(0.0, 10.0, "m", gt=True))
    # joint angles the leg never leaves in a course (rad, joint side, lo < hi): thesis runs hip -5.55..1.58 (backflip),
    # knee -2.65..0.00, the sim at rest knee -2.90; a flipped-torque loop spun them past (bench/faults.py --runaway)
    hip_range_rad: tuple[float, float] = (-6.0, 2.5)
    knee_range_rad: tuple[float, float] = (-3.3, 0.5)

    def validate(self) -> None:
        for name in ("hip_range_rad", "knee_range_rad"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(name, "must be two finite angles, lower first", [lo, hi])
            if not (lo >= -POSITION_LIMIT_MAX_RAD and hi <= POSITION_LIMIT_MAX_RAD):
                raise ConfigError(name, f"must lie within +-{POSITION_LIMIT_MAX_RAD} rad", [lo, hi])


@dataclass(frozen=True)
class RobotConfig:
    name: str
    geometry: Geometry
    masses: Masses
    servos: Servos
    states: States
    triggers: Triggers
    contact: Contact
    control: Control
    estimator: Estimator
    planner: PlannerModel
    sim: Sim
    realtime: Realtime = field(default_factory=Realtime)
    safety: Safety = field(default_factory=Safety)
    tracker: Tracker = field(default_factory=Tracker)
    lockstep: Lockstep = field(default_factory=Lockstep)

    def validate(self) -> None:
        """The servo watchdog is a few periods of the realtime loop (``control.rate_hz``), and the planner models the
        controller's take-off and flight radii."""
        period_s = 1.0 / self.control.rate_hz
        lo, hi = WATCHDOG_MIN_PERIODS * period_s, max(WATCHDOG_MAX_PERIODS * period_s, WATCHDOG_FLOOR_S)
        wd = self.servos.watchdog_timeout_s
        if not lo <= wd <= hi:
            raise ConfigError("servos.watchdog_timeout_s",
                              f"must be {WATCHDOG_MIN_PERIODS:g} to {WATCHDOG_MAX_PERIODS:g} periods of "
                              f"control.rate_hz ({self.control.rate_hz:g} Hz; up to {WATCHDOG_FLOOR_S} s for a fast "
                              f"loop): {lo:.4f} to {hi:.4f} s", wd)
        if self.servos.command_staleness_s < 2.0 * period_s:
            raise ConfigError("servos.command_staleness_s", f"must be >= 2 periods of control.rate_hz "
                              f"({2.0 * period_s:.4f} s): an answer is a period old when the next tick uses it",
                              self.servos.command_staleness_s)
        if self.planner.takeoff_r_m != self.triggers.takeoff_r_m:
            raise ConfigError("planner.takeoff_r_m", f"must equal triggers.takeoff_r_m ({self.triggers.takeoff_r_m} m)",
                              self.planner.takeoff_r_m)
        if self.planner.flight_r_m != self.states.flight.r_m:
            raise ConfigError("planner.flight_r_m", f"must equal states.flight.r_m ({self.states.flight.r_m} m)",
                              self.planner.flight_r_m)


# --------------------------------------------------------------------------------------- course
MAX_OBSTACLE_HEIGHT_M = 1.0  # no jump of the leg (v <= 3 m/s at <= 90 deg, g >= 4 m/s^2) clears more than ~1.2 m
MAX_LAP_M = 100.0  # a lap is the boom's parkour circle (7.2 m on the rig, ROBOT_FACTS §1)
MAX_LAPS = 10
START_Z_TOL_M = 0.01  # a course's start_z_m names the box top within this (m)
MAX_COURSE_X_M = 1000.0


@dataclass(frozen=True)
class Obstacle:
    """A box on the course: front edge ``x_m - width_m/2``, back edge ``x_m + width_m/2``."""

    x_m: float = field(metadata={"min": -MAX_COURSE_X_M, "max": MAX_COURSE_X_M, "unit": "m"})
    height_m: float = field(metadata={"gt": 0.0, "max": MAX_OBSTACLE_HEIGHT_M, "unit": "m"})
    width_m: float = field(metadata={"gt": 0.0, "max": MAX_LAP_M, "unit": "m"})

    @property
    def front_m(self) -> float:
        return self.x_m - self.width_m / 2.0

    @property
    def back_m(self) -> float:
        return self.x_m + self.width_m / 2.0


@dataclass(frozen=True)
class RestrictedArea:
    """No landing where ``abs(x - x_m) < half_width_m``."""

    x_m: float = field(metadata={"min": -MAX_COURSE_X_M, "max": MAX_COURSE_X_M, "unit": "m"})
    half_width_m: float = field(metadata={"gt": 0.0, "max": MAX_LAP_M, "unit": "m"})


@dataclass(frozen=True)
class Course:
    name: str
    start_x_m: float = field(metadata={"min": -MAX_COURSE_X_M, "max": MAX_COURSE_X_M, "unit": "m"})
    goal_x_m: float = field(metadata={"min": -MAX_COURSE_X_M, "max": MAX_COURSE_X_M, "unit": "m"})
    edge_margin_m: float = field(metadata={"min": 0.0, "max": 0.5, "unit": "m"})
    clearance_margin_m: float = field(metadata={"min": 0.0, "max": 0.5, "unit": "m"})
    n_jumps: int | None = field(default=None, metadata={"min": 1, "max": 200})
    obstacles: list[Obstacle] = field(default_factory=list)
    restricted: list[RestrictedArea] = field(default_factory=list)
    # where the run starts: on the floor (0), or on a box top -- its height (m) or its index (start_box)
    start_z_m: float = field(default=0.0, metadata={"min": 0.0, "max": MAX_OBSTACLE_HEIGHT_M, "unit": "m"})
    start_box: int | None = field(default=None, metadata={"min": 0})
    # laps of the boom's circle: obstacles and restricted areas describe the circle once (x in [start_x_m,
    # start_x_m + lap_m)); the run ends at goal_x_m in the last lap (unrolled x).  7.2 m = one yaw turn (ROBOT_FACTS §1)
    laps: int = field(default=1, metadata={"min": 1, "max": MAX_LAPS})
    lap_m: float = field(default=7.2, metadata={"gt": 0.0, "max": MAX_LAP_M, "unit": "m"})

    def start_point(self) -> tuple[float, float]:
        """The start ``(x, z)`` (m): on the floor, or on the top of ``start_box`` / the box at ``start_z_m``."""
        box = self.start_obstacle()
        return (self.start_x_m, 0.0 if box is None else self.obstacles[box].height_m)

    def start_obstacle(self) -> int | None:
        """Index of the obstacle the start stands on, or None (the floor)."""
        if self.start_box is not None:
            return self.start_box
        if self.start_z_m <= 0.0:
            return None
        for i, o in enumerate(self.obstacles):
            if o.front_m <= self.start_x_m <= o.back_m and abs(o.height_m - self.start_z_m) <= START_Z_TOL_M:
                return i
        return None

    def unrolled(self) -> Course:
        """The course the planner plans: every lap's copy of the obstacles and restricted areas (up to the goal)
        in unrolled x, ``laps = 1``; the course itself when it has one lap."""
        if self.laps == 1:
            return self
        obst = [replace(o, x_m=o.x_m + k * self.lap_m) for k in range(self.laps) for o in self.obstacles
                if o.front_m + k * self.lap_m < self.goal_x_m]
        areas = [replace(r, x_m=r.x_m + k * self.lap_m) for k in range(self.laps) for r in self.restricted
                 if r.x_m - r.half_width_m + k * self.lap_m < self.goal_x_m]
        return replace(self, obstacles=obst, restricted=areas, laps=1,
                       lap_m=max(self.lap_m, self.goal_x_m - self.start_x_m))

    def validate(self) -> None:
        self._validate_finite()
        if self.goal_x_m <= self.start_x_m:
            raise ConfigError("goal_x_m", f"must be beyond start_x_m ({self.start_x_m})", self.goal_x_m)
        if self.goal_x_m - self.start_x_m > self.laps * self.lap_m + 1e-9:
            raise ConfigError("goal_x_m", f"lies beyond {self.laps} lap(s) of lap_m = {self.lap_m} m from the start "
                              f"(set laps, at most {MAX_LAPS})", self.goal_x_m)
        if self.laps > 1:
            for i, o in enumerate(self.obstacles):
                if not (self.start_x_m < o.front_m and o.back_m < self.start_x_m + self.lap_m):
                    raise ConfigError(f"obstacles[{i}].x_m", f"must lie within the first lap ({self.start_x_m} to "
                                      f"{self.start_x_m + self.lap_m} m): a course with laps describes the circle "
                                      "once", o.x_m)
            for i, r in enumerate(self.restricted):
                if not (self.start_x_m <= r.x_m < self.start_x_m + self.lap_m):
                    raise ConfigError(f"restricted[{i}].x_m", "must lie within the first lap", r.x_m)
            self.unrolled().validate()  # lap copies must not overlap each other or the goal
        self._validate_start()
        order = sorted(range(len(self.obstacles)), key=lambda i: self.obstacles[i].x_m)
        for a, b in itertools.pairwise(order):
            oa, ob = self.obstacles[a], self.obstacles[b]
            if ob.front_m < oa.back_m:
                raise ConfigError(f"obstacles[{b}].x_m", f"overlaps obstacle {a} (back edge {oa.back_m:.3f} m)",
                                  ob.x_m)
        for i, o in enumerate(self.obstacles):
            # a box narrower than twice edge_margin_m has no landing room: it is one to clear, not to land on
            if o.front_m - self.edge_margin_m < self.goal_x_m < o.back_m + self.edge_margin_m:
                raise ConfigError("goal_x_m", f"lies on or within edge_margin_m of obstacle {i}", self.goal_x_m)
        for i, r in enumerate(self.restricted):
            if abs(self.goal_x_m - r.x_m) < r.half_width_m:
                raise ConfigError("goal_x_m", f"lies in restricted area {i}", self.goal_x_m)
        # a start inside a restricted area or within edge_margin_m of an edge is allowed: it is planned out of it

    def _validate_start(self) -> None:
        if self.start_box is not None:
            if self.start_box >= len(self.obstacles):
                raise ConfigError("start_box", f"no such obstacle (the course has {len(self.obstacles)})",
                                  self.start_box)
            o = self.obstacles[self.start_box]
            if not o.front_m <= self.start_x_m <= o.back_m:
                raise ConfigError("start_x_m", f"must lie on the top of start_box {self.start_box} "
                                  f"({o.front_m:.4f} to {o.back_m:.4f} m)", self.start_x_m)
            if self.start_z_m not in (0.0, o.height_m):
                raise ConfigError("start_z_m", f"disagrees with start_box {self.start_box} (height {o.height_m} m)",
                                  self.start_z_m)
            return
        box = self.start_obstacle()
        if self.start_z_m > 0.0 and box is None:
            raise ConfigError("start_z_m", f"is no box top at start_x_m = {self.start_x_m} m (a start is on the floor "
                              "or on a box)", self.start_z_m)
        if box is None:
            for i, o in enumerate(self.obstacles):
                if o.front_m <= self.start_x_m <= o.back_m:
                    raise ConfigError(f"obstacles[{i}].x_m", f"stands over the start (start_x_m = {self.start_x_m}) "
                                      f"on the floor: give start_z_m = {o.height_m} or start_box = {i} to start on its "
                                      "top", o.x_m)

    def _validate_finite(self) -> None:
        """Every number must be finite (a bus CourseSpec or a Course built in code can carry NaN or inf)."""
        nums = {"start_x_m": self.start_x_m, "goal_x_m": self.goal_x_m, "edge_margin_m": self.edge_margin_m,
                "clearance_margin_m": self.clearance_margin_m, "start_z_m": self.start_z_m, "lap_m": self.lap_m}
        for i, o in enumerate(self.obstacles):
            nums |= {f"obstacles[{i}].x_m": o.x_m, f"obstacles[{i}].height_m": o.height_m,
                     f"obstacles[{i}].width_m": o.width_m}
        for i, r in enumerate(self.restricted):
            nums |= {f"restricted[{i}].x_m": r.x_m, f"restricted[{i}].half_width_m": r.half_width_m}
        for name, v in nums.items():
            if not math.isfinite(v):
                raise ConfigError(name, "must be finite", v)


def load_robot(path: str | Path = DEFAULT_ROBOT) -> RobotConfig:
    """Load and validate a robot TOML file."""
    return load_toml(RobotConfig, path)


def load_course(path: str | Path = DEFAULT_COURSE) -> Course:
    """Load and validate a course TOML file."""
    return load_toml(Course, path)


def resolve_config_path(folder: str, name_or_path: str | Path) -> Path:
    """A file name in ``config/<folder>/`` (``seed_parkour`` -> config/courses/seed_parkour.toml) or a path as it is
    (a ``.toml`` name, or any file that exists)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return CONFIG_DIR / folder / f"{name_or_path}.toml"


def resolve_robot_path(name_or_path: str | Path) -> Path:
    """``thesis_leg_v2`` or a path -> the TOML path."""
    return resolve_config_path("robots", name_or_path)


def resolve_course_path(name_or_path: str | Path) -> Path:
    """``seed_parkour`` or a path -> the TOML path."""
    return resolve_config_path("courses", name_or_path)


# --------------------------------------------------------------------------------------- bus form
def course_to_spec(course: Course, stamp_ns: int = 0, seq: int = 0) -> CourseSpec:
    """The course as a :class:`~shared.messages.CourseSpec` bus message (``n_jumps`` None -> 0)."""
    return CourseSpec(stamp_ns=stamp_ns, seq=seq, name=course.name, start_x_m=course.start_x_m,
                      goal_x_m=course.goal_x_m, n_jumps=course.n_jumps or 0, edge_margin_m=course.edge_margin_m,
                      clearance_margin_m=course.clearance_margin_m,
                      obstacles=tuple(ObstacleSpec(o.x_m, o.height_m, o.width_m) for o in course.obstacles),
                      restricted=tuple(AreaSpec(r.x_m, r.half_width_m) for r in course.restricted),
                      start_z_m=course.start_z_m, start_box=-1 if course.start_box is None else course.start_box,
                      laps=course.laps, lap_m=course.lap_m)


def course_from_spec(spec: CourseSpec) -> Course:
    """Validate a bus course like a course file (raises ConfigError naming the field)."""
    data = {"name": spec.name, "start_x_m": spec.start_x_m, "goal_x_m": spec.goal_x_m,
            "edge_margin_m": spec.edge_margin_m, "clearance_margin_m": spec.clearance_margin_m,
            "obstacles": [{"x_m": o.x_m, "height_m": o.height_m, "width_m": o.width_m} for o in spec.obstacles],
            "restricted": [{"x_m": r.x_m, "half_width_m": r.half_width_m} for r in spec.restricted],
            "start_z_m": spec.start_z_m, "laps": spec.laps, "lap_m": spec.lap_m}
    if spec.start_box >= 0:
        data["start_box"] = spec.start_box
    if spec.n_jumps:
        data["n_jumps"] = spec.n_jumps
    return build(Course, data)
