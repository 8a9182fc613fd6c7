"""Lost replan requests are re-sent (issue 16): a lockstep controller waiting for the answer to its ReplanRequest
(the planner was down when it went out) sends the same request again every lockstep.replan_resend_s until answered;
the planner takes a request only once.  Also: ``hopper run`` fails on a latched bridge, but leaves a vanished
controller to its liveliness watch (which names the dead service)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from test_controller_service import CYCLE, LAUNCH, STAGED, TIMEOUT, plan, robot_with, running

from hopper_cli.run import Monitor
from shared import messages as m
from shared.config import load_robot
from shared.zenoh_config import ZenohSettings

REPLAN_RESEND_S = load_robot().lockstep.replan_resend_s


def test_an_unanswered_replan_request_is_sent_again(router: ZenohSettings, wait_until: Callable[..., Any]) -> None:
    robot = robot_with(feedback="replan", replan_timeout_s=30.0, input_staleness_s=0.01)
    with running(router, wait_until, robot, with_plan=False, time_mode="lockstep") as (ctl, t):
        seq = t.send(STAGED)
        t.plan.put(plan())
        assert t.answer(seq).state == "STAGING"
        t.step(LAUNCH)
        for r_theta, tau in CYCLE:
            cmd = t.step(r_theta, tau, x=0.48)
        assert cmd.jump == 1
        first = t.replans.get(timeout=TIMEOUT)  # lost: nobody answers it
        seq = t.send(LAUNCH)
        again = t.replans.get(timeout=TIMEOUT + 2 * REPLAN_RESEND_S)
        assert (again.request_id, again.stamp_ns, again.next_jump, again.x_m) == (
            first.request_id, first.stamp_ns, first.next_jump, first.x_m) and again.seq > first.seq
        assert ctl.plans.resends >= 1 and t.commands.empty()  # still holding its answer
        t.plan.put(plan(first_jump=1, n=1, plan_id=3, v=2.6, request_id=first.request_id))  # a planner is back
        cmd = t.answer(seq)
        assert cmd.state == "EXERTION" and ctl.core.plan_id == 3


def _event(kind: str, reason: str) -> m.SafetyEvent:
    return m.SafetyEvent(stamp_ns=0, seq=0, source="motor_bridge", kind=kind, reason=reason, safe_state="damping",
                         hip_mode=10, knee_mode=10)


def test_hopper_run_fails_on_a_latched_bridge() -> None:
    mon = Monitor()
    mon.on_bridge(_event("latched", "controller liveliness token gone: a restarted controller needs a new arm"))
    assert not mon.failure  # the liveliness watch reports the dead controller
    mon.on_bridge(_event("latched", "divergence guard: boom running backwards at 1.10 m/s"))
    assert mon.failure == ("the motor bridge latched its safe state: divergence guard: boom running backwards at "
                           "1.10 m/s")
    assert mon.finished.is_set()
