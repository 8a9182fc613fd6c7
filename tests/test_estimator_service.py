"""The live estimator service on a loopback router: one estimate per sample, bad input counted and flagged."""

from __future__ import annotations

import math
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from services.estimator.main import EstimatorService
from shared import messages as m
from shared import topics
from shared.config import load_robot
from shared.kinematics import LegGeometry, leg_ik
from shared.runtime import Service, query_status, wait_alive
from shared.zenoh_config import ZenohSettings

ROBOT = load_robot()
DT_NS = 7_692_308
Q = leg_ik(0.14, math.radians(115.0), LegGeometry.from_config(ROBOT.geometry))
NAN = float("nan")


def sample(seq: int, stamp_ns: int | None = None, **kw: float) -> m.JointState:
    values = {"hip_pos_rad": Q[0], "hip_vel_radps": 0.0, "hip_tau_nm": 2.0, "knee_pos_rad": Q[1],
              "knee_vel_radps": 0.0, "knee_tau_nm": -2.0, "pitch_pos_rad": 0.0, "yaw_pos_rad": 0.001 * seq,
              "pitch_vel_radps": 0.0, "yaw_vel_radps": 0.0}
    values.update(kw)
    return m.JointState(stamp_ns=seq * DT_NS if stamp_ns is None else stamp_ns, seq=seq, hip_mode=10, knee_mode=10,
                        hip_fault=0, knee_fault=0, **values)


class _Pub:
    """A plain zenoh publisher on the joint-state key (its matching status tells when the estimator listens)."""

    def __init__(self, svc: Service) -> None:
        self.z = svc.session.declare_publisher(topics.JOINT_STATE.key(), encoding="application/msgpack")

    def put(self, msg: m.Message) -> None:
        self.z.put(m.encode(msg))


class Bench:
    """A test client: publishes joint states, collects foot states, queries the estimator's status."""

    def __init__(self, svc: Service) -> None:
        self.svc = svc
        self.pub = _Pub(svc)
        self.out: list[m.FootState] = []
        self._lock = threading.Lock()
        svc.subscribe(topics.FOOT_STATE, self._on)

    def _on(self, est: m.FootState) -> None:
        with self._lock:
            self.out.append(est)

    def got(self) -> list[m.FootState]:
        with self._lock:
            return list(self.out)

    def info(self) -> dict[str, float]:
        for st in query_status(self.svc.session, timeout=2.0):
            if st.service == "estimator":
                return dict(st.info)
        return {}

    def wait_matched(self, wait_until: Callable[..., Any]) -> None:
        """Publishing before the estimator's subscription reached the router would lose samples."""
        wait_until(lambda: self.pub.z.matching_status.matching, timeout=10.0, what="estimator subscription")


@pytest.fixture
def bench(router: ZenohSettings, wait_until: Callable[..., Any]) -> Iterator[tuple[EstimatorService, Bench]]:
    with EstimatorService(ROBOT, router) as est, Service("bench", router) as client:
        loop = threading.Thread(target=est.run_until_stopped, daemon=True)
        loop.start()
        b = Bench(client)
        b.wait_matched(wait_until)
        yield est, b
        est.svc.stop_event.set()
        loop.join(5.0)


def test_one_estimate_per_sample_with_the_same_stamp_and_seq(bench: tuple[EstimatorService, Bench],
                                                             wait_until: Callable[..., Any]) -> None:
    _, b = bench
    for i in range(20):
        b.pub.put(sample(i))
    wait_until(lambda: len(b.got()) == 20, timeout=10.0, what="20 estimates")
    got = b.got()
    assert [(e.stamp_ns, e.seq) for e in got] == [(i * DT_NS, i) for i in range(20)]
    assert all(e.valid and e.contact for e in got)
    assert got[-1].r_m == pytest.approx(0.14)


def test_status_reports_the_deadline_accounting_of_every_estimate(bench: tuple[EstimatorService, Bench],
                                                                   wait_until: Callable[..., Any]) -> None:
    """One tick per joint state: its latency to the published estimate, against one control period."""
    _, b = bench
    for i in range(10):
        b.pub.put(sample(i))
    info = wait_until(lambda: (i := b.info()) and i.get("deadline_ticks") == 10 and i, timeout=10.0,
                      what="10 ticks in the status")
    assert info["deadline_missed"] >= 0.0
    assert 0.0 < info["lateness_p50_ms"] <= info["lateness_p99_ms"] <= info["lateness_max_ms"]


def test_a_lockstep_estimator_keeps_no_deadlines(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    """On the sim's clock the loop waits for every stage: wall-clock latency is no missed deadline, none is reported."""
    with EstimatorService(ROBOT, router, deadlines=False) as est, Service("bench", router) as client:
        b = Bench(client)
        b.wait_matched(wait_until)
        for i in range(10):
            b.pub.put(sample(i))
        wait_until(lambda: len(b.got()) == 10, timeout=10.0, what="10 estimates")
        info = wait_until(b.info, timeout=10.0, what="the estimator's status")
        assert est.deadlines is None
        assert not any(k.startswith(("deadline_", "lateness_")) for k in info), info


def test_bad_input_is_counted_flagged_and_survived(bench: tuple[EstimatorService, Bench],
                                                   wait_until: Callable[..., Any]) -> None:
    est, b = bench
    stale_gap = round(ROBOT.estimator.input_staleness_s * 1e9) + DT_NS
    script = [sample(0), sample(1), sample(2),
              sample(2),                            # duplicate
              sample(5), sample(4),                 # 3 dropped, then 4 arrives late (reordered)
              sample(6, hip_pos_rad=NAN),           # NaN joint reading
              sample(7, pitch_pos_rad=NAN, knee_tau_nm=NAN),
              sample(8, stamp_ns=8 * DT_NS + stale_gap),  # after a stale gap in the stream
              sample(9, stamp_ns=9 * DT_NS + stale_gap)]
    for js in script:
        b.pub.put(js)
    b.svc.session.put(topics.JOINT_STATE.key(), b"\x93garbage")  # not a message at all
    wait_until(lambda: len(b.got()) == len(script), timeout=10.0, what="one estimate per sample")
    got = b.got()
    assert [e.seq for e in got] == [0, 1, 2, 2, 5, 4, 6, 7, 8, 9]
    assert [e.valid for e in got] == [True, True, True, False, True, False, False, False, False, True]
    assert all(math.isfinite(e.foot_x_m) and math.isfinite(e.r_m) for e in got)
    info = wait_until(lambda: (i := b.info()) and i.get("samples") == len(script) and i, timeout=10.0,
                      what="status info")
    assert info["duplicate"] == 1 and info["out_of_order"] == 1 and info["missing"] == 2
    assert info["non_finite"] == 2 and info["stale"] == 1 and info["invalid"] == 5
    statuses = {s.service: s for s in query_status(b.svc.session, timeout=2.0)}
    assert statuses["estimator"].dropped_bad == 1  # the garbage payload, dropped by the runtime
    # still running: a fresh sample still gets its estimate
    b.pub.put(sample(10, stamp_ns=10 * DT_NS + stale_gap))
    wait_until(lambda: len(b.got()) == len(script) + 1, timeout=10.0, what="estimate after bad input")
    assert b.got()[-1].valid
    # stale input: no sample for longer than the staleness -> input_stale in the status
    wait_until(lambda: b.info().get("input_stale") == 1.0, timeout=10.0, what="input_stale")
    assert est.check_stale()
    b.pub.put(sample(11, stamp_ns=11 * DT_NS + stale_gap))
    wait_until(lambda: b.info().get("input_stale") == 0.0, timeout=10.0, what="input resumed")
    assert b.info()["stale_periods"] >= 1


def test_plan_sets_the_contact_threshold(bench: tuple[EstimatorService, Bench], wait_until: Callable[..., Any],
                                         router: ZenohSettings) -> None:
    est, b = bench
    jump = m.PlanJump(t_s=0.4, v_mps=2.5, theta_deg=65.0, x_takeoff_m=0.0, z_takeoff_m=0.0, x_land_m=0.7,
                      z_land_m=0.35, surface=0, surface_height_m=0.35, staging_theta_deg=115.0)
    plan = m.Plan(stamp_ns=0, seq=0, plan_id=3, course_name="t", status="ok", objective_s=0.4, bound_s=0.4,
                  gap=0.0, solve_time_s=0.0, start_x_m=0.0, start_z_m=0.0, first_jump=0, jumps=(jump,), message="")
    b.svc.publisher(topics.PLAN).put(plan)
    wait_until(lambda: b.info().get("plan_jumps") == 1.0, timeout=10.0, what="plan adopted")
    b.pub.put(sample(0, hip_tau_nm=0.7, knee_tau_nm=0.0))  # above the 0.5 Nm climb threshold of jump 0
    wait_until(lambda: len(b.got()) == 1, timeout=10.0, what="estimate")
    assert b.got()[0].contact
    assert est.core.thresholds == (ROBOT.contact.climb_threshold_nm,)


def test_console_script_runs_and_stops_cleanly(router: ZenohSettings, spawn: Any,
                                               wait_until: Callable[..., Any]) -> None:
    proc = spawn("hopper-estimator", "--connect", router.connect[0])
    with Service("bench", router) as client:
        missing = wait_alive(client.session, {"estimator"}, timeout=20.0)
        assert not missing, proc.stderr()
        b = Bench(client)
        b.wait_matched(wait_until)
        b.pub.put(sample(0))
        wait_until(lambda: len(b.got()) == 1, timeout=10.0, what="estimate from the subprocess")
        assert b.got()[0].seq == 0 and b.got()[0].valid
    proc.signal(signal.SIGTERM)
    assert proc.wait(10.0) == 0


def test_console_script_config_error_exits_2(spawn: Any) -> None:
    proc = spawn("hopper-estimator", "--set", "estimator.velocity_window=4")
    assert proc.wait(30.0) == 2
    err = proc.stderr().strip().splitlines()
    assert len(err) == 1 and "velocity_window" in err[0]
