"""Disk full and other drops (issue 16): the recorder reports ENOSPC in one line and keeps what it has, the stack
runs on, ``hopper run`` ends with its FAILED line and a summary where there is room; handler tracebacks are
rate-limited; every drop, CAN included, counts in the status.

The full-disk tests mount a small tmpfs (root only); where mounting is refused they are skipped with the reason.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from services.recorder.core import Recorder
from shared import messages as m
from shared import topics as t
from shared.mcap_io import repair
from shared.runtime import Service, query_status
from shared.zenoh_config import ZenohSettings

BIN = Path(sys.executable).parent


@contextlib.contextmanager
def tmpfs(path: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``path`` (skips the test where mounting is refused)."""
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                       text=True, timeout=20, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs to fill ({r.stderr.strip() or 'mount exit ' + str(r.returncode)})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=20, check=False)


class _FullAfter:
    """A sink that takes ``n`` records, then fails like a full disk."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.written = 0

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> None:
        if self.written >= self.n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.written += 1


def test_recorder_core_stops_recording_at_a_write_error_and_counts_the_rest() -> None:
    rec = Recorder(_FullAfter(3))
    results = [rec.record("hopper/x", b"\x80", i) for i in range(10)]
    assert results == [True] * 3 + [False] * 7
    assert "ENOSPC" in rec.failure and "3 messages written so far are kept" in rec.failure
    assert "\n" not in rec.failure
    info = rec.info()
    assert info["recorded"] == 3 and info["write_failed"] == 1 and info["dropped_unwritten"] == 7


def test_handler_tracebacks_are_rate_limited_per_handler(monkeypatch: pytest.MonkeyPatch,
                                                         caplog: pytest.LogCaptureFixture) -> None:
    """Issue 16: the estimator's plan handler logged 659 OverflowError tracebacks (460 KB).  Now one per second per
    handler, and the next one says how many were held back."""
    import shared.runtime as rt

    clock = [1000.0]
    monkeypatch.setattr(rt.time, "monotonic", lambda: clock[0])
    svc = Service("t", ZenohSettings.client(1))  # never opened: only its logging is used
    caplog.set_level(logging.ERROR, logger="hopper.t")

    def fail(what: str) -> None:
        try:
            raise OverflowError("math range error")
        except OverflowError:
            svc._handler_error(what)

    for _ in range(659):
        fail("handler error on plan")
    fail("handler error on course")  # another handler has its own budget
    assert [r.message for r in caplog.records] == ["handler error on plan", "handler error on course"]
    assert all(r.exc_info is not None for r in caplog.records)
    clock[0] += rt.TRACEBACK_INTERVAL_S
    fail("handler error on plan")
    assert caplog.records[-1].message == "handler error on plan (658 more since the last one, not shown)"
    assert len(caplog.records) == 3


def _status(svc: Service, name: str) -> m.ServiceStatus | None:
    return next((st for st in query_status(svc.session, timeout=2.0) if st.service == name), None)


def test_full_disk_recorder_says_so_once_stays_up_and_the_file_repairs(
        tmp_path: Path, router: ZenohSettings, spawn: Any, wait_until: Callable[..., Any]) -> None:
    with tmpfs(tmp_path / "full", "256k") as disk:
        out = disk / "run.mcap"
        rec = spawn("hopper-recorder", "--connect", router.connect[0], "-o", str(out), "--flush-interval", "0.1")
        with Service("filler", router) as svc:
            wait_until(lambda: "recorder" in svc.alive(), 30.0, what="recorder up")
            pub = svc.publisher(t.CONTROLLER_EVENTS)
            noise = {f"v{i}": float(i) * 1.2345678901 for i in range(200)}  # ~2 KB each, poorly compressible
            for i in range(2000):  # ~4 MB into a 256 KB disk, bounded
                pub.put(m.ControllerEvent(stamp_ns=time.monotonic_ns(), seq=i, event="fill", from_state="a",
                                          to_state=f"{i}", jump=i, values={k: v * i for k, v in noise.items()}))
                if i % 100 == 99:
                    st = _status(svc, "recorder")
                    if st is not None and st.info.get("write_failed"):
                        break
            st = wait_until(lambda: (s := _status(svc, "recorder")) and s.info.get("write_failed") and s, 30.0,
                            what="the recorder to report the full disk")
            assert rec.poll() is None  # still on the bus
            assert "ENOSPC" in st.last_error and st.info["recorded"] > 0
            pub.put(m.ControllerEvent(stamp_ns=time.monotonic_ns(), seq=9999, event="after", from_state="a",
                                      to_state="b", jump=0, values={}))
            wait_until(lambda: (s := _status(svc, "recorder")) and s.info["dropped_unwritten"] > 0, 10.0,
                       what="later samples counted as not written")
        code = rec.stop()
        err = rec.stderr()
        assert code == 2 and "Traceback" not in err, err[-3000:]
        assert len([ln for ln in err.splitlines() if "ENOSPC" in ln]) == 2  # the report, and the exit line
        assert "hopper log repair" in err.strip().splitlines()[-1]
        n = repair(out, tmp_path / "repaired.mcap")  # elsewhere: the full disk has no room
        assert n > 0


@pytest.mark.slow
def test_hopper_run_on_a_full_disk_ends_failed_with_a_summary_elsewhere(tmp_path: Path) -> None:
    """A whole course0 run into a 384 KB folder (its log is ~0.8 MB at 250 Hz): the stack runs to the end, the run
    ends with one FAILED line naming the recorder, and the summary (and the repaired log) go to a temporary folder."""
    with tmpfs(tmp_path / "full", "384k") as disk:
        out = disk / "run"
        r = subprocess.run([str(BIN / "hopper"), "run", "--course", "course0", "--out", str(out), "--no-plots",
                            "--quiet", "--timeout-s", "240"], capture_output=True, text=True, timeout=400, check=False)
        assert r.returncode == 1, r.stderr[-3000:]
        assert "Traceback" not in r.stderr, r.stderr[-3000:]
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith("hopper run: FAILED:") and "recorder could not write" in last, last
        moved = re.search(r"summary\.json: .*; written to (\S+summary\.json) instead", r.stdout + r.stderr)
        where = Path(moved.group(1)) if moved else out / "summary.json"
        summary = json.loads(where.read_text())
        assert "recorder could not write" in summary["failure"]
        assert summary["jumps"], "the repaired log still holds the landings it recorded"


def test_bad_can_payloads_count_in_the_sims_status(router: ZenohSettings, spawn: Any,
                                                   wait_until: Callable[..., Any]) -> None:
    """Issue 16: 20k bad CAN payloads showed only in the logs.  Now the process owning the bus counts them in its
    status (dropped_bad, and info can_dropped_bad)."""
    sim = spawn("hopper-sim", "--connect", router.connect[0], "--time-mode", "lockstep", "--flat")
    with Service("intruder", router) as svc:
        wait_until(lambda: "sim" in svc.alive(), 60.0, what="sim up")
        key = t.CAN_FRAMES.key(channel="can0")
        pub = svc.session.declare_publisher(key)
        wait_until(lambda: pub.matching_status.matching, 10.0, what="the sim's CAN subscriber")
        for i in range(500):  # bounded, loopback
            pub.put(b"\xc1" if i % 2 else b"\x81\xa4type\xa8CanFrame")  # not msgpack / a CanFrame missing fields
        st = wait_until(lambda: (s := _status(svc, "sim")) and s.info.get("can_dropped_bad", 0) >= 500 and s, 30.0,
                        what="500 CAN drops in the sim's status")
        assert st.dropped_bad >= 500
    assert sim.poll() is None
