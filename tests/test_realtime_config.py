"""The robot file's ``[realtime]`` table: validation, how launchers pass it on, and a service process applying it."""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_realtime import FakeSched

from hopper_cli import run as run_cli
from hopper_cli import up
from hopper_cli.procs import Proc, ProcessGroup, script_path, terminate, wait_router
from shared import realtime
from shared.config import load_robot, resolve_robot_path
from shared.errors import ConfigError
from shared.runtime import Service, query_status
from shared.service_cli import apply_overrides, apply_realtime, describe_realtime, latency_hold, service_name
from shared.zenoh_config import ZenohSettings, free_loopback_port

CONTROL_PATH = ("router", "sim", "motor_bridge", "estimator", "controller")


@pytest.mark.parametrize("name", ["thesis_leg_v2", "sim_tuned", "sim_rt"])
def test_robot_files_put_the_control_path_above_planner_and_recorder(name: str) -> None:
    rt = load_robot(resolve_robot_path(name)).realtime
    assert rt.enabled and not rt.in_lockstep
    for svc in CONTROL_PATH:
        ps = rt.for_service(svc)
        assert ps is not None and ps.policy == "fifo" and ps.priority >= 50 and ps.gc == "frozen", svc
    planner = rt.for_service("planner")  # certifies in the background: below every fifo loop, above normal processes
    assert planner is not None and planner.policy == "normal" and planner.nice < 0 and planner.gc == "enabled"
    recorder, loop = rt.for_service("recorder"), rt.for_service("motor_bridge")  # below the loop, above normal
    assert recorder is not None and loop is not None and recorder.policy == "fifo"
    assert 0 < recorder.priority < loop.priority and recorder.gc == "enabled"
    assert rt.for_service("foxglove") is None and rt.for_service("enabled") is None


@pytest.mark.parametrize(("field", "value", "named"), [
    ("realtime.controller.priority", "0", "realtime.controller.priority"),
    ("realtime.controller.priority", "120", "realtime.controller.priority"),
    ("realtime.planner.nice", "25", "realtime.planner.nice"),
    ("realtime.router.policy", '"rr"', "realtime.router.policy"),
    ("realtime.sim.cpus", "[-1]", "realtime.sim.cpus"),
    ("realtime.sim.gc", '"off"', "realtime.sim.gc"),
    ("realtime.enabled", '"yes"', "realtime.enabled"),
    ("realtime.cpu_latency_us", "-2", "realtime.cpu_latency_us"),
    ("realtime.cpu_latency_us", "0.5", "realtime.cpu_latency_us"),
])
def test_bad_realtime_values_name_the_field(field: str, value: str, named: str) -> None:
    robot = load_robot(resolve_robot_path("sim_tuned"))
    with pytest.raises(ConfigError) as err:
        apply_overrides(robot, [f"{field}={value}"])
    assert named in str(err.value)


def test_an_unknown_service_table_is_an_error_naming_it(tmp_path: Path) -> None:
    base = resolve_robot_path("thesis_leg_v2").resolve()
    f = tmp_path / "r.toml"
    f.write_text(f'extends = "{base}"\n[realtime.planer]\npolicy = "normal"\n')
    with pytest.raises(ConfigError, match=r"realtime\.planer"):
        load_robot(f)


@pytest.fixture
def clean_state() -> object:
    import gc
    yield None
    gc.enable()
    realtime._state.clear()


def test_apply_realtime_obeys_enabled_and_lockstep(clean_state: object) -> None:
    robot = load_robot(resolve_robot_path("sim_tuned"))
    sched = FakeSched()
    rep = apply_realtime("controller", robot, sched=sched)
    assert rep is not None and rep.fifo and {c[2] for c in sched.calls if c[0] == "fifo"} == {53}
    sched.calls.clear()
    rep = apply_realtime("controller", robot, lockstep=True, sched=sched)
    assert rep is not None and rep.skipped and sched.calls == []
    rep = apply_realtime("controller", apply_overrides(robot, ["realtime.enabled=false"]), sched=sched)
    assert rep is not None and rep.skipped == "realtime.enabled = false" and sched.calls == []
    rep = apply_realtime("controller", apply_overrides(robot, ["realtime.in_lockstep=true"]), lockstep=True,
                         sched=sched)
    assert rep is not None and rep.fifo and sched.calls
    assert apply_realtime("foxglove", robot, sched=sched) is None
    assert service_name("hopper-motor-bridge") == "motor_bridge" and service_name("hopper-sim") == "sim"


def test_describe_realtime_is_one_line() -> None:
    robot = load_robot(resolve_robot_path("sim_tuned"))
    line = describe_realtime(robot, ["router", "planner", "foxglove"])
    assert line.startswith("scheduling: router FIFO 54, planner nice -5") and "\n" not in line
    assert "OS defaults in lockstep" in describe_realtime(robot, ["router"], lockstep=True)


def test_launchers_pass_the_robot_to_every_service_and_turn_rt_off_in_lockstep(tmp_path: Path) -> None:
    kw = {"robot_path": Path("r.toml"), "course_path": Path("c.toml"), "overrides": ["control.rate_hz=500"],
          "out": tmp_path}
    for name in ("router", "recorder", "planner", "controller"):
        rt_args = run_cli._service_args(name, "tcp/127.0.0.1:1", realtime=True, **kw)  # type: ignore[arg-type]
        assert rt_args[rt_args.index("--robot") + 1] == "r.toml" and "control.rate_hz=500" in rt_args
        assert "realtime.enabled=false" not in rt_args
        ls_args = run_cli._service_args(name, "tcp/127.0.0.1:1", realtime=False, **kw)  # type: ignore[arg-type]
        assert "realtime.enabled=false" in ls_args, name
        ls_on = run_cli._service_args(name, "tcp/127.0.0.1:1", realtime=False, rt_in_lockstep=True,
                                      **kw)  # type: ignore[arg-type]
        assert "realtime.enabled=false" not in ls_on
    ns = argparse.Namespace(connect="tcp/127.0.0.1:7447", namespace=None, record=None, robot="sim_tuned",
                            overrides=["realtime.planner.nice=12"])
    argv = up.service_argv("router", ns, {})
    assert argv[:2] == ["--listen", "tcp/127.0.0.1:7447"] and "sim_tuned" in argv and "realtime.planner.nice=12" in argv


def test_a_router_process_runs_every_thread_at_its_fifo_priority(tmp_path: Path) -> None:
    """The real thing: ``hopper-router --robot sim_tuned`` applies [realtime.router] to all its threads."""
    why = realtime.probe_fifo(54)
    if why:
        pytest.skip(f"SCHED_FIFO refused here ({why})")
    port = free_loopback_port()
    with ProcessGroup(log_dir=tmp_path) as pg:
        proc = pg.start("router", ["--listen", f"tcp/127.0.0.1:{port}", "--robot", "sim_tuned"])
        wait_router(port, pg)
        pid = proc.popen.pid
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        assert len(tids) > 1  # zenoh's threads too
        for tid in tids:
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO, tid
            assert os.sched_getparam(tid).sched_priority == 54
        with Service("probe", ZenohSettings.client(port)) as probe:  # and its status says so
            info: dict[str, float] = next(
                (st.info for st in query_status(probe.session, timeout=5.0) if st.service == "router"), {})
        assert info.get("rt_fifo") == 1.0 and info.get("rt_priority") == 54.0 and info.get("gc_disabled") == 1.0
        assert info.get("gc_frozen", 0.0) > 1000.0  # the start-up heap, frozen once the session was up
        if os.access(realtime.CPU_LATENCY_DEVICE, os.W_OK):  # realtime.cpu_latency_us = 0 held while it runs
            assert info.get("cpu_latency_us") == 0.0
    log = (tmp_path / "router.log").read_text()
    assert "real-time setup refused" not in log and "SCHED_FIFO" not in log


def test_a_router_refused_sched_fifo_warns_once_and_runs(tmp_path: Path) -> None:
    """The refusal for real: without CAP_SYS_NICE (setpriv drops it) SCHED_FIFO is EPERM; the router says so in one
    line and serves anyway."""
    setpriv = shutil.which("setpriv")
    if setpriv is None or os.geteuid() != 0:
        pytest.skip("needs root and setpriv to drop CAP_SYS_NICE")
    port = free_loopback_port()
    log = tmp_path / "router.log"
    argv = [setpriv, "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice", script_path("hopper-router"),
            "--listen", f"tcp/127.0.0.1:{port}", "--robot", "sim_tuned"]
    with log.open("wb") as out:
        popen = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 start_new_session=True)
    try:
        with ProcessGroup() as pg:
            pg.procs.append(Proc("router", argv, popen))  # so wait_router sees an early exit
            wait_router(port, pg)
            with Service("probe", ZenohSettings.client(port)) as probe:
                info: dict[str, float] = next(
                    (st.info for st in query_status(probe.session, timeout=5.0) if st.service == "router"), {})
            assert popen.poll() is None
            terminate(popen, grace_s=30.0)  # a clean SIGTERM stop, given time on a loaded box (the group's is 5 s)
    finally:
        terminate(popen)
    assert info.get("rt_fifo") == 0.0 and info.get("rt_refused", 0.0) >= 1.0 and info.get("gc_disabled") == 1.0
    lines = [ln for ln in log.read_text().splitlines() if "SCHED_FIFO" in ln or "real-time" in ln]
    assert len(lines) == 1 and "warning: real-time setup refused (SCHED_FIFO 54: EPERM" in lines[0], lines
    assert popen.returncode in (0, -15)


def test_overrides_that_must_agree_change_together() -> None:
    """``--set`` values are validated together: a normal process can become a fifo one in one command."""
    robot = load_robot(resolve_robot_path("sim_tuned"))
    changed = apply_overrides(robot, ['realtime.planner.policy="fifo"', "realtime.planner.priority=40",
                                      "realtime.planner.nice=0"])
    ps = changed.realtime.planner
    assert (ps.policy, ps.priority, ps.nice) == ("fifo", 40, 0)
    with pytest.raises(ConfigError, match=r"realtime\.planner\.priority"):  # the end state is still checked
        apply_overrides(robot, ['realtime.planner.policy="fifo"', "realtime.planner.nice=0"])
    assert apply_overrides(robot, ["control.rate_hz=400", "control.rate_hz=300"]).control.rate_hz == 300.0


def test_the_cpu_latency_request_is_written_held_and_released(tmp_path: Path) -> None:
    """The PM QoS request: the latency as the kernel's native s32, the file kept open while held (the kernel ends
    the request when it is closed); -1 asks nothing; a refusal is one warning line naming the device and errno."""
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    warnings: list[str] = []
    with realtime.hold_cpu_latency(0, "test", path=str(dev), warn=warnings.append) as hold:
        assert hold.held and hold.latency_us == 0 and not hold.refused
        assert dev.read_bytes() == (0).to_bytes(4, sys.byteorder, signed=True)
        fds = [os.readlink(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")
               if os.path.exists(f"/proc/self/fd/{fd}")]
        assert str(dev) in fds  # still open: the request holds
    assert not hold.held
    assert str(dev) not in [os.readlink(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")
                            if os.path.exists(f"/proc/self/fd/{fd}")]
    with realtime.hold_cpu_latency(250, "test", path=str(dev), warn=warnings.append) as hold:
        assert dev.read_bytes() == (250).to_bytes(4, sys.byteorder, signed=True)
    none = realtime.hold_cpu_latency(-1, "test", path=str(tmp_path / "absent"), warn=warnings.append)
    assert not none.held and warnings == []
    refused = realtime.hold_cpu_latency(0, "controller", path=str(tmp_path / "no" / "device"), warn=warnings.append)
    assert not refused.held and "ENOENT" in refused.refused
    assert len(warnings) == 1 and warnings[0].startswith("controller: warning: CPU wake-up latency request (0 us) "
                                                         "refused") and str(tmp_path / "no" / "device") in warnings[0]


def test_launchers_hold_the_cpu_latency_in_both_clocks_unless_realtime_is_off() -> None:
    robot = load_robot(resolve_robot_path("sim_rt"))
    assert robot.realtime.cpu_latency_us == 0  # every robot file inherits thesis_leg_v2's
    assert "CPU wake-up latency <= 0 us" in describe_realtime(robot, ["router"], lockstep=True)
    assert "CPU wake-up latency <= 0 us" in describe_realtime(robot, ["router"], lockstep=False)
    off = apply_overrides(robot, ["realtime.enabled=false"])
    hold = latency_hold(off, "test")
    assert not hold.held and not hold.refused  # nothing asked
