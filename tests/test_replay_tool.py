"""``hopper replay``: bus replay (timing, filters, namespaces, QoS) and lockstep service replay.

The services here are small in-process stand-ins built on :class:`shared.runtime.Service`, so the
tool is tested without the real estimator, controller or planner.
"""

from __future__ import annotations

import functools
import re
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from hopper_cli import replay as rp
from shared import messages as m
from shared import topics as t
from shared.errors import HopperError
from shared.mcap_io import McapLogWriter, read_log
from shared.runtime import Service
from shared.zenoh_config import ZenohSettings

N = 120
PERIOD_NS = 2_000_000  # 500 Hz
T0_NS = 10**9


def _joint(i: int) -> m.JointState:
    return m.JointState(stamp_ns=T0_NS + i * PERIOD_NS, seq=i, hip_pos_rad=0.01 * i, hip_vel_radps=0.0,
                        hip_tau_nm=0.0, knee_pos_rad=-2.0, knee_vel_radps=0.0, knee_tau_nm=0.0, pitch_pos_rad=0.0,
                        yaw_pos_rad=0.0, pitch_vel_radps=0.0, yaw_vel_radps=0.0, hip_mode=10, knee_mode=10,
                        hip_fault=0, knee_fault=0)


def _foot(i: int, x: float = 0.0) -> m.FootState:
    return m.FootState(stamp_ns=T0_NS + i * PERIOD_NS, seq=i, valid=True, foot_x_m=x, foot_z_m=0.0, hip_x_m=x,
                       hip_z_m=0.2, knee_x_m=x, knee_z_m=0.1, vx_mps=0.0, vz_mps=0.0, foot_speed_mps=0.0, r_m=0.14,
                       theta_rad=2.0, contact=True, contact_source="torque", hip_pos_rad=0.01 * i, knee_pos_rad=-2.0,
                       hip_vel_radps=0.0, knee_vel_radps=0.0, hip_tau_nm=0.0, knee_tau_nm=0.0, yaw_pos_rad=0.0)


def _plan(plan_id: int) -> m.Plan:
    return m.Plan(stamp_ns=plan_id, seq=plan_id, plan_id=plan_id, course_name="c", status="optimal", objective_s=1.0,
                  bound_s=1.0, gap=0.0, solve_time_s=0.1, start_x_m=0.0, start_z_m=0.0, first_jump=0, jumps=(),
                  message="")


COURSE = m.CourseSpec(stamp_ns=1, seq=0, name="c", start_x_m=0.0, goal_x_m=1.4, n_jumps=3, edge_margin_m=0.03,
                      clearance_margin_m=0.05, obstacles=(), restricted=())
PLAN_SWITCH = N // 2


@pytest.fixture
def log_path(tmp_path: Path) -> Path:
    """JointState and FootState at 500 Hz, Plan 1 at the start and Plan 2 halfway, a course, a bad payload."""
    path = tmp_path / "run.mcap"
    with McapLogWriter(path) as w:
        w.write_msg(t.COURSE.key(), COURSE, log_time_ns=T0_NS - 2)
        w.write_msg(t.PLAN.key(), _plan(1), log_time_ns=T0_NS - 1)
        for i in range(N):
            log_ns = T0_NS + i * PERIOD_NS
            if i == PLAN_SWITCH:
                w.write_msg(t.PLAN.key(), _plan(2), log_time_ns=log_ns)
                w.write(t.JOINT_STATE.key(), b"\xc1\xc1", log_ns, log_ns, 0)
            w.write_msg(t.JOINT_STATE.key(), _joint(i), log_time_ns=log_ns)
            w.write_msg(t.FOOT_STATE.key(), _foot(i, 0.001 * i), log_time_ns=log_ns + 1)
    return path


class Listener:
    """Collects decoded messages per topic on its own Service."""

    def __init__(self, svc: Service, *topics: t.Topic) -> None:
        self.got: dict[str, list[Any]] = {tp.name: [] for tp in topics}
        self._cond = threading.Condition()
        for tp in topics:
            svc.subscribe(tp, functools.partial(self._add, tp.name))

    def _add(self, name: str, msg: Any) -> None:
        with self._cond:
            self.got[name].append(msg)
            self._cond.notify_all()

    def wait(self, name: str, n: int, timeout: float = 10.0) -> list[Any]:
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.got[name]) >= n, timeout), \
                f"{name}: {len(self.got[name])} of {n} messages"
            return list(self.got[name])


# ----------------------------------------------------------------------------------- bus replay
def test_fast_replay_delivers_every_message_in_order(router: ZenohSettings, log_path: Path) -> None:
    with Service("listener", router) as svc:
        lis = Listener(svc, t.JOINT_STATE, t.PLAN, t.COURSE, t.FOOT_STATE)
        stats = rp.replay(log_path, router, speed=None)
        joints = lis.wait("joint_state", N)
        plans = lis.wait("plan", 2)
    assert [j.seq for j in joints] == list(range(N))
    assert joints[7] == _joint(7) and [p.plan_id for p in plans] == [1, 2]
    assert stats.skipped == 1
    assert stats.published == {t.JOINT_STATE.key(): N, t.FOOT_STATE.key(): N, t.PLAN.key(): 2, t.COURSE.key(): 1}


def test_paced_replay_keeps_the_recorded_spacing(router: ZenohSettings, log_path: Path) -> None:
    """At speed 4 the ~0.24 s of log take at least ~0.06 s: the pacer waits (a lower bound, not a speed claim)."""
    span_s = (N - 1) * PERIOD_NS * 1e-9 + 2e-9
    with Service("listener", router) as svc:
        lis = Listener(svc, t.JOINT_STATE, t.PLAN)
        stats = rp.replay(log_path, router, speed=4.0, topics=["joint_state", "plan"])
        lis.wait("joint_state", N)
    assert stats.wall_s >= 0.95 * span_s / 4.0
    assert set(stats.published) == {t.JOINT_STATE.key(), t.PLAN.key()}


def test_topics_accept_key_expressions_and_namespaces_move(router: ZenohSettings, log_path: Path) -> None:
    ns_settings = replace(router, namespace="r2")
    with Service("listener", ns_settings) as svc:
        lis = Listener(svc, t.FOOT_STATE, t.PLAN)
        stats = rp.replay(log_path, ns_settings, speed=None, topics=["hopper/estimator/**"])
        feet = lis.wait("foot_state", N)
    assert set(stats.published) == {t.FOOT_STATE.key("r2")}
    assert feet[-1] == _foot(N - 1, 0.001 * (N - 1)) and lis.got["plan"] == []


def test_unknown_filter_and_bad_expression_are_errors(router: ZenohSettings, log_path: Path) -> None:
    with pytest.raises(HopperError, match="no replayable messages"):
        rp.replay(log_path, router, speed=None, topics=["hopper/sim/**"])
    with pytest.raises(HopperError, match="not a key expression"):
        rp.replay(log_path, router, speed=None, topics=["hopper//x"])


# ----------------------------------------------------------------------------------- service stand-ins
@pytest.fixture
def fake_estimator(router: ZenohSettings) -> Iterator[Service]:
    """Answers every JointState with a FootState of the same seq (foot x = 2 * hip angle); drops seq 5."""
    with Service("estimator", router) as svc:
        pub = svc.publisher(t.FOOT_STATE)
        svc.subscribe(t.PLAN, lambda plan: None)

        def on_joint(js: m.JointState) -> None:
            if js.seq != 5:
                pub.put(replace(_foot(js.seq, 2.0 * js.hip_pos_rad), stamp_ns=js.stamp_ns))

        svc.subscribe(t.JOINT_STATE, on_joint)
        yield svc


@pytest.fixture
def fake_controller(router: ZenohSettings) -> Iterator[Service]:
    """One JointCommand per FootState whose tau_ff is the latest plan_id: order of plan vs estimates shows."""
    with Service("controller", router) as svc:
        cmd, events = svc.publisher(t.JOINT_COMMAND), svc.publisher(t.CONTROLLER_EVENTS)
        plan = [0]

        def on_plan(p: m.Plan) -> None:
            plan[0] = p.plan_id
            events.put(m.ControllerEvent(stamp_ns=p.stamp_ns, seq=events.next_seq(), event="plan", from_state="",
                                         to_state="", jump=0, values={"plan_id": float(p.plan_id)}))

        def on_foot(f: m.FootState) -> None:
            target = m.JointTarget(f.hip_pos_rad, 0.0, 0.0, 0.0, float(plan[0]))
            foot = m.JointTarget(f.foot_x_m, 0.0, 0.0, 0.0, 0.0)
            cmd.put(m.JointCommand(stamp_ns=f.stamp_ns, seq=cmd.next_seq(), hip=target, knee=foot,
                                   state="STAGING", jump=0, source_seq=f.seq))

        svc.subscribe(t.PLAN, on_plan)
        svc.subscribe(t.FOOT_STATE, on_foot)
        yield svc


# ----------------------------------------------------------------------------------- service replay
def _recorded(path: Path, topic: t.Topic) -> list[Any]:
    return [r.msg for r in read_log(path, [topic.key()])]


def test_estimator_lockstep_records_one_answer_per_input(router: ZenohSettings, fake_estimator: Service,
                                                         log_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "est.mcap"
    res = rp.replay_service(log_path, "estimator", out, router, timeout_s=0.3, settle_s=0.05)
    feet = _recorded(out, t.FOOT_STATE)
    assert (res.inputs, res.primaries, res.answered, res.missed, res.skipped) == (N + 2, N, N - 1, 1, 1)
    assert [f.seq for f in feet] == [i for i in range(N) if i != 5]
    assert next(f for f in feet if f.seq == 10).foot_x_m == pytest.approx(2.0 * 0.01 * 10)
    assert res.outputs == {t.FOOT_STATE.key(): N - 1}
    log_ns = [r.log_time_ns for r in read_log(out)]
    assert log_ns[0] == T0_NS + 1 and log_ns == sorted(log_ns)  # 1 ns after the input they answer


def test_controller_sees_each_plan_before_the_next_estimate(router: ZenohSettings, fake_controller: Service,
                                                            log_path: Path, tmp_path: Path) -> None:
    runs = []
    for k in range(2):
        out = tmp_path / f"ctl{k}.mcap"
        res = rp.replay_service(log_path, "controller", out, router, timeout_s=2.0, settle_s=0.05)
        assert (res.primaries, res.answered) == (N, N)
        runs.append([(c.source_seq, c.hip.tau_ff_nm, c.hip.q_des_rad) for c in _recorded(out, t.JOINT_COMMAND)])
        events = _recorded(out, t.CONTROLLER_EVENTS)
        assert [e.values["plan_id"] for e in events[-2:]] == [1.0, 2.0]
    assert [tau for _, tau, _ in runs[0]] == [1.0] * PLAN_SWITCH + [2.0] * (N - PLAN_SWITCH)
    assert runs[0] == runs[1]  # two replays of one log give identical controller outputs


def test_estimator_record_with_inputs_feeds_the_controller(router: ZenohSettings, fake_estimator: Service,
                                                          fake_controller: Service, log_path: Path,
                                                          tmp_path: Path) -> None:
    est = tmp_path / "est.mcap"
    rp.replay_service(log_path, "estimator", est, router, timeout_s=0.3, settle_s=0.05, with_inputs=True)
    assert {r.key for r in read_log(est)} == {t.JOINT_STATE.key(), t.PLAN.key(), t.FOOT_STATE.key()}
    ctl = tmp_path / "ctl.mcap"
    res = rp.replay_service(est, "controller", ctl, router, timeout_s=2.0, settle_s=0.05)
    cmds = _recorded(ctl, t.JOINT_COMMAND)
    assert (res.primaries, res.answered) == (N - 1, N - 1)
    assert [c.source_seq for c in cmds] == [i for i in range(N) if i != 5]
    assert [c.hip.tau_ff_nm for c in cmds] == [1.0] * (PLAN_SWITCH - 1) + [2.0] * (N - PLAN_SWITCH)
    assert cmds[10].knee.q_des_rad == pytest.approx(2.0 * 0.01 * 11)  # the estimator's foot x, not the log's


def test_missing_service_is_a_clear_error(router: ZenohSettings, log_path: Path, tmp_path: Path) -> None:
    with pytest.raises(HopperError, match="service planner is not on the bus"):
        rp.replay_service(log_path, "planner", tmp_path / "p.mcap", router, alive_timeout_s=0.3)


def test_service_that_stops_answering_ends_the_replay(router: ZenohSettings, log_path: Path, tmp_path: Path) -> None:
    with Service("estimator", router) as mute:
        mute.subscribe(t.JOINT_STATE, lambda js: None)  # receives, never answers
        mute.subscribe(t.PLAN, lambda plan: None)
        with pytest.raises(HopperError, match="answered none of the last 25 inputs"):
            rp.replay_service(log_path, "estimator", tmp_path / "e.mcap", router, timeout_s=0.01, settle_s=0.01)


def test_planner_gets_course_and_answers_are_recorded(router: ZenohSettings, log_path: Path, tmp_path: Path) -> None:
    with Service("planner", router) as svc:
        pub = svc.publisher(t.PLAN)
        svc.subscribe(t.COURSE, lambda c: pub.put(_plan(40 + c.seq)))
        out = tmp_path / "plan.mcap"
        res = rp.replay_service(log_path, "planner", out, router, settle_s=0.05)
    assert (res.inputs, res.answered) == (1, 1)
    assert [p.plan_id for p in _recorded(out, t.PLAN)] == [40]


# ----------------------------------------------------------------------------------- CLI
def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hopper_cli.main", "replay", *args], check=False,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_replays_onto_the_bus(router: ZenohSettings, router_endpoint: str, log_path: Path) -> None:
    with Service("listener", router) as svc:
        lis = Listener(svc, t.JOINT_STATE)
        proc = _cli(str(log_path), "--fast", "--topics", "joint_state", "--connect", router_endpoint)
        assert proc.returncode == 0, proc.stderr
        assert [j.seq for j in lis.wait("joint_state", N)] == list(range(N))
    assert f"replayed {N} messages on 1 keys" in proc.stdout and "(1 undecodable skipped)" in proc.stdout


@pytest.mark.parametrize("args", [
    ["--service", "estimator"],
    ["--record", "x.mcap"],
    ["--speed", "0"],
    ["--speed", "nan"],
    ["--service", "estimator", "--record", "o.mcap", "--topics", "joint_state"],
    ["--service", "nope", "--record", "o.mcap"],
])
def test_cli_bad_flags_exit_2_with_one_line(args: list[str], log_path: Path, tmp_path: Path) -> None:
    proc = _cli(str(log_path), *[str(tmp_path / a) if a.endswith(".mcap") else a for a in args])
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_cli_missing_log_and_dead_router(tmp_path: Path, free_port: int, log_path: Path) -> None:
    proc = _cli(str(tmp_path / "none.mcap"))
    assert proc.returncode == 2 and "no such log file" in proc.stderr
    proc = _cli(str(log_path), "--fast", "--connect", f"tcp/127.0.0.1:{free_port}")
    assert proc.returncode == 2 and "cannot open a zenoh client session" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1



def test_service_that_leaves_the_bus_ends_the_replay(router: ZenohSettings, log_path: Path, tmp_path: Path) -> None:
    est = Service("estimator", router).__enter__()
    pub = est.publisher(t.FOOT_STATE)
    answered = threading.Event()

    def on_joint(js: m.JointState) -> None:
        if js.seq < 10:
            pub.put(_foot(js.seq))
        elif not answered.is_set():
            answered.set()
            threading.Thread(target=est.close).start()  # the process "dies" after ten answers

    est.subscribe(t.JOINT_STATE, on_joint)
    est.subscribe(t.PLAN, lambda plan: None)
    try:  # the Plan and 11 joint states went out when the 11th answer failed to come
        with pytest.raises(HopperError, match="service estimator left the bus after 12 inputs"):
            rp.replay_service(log_path, "estimator", tmp_path / "e.mcap", router, timeout_s=0.5, settle_s=0.01)
    finally:
        est.close()
    assert [f.seq for f in _recorded(tmp_path / "e.mcap", t.FOOT_STATE)] == list(range(10))


def test_cli_replay_stops_cleanly_on_sigterm(router: ZenohSettings, router_endpoint: str, log_path: Path,
                                             spawn: Any) -> None:
    with Service("listener", router) as svc:
        lis = Listener(svc, t.JOINT_STATE)
        proc = spawn("hopper", "replay", str(log_path), "--speed", "0.01", "--topics", "joint_state",
                     "--connect", router_endpoint)
        lis.wait("joint_state", 2, timeout=30.0)
        assert proc.stop(timeout=10.0) == 0
        found = re.search(r"replayed (\d+) messages on 1 keys", proc.stdout())
        assert found is not None, proc.stdout() + proc.stderr()
        replayed = int(found.group(1))
        assert 2 <= replayed < N
        assert [j.seq for j in lis.wait("joint_state", replayed)] == list(range(replayed))
