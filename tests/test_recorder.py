"""The recorder process: every message of a burst is stored; SIGTERM gives a complete indexed file;
a SIGKILLed recorder's file reads back after repair with nothing lost before the last flush."""

from __future__ import annotations

import shutil
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import pytest
from mcap.reader import make_reader

from hopper_cli.main import main as hopper_main
from services.recorder.core import Recorder, envelope_stamp
from shared import messages as m
from shared import topics as t
from shared.errors import HopperError
from shared.mcap_io import read_log, repair
from shared.runtime import Service, query_status
from shared.zenoh_config import ZenohSettings

JUNK_KEY = "hopper/test/junk"  # test-only key: not in the registry, so the recorder must still take it


def joint_state(seq: int) -> m.JointState:
    return m.JointState(time.monotonic_ns(), seq, 0.1 * seq, 0.0, 0.0, -0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                        10, 10, 0, 0)


# ------------------------------------------------------------------------------------------ core
def test_envelope_stamp_is_lenient() -> None:
    msg = joint_state(7)
    assert envelope_stamp(m.encode(msg)) == (msg.stamp_ns, 7)
    assert envelope_stamp(msgpack.packb({"stamp_ns": 5, "seq": 2, "whatever": "x"})) == (5, 2)
    assert envelope_stamp(msgpack.packb({"stamp_ns": 5, "seq": -1})) == (5, 0)
    for bad in (b"", b"\xc1", b"hello world", msgpack.packb([1, 2]), msgpack.packb({"stamp_ns": True}),
                msgpack.packb({"stamp_ns": -5}), msgpack.packb({"stamp_ns": 1.5}), msgpack.packb({"seq": 1})):
        assert envelope_stamp(bad) is None


class _Sink:
    def __init__(self) -> None:
        self.rows: list[tuple[str, bytes, int, int, int]] = []

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> None:
        self.rows.append((key, payload, log_time_ns, publish_time_ns, sequence))


def test_recorder_core_keeps_every_payload() -> None:
    sink = _Sink()
    rec = Recorder(sink)
    good = m.encode(joint_state(3))
    rec.record("hopper/a", good, rx_ns=1_000)
    rec.record("hopper/b", b"\x00garbage", rx_ns=2_000)
    assert sink.rows[0][:2] == ("hopper/a", good) and sink.rows[0][2] == 1_000 and sink.rows[0][4] == 3
    assert sink.rows[0][3] == m.decode(good).stamp_ns
    assert sink.rows[1] == ("hopper/b", b"\x00garbage", 2_000, 2_000, 0)
    assert rec.info() == {"recorded": 2.0, "unstamped": 1.0, "payload_bytes": float(len(good) + 8), "keys": 2.0,
                          "write_failed": 0.0, "dropped_unwritten": 0.0}


# ------------------------------------------------------------------------------------------ process
def _recorded(session: Any) -> float:
    for st in query_status(session, timeout=1.0):
        if st.service == "recorder":
            return float(st.info.get("recorded", 0.0))
    return -1.0


def _start_recorder(spawn: Any, router: ZenohSettings, out: Path, *extra: str) -> Any:
    return spawn("hopper-recorder", "-o", str(out), "--connect", router.connect[0], "--log-level", "WARNING", *extra)


def _publish_burst(svc: Service, n: int, wait_until: Callable[..., Any], junk: int = 0) -> list[m.JointState]:
    pub = svc.publisher(t.JOINT_STATE)
    raw = svc.session.declare_publisher(JUNK_KEY)
    wait_until(pub.has_subscribers, timeout=20.0, what="the recorder's subscription")
    wait_until(lambda: raw.matching_status.matching,  # type: ignore[attr-defined]  # stub says bool
               timeout=20.0, what="the recorder's subscription (junk)")
    sent = []
    for i in range(n):
        msg = joint_state(pub.next_seq())
        pub.put(msg)
        sent.append(msg)
        if junk and i % (n // junk) == 0:
            raw.put(b"\xffnot msgpack at all")
    return sent


def _check_records(path: Path, sent: list[m.JointState]) -> None:
    recs = [r for r in read_log(path) if r.key == t.JOINT_STATE.key()]
    assert len(recs) == len(sent)
    assert [r.msg for r in recs] == sent
    for r, s in zip(recs, sent):
        assert r.publish_time_ns == s.stamp_ns and r.sequence == s.seq
        assert r.log_time_ns >= r.publish_time_ns  # received after it was stamped (same monotonic clock)


def test_burst_of_10k_then_sigterm_is_complete_and_indexed(tmp_path: Path, router: ZenohSettings, spawn: Any,
                                                           wait_until: Callable[..., Any]) -> None:
    out = tmp_path / "burst.mcap"
    proc = _start_recorder(spawn, router, out)
    with Service("burst", router) as svc:
        sent = _publish_burst(svc, 10_000, wait_until, junk=10)
        wait_until(lambda: _recorded(svc.session) >= 10_010, timeout=60.0, what="10k messages recorded")
    proc.signal(signal.SIGTERM)
    assert proc.wait(20.0) == 0, proc.stderr()

    _check_records(out, sent)
    junk = [r for r in read_log(out) if r.key == JUNK_KEY]
    assert len(junk) == 10 and all(r.msg is None and r.publish_time_ns == r.log_time_ns for r in junk)

    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 10_010
    assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
        t.JOINT_STATE.key(): "msgpack", JUNK_KEY: "msgpack"}
    assert summary.chunk_indexes and all(ci.compression == "zstd" for ci in summary.chunk_indexes)


def test_sigint_also_gives_a_complete_file(tmp_path: Path, router: ZenohSettings, spawn: Any,
                                           wait_until: Callable[..., Any]) -> None:
    out = tmp_path / "sigint.mcap"
    proc = _start_recorder(spawn, router, out)
    with Service("burst", router) as svc:
        sent = _publish_burst(svc, 200, wait_until)
        wait_until(lambda: _recorded(svc.session) >= 200, timeout=30.0, what="200 messages recorded")
    proc.signal(signal.SIGINT)
    assert proc.wait(20.0) == 0, proc.stderr()
    _check_records(out, sent)


def test_sigkilled_file_reads_back_after_repair(tmp_path: Path, router: ZenohSettings, spawn: Any,
                                                wait_until: Callable[..., Any]) -> None:
    out = tmp_path / "killed.mcap"
    probe = tmp_path / "probe.mcap"
    proc = _start_recorder(spawn, router, out, "--flush-interval", "0.5")
    with Service("burst", router) as svc:
        sent = _publish_burst(svc, 3000, wait_until)
        wait_until(lambda: _recorded(svc.session) >= 3000, timeout=30.0, what="3000 messages recorded")

        def flushed() -> bool:  # the idle recorder's periodic flush put everything on disk
            shutil.copyfile(out, tmp_path / "copy.mcap")
            return repair(tmp_path / "copy.mcap", probe) == 3000

        wait_until(flushed, timeout=10.0, interval=0.1, what="the periodic flush")
        proc.signal(signal.SIGKILL)
        assert proc.wait(10.0) == -signal.SIGKILL

    with pytest.raises(HopperError, match="repair"):
        list(read_log(out))
    fixed = tmp_path / "fixed.mcap"
    assert hopper_main(["log", "repair", str(out), "-o", str(fixed)]) == 0
    _check_records(fixed, sent)
    with fixed.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == 3000


def test_repair_default_output_and_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "x.mcap"
    src.write_bytes(b"definitely not mcap")
    assert hopper_main(["log", "repair", str(src)]) == 2
    assert hopper_main(["log", "repair", str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "not an MCAP file" in err[0] and "no such file" in err[1]
