"""The service runtime every process shell uses.

:class:`Service` opens the zenoh session (through :mod:`shared.zenoh_config`), declares the liveliness
token ``hopper/alive/<service>``, answers ``hopper/status/<service>`` with a :class:`ServiceStatus`,
turns SIGINT/SIGTERM into a stop event and hands out typed publishers and subscriptions that decode
strictly: a bad payload is dropped, counted and logged, never raised into the service.
"""

from __future__ import annotations

import collections
import contextlib
import gc
import logging
import os
import queue
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from types import FrameType, TracebackType
from typing import Any, Generic, TypeVar

import zenoh

from shared import messages as m
from shared import realtime
from shared import topics as t
from shared.errors import DecodeError
from shared.zenoh_config import ZenohSettings, open_session

M = TypeVar("M", bound=m.Message)
TRACEBACK_INTERVAL_S = 1.0  # a handler's exception tracebacks are logged at most this often
# zenoh's teardown of one session (undeclares, session close) may take this long in Service.close(); zenoh's own
# bound on a session close is 10 s, beyond hopper's 5 s SIGTERM grace (hopper_cli.procs.terminate)
CLOSE_TIMEOUT_S = 2.0
EXIT_JOIN_S = 1.0  # at a service process's end, its other non-daemon threads (zenoh callback threads) get this long
log = logging.getLogger("hopper")
_unfinished_closes: list[str] = []  # services of this process whose zenoh teardown did not finish in close()


def thread_stack(th: threading.Thread) -> str:
    """Where ``th`` is now: its Python stack, innermost last (empty if it is gone)."""
    frame = sys._current_frames().get(th.ident or -1)
    return "".join(traceback.format_stack(frame)).rstrip() if frame is not None else ""


def finish_process(rc: int, wait_s: float = EXIT_JOIN_S) -> int:
    """End a service process in bounded time; returns ``rc`` (the normal interpreter exit follows) or exits.

    Python's exit joins every non-daemon thread, and zenoh runs each subscriber's callback on one; a callback that
    never returns (a BLOCK put on a stalled bus, a lock) would keep the process alive after it said "down", until
    hopper killed it.  Here those threads get ``wait_s``; any still running is logged with its stack and the process
    exits at once with ``rc`` (its logs flushed), as it does when zenoh did not finish a close.  The heap is frozen
    first, so the interpreter's final collection does not scan it (0.2 s of CPU in the planner)."""
    gc.freeze()
    deadline = time.monotonic() + wait_s
    stuck = []
    for th in threading.enumerate():
        if th is threading.current_thread() or th.daemon:
            continue
        th.join(max(0.0, deadline - time.monotonic()))
        if th.is_alive():
            stuck.append(th)
    if not stuck and not _unfinished_closes:
        return rc
    for th in stuck:
        log.warning("exiting with thread %s still running, at:\n%s", th.name, thread_stack(th))
    if _unfinished_closes:
        log.warning("exiting without zenoh's teardown of %s", ", ".join(_unfinished_closes))
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    os._exit(rc)


def setup_logging(service: str, level: str = "INFO") -> logging.Logger:
    """Timestamped log lines on stderr: ``2026-12-13 04:40:01.123 planner INFO message``."""
    root = logging.getLogger()
    if not any(getattr(h, "_hopper", False) for h in root.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter(f"%(asctime)s.%(msecs)03d {service} %(levelname)s %(message)s",
                                         "%Y-%m-%d %H:%M:%S"))
        h._hopper = True  # type: ignore[attr-defined]
        root.addHandler(h)
    root.setLevel(level.upper())
    return logging.getLogger(f"hopper.{service}")


def _cc(topic: t.Topic) -> zenoh.CongestionControl:
    return zenoh.CongestionControl.BLOCK if topic.block else zenoh.CongestionControl.DROP


class Counters:
    """Thread-safe message counters for the status queryable."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received: collections.Counter[str] = collections.Counter()
        self.published: collections.Counter[str] = collections.Counter()
        self.dropped_bad = 0
        self.last_error = ""

    def rx(self, name: str) -> None:
        with self._lock:
            self.received[name] += 1

    def tx(self, name: str) -> None:
        with self._lock:
            self.published[name] += 1

    def bad(self, error: str) -> None:
        with self._lock:
            self.dropped_bad += 1
            self.last_error = error


class Publisher(Generic[M]):
    """A declared zenoh publisher for one registry topic; ``put`` encodes and counts."""

    def __init__(self, service: Service, topic: t.Topic, key: str) -> None:
        self.topic = topic
        self.key = key
        self._service = service
        self._seq = 0
        self._pub = service.session.declare_publisher(
            key, encoding="application/msgpack", congestion_control=_cc(topic),
            priority=getattr(zenoh.Priority, topic.priority), express=topic.express)

    def next_seq(self) -> int:
        """The next sequence number of this publisher (0, 1, 2, ...)."""
        s = self._seq
        self._seq += 1
        return s

    def put(self, msg: m.Message) -> None:
        self._pub.put(m.encode(msg))
        self._service.counters.tx(self.topic.name)

    def put_raw(self, payload: bytes) -> None:
        """Publish already-encoded bytes (replay)."""
        self._pub.put(payload)
        self._service.counters.tx(self.topic.name)

    def has_subscribers(self) -> bool:
        """True once at least one remote subscriber matches this key (zenoh matching status)."""
        # the 1.10.2 stub says bool, but the runtime object is a MatchingStatus (always truthy)
        return bool(self._pub.matching_status.matching)  # type: ignore[attr-defined]

    def undeclare(self) -> None:
        self._pub.undeclare()


class Latest(Generic[M]):
    """Latest-value holder for a state topic, with the monotonic receive time for freshness checks."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._msg: M | None = None
        self._rx_ns = 0
        self.count = 0

    def _set(self, msg: M) -> None:
        with self._cond:
            self._msg = msg
            self._rx_ns = time.monotonic_ns()
            self.count += 1
            self._cond.notify_all()

    def get(self) -> M | None:
        with self._lock:
            return self._msg

    def age_s(self) -> float:
        """Seconds since the last message arrived (inf if none yet)."""
        with self._lock:
            return float("inf") if self._msg is None else (time.monotonic_ns() - self._rx_ns) * 1e-9

    def wait(self, timeout: float, after: int = 0) -> M | None:
        """Wait until more than ``after`` messages arrived; return the latest (None on timeout)."""
        with self._cond:
            self._cond.wait_for(lambda: self.count > after, timeout)
            return self._msg if self.count > after else None


class Service:
    """A hopper process on the bus.  Use as a context manager::

        with Service("planner", settings) as svc:
            pub = svc.publisher(topics.PLAN)
            svc.subscribe(topics.COURSE, on_course)
            svc.wait()
    """

    def __init__(self, name: str, settings: ZenohSettings, info: Callable[[], dict[str, float]] | None = None, *,
                 announce: bool = True) -> None:
        """``announce`` False: the liveliness token waits for :meth:`announce` (a lockstep peer declares it once its
        subscriptions are up, so that whoever sees it may count on it hearing what is published next)."""
        self.name = name
        self._announce = announce
        self._token: zenoh.LivelinessToken | None = None
        self.settings = settings
        self.ns = settings.namespace
        self.counters = Counters()
        self.stop_event = threading.Event()
        self.log = logging.getLogger(f"hopper.{name}")
        self._info = info
        self._t0 = time.monotonic()
        self._declared: list[Any] = []
        self._session: zenoh.Session | None = None
        self._bad_log_next = 0.0
        self._drop_sources: list[Callable[[], int]] = []  # drops counted outside the Service (a CAN bus)
        self._tb_lock = threading.Lock()
        self._tb_next: dict[str, tuple[float, int]] = {}  # handler -> (monotonic s of its next traceback, held back)
        self._tracked: list[Callable[[], dict[str, float]]] = [realtime.process_info]

    def track(self, stats: realtime.DeadlineStats | realtime.RateKeeper) -> None:
        """Report a loop's deadline accounting (missed deadlines, lateness p50/p99/max) in this service's status."""
        self._tracked.append((stats.stats if isinstance(stats, realtime.RateKeeper) else stats).info)

    # lifecycle -------------------------------------------------------------------------------
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError(f"service {self.name} is not open")
        return self._session

    def __enter__(self) -> Service:
        self._session = open_session(self.settings, self.name)  # on a secure bus: its role by default
        self._declared.append(self.session.declare_queryable(t.STATUS.key(self.ns, service=self.name),
                                                             self._on_status))
        if self._announce:
            self.announce()
        self.log.info("up (zenoh %s, connect=%s listen=%s)", self.settings.mode,
                      ",".join(self.settings.connect), ",".join(self.settings.listen))
        m.warm_up()  # no first-use codec builds inside the loop
        realtime.finish_startup()  # the "frozen" gc policy: the start-up heap is frozen once the session is up
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def announce(self) -> None:
        """Declare this service's liveliness token (``hopper/alive/<name>``), once."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(t.ALIVE.key(self.ns, service=self.name))

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Undeclare everything and close the session (idempotent); True if zenoh finished within ``timeout_s``.

        The teardown runs on a thread of its own: zenoh may block in it (a session close waits for its transport,
        up to zenoh's 10 s), and a service must stop within hopper's SIGTERM grace.  When it does not finish in time
        its stack is logged and the service goes on ("down"); :func:`finish_process` then ends the process."""
        if self._session is None:
            return True
        session, declared, token = self._session, list(reversed(self._declared)), self._token
        self._session, self._token = None, None
        self._declared.clear()

        def teardown() -> None:
            for d in declared:
                try:
                    d.undeclare()
                except Exception as exc:  # already gone with the session
                    self.log.debug("undeclare failed: %s", exc)
            try:
                if token is not None:
                    token.undeclare()
            except Exception as exc:
                self.log.debug("token undeclare failed: %s", exc)
            try:
                session.close()
            except Exception as exc:  # zenoh's own close timeout
                self.log.warning("zenoh session close failed: %s", exc)

        th = threading.Thread(target=teardown, name=f"{self.name}-close", daemon=True)
        th.start()
        th.join(timeout_s)
        finished = not th.is_alive()
        if not finished:
            _unfinished_closes.append(self.name)
            self.log.warning("zenoh did not close the session within %.1f s; going on without it, at:\n%s",
                             timeout_s, thread_stack(th))
        self.log.info("down")
        return finished

    def install_signal_handlers(self) -> None:
        """SIGINT and SIGTERM set :attr:`stop_event` (main thread only)."""
        stop_on_signals(self.stop_event, self.log)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until stopped; True if the stop event fired."""
        return self.stop_event.wait(timeout)

    # status ----------------------------------------------------------------------------------
    def status(self) -> m.ServiceStatus:
        c = self.counters
        info = realtime.merged_info(self._tracked)
        info.update(self._info() if self._info else {})
        return m.ServiceStatus(stamp_ns=time.monotonic_ns(), seq=0, service=self.name,
                               uptime_s=time.monotonic() - self._t0,
                               received={k: float(v) for k, v in c.received.items()},
                               published={k: float(v) for k, v in c.published.items()},
                               dropped_bad=c.dropped_bad + sum(f() for f in self._drop_sources),
                               last_error=c.last_error,
                               info={k: float(v) for k, v in info.items()})

    def add_drop_source(self, count: Callable[[], int]) -> None:
        """Count ``count()`` (bad input dropped elsewhere in this process, e.g. its CAN bus) in the status's
        ``dropped_bad``."""
        self._drop_sources.append(count)

    def _on_status(self, query: zenoh.Query) -> None:
        with query:
            # on its own key, not the query's (maybe a wildcard): the bus's access control admits only that
            query.reply(t.STATUS.key(self.ns, service=self.name), m.encode(self.status()),
                        encoding="application/msgpack")

    # pub / sub -------------------------------------------------------------------------------
    def publisher(self, topic: t.Topic, **params: str) -> Publisher[Any]:
        pub: Publisher[Any] = Publisher(self, topic, topic.key(self.ns, **params))
        self._declared.append(pub)
        return pub

    def _decode(self, topic: t.Topic, sample: zenoh.Sample) -> m.Message | None:
        try:
            msg = m.decode(sample.payload.to_bytes(), topic.msg)
        except DecodeError as exc:
            err = f"{sample.key_expr}: {exc}"
            self.counters.bad(err)
            now = time.monotonic()
            if now >= self._bad_log_next:  # at most one log line per second
                self.log.warning("dropped bad message (%d so far): %s", self.counters.dropped_bad, err)
                self._bad_log_next = now + 1.0
            return None
        self.counters.rx(topic.name)
        return msg

    def _handler_error(self, what: str) -> None:
        """Log the exception being handled with its traceback, at most once per second per handler (``what``);
        the lines it held back are counted in the next one (issue 16: 659 tracebacks of one handler, 460 KB)."""
        now = time.monotonic()
        with self._tb_lock:
            next_s, held = self._tb_next.get(what, (0.0, 0))
            if now < next_s:
                self._tb_next[what] = (next_s, held + 1)
                return
            self._tb_next[what] = (now + TRACEBACK_INTERVAL_S, 0)
        more = f" ({held} more since the last one, not shown)" if held else ""
        self.log.exception("%s%s", what, more)

    def subscribe(self, topic: t.Topic, callback: Callable[[Any], None], key: str | None = None,
                  inline: bool = False, **params: str) -> None:
        """FIFO subscription: ``callback(msg)`` for every valid message, in order.

        By default the callback runs on a thread of its own, fed by zenoh through a queue.  ``inline=True``
        runs it on zenoh's receive thread (``Callback(indirect=False)``): no thread hand-off, for the
        control path.  An inline callback must return quickly and never block: while it runs, nothing
        else arrives on this session.  Bad messages are dropped, counted and logged either way;
        exceptions in the callback are logged and counted, never propagated.
        """

        def _cb(sample: zenoh.Sample) -> None:
            msg = self._decode(topic, sample)
            if msg is None:
                return
            try:
                callback(msg)
            except Exception as exc:
                self.counters.bad(f"handler error on {topic.name}: {exc!r}")
                self._handler_error(f"handler error on {topic.name}")

        k = key or (topic.pattern(self.ns) if "{" in topic.suffix and not params else topic.key(self.ns, **params))
        handler: Any = zenoh.handlers.Callback(_cb, indirect=False) if inline else _cb
        self._declared.append(self.session.declare_subscriber(k, handler))

    def subscribe_raw(self, key: str, callback: Callable[[zenoh.Sample], None]) -> None:
        """Undecoded subscription on any key expression (recorder, echo): ``callback(sample)`` in order.

        Exceptions in the callback are logged and counted, never propagated.
        """

        def _cb(sample: zenoh.Sample) -> None:
            try:
                callback(sample)
            except Exception as exc:
                self.counters.bad(f"handler error on {key}: {exc!r}")
                self._handler_error(f"handler error on {key}")

        self._declared.append(self.session.declare_subscriber(key, _cb))

    def latest(self, topic: t.Topic, inline: bool = False, **params: str) -> Latest[Any]:
        """Latest-value subscription for a state topic (``inline``: see :meth:`subscribe`)."""
        holder: Latest[Any] = Latest()
        self.subscribe(topic, holder._set, inline=inline, **params)
        return holder

    def fifo(self, topic: t.Topic, maxsize: int = 0, inline: bool = False, **params: str) -> queue.Queue[Any]:
        """FIFO queue subscription for commands and events.

        ``inline`` (see :meth:`subscribe`) needs an unbounded queue (``maxsize`` 0): a full queue would
        block zenoh's receive thread.
        """
        if inline and maxsize:
            raise ValueError("an inline fifo must be unbounded (maxsize=0): a full queue would block zenoh")
        q: queue.Queue[Any] = queue.Queue(maxsize)
        self.subscribe(topic, q.put, inline=inline, **params)
        return q

    def queryable(self, topic: t.Topic, handler: Callable[[zenoh.Query], m.Message | None], **params: str) -> None:
        """Answer queries on ``topic`` with ``handler(query)`` (None = no reply)."""

        def _on_query(query: zenoh.Query) -> None:
            with query:
                try:
                    reply = handler(query)
                except Exception as exc:
                    self.counters.bad(f"query handler error on {topic.name}: {exc!r}")
                    self._handler_error(f"query handler error on {topic.name}")
                    query.reply_err(f"{type(exc).__name__}: {exc}")
                    return
                if reply is not None:
                    query.reply(key, m.encode(reply), encoding="application/msgpack")

        key = topic.key(self.ns, **params)  # replies on the declared key (a wildcard query's key may not be replied on)
        self._declared.append(self.session.declare_queryable(key, _on_query))

    def query(self, topic: t.Topic, timeout_s: float, **params: str) -> list[m.Message]:
        """Ask ``topic``'s queryables once: their decoded answers (a reply that does not decode is dropped and
        counted as bad, an error reply is skipped).  Raises zenoh.ZError when the session is closing."""
        assert topic.msg is not None
        out: list[m.Message] = []
        for rep in self.session.get(topic.key(self.ns, **params), timeout=timeout_s):
            if rep.ok is None:
                continue
            try:
                out.append(m.decode(rep.ok.payload.to_bytes(), topic.msg))
            except DecodeError as exc:
                self.counters.bad(f"{topic.name} reply: {exc}")
        return out

    # discovery -------------------------------------------------------------------------------
    def alive(self, timeout: float = 1.0) -> set[str]:
        """Names of the services whose liveliness token is present now."""
        return alive_services(self.session, self.ns, timeout)

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """``callback(service, is_alive)`` whenever a token appears (True) or goes (False)."""
        self.watch_tokens(t.ALIVE, callback)

    def watch_tokens(self, topic: t.Topic, callback: Callable[[str, bool], None]) -> None:
        """``callback(service, present)`` whenever a liveliness token of ``topic`` (``.../{service}``) appears or
        goes; the tokens present now are reported first."""

        def _cb(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            callback(name, sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(self.session.liveliness().declare_subscriber(topic.pattern(self.ns), _cb,
                                                                           history=True))

    def declare_token(self, topic: t.Topic) -> zenoh.LivelinessToken:
        """A liveliness token of ``topic`` for this service (``undeclare()`` it; the session's close drops it)."""
        return self.session.liveliness().declare_token(topic.key(self.ns, service=self.name))


def alive_services(session: zenoh.Session, namespace: str | None = None, timeout: float = 1.0) -> set[str]:
    names = set()
    for rep in session.liveliness().get(t.ALIVE.pattern(namespace), timeout=timeout):
        if rep.ok is not None:
            names.add(str(rep.ok.key_expr).rsplit("/", 1)[-1])
    return names


def wait_alive(session: zenoh.Session, services: set[str], timeout: float, namespace: str | None = None) -> set[str]:
    """Wait until every service in ``services`` is alive; returns the missing ones (empty on success)."""
    deadline = time.monotonic() + timeout
    missing = set(services)
    while missing and time.monotonic() < deadline:
        remaining = max(0.05, deadline - time.monotonic())
        missing = services - alive_services(session, namespace, timeout=min(0.5, remaining))
        if missing:
            time.sleep(0.02)  # poll interval of a condition wait, bounded by the deadline
    return missing


def stop_on_signals(stop: threading.Event, log: logging.Logger | None = None) -> threading.Event:
    """SIGINT and SIGTERM set ``stop`` (main thread only; ``log`` says which signal); returns ``stop``."""

    def _handler(signum: int, frame: FrameType | None) -> None:
        if log is not None:
            log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return stop


def service_status(session: zenoh.Session, service: str, namespace: str | None = None,
                   timeout: float = 1.0) -> m.ServiceStatus | None:
    """One service's :class:`ServiceStatus` (None: no good reply within ``timeout``)."""
    return next(query_status(session, namespace, timeout, service=service), None)


def query_status(session: zenoh.Session, namespace: str | None = None, timeout: float = 1.0,
                 service: str | None = None) -> Iterator[Any]:
    """Every service's :class:`ServiceStatus` (or ``service``'s only; bad replies are skipped)."""
    key = t.STATUS.pattern(namespace) if service is None else t.STATUS.key(namespace, service=service)
    for rep in session.get(key, target=zenoh.QueryTarget.ALL,
                           consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if rep.ok is None:
            continue
        try:
            yield m.decode(rep.ok.payload.to_bytes(), m.ServiceStatus)
        except DecodeError:
            continue
