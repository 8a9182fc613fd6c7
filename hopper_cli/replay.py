"""``hopper replay RUN.mcap``: put a log back onto the bus.

Two modes:

- **Bus replay** (default): republish every message of the log (or of ``--topics``) at the recorded
  timing (log-time deltas divided by ``--speed``), or as fast as possible with ``--fast``.  Each key gets
  a publisher with its topic's QoS from the registry; payloads are sent byte for byte, undecodable ones
  are skipped.  ``--namespace`` moves the keys into another robot namespace.
- **Service replay** (``--service NAME --record OUT.mcap``): send one live service only its inputs from the
  log and record what it publishes.  estimator: JointState, Plan -> FootState; controller: FootState, Plan,
  StopRequest -> JointCommand, ControllerEvent, ReplanRequest; planner: CourseSpec, ReplanRequest -> Plan.
  By default it runs in lockstep: after each primary input (JointState, FootState, CourseSpec or
  ReplanRequest) it waits for the answer (FootState with the same seq, JointCommand with
  ``source_seq`` = seq, any Plan) up to ``--timeout`` s; after each other input it waits until the
  service's status counters show it arrived.  Outputs are logged 1 ns after the log time of the input
  sent last, so two replays of one log give comparable files; ``--with-inputs`` also logs the inputs,
  so the file can feed the next service (estimator, then controller).

Before sending, the tool waits until the service is alive and its input subscriptions match, and
does a status round trip so the service knows the recording subscriptions.  Start the service fresh
for a service replay: its state (the controller's state machine, the estimator's filters) carries over.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from hopper_cli.logtools import log_keys, retarget_key, split_key
from shared import messages as m
from shared import topics as t
from shared.errors import HopperError
from shared.mcap_io import McapLogWriter, read_log
from shared.runtime import Publisher, Service, service_status, setup_logging, stop_on_signals, wait_alive
from shared.service_cli import add_log_level_arg
from shared.zenoh_config import ZenohSettings, add_zenoh_args, settings_from_args

log = logging.getLogger("hopper.replay")

MATCH_TIMEOUT_S = 2.0
ALIVE_TIMEOUT_S = 10.0
MAX_CONSECUTIVE_MISSES = 25
STATUS_TIMEOUT_S = 1.0
POLL_S = 0.01
QUIET_S = 0.02  # outputs of one input arrive within this of each other; the controller's stale hold is 50 ms


# ----------------------------------------------------------------------------------- service table
def _same_seq(inp: m.Message, out: m.Message) -> bool:
    return isinstance(out, m.FootState) and out.seq == inp.seq


def _answers_estimate(inp: m.Message, out: m.Message) -> bool:
    return isinstance(out, m.JointCommand) and out.source_seq == inp.seq


def _any_plan(inp: m.Message, out: m.Message) -> bool:
    return isinstance(out, m.Plan)


@dataclass(frozen=True)
class ServiceIO:
    """What one service reads and writes on the bus, for a service replay.

    :param primaries: inputs that get an answer (lockstep waits for it).
    :param answers: ``answers(input, output)`` is True when ``output`` answers primary ``input``.
    :param timeout_s: default wait for one answer (s).
    """

    inputs: tuple[t.Topic, ...]
    primaries: tuple[t.Topic, ...]
    outputs: tuple[t.Topic, ...]
    answers: Callable[[m.Message, m.Message], bool]
    timeout_s: float


SERVICES: dict[str, ServiceIO] = {
    "estimator": ServiceIO((t.JOINT_STATE, t.PLAN), (t.JOINT_STATE,), (t.FOOT_STATE,), _same_seq, 1.0),
    "controller": ServiceIO((t.FOOT_STATE, t.PLAN, t.STOP), (t.FOOT_STATE,),
                            (t.JOINT_COMMAND, t.CONTROLLER_EVENTS, t.REPLAN_REQUEST), _answers_estimate, 1.0),
    "planner": ServiceIO((t.COURSE, t.REPLAN_REQUEST), (t.COURSE, t.REPLAN_REQUEST), (t.PLAN,), _any_plan, 60.0),
}


# ----------------------------------------------------------------------------------- results
@dataclass
class ReplayStats:
    """What a bus replay sent: messages per key, undecodable payloads skipped, wall time (s)."""

    published: dict[str, int] = field(default_factory=dict)
    skipped: int = 0
    wall_s: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.published.values())


@dataclass
class ServiceReplayResult:
    """A service replay: inputs sent (undecodable skipped), primaries answered / not in time, outputs per key
    (``ignored``: outputs that came before the first input and were not recorded)."""

    inputs: int = 0
    skipped: int = 0
    ignored: int = 0
    primaries: int = 0
    answered: int = 0
    missed: int = 0
    outputs: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0


# ----------------------------------------------------------------------------------- selection
def _key_filter(patterns: list[str] | None) -> Callable[[str, t.Topic], bool]:
    """``--topics`` entries are registry topic names (``joint_state``) or key expressions (``hopper/estimator/**``)."""
    if not patterns:
        return lambda key, topic: True
    names = {p for p in patterns if p in t.BY_NAME}
    try:
        exprs = [zenoh.KeyExpr(p) for p in patterns if p not in names]
    except zenoh.ZError as exc:
        raise HopperError(f"--topics: not a key expression: {str(exc).split(' at /', 1)[0]}") from None
    return lambda key, topic: topic.name in names or any(e.intersects(zenoh.KeyExpr(key)) for e in exprs)


@dataclass(frozen=True)
class _Route:
    """Where a recorded key goes: its topic and the key to publish on."""

    topic: t.Topic
    key: str


def _routes(path: Path, keep: Callable[[str, t.Topic], bool], to_ns: str | None,
            keep_ns: bool) -> dict[str, _Route]:
    out: dict[str, _Route] = {}
    for key in log_keys(path):
        found = split_key(key)
        if found is None or found[0].msg is None or found[0].kind in ("query", "liveliness") or not keep(key, found[0]):
            continue
        topic, ns = found
        out[key] = _Route(topic, key if keep_ns else retarget_key(key, ns, to_ns))
    return out


def _wait_matching(pubs: dict[str, Publisher[m.Message]], timeout_s: float) -> list[str]:
    """Wait until every publisher has a subscriber (or the timeout); returns the keys without one."""
    deadline = time.monotonic() + timeout_s
    while True:
        missing = [k for k, p in pubs.items() if not p.has_subscribers()]
        if not missing or time.monotonic() >= deadline:
            return missing
        time.sleep(POLL_S)  # poll interval of a bounded condition wait


class _Pacer:
    """Turns log times into wall-clock send times: ``(log_time - first) / speed`` after the start."""

    def __init__(self, speed: float | None) -> None:
        self._speed = speed
        self._t0: float | None = None
        self._log0 = 0

    def delay_s(self, log_time_ns: int) -> float:
        """Seconds to wait before sending a message logged at ``log_time_ns`` (0 in --fast mode)."""
        if self._speed is None:
            return 0.0
        if self._t0 is None:
            self._t0, self._log0 = time.monotonic(), log_time_ns
        return self._t0 + (log_time_ns - self._log0) * 1e-9 / self._speed - time.monotonic()


# ----------------------------------------------------------------------------------- bus replay
def replay(path: str | Path, settings: ZenohSettings, *, speed: float | None = 1.0, topics: list[str] | None = None,
           match_timeout_s: float = MATCH_TIMEOUT_S, stop: threading.Event | None = None) -> ReplayStats:
    """Republish a log onto the bus.

    :param speed: time scale (2.0 = twice as fast); None = as fast as possible.
    :param topics: registry topic names or key expressions to replay (None = all).
    :param match_timeout_s: wait up to this long for subscribers before starting (s).
    :param stop: set it to end the replay early (e.g. from a signal handler).
    """
    p = Path(path)
    routes = _routes(p, _key_filter(topics), settings.namespace, settings.namespace is None)
    if not routes:
        raise HopperError(f"{p}: no replayable messages (check --topics)")
    stats = ReplayStats()
    with Service("replay", settings) as svc:
        pubs: dict[str, Publisher[m.Message]] = {r.key: Publisher(svc, r.topic, r.key) for r in routes.values()}
        unmatched = _wait_matching(pubs, match_timeout_s)
        if unmatched:
            log.info("no subscriber yet for %s; replaying anyway", ", ".join(unmatched))
        pacer, stop = _Pacer(speed), stop or svc.stop_event
        t_start = time.monotonic()
        for rec in read_log(p, list(routes)):
            if rec.msg is None:
                stats.skipped += 1
                continue
            delay = pacer.delay_s(rec.log_time_ns)
            if (delay > 0 and stop.wait(delay)) or stop.is_set():
                break
            key = routes[rec.key].key
            pubs[key].put_raw(rec.payload)
            stats.published[key] = stats.published.get(key, 0) + 1
        stats.wall_s = time.monotonic() - t_start
    return stats


# ----------------------------------------------------------------------------------- service replay
class _Outputs:
    """Collects a service's outputs (subscriber threads) and writes them from the caller's thread."""

    def __init__(self, svc: Service, io: ServiceIO, writer: McapLogWriter) -> None:
        self._q: queue.Queue[tuple[str, m.Message]] = queue.Queue()
        self._writer = writer
        self.log_ns = 0
        self.counts: dict[str, int] = {}
        for topic in io.outputs:
            svc.subscribe(topic, functools.partial(self._put, topic.key(svc.ns)))

    def _put(self, key: str, msg: m.Message) -> None:
        self._q.put((key, msg))

    def take(self, timeout_s: float) -> m.Message | None:
        """Record the next output (waiting up to ``timeout_s``); None if none came."""
        try:
            key, msg = self._q.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None
        self._writer.write_msg(key, msg, log_time_ns=self.log_ns)
        self.counts[key] = self.counts.get(key, 0) + 1
        return msg

    def until(self, deadline: float, done: Callable[[m.Message], bool] | None = None) -> bool:
        """Record outputs until one satisfies ``done`` (True) or the monotonic ``deadline`` passes (False)."""
        while True:
            msg = self.take(deadline - time.monotonic())
            if msg is None:
                return False
            if done is not None and done(msg):
                return True

    def discard(self) -> int:
        """Drop what arrived so far (outputs no input of this replay caused); returns how many."""
        n = 0
        with contextlib.suppress(queue.Empty):
            while True:
                self._q.get_nowait()
                n += 1
        return n

    def settle(self, quiet_s: float, max_s: float) -> None:
        """Record outputs until none arrives for ``quiet_s``, for at most ``max_s`` (a controller holding on a
        stale input re-publishes forever)."""
        deadline = time.monotonic() + max_s
        while (left := deadline - time.monotonic()) > 0 and self.take(min(quiet_s, left)) is not None:
            pass


def _status(svc: Service, name: str, timeout_s: float = STATUS_TIMEOUT_S) -> m.ServiceStatus | None:
    return service_status(svc.session, name, svc.ns, timeout_s)


class _ServiceReplay:
    """One service replay run (see the module docstring)."""

    def __init__(self, svc: Service, name: str, io: ServiceIO, outputs: _Outputs, timeout_s: float) -> None:
        self.svc, self.name, self.io, self.outputs, self.timeout_s = svc, name, io, outputs, timeout_s
        self.result = ServiceReplayResult()
        self._alive = True
        self._sent: dict[str, int] = {}
        self._baseline: dict[str, float] = {}
        self._uncounted: set[str] = set()
        self._misses = 0

    def start(self, pubs: dict[str, Publisher[m.Message]], alive_timeout_s: float) -> None:
        """Wait for the service, its input subscriptions and a status round trip; note its receive counters."""
        missing = wait_alive(self.svc.session, {self.name}, alive_timeout_s, self.svc.ns)
        if missing:
            raise HopperError(f"service {self.name} is not on the bus (no liveliness token within "
                              f"{alive_timeout_s:g} s)")
        self.svc.watch_alive(self._on_alive)
        unmatched = _wait_matching(pubs, MATCH_TIMEOUT_S)
        if unmatched:
            log.warning("%s does not subscribe to %s; sending anyway", self.name, ", ".join(unmatched))
        status = _status(self.svc, self.name)  # a round trip: the service now knows our subscriptions
        if status is None:
            raise HopperError(f"service {self.name} does not answer its status query")
        self._baseline = dict(status.received)

    def _on_alive(self, service: str, alive: bool) -> None:
        if service == self.name:
            self._alive = alive

    def after_primary(self, msg: m.Message) -> None:
        self.result.primaries += 1
        if self.outputs.until(time.monotonic() + self.timeout_s, lambda out: self.io.answers(msg, out)):
            self.result.answered += 1
            self._misses = 0
            return
        self.result.missed += 1
        self._misses += 1
        if not self._alive:
            raise HopperError(f"service {self.name} left the bus after {self.result.inputs} inputs")
        if self._misses >= MAX_CONSECUTIVE_MISSES:
            raise HopperError(f"service {self.name} answered none of the last {self._misses} inputs "
                              f"(timeout {self.timeout_s:g} s each)")

    def after_secondary(self, topic: t.Topic) -> None:
        """Wait until the service's status shows every ``topic`` message sent so far arrived."""
        n = self._sent[topic.name] = self._sent.get(topic.name, 0) + 1
        if topic.name in self._uncounted:
            return
        want = self._baseline.get(topic.name, 0.0) + n
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            status = _status(self.svc, self.name)
            if status is not None and status.received.get(topic.name, 0.0) >= want:
                return
            self.outputs.take(POLL_S)
        log.warning("%s's status never showed %s arriving; no longer waiting for it", self.name, topic.name)
        self._uncounted.add(topic.name)


def replay_service(path: str | Path, service: str, out: str | Path, settings: ZenohSettings, *,
                   timeout_s: float | None = None, lockstep: bool = True, speed: float | None = 1.0,
                   settle_s: float = 1.0, alive_timeout_s: float = ALIVE_TIMEOUT_S, with_inputs: bool = False,
                   stop: threading.Event | None = None) -> ServiceReplayResult:
    """Send a live service its inputs from ``path`` and record its outputs to ``out``.

    :param timeout_s: wait for each answer (s; default per service, see :data:`SERVICES`).
    :param lockstep: wait for each answer before the next input; else pace by ``speed`` (None = fast).
    :param settle_s: after the last input, record stragglers until none came for 20 ms, at most this long (s).
    :param alive_timeout_s: how long to wait for the service to appear on the bus (s).
    :param with_inputs: also write the inputs sent into ``out`` (it can then feed the next service's replay).
    :param stop: set it to end the replay early (the outputs so far are kept).
    """
    io = SERVICES.get(service)
    if io is None:
        raise HopperError(f"--service must be one of {', '.join(SERVICES)} (got {service!r})")
    p = Path(path)
    routes = _routes(p, lambda key, topic: topic in io.inputs, settings.namespace, False)
    if not routes:
        raise HopperError(f"{p}: holds none of {service}'s inputs ({', '.join(tp.name for tp in io.inputs)})")
    t_start = time.monotonic()
    with Service(f"replay-{service}", settings) as svc, McapLogWriter(out) as writer:
        outputs = _Outputs(svc, io, writer)
        pubs: dict[str, Publisher[m.Message]] = {r.key: Publisher(svc, r.topic, r.key) for r in routes.values()}
        run = _ServiceReplay(svc, service, io, outputs, io.timeout_s if timeout_s is None else timeout_s)
        run.start(pubs, alive_timeout_s)
        run.result.ignored = outputs.discard()
        pacer, stop = _Pacer(None if lockstep else speed), stop or svc.stop_event
        for rec in read_log(p, list(routes)):
            if stop.is_set():
                break
            if rec.msg is None:
                run.result.skipped += 1
                continue
            outputs.until(time.monotonic() + pacer.delay_s(rec.log_time_ns))
            route = routes[rec.key]
            outputs.log_ns = rec.log_time_ns + 1
            pubs[route.key].put_raw(rec.payload)
            if with_inputs:
                writer.write(route.key, rec.payload, rec.log_time_ns, rec.publish_time_ns, rec.sequence)
            run.result.inputs += 1
            if lockstep and route.topic in io.primaries:
                run.after_primary(rec.msg)
            elif lockstep:
                run.after_secondary(route.topic)
        outputs.settle(QUIET_S, settle_s)
        run.result.outputs = dict(outputs.counts)
        run.result.wall_s = time.monotonic() - t_start
    return run.result


# ----------------------------------------------------------------------------------- CLI
def build_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, metavar="RUN.mcap", help="the log to replay")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="time scale of the recorded timing (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    parser.add_argument("--topics", nargs="+", metavar="KEY", help="only these topic names or key expressions")
    parser.add_argument("--service", choices=sorted(SERVICES), help="replay only this service's inputs")
    parser.add_argument("--record", type=Path, metavar="OUT.mcap", help="with --service: record its outputs here")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="with --service: wait this long for each answer (default 1 s; planner 60 s)")
    parser.add_argument("--with-inputs", action="store_true",
                        help="with --service: also record the inputs sent (the file can feed the next service)")
    parser.add_argument("--no-lockstep", action="store_true",
                        help="with --service: pace the inputs by --speed/--fast instead of waiting for answers")
    add_log_level_arg(parser)
    add_zenoh_args(parser)


def _check_args(args: argparse.Namespace) -> None:
    if not args.fast and not (args.speed > 0 and math.isfinite(args.speed)):
        raise HopperError(f"--speed must be a positive number (got {args.speed})")
    if args.service and args.record is None:
        raise HopperError("--service needs --record OUT.mcap")
    if args.record is not None and not args.service:
        raise HopperError("--record needs --service NAME")
    if args.with_inputs and not args.service:
        raise HopperError("--with-inputs needs --service NAME")
    if args.service and args.topics:
        raise HopperError("--topics does not apply to --service (the service's inputs are replayed)")
    if args.timeout is not None and not args.timeout > 0:
        raise HopperError(f"--timeout must be > 0 (got {args.timeout})")
    if not args.log.is_file():
        raise HopperError(f"{args.log}: no such log file")
    if args.record is not None and args.record.resolve() == args.log.resolve():
        raise HopperError(f"{args.record}: the recording must not overwrite the replayed log")


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    setup_logging("replay", args.log_level)
    settings = settings_from_args(args)
    speed = None if args.fast else args.speed
    stop = stop_on_signals(threading.Event())  # the replay then ends cleanly, closing its log
    if args.service:
        res = replay_service(args.log, args.service, args.record, settings, timeout_s=args.timeout,
                             lockstep=not args.no_lockstep, speed=speed, with_inputs=args.with_inputs, stop=stop)
        outs = ", ".join(f"{k} {n}" for k, n in sorted(res.outputs.items())) or "none"
        print(f"{args.service}: sent {res.inputs} inputs, {res.answered}/{res.primaries} answered "
              f"({res.missed} timed out) in {res.wall_s:.1f} s; recorded to {args.record}: {outs}")
        return 0
    stats = replay(args.log, settings, speed=speed, topics=args.topics, stop=stop)
    print(f"replayed {stats.total} messages on {len(stats.published)} keys in {stats.wall_s:.1f} s"
          f" ({stats.skipped} undecodable skipped)")
    return 0

