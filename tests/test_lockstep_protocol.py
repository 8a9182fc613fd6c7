"""The lockstep protocol's one rule (shared/lockstep.PeerWait): a wait ends on its answer, or when a peer it waits on
leaves the bus; ``lockstep.stuck_s`` is the last resort, paused by plan-wait tokens.  And its one settings table:
the four wall-clock waits of older robot files are refused with the reason, not as unknown fields."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.config import CONFIG_DIR, load_robot
from shared.errors import ConfigError
from shared.lockstep import Peers, PeerWait, Verdict


def _peers(*names: str) -> Peers:
    p = Peers()
    for n in names:
        p.update(n, True)
    return p


def test_a_wait_ends_on_its_answer_or_when_its_peer_leaves() -> None:
    alive = _peers("controller", "estimator")
    w = PeerWait(alive, ("controller", "estimator"), stuck_s=10.0, start_s=0.0)
    assert w.verdict(False, 5.0) is Verdict.WAITING
    assert w.verdict(True, 5.0) is Verdict.ANSWERED
    alive.update("estimator", False)
    assert w.verdict(False, 5.1) is Verdict.PEER_GONE


def test_a_peer_not_yet_on_the_bus_is_waited_for_until_stuck() -> None:
    alive = Peers()
    w = PeerWait(alive, ("planner",), stuck_s=10.0, start_s=0.0)
    assert w.verdict(False, 9.0) is Verdict.WAITING  # it may still be starting
    alive.update("planner", True)
    assert w.verdict(False, 9.5) is Verdict.WAITING
    alive.update("planner", False)  # seen, then gone
    assert w.verdict(False, 9.6) is Verdict.PEER_GONE
    assert PeerWait(Peers(), ("planner",), stuck_s=10.0, start_s=0.0).verdict(False, 10.0) is Verdict.STUCK


def test_a_plan_wait_token_pauses_the_stuck_clock() -> None:
    alive, holds = _peers("controller", "estimator"), Peers()
    w = PeerWait(alive, ("controller",), stuck_s=1.0, start_s=0.0, holds=holds)
    holds.update("controller", True)
    holds.changed_s = 0.5
    assert w.verdict(False, 100.0) is Verdict.WAITING  # the controller waits on a plan: no stall
    holds.update("controller", False)
    holds.changed_s = 100.0  # the token went at 100 s: the stuck clock counts from there
    assert w.verdict(False, 100.5) is Verdict.WAITING
    assert w.verdict(False, 101.0) is Verdict.STUCK


@pytest.mark.parametrize(("section", "field"), [("servos", "lockstep_wait_s"), ("servos", "lockstep_answer_wait_s"),
                                                 ("control", "lockstep_plan_wait_s"), ("sim", "lockstep_stall_s")])
def test_an_old_wall_clock_wait_in_a_robot_file_is_refused_with_the_reason(tmp_path: Path, section: str,
                                                                             field: str) -> None:
    p = tmp_path / "old.toml"
    p.write_text(f'extends = "{CONFIG_DIR / "robots" / "thesis_leg_v2.toml"}"\n[{section}]\n{field} = 1.0\n')
    with pytest.raises(ConfigError) as err:
        load_robot(p)
    assert err.value.field == f"{section}.{field}" and "retired" in str(err.value) and "liveliness" in str(err.value)


def test_the_robot_files_carry_the_one_lockstep_table() -> None:
    robot = load_robot()
    assert robot.lockstep.stuck_s == 600.0 and robot.lockstep.replan_resend_s == 1.0


def test_a_peer_that_joined_after_the_question_went_out_cannot_answer_it() -> None:
    """A restarted controller never heard the joint state its predecessor was asked: the wait ends (the next state
    goes to it) instead of holding the clock for an answer that cannot come."""
    alive = Peers()
    alive.update("controller", True)
    asked = alive.since_s["controller"] + 1.0  # the state went out after the controller came
    assert PeerWait(alive, ("controller",), 10.0, asked, asked_s=asked).verdict(False, asked) is Verdict.WAITING
    alive.update("controller", False)
    alive.update("controller", True)  # restarted: a new token
    alive.since_s["controller"] = asked + 0.5
    w = PeerWait(alive, ("controller",), 10.0, asked + 0.6, asked_s=asked)
    assert w.verdict(False, asked + 0.6) is Verdict.PEER_GONE
    assert PeerWait(alive, ("controller",), 10.0, asked + 0.6).verdict(False, asked + 0.6) is Verdict.WAITING
