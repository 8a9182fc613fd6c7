"""Shared pytest fixtures for every hopper test (keep them backward compatible).

- ``free_port``: a free TCP port on 127.0.0.1.
- ``router``: an in-process zenoh router on a free loopback port; yields the client
  :class:`~shared.zenoh_config.ZenohSettings` that connect to it (``router.connect[0]`` is the endpoint).
- ``router_endpoint``: the same router's endpoint string, e.g. ``tcp/127.0.0.1:40123``.
- ``router_process``: a ``hopper-router`` subprocess on a free port, ready; yields its endpoint string.
- ``shared_dir``: ``../shared`` beside the repo root (thesis data, facts), or the test is skipped.
- ``spawn``: start a console script (``spawn("hopper-recorder", "-o", path, ...)``) or a module
  (``spawn.module("services.sim.main", ...)``) or a script (``spawn.script(path, ...)``) as a subprocess;
  it is stopped at teardown (SIGTERM, then SIGKILL).
- ``wait_until``: poll a condition with a timeout (never sleep to synchronise).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from shared.errors import HopperError
from shared.runtime import Service, alive_services
from shared.zenoh_config import ZenohSettings, free_loopback_port, open_session

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"
BIN_DIR = Path(sys.executable).parent
# Test modules that measure real time (real-time runs and loops, wall-clock latency bounds, CPU hogs, the SIGTERM
# grace): marked ``serial``, so scripts/test.sh runs them alone after the parallel part (``pytest -n 2``), where a
# test beside them would steal the CPU they time.  Any test may also be marked ``@pytest.mark.serial`` itself.
SERIAL_MODULES = ("test_bridge", "test_controller_service", "test_faults_kill", "test_realtime_load",
                  "test_rehearsal", "test_shutdown", "test_sim_process")


# the longest tests besides the ``slow`` ones (30-80 s each on a quiet 2-core box): they start first
LONG_TESTS = ("test_replan_from_every_perturbed_landing_certified", "test_replan_is_published_quick_then_certified")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.path.stem
        if module in SERIAL_MODULES or module.startswith("test_faults_kill"):
            item.add_marker(pytest.mark.serial)
    # the long tests first, so that on two workers none of them starts last and runs on alone (stable otherwise)
    items.sort(key=lambda item: not (item.get_closest_marker("slow") or item.originalname in LONG_TESTS))


def poll_until(cond: Callable[[], Any], timeout: float = 10.0, interval: float = 0.01, what: str = "condition") -> Any:
    """Return ``cond()``'s first truthy value; fail the test after ``timeout`` seconds.

    :param interval: seconds between polls (a poll interval, not a synchronising sleep).
    """
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


@pytest.fixture
def free_port() -> int:
    return free_loopback_port()


@pytest.fixture
def router() -> Iterator[ZenohSettings]:
    """An in-process router on a free loopback port; yields client settings that reach it."""
    port = free_loopback_port()
    with Service("router", ZenohSettings.router(port)):
        yield ZenohSettings.client(port)


@pytest.fixture
def router_endpoint(router: ZenohSettings) -> str:
    return router.connect[0]


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED_DIR.is_dir():
        pytest.skip(f"reference data not available: {SHARED_DIR} is absent (clone shared/ beside the repo)")
    return SHARED_DIR


@pytest.fixture
def wait_until() -> Callable[..., Any]:
    return poll_until


class Proc:
    """A subprocess started by :class:`Spawner`; stdout and stderr go to files under ``tmp_path``."""

    def __init__(self, argv: list[str], log_dir: Path, env: dict[str, str], cwd: Path) -> None:
        self.argv = argv
        stem = f"{Path(argv[0]).name}-{os.getpid()}-{time.monotonic_ns()}"
        self.stdout_path = log_dir / f"{stem}.out"
        self.stderr_path = log_dir / f"{stem}.err"
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.popen = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env, cwd=cwd)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def wait(self, timeout: float = 10.0) -> int:
        """Wait for exit; fails the test (with the process's stderr) on timeout."""
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.argv[0]} did not exit within {timeout} s; stderr:\n{self.stderr()[-2000:]}")

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait, then SIGKILL if needed; returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5.0)
        return int(self.popen.returncode)


class Spawner:
    """Callable fixture object: ``spawn("hopper-router", "--listen", ep)`` -> :class:`Proc`."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[Proc] = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")

    def __call__(self, script: str, *args: str, cwd: Path | None = None) -> Proc:
        exe = BIN_DIR / script
        path = str(exe) if exe.exists() else shutil.which(script)
        if path is None:
            pytest.fail(f"console script {script!r} not found next to {sys.executable} or on PATH")
        return self._start([path, *args], cwd)

    def module(self, module: str, *args: str, cwd: Path | None = None) -> Proc:
        """Start ``python -m module args...`` with this interpreter."""
        return self._start([sys.executable, "-m", module, *args], cwd)

    def script(self, path: str | Path, *args: str, cwd: Path | None = None) -> Proc:
        """Start ``python path args...`` with this interpreter (helper scripts beside the tests)."""
        return self._start([sys.executable, str(path), *args], cwd)

    def _start(self, argv: list[str], cwd: Path | None) -> Proc:
        proc = Proc(argv, self.log_dir, self.env, cwd or REPO_ROOT)
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in reversed(self.procs):
            proc.stop(timeout=5.0)


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Spawner]:
    log_dir = tmp_path / "proc_logs"
    log_dir.mkdir(exist_ok=True)
    spawner = Spawner(log_dir)
    try:
        yield spawner
    finally:
        spawner.stop_all()


def _router_reachable(endpoint: str, proc: Proc) -> bool:
    if proc.poll() is not None:
        pytest.fail(f"hopper-router exited with {proc.poll()}: {proc.stderr()[-2000:]}")
    try:
        with open_session(ZenohSettings(connect=(endpoint,))) as session:
            return "router" in alive_services(session, timeout=1.0)
    except HopperError:
        return False


@pytest.fixture
def router_process(spawn: Spawner) -> str:
    """A ``hopper-router`` subprocess on a free loopback port, already accepting clients; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = spawn("hopper-router", "--listen", endpoint, "--log-level", "WARNING")
    poll_until(lambda: _router_reachable(endpoint, proc), timeout=30.0, interval=0.05, what="hopper-router")
    return endpoint
