"""Start, watch and stop the stack's service processes (used by ``hopper up`` and ``hopper run``)."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from shared.errors import HopperError
from shared.runtime import Service
from shared.security import Security, child_env
from shared.zenoh_config import ZenohSettings

log = logging.getLogger("hopper.procs")

# service name -> console script (see [project.scripts] in pyproject.toml)
SCRIPTS: dict[str, str] = {
    "router": "hopper-router",
    "recorder": "hopper-recorder",
    "sim": "hopper-sim",
    "tracker": "hopper-tracker",
    "motor_bridge": "hopper-motor-bridge",
    "estimator": "hopper-estimator",
    "planner": "hopper-planner",
    "controller": "hopper-controller",
}


def script_path(script: str) -> str:
    """The console script next to the running interpreter (the venv's bin), else on PATH."""
    cand = Path(sys.executable).parent / script
    return str(cand) if cand.exists() else script


def terminate(popen: subprocess.Popen[bytes], grace_s: float = 5.0, name: str = "") -> int | None:
    """Stop a process: SIGTERM, then SIGKILL if it is still running after ``grace_s``; its exit code."""
    if popen.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            popen.send_signal(signal.SIGTERM)
        try:
            popen.wait(grace_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.1f s; killing it", name or popen.args, grace_s)
            with contextlib.suppress(ProcessLookupError):
                popen.kill()
            popen.wait(5.0)
    return popen.returncode


@dataclass
class Proc:
    name: str
    argv: list[str]
    popen: subprocess.Popen[bytes]
    log_file: IO[bytes] | None = None
    stopped: bool = False

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log_path(self) -> Path | None:
        name = getattr(self.log_file, "name", None)
        return Path(name) if isinstance(name, str) else None

    def last_error(self, max_bytes: int = 65536) -> str:
        """The last error line the process wrote to its log (e.g. ``hopper-motor-bridge: error: ...``), or ''."""
        path = self.log_path()
        if path is None:
            return ""
        if self.log_file is not None and not self.log_file.closed:
            self.log_file.flush()
        try:
            with path.open("rb") as f:
                f.seek(max(0, path.stat().st_size - max_bytes))
                lines = f.read().decode("utf-8", "replace").splitlines()
        except OSError:
            return ""
        for marks in ((": error:",), ("Error", "ERROR", "error")):
            hits = [ln.strip() for ln in lines if any(k in ln for k in marks)]
            if hits:
                return hits[-1]
        return ""

    def exit_message(self) -> str:
        """``NAME exited with code N: <its last error line> (log: PATH)``."""
        err = self.last_error()
        where = f" (log: {self.log_path()})" if self.log_path() is not None else ""
        return f"{self.name} exited with code {self.popen.returncode}{': ' + err if err else ''}{where}"


@dataclass
class ProcessGroup:
    """A set of service processes, stopped in reverse start order (SIGTERM, then SIGKILL after a grace).

    :param security: the bus credentials; each child logs in with them as the role of its name
        (``$HOPPER_SECURITY_DIR`` / ``$HOPPER_ZENOH_USER`` in its environment); None: an open bus.
    """

    log_dir: Path | None = None
    procs: list[Proc] = field(default_factory=list)
    security: Security | None = None

    def start(self, name: str, args: list[str]) -> Proc:
        argv = [script_path(SCRIPTS[name]), *args]
        out: IO[bytes] | None = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = (self.log_dir / f"{name}.log").open("wb")
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env.update(child_env(self.security, name))
        popen = subprocess.Popen(argv, stdout=out or subprocess.DEVNULL, stderr=subprocess.STDOUT if out else None,
                                 stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        proc = Proc(name, argv, popen, out)
        self.procs.append(proc)
        log.debug("started %s (pid %d): %s", name, popen.pid, " ".join(argv))
        return proc

    def dead(self) -> list[Proc]:
        """Processes that exited without being asked to."""
        return [p for p in self.procs if not p.stopped and not p.alive()]

    def stop(self, name: str, grace_s: float = 5.0) -> int | None:
        for p in self.procs:
            if p.name == name:
                return self._stop(p, grace_s)
        return None

    def _stop(self, p: Proc, grace_s: float) -> int | None:
        p.stopped = True
        terminate(p.popen, grace_s, p.name)
        if p.log_file is not None and not p.log_file.closed:
            p.log_file.close()
        return p.popen.returncode

    def stop_all(self, grace_s: float = 5.0,
                 keep_last: tuple[str, ...] = ("recorder", "router")) -> dict[str, int | None]:
        """Stop every process, newest first, but ``keep_last`` ones at the very end (in that order)."""
        order = [p for p in reversed(self.procs) if p.name not in keep_last]
        order += [p for name in keep_last for p in self.procs if p.name == name]
        return {p.name: self._stop(p, grace_s) for p in order}

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def wait_for(cond: object, timeout_s: float, interval_s: float = 0.05) -> bool:
    """Poll ``cond()`` until true or timeout (a bounded condition wait)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(interval_s)
    return bool(cond())  # type: ignore[operator]


def wait_router(port: int, pg: ProcessGroup, timeout_s: float = 20.0) -> None:
    """Wait until the group's router accepts a client on ``tcp/127.0.0.1:port`` (raises HopperError)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(p.name == "router" for p in pg.dead()):
            raise HopperError(f"the router exited at start-up (port {port} busy?)")
        try:
            with Service("probe", ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), security=pg.security)):
                return
        except HopperError:
            time.sleep(0.05)  # poll interval while the router process starts
    raise HopperError(f"the router did not come up on tcp/127.0.0.1:{port} within {timeout_s:.0f} s")
