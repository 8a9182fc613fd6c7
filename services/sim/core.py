"""The simulator's pure stepping core: MuJoCo rig + simulated moteus servos.  No clock, no network.

Use::

    core = SimCore(robot, course)                 # starts in model.default_start_pose
    reply = core.handle_frame(arb_id, data)       # a moteus request -> Reply (or None), at sim time t_k
    if core.all_commanded:                        # every servo got its frame of this tick
        core.step()                               # advance one control period (sim.substeps physics steps)
    truth = core.truth()

Sim time is ``tick * period_ns`` (integer ns), so runs are bit-for-bit repeatable.  The servos'
control law and watchdog are evaluated at every physics sub-step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
from moteus.protocol import Mode, Register

from services.sim import model as mdl
from services.sim.servos import (
    UNDER_COMMAND,
    Readout,
    Reply,
    ServoParams,
    SimServo,
    decode_request,
    encode_reply,
    encoder_rev,
    register_values,
)
from shared import messages as m
from shared.config import Course, EncoderSource, RobotConfig
from shared.joint_units import JointUnits
from shared.scenario import Scenario, ScenarioPlayer, Started

_ENCODER_REGS = {1: (int(Register.ENCODER_1_POSITION), int(Register.ENCODER_1_VELOCITY)),
                 2: (int(Register.ENCODER_2_POSITION), int(Register.ENCODER_2_VELOCITY))}
YAW, PITCH, HIP, KNEE = range(4)  # dof indices, in model.JOINTS order


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at the current sim time.  x is parkour x (along the unrolled circle), z is height above
    the floor; boom angles are in the thesis logging convention (what perfect boom encoders read)."""

    sim_time_ns: int
    foot_x_m: float
    foot_z_m: float
    hip_z_m: float
    contact: bool
    pitch_pos_rad: float
    yaw_pos_rad: float

    def message(self, seq: int) -> m.SimTruth:
        """As the bus message (stamped with sim time)."""
        return m.SimTruth(stamp_ns=self.sim_time_ns, seq=seq, sim_time_s=self.sim_time_ns * 1e-9,
                          foot_x_m=self.foot_x_m, foot_z_m=self.foot_z_m, hip_z_m=self.hip_z_m, contact=self.contact,
                          pitch_rad=self.pitch_pos_rad, yaw_rad=self.yaw_pos_rad)


@dataclass(frozen=True, slots=True)
class ModeChange:
    """A servo's mode changed (``at_s``: sim time; a watchdog trip: when it tripped, ``after_command_ms`` after the
    servo's last command frame)."""

    servo_id: int
    old: int
    new: int
    at_s: float
    watchdog: bool
    after_command_ms: float

    def describe(self) -> str:
        if self.watchdog:
            return (f"servo {self.servo_id}: mode {self.old} -> {self.new} (watchdog timeout) at sim t = "
                    f"{self.at_s:.4f} s, {self.after_command_ms:.1f} ms after its last command frame")
        return f"servo {self.servo_id}: mode {self.old} -> {self.new} at sim t = {self.at_s:.4f} s"


@dataclass(frozen=True, slots=True)
class _Joint:
    dof: int
    units: JointUnits


class SimCore:
    """The rig and its two servos.

    :param robot: robot config (geometry, masses, servos, ``[sim]``).
    :param course: obstacles to place on the parkour circle (None: flat floor).
    :param start: initial pose (default :func:`~services.sim.model.default_start_pose`).
    :param scenario: obstacle moves to play over the run (the boxes are MuJoCo mocap bodies).
    """

    def __init__(self, robot: RobotConfig, course: Course | None = None, start: mdl.Pose | None = None,
                 scenario: Scenario | None = None) -> None:
        self.robot = robot
        self.model = mujoco.MjModel.from_xml_string(mdl.build_mjcf(robot, course))
        self.data = mujoco.MjData(self.model)
        self.substeps = robot.sim.substeps
        self.period_ns = round(1e9 / robot.sim.rate_hz)
        self.substep_s = self.model.opt.timestep
        self.substep_ns = self.period_ns // self.substeps
        self.tick = 0
        self.substep_in_tick = 0  # physics steps done of the current tick (real time only; lockstep: always 0)
        servos = robot.servos
        self.joints = {servos.hip.id: _Joint(HIP, JointUnits.from_config(servos.hip)),
                       servos.knee.id: _Joint(KNEE, JointUnits.from_config(servos.knee))}
        self.servos = {servos.hip.id: SimServo(ServoParams.from_config(robot, servos.hip)),
                       servos.knee.id: SimServo(ServoParams.from_config(robot, servos.knee))}
        self.servo_ids = frozenset(self.servos)
        self._modes = {sid: servo.mode for sid, servo in self.servos.items()}  # as last reported by mode_changes
        self._encoders = self._encoder_map(robot)
        self._pending: set[int] = set()
        self._foot_geom = self.model.geom(mdl.FOOT_GEOM).id
        self._foot_site = self.model.site(mdl.FOOT_GEOM).id
        self._hip_body = self.model.body("thigh").id
        self.obstacles = list(course.obstacles) if course is not None else []
        if scenario is not None and course is not None:
            scenario.check_course(course)
        self.player = ScenarioPlayer(self.obstacles, scenario)
        self._mocap = [int(self.model.body(f"obstacle{i}").mocapid[0]) for i in range(len(self.obstacles))]
        self.moves: list[Started] = []  # moves begun since the shell last took them (:meth:`take_moves`)
        self.set_pose(start or mdl.default_start_pose(robot))

    @staticmethod
    def _encoder_map(robot: RobotConfig) -> dict[int, list[tuple[EncoderSource, str]]]:
        """servo id -> the boom encoders wired to its aux ports, with the boom angle each reads."""
        out: dict[int, list[tuple[EncoderSource, str]]] = {}
        for enc, angle in ((robot.servos.pitch_encoder, "pitch"), (robot.servos.yaw_encoder, "yaw")):
            out.setdefault(getattr(robot.servos, enc.servo).id, []).append((enc, angle))
        return out

    # ---------------------------------------------------------------------------------- state
    def set_pose(self, pose: mdl.Pose) -> None:
        """Put the rig in ``pose`` (positions and velocities) and recompute derived quantities."""
        self.data.qpos[:] = pose.qpos
        self.data.qvel[:] = pose.qvel
        mujoco.mj_forward(self.model, self.data)

    @property
    def time_ns(self) -> int:
        return self.tick * self.period_ns + self.substep_in_tick * self.substep_ns

    @property
    def time_s(self) -> float:
        return self.time_ns * 1e-9

    @property
    def under_command(self) -> bool:
        """A servo holds a mode whose torque only a frame or its watchdog ends (position or damping)."""
        return any(s.mode in UNDER_COMMAND for s in self.servos.values())

    def mode_changes(self) -> list[ModeChange]:
        """The servos' mode changes since the last call."""
        out = []
        for sid, servo in self.servos.items():
            old = self._modes[sid]
            if servo.mode == old:
                continue
            self._modes[sid] = servo.mode
            trip = servo.mode == Mode.TIMEOUT
            out.append(ModeChange(sid, old, servo.mode, servo.timeout_at_s if trip else self.time_s, trip,
                                  (servo.timeout_at_s - servo.last_command_s) * 1e3 if trip else math.nan))
        return out

    @property
    def all_commanded(self) -> bool:
        """Every servo received a frame since the last :meth:`step` (lockstep: time to advance)."""
        return self._pending == self.servo_ids

    def discard_tick(self) -> None:
        """Forget the frames of this tick without advancing (a paused lockstep clock)."""
        self._pending.clear()

    def readout(self, servo_id: int) -> Readout:
        """What servo ``servo_id`` measures now (servo side), including its aux encoders."""
        j = self.joints[servo_id]
        pos = j.units.servo_rev(float(self.data.qpos[j.dof]))
        vel = j.units.servo_rps(float(self.data.qvel[j.dof]))
        tau = self.servos[servo_id].torque_nm(pos, vel, self.time_s)
        return Readout(pos, vel, tau, self._aux(servo_id))

    def _aux(self, servo_id: int) -> dict[int, float]:
        pitch_pos, yaw_pos = mdl.encoders_from_pose(self.robot, float(self.data.qpos[YAW]),
                                                    float(self.data.qpos[PITCH]))
        rates = {"pitch": (pitch_pos, -float(self.data.qvel[PITCH])), "yaw": (yaw_pos, float(self.data.qvel[YAW]))}
        out = {}
        for enc, angle in self._encoders.get(servo_id, ()):
            pos_reg, vel_reg = _ENCODER_REGS[enc.aux]
            value, rate = rates[angle]
            out[pos_reg] = encoder_rev(value, enc.sign, enc.zero_offset_rad)
            out[vel_reg] = encoder_rev(rate, enc.sign, 0.0)
        return out

    # ---------------------------------------------------------------------------------- boxes
    def _place_boxes(self) -> None:
        """Put each mocap box where the player has it (the physics sees it from the next step)."""
        for i, x in enumerate(self.player.x_m):
            pos, quat = mdl.obstacle_pose(self.robot, x, self.obstacles[i].height_m)
            self.data.mocap_pos[self._mocap[i]] = pos
            self.data.mocap_quat[self._mocap[i]] = quat

    def _play(self) -> None:
        """The scenario at the end of a tick: moves due now begin, moving boxes move (nothing to do, no work: this
        runs in every tick of the loop)."""
        if not self.obstacles or self.player.idle:
            return
        self.moves += self.player.step(self.time_s, self.foot_contact())
        self._place_boxes()

    def hand_move(self, box: int, x_m: float, speed_mps: float, why: str) -> Started:
        """Move box ``box`` by hand from now.  :raises ConfigError: no such box, or a bad value."""
        started = self.player.hand(box, x_m, speed_mps, self.time_s, why)
        self.moves.append(started)
        self._place_boxes()
        return started

    def take_moves(self) -> list[Started]:
        """The moves begun since the last call."""
        out, self.moves = self.moves, []
        return out

    def obstacle_poses(self, seq: int) -> m.ObstaclePoses:
        """Where the boxes stand now (ground truth, stamped with sim time)."""
        return m.ObstaclePoses(stamp_ns=self.time_ns, seq=seq, source="sim", poses=tuple(
            m.ObstaclePose(i, x, o.height_m, o.width_m) for i, (x, o) in enumerate(zip(self.player.x_m,
                                                                                   self.obstacles))))

    def status(self) -> dict[str, float]:
        """Tick, sim time and each servo's mode and fault, for the status queryable."""
        out = {"tick": float(self.tick), "sim_time_s": self.time_s}
        if self.obstacles:
            out |= {"scenario_moves_pending": float(self.player.pending)}
        for sid, servo in self.servos.items():
            out[f"servo{sid}_mode"] = float(servo.mode)
            out[f"servo{sid}_fault"] = float(servo.fault)
        return out

    def truth(self) -> Truth:
        d = self.data
        foot = d.site_xpos[self._foot_site]
        yaw = float(d.qpos[YAW])
        rel = math.remainder(math.atan2(float(foot[0]), -float(foot[1])) - yaw, 2.0 * math.pi)
        pitch_pos, yaw_pos = mdl.encoders_from_pose(self.robot, yaw, float(d.qpos[PITCH]))
        return Truth(self.time_ns, self.robot.geometry.parkour_radius_m * (yaw + rel), float(foot[2]),
                     float(d.xpos[self._hip_body][2]), self.foot_contact(), pitch_pos, yaw_pos)

    def rig_contact(self) -> bool:
        """Any part of the leg (foot, shank, thigh, hip bracket) touches the floor or an obstacle."""
        return self.data.ncon > 0

    def foot_contact(self) -> bool:
        """The foot touches the floor or an obstacle."""
        d = self.data
        if d.ncon == 0:  # in flight: skip building the contact arrays (a fifth of the sim's per-tick work)
            return False
        return bool((d.contact.geom[:d.ncon] == self._foot_geom).any())

    # ---------------------------------------------------------------------------------- frames
    def handle_frame(self, arbitration_id: int, data: bytes) -> Reply | None:
        """Apply a moteus request at the current sim time; the reply (state at this time) if one is wanted.

        Frames for no simulated servo (and servo replies) are ignored.

        :raises ValueError: the payload is not a valid moteus frame.
        """
        req = decode_request(arbitration_id, data, self.servo_ids)
        if req is None:
            return None
        servo, j = self.servos[req.servo_id], self.joints[req.servo_id]
        servo.write(req.writes, self.time_s, j.units.servo_rev(float(self.data.qpos[j.dof])))
        self._pending.add(req.servo_id)
        if not (req.reply_wanted and req.query):
            return None
        return Reply(req.reply_id(), encode_reply(req.query, register_values(servo, self.readout(req.servo_id))))

    def write_registers(self, servo_id: int, writes: Mapping[int, float]) -> None:
        """Apply register writes (scaled, as ``parse_registers`` returns them) without a CAN frame: the
        offline tools' path to the same servo logic.  Does not count towards :attr:`all_commanded`."""
        j = self.joints[servo_id]
        self.servos[servo_id].write(writes, self.time_s, j.units.servo_rev(float(self.data.qpos[j.dof])))

    def inject_fault(self, servo_id: int, code: int) -> bool:
        """Fault servo ``servo_id`` (mode FAULT, fault ``code``); False if there is no such servo."""
        servo = self.servos.get(servo_id)
        if servo is None:
            return False
        servo.inject_fault(code)
        return True

    # ---------------------------------------------------------------------------------- time
    def step(self) -> None:
        """Advance one control period: ``substeps`` physics steps, servo torques recomputed before each."""
        if self.substep_in_tick:  # real time, mid-tick: the rest of this tick
            self.step_substeps(self.substeps - self.substep_in_tick)
            return
        m, d = self.model, self.data
        qpos, qvel, qfrc = d.qpos, d.qvel, d.qfrc_applied
        t0 = self.time_s
        drives = [(j.dof, j.units, self.servos[sid]) for sid, j in self.joints.items()]
        for k in range(self.substeps):
            now = t0 + k * self.substep_s
            for dof, units, servo in drives:
                tau = servo.torque_nm(units.servo_rev(qpos[dof]), units.servo_rps(qvel[dof]), now)
                qfrc[dof] = units.joint_torque(tau)
            mujoco.mj_step(m, d)
        mujoco.mj_fwdPosition(m, d)  # positions and contacts of the new state (mj_step leaves those of its start)
        self.tick += 1
        self._pending.clear()
        self._play()

    def step_substeps(self, n: int) -> bool:
        """Real time: advance ``n`` physics steps, at most to the end of the current tick; True if that tick ended.

        A real-time sim steps up to the wall clock before it answers each frame: the reply carries the state of
        now (not of the last tick boundary) and the frame's command acts from now on, as a servo does.  Stepping a
        whole period at each boundary instead added 0-4 ms to the state's age and 0-4 ms before a command acted."""
        m, d = self.model, self.data
        qpos, qvel, qfrc = d.qpos, d.qvel, d.qfrc_applied
        drives = [(j.dof, j.units, self.servos[sid]) for sid, j in self.joints.items()]
        for _ in range(max(0, min(n, self.substeps - self.substep_in_tick))):
            now = self.time_s
            for dof, units, servo in drives:
                tau = servo.torque_nm(units.servo_rev(qpos[dof]), units.servo_rps(qvel[dof]), now)
                qfrc[dof] = units.joint_torque(tau)
            mujoco.mj_step(m, d)
            self.substep_in_tick += 1
        mujoco.mj_fwdPosition(m, d)
        if self.substep_in_tick < self.substeps:
            return False
        self.substep_in_tick = 0
        self.tick += 1
        self._pending.clear()
        self._play()
        return True
