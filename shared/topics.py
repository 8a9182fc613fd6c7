"""The one topic registry: every key expression, its message type, nominal rate and QoS.

Keys live under ``hopper/`` with an optional robot namespace: ``hopper/<ns>/<suffix>``.  Services get
keys only from here (``topic.key(ns)``), never by spelling strings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from shared import messages as m

PREFIX = "hopper"
Kind = Literal["state", "command", "event", "config", "query", "liveliness"]


@dataclass(frozen=True)
class Topic:
    """One key expression of the bus.

    :param suffix: key below ``hopper/[<ns>/]``; may hold ``{name}`` placeholders filled by :meth:`key`.
    :param msg: message type carried (``None`` for liveliness).
    :param rate_hz: nominal publish rate (``None``: on change / on event).
    :param kind: ``state`` (latest value wins), ``command``/``event`` (FIFO, never drop), ``query``...
    :param block: congestion control BLOCK (True) or DROP.
    :param priority: zenoh priority name.
    :param express: send at once instead of batching.
    """

    name: str
    suffix: str
    msg: type[m.Message] | None
    rate_hz: float | None
    kind: Kind
    block: bool = True
    priority: str = "DATA"
    express: bool = False

    def key(self, namespace: str | None = None, **params: str) -> str:
        """The concrete key, e.g. ``JOINT_STATE.key()`` -> ``hopper/bridge/joint_state``."""
        return self._join(namespace, self.suffix.format(**params) if params else self.suffix)

    def pattern(self, namespace: str | None = None) -> str:
        """Key expression matching every instance of a templated topic (placeholders -> ``*``)."""
        return self._join(namespace, "/".join("*" if p.startswith("{") else p for p in self.suffix.split("/")))

    @staticmethod
    def _join(namespace: str | None, suffix: str) -> str:
        return f"{PREFIX}/{namespace}/{suffix}" if namespace else f"{PREFIX}/{suffix}"


def _rt(name: str, suffix: str, msg: type[m.Message], rate: float | None, kind: Kind) -> Topic:
    return Topic(name, suffix, msg, rate, kind, block=True, priority="REAL_TIME", express=True)


JOINT_STATE = _rt("joint_state", "bridge/joint_state", m.JointState, 500.0, "state")
JOINT_COMMAND = _rt("joint_command", "controller/command", m.JointCommand, 500.0, "command")
FOOT_STATE = _rt("foot_state", "estimator/foot_state", m.FootState, 500.0, "state")
CAN_FRAMES = _rt("can_frames", "can/{channel}", m.CanFrame, 2000.0, "command")
# all frames of one moteus cycle in one message, both directions (shared/can_cycle.py)
CAN_CYCLE = _rt("can_cycle", "can/{channel}/cycle", m.CanCycle, 1000.0, "command")
SIM_TICK = _rt("sim_tick", "sim/tick", m.SimTick, 500.0, "event")
# SIM_TRUTH is batched (express off): ground truth is off the control path
SIM_TRUTH = Topic("sim_truth", "sim/truth", m.SimTruth, 500.0, "state", priority="DATA_HIGH")
SIM_CONTROL = Topic("sim_control", "sim/control", m.SimControl, None, "command", priority="INTERACTIVE_HIGH")
BRIDGE_EVENTS = Topic("bridge_events", "bridge/events", m.SafetyEvent, None, "event", priority="INTERACTIVE_HIGH")
CONTROLLER_EVENTS = Topic("controller_events", "controller/events", m.ControllerEvent, None, "event",
                          priority="INTERACTIVE_HIGH")
PLAN = Topic("plan", "planner/plan", m.Plan, None, "event", priority="INTERACTIVE_HIGH")
COURSE = Topic("course", "planner/course", m.CourseSpec, None, "config", priority="INTERACTIVE_HIGH")
REPLAN_REQUEST = Topic("replan_request", "planner/replan_request", m.ReplanRequest, None, "command",
                       priority="INTERACTIVE_HIGH")
# issue 18, the changing world: the sim's boxes as they stand (ground truth), the tracker's view of them (the course's
# live source, like MPPC's Vicon stream), and a hand (or a scenario) moving one in the sim
SIM_OBSTACLES = Topic("sim_obstacles", "sim/obstacles", m.ObstaclePoses, 100.0, "state", priority="DATA_HIGH")
OBSTACLES = Topic("obstacles", "tracker/obstacles", m.ObstaclePoses, 100.0, "state", priority="INTERACTIVE_HIGH")
OBSTACLE_MOVE = Topic("obstacle_move", "sim/obstacle_move", m.ObstacleMove, None, "command",
                      priority="INTERACTIVE_HIGH")
OBSTACLE_MOVED = Topic("obstacle_moved", "sim/obstacle_moved", m.ObstacleMove, None, "event",
                       priority="INTERACTIVE_HIGH")  # each move the sim began (scripted or by hand), stamped sim time
STOP = Topic("stop", "control/stop", m.StopRequest, None, "command", priority="REAL_TIME", express=True)
# the operator arms (or disarms) the motor bridge: it moves the servos only while armed (issue 16)
ARM = Topic("arm", "bridge/arm", m.ArmRequest, None, "command", priority="REAL_TIME", express=True)

# queryables (request/reply); the reply message type is given
PLAN_QUERY = Topic("plan_query", "planner/query/plan", m.Plan, None, "query")
CONTROLLER_STATE_QUERY = Topic("controller_state", "controller/query/state", m.ControllerEvent, None, "query")
STATUS = Topic("status", "status/{service}", m.ServiceStatus, None, "query")
ALIVE = Topic("alive", "alive/{service}", None, None, "liveliness")
# present while a lockstep service holds its answer waiting for a plan (the bridge and the sim then wait longer)
PLAN_WAIT = Topic("plan_wait", "lockstep/plan_wait/{service}", None, None, "liveliness")

ALL: tuple[Topic, ...] = (JOINT_STATE, JOINT_COMMAND, FOOT_STATE, CAN_FRAMES, SIM_TICK, SIM_TRUTH, SIM_CONTROL,
                          BRIDGE_EVENTS, CONTROLLER_EVENTS, PLAN, COURSE, REPLAN_REQUEST, STOP, ARM, PLAN_QUERY,
                          CONTROLLER_STATE_QUERY, STATUS, ALIVE, PLAN_WAIT, CAN_CYCLE, SIM_OBSTACLES, OBSTACLES,
                          OBSTACLE_MOVE, OBSTACLE_MOVED)
BY_NAME = {t.name: t for t in ALL}


def all_keys(namespace: str | None = None) -> str:
    """Key expression for every hopper key (what the recorder subscribes to)."""
    return f"{PREFIX}/{namespace}/**" if namespace else f"{PREFIX}/**"


def topic_for_key(key: str, namespace: str | None = None) -> Topic | None:
    """The registry entry a concrete key belongs to, or None."""
    base = f"{PREFIX}/{namespace}/" if namespace else f"{PREFIX}/"
    if not key.startswith(base):
        return None
    rest = key[len(base):].split("/")
    for t in ALL:
        parts = t.suffix.split("/")
        if len(parts) == len(rest) and all(p.startswith("{") or p == r for p, r in zip(parts, rest)):
            return t
    return None


# ------------------------------------------------------------------------------------------ access control
# Who may use each topic.  The bus's default-deny access-control policy is generated from this table
# (shared/security.py), so a topic added above needs its row here (tests/test_security.py checks that).
# Roles are the zenoh usernames of the services (``hopper security init`` makes one password per role).
ROLES: tuple[str, ...] = ("router", "recorder", "sim", "motor_bridge", "estimator", "planner", "controller",
                          "operator", "viewer", "replay", "tracker")
# may subscribe to / query / watch every key (they change nothing): the recorder and the operator's tools
OBSERVERS: tuple[str, ...] = ("recorder", "operator", "viewer", "replay")


@dataclass(frozen=True)
class Access:
    """Who may use a topic, besides :data:`OBSERVERS` (who read everything).

    :param writers: publish (state/command/event/config), answer (query: the queryable) or hold the
        token (liveliness: each on its own ``{service}`` key only).
    :param readers: subscribe, query (``get``) or watch the tokens.
    """

    writers: tuple[str, ...]
    readers: tuple[str, ...] = ()


_EVERY_ROLE = ROLES
ACCESS: dict[str, Access] = {
    # the bridge publishes the measured joints; replay re-publishes recorded ones (a replay identity
    # exists only in a deployment made with `hopper security init --with-replay`)
    JOINT_STATE.name: Access(("motor_bridge", "replay"), ("estimator", "controller")),
    JOINT_COMMAND.name: Access(("controller",), ("motor_bridge",)),  # only the controller drives the servos
    FOOT_STATE.name: Access(("estimator", "replay"), ("controller",)),
    # one key per channel carries both directions: the bridge's requests and the simulated servos' answers
    CAN_FRAMES.name: Access(("motor_bridge", "sim"), ("motor_bridge", "sim")),
    CAN_CYCLE.name: Access(("motor_bridge", "sim"), ("motor_bridge", "sim")),  # the same, a cycle per message
    SIM_TICK.name: Access(("sim",), ("motor_bridge", "controller", "estimator")),
    SIM_TRUTH.name: Access(("sim", "replay"), ("estimator", "controller")),
    SIM_CONTROL.name: Access(("operator",), ("sim",)),  # fault injection is the operator's
    BRIDGE_EVENTS.name: Access(("motor_bridge", "replay"), ("controller", "estimator", "planner")),
    CONTROLLER_EVENTS.name: Access(("controller", "replay"), ("motor_bridge", "estimator", "planner")),
    PLAN.name: Access(("planner", "replay"), ("controller", "estimator", "motor_bridge")),
    COURSE.name: Access(("operator", "replay"), ("planner", "sim")),  # only the operator changes the course
    REPLAN_REQUEST.name: Access(("controller", "replay"), ("planner",)),
    SIM_OBSTACLES.name: Access(("sim", "replay"), ("tracker",)),  # what the sim shows; the tracker observes it
    OBSTACLES.name: Access(("tracker", "replay"), ("planner",)),  # the course's live source
    OBSTACLE_MOVE.name: Access(("operator",), ("sim",)),  # a hand on a box: the operator's (hopper course move)
    OBSTACLE_MOVED.name: Access(("sim", "replay"), ()),  # for the log and the operator
    ARM.name: Access(("operator",), ("motor_bridge", "controller")),  # only the operator arms (hopper run does)
    STOP.name: Access(("operator", "replay"), ("controller", "motor_bridge", "sim", "planner", "estimator")),
    PLAN_QUERY.name: Access(("planner",), ("controller", "estimator")),
    CONTROLLER_STATE_QUERY.name: Access(("controller",), ()),
    STATUS.name: Access(_EVERY_ROLE, ()),  # each service answers on status/<its own name> only
    ALIVE.name: Access(_EVERY_ROLE, _EVERY_ROLE),  # each service holds alive/<its own name> only
    PLAN_WAIT.name: Access(("controller", "estimator"), ("motor_bridge", "sim")),
}
