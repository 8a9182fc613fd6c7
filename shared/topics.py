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
                          CONTROLLER_STATE_QUERY, STATUS, ALIVE, PLAN_WAIT)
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
