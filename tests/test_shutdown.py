"""A service stops within hopper's SIGTERM grace, cleanly, even when zenoh blocks (CI: the estimator of a
`hopper run` beside a flooded one did not stop within 5 s and was killed: "unclean shutdown").

Two ways a service could outlive its "down": zenoh's session close waits for its transport (up to zenoh's own
10 s), and Python's exit joins every zenoh callback thread, so a callback that never returns (a BLOCK put on a
stalled bus) kept the process alive until it was killed.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hopper_cli.procs import terminate
from shared import runtime
from shared import topics as t
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings
from tests.test_messages import example

STUCK_SERVICE = Path(__file__).with_name("stuck_service.py")
GRACE_S = 5.0  # hopper_cli.procs.terminate's default: SIGTERM, then SIGKILL after this long


class _BlockingClose:
    """A session whose close() blocks until released (as zenoh's did, waiting for its transport)."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.release = threading.Event()

    def close(self) -> None:
        self.release.wait()
        self.session.close()


def test_close_is_bounded_when_zenoh_blocks_in_the_session_close(router: ZenohSettings,
                                                                 monkeypatch: pytest.MonkeyPatch,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(runtime, "_unfinished_closes", [])
    svc = Service("closer", router).__enter__()
    svc.publisher(t.STOP)
    blocking = _BlockingClose(svc.session)
    svc._session = blocking  # type: ignore[assignment]
    try:
        with caplog.at_level("INFO", logger="hopper.closer"):
            assert svc.close(timeout_s=0.5) is False
        assert runtime._unfinished_closes == ["closer"]  # finish_process will not wait for zenoh
        text = caplog.text
        assert "did not close the session within 0.5 s" in text and "release.wait()" in text  # where it hung
        assert text.rstrip().endswith("down")
        assert svc.close() is True  # idempotent: nothing left to close
    finally:
        blocking.release.set()  # let the real close finish


def test_close_finishes_and_says_so(router: ZenohSettings, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime, "_unfinished_closes", [])
    svc = Service("closer", router).__enter__()
    svc.subscribe(t.STOP, lambda msg: None)
    assert svc.close() is True and runtime._unfinished_closes == []
    with pytest.raises(RuntimeError, match="not open"):
        svc.session  # noqa: B018


def test_a_service_with_a_callback_that_never_returns_stops_cleanly_within_the_grace(
        router_process: str, spawn: Any, wait_until: Callable[..., Any]) -> None:
    proc = spawn.script(STUCK_SERVICE, "--connect", router_process)
    with Service("poker", ZenohSettings(connect=(router_process,))) as svc:
        wait_until(lambda: "stuck" in svc.alive(), timeout=30.0, what="the stuck service's token")
        stop = svc.publisher(t.STOP)
        msg = example(t.STOP.msg)

        def entered() -> bool:  # put until one arrives (the subscriber is declared after the token)
            stop.put(msg)
            return "callback entered" in proc.stderr()

        wait_until(entered, timeout=10.0, interval=0.05, what="the callback to block")
    t0 = time.monotonic()
    rc = terminate(proc.popen, grace_s=GRACE_S, name="stuck")
    waited_s = time.monotonic() - t0
    err = proc.stderr()
    assert rc == 0, (rc, waited_s, err[-3000:])  # not killed (-9): a clean exit within the grace
    assert "signal SIGTERM: stopping" in err and "down" in err
    assert "still running" in err and "never.wait()" in err  # the stuck callback named, with where it hung
    assert proc.popen.returncode != -signal.SIGKILL
