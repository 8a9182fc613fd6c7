"""Issue 16's foreign session against a whole `hopper run` (lockstep, course 0, secure bus).

While the run flies, an intruder logged in to its router (but authorised for nothing) floods every key
with forged messages -- commands, a stop, a course, a sim fault, a 2^62 tick, a forged plan and an
answer to the plan query, an arm -- and fakes the controller's liveliness.  The run is unaffected: it
reaches the goal with the same joint commands, bit for bit, as a run beside it that nobody attacked
(lockstep runs repeat exactly), and none of the forged messages is in its log.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from shared import messages as m
from shared import security
from shared import topics as t
from shared.mcap_io import read_log, read_messages
from shared.zenoh_config import ZenohSettings, config_dict, free_loopback_port
from tests.test_e2e import _finish, _start, _summary
from tests.test_messages import example
from tests.test_security import INTRUDER, PUT_TOPICS, _key

FORGED_PLAN_ID = 9999
HUGE_TICK = 1 << 62


def _forged(tp: t.Topic) -> bytes:
    msg: Any = example(tp.msg)  # type: ignore[arg-type]
    if tp is t.JOINT_COMMAND:
        msg = dataclasses.replace(msg, hip=dataclasses.replace(msg.hip, tau_ff_nm=2.0))  # moved the foot 1.3 m
    elif tp is t.SIM_TICK:
        msg = dataclasses.replace(msg, tick=HUGE_TICK)
    elif tp is t.PLAN:
        msg = dataclasses.replace(msg, plan_id=FORGED_PLAN_ID)
    elif tp is t.ARM:
        msg = dataclasses.replace(msg, operator=INTRUDER)
    return m.encode(msg)


@pytest.mark.slow
def test_foreign_session_floods_a_secure_run_which_flies_as_if_alone(tmp_path: Path,
                                                                    wait_until: Callable[..., Any]) -> None:
    sec = security.init(tmp_path / "security")
    with sec.dictionary.open("a") as f:
        f.write(f"{INTRUDER}:letmein\n")
    port = free_loopback_port()
    attacked = _start("course0", tmp_path / "attacked", "--port", str(port), "--security-dir", str(sec.dir))
    alone = _start("course0", tmp_path / "alone", "--security-dir", str(sec.dir))
    wait_until(lambda: (tmp_path / "attacked" / "pids.json").exists() or attacked.poll() is not None,
               timeout=120.0, what="the attacked run's services")
    cfg = config_dict(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), security=None))
    cfg["transport"] = {"auth": {"usrpwd": {"user": INTRUDER, "password": "letmein"}}}
    sent = [0]
    stop = threading.Event()

    def flood(session: zenoh.Session) -> None:
        payloads = [(_key(tp), _forged(tp)) for tp in PUT_TOPICS]
        command = (t.JOINT_COMMAND.key(), _forged(t.JOINT_COMMAND))
        deadline = time.monotonic() + 60.0  # bounded: 60 s or the end of the run
        while not stop.is_set() and time.monotonic() < deadline:
            for key, payload in payloads + [command] * 200:  # every key, and a flood of commands
                session.put(key, payload)
                sent[0] += 1
            stop.wait(0.05)

    with zenoh.open(zenoh.Config.from_json5(json.dumps(cfg))) as intruder:
        forged_plan = m.encode(dataclasses.replace(example(m.Plan), plan_id=FORGED_PLAN_ID))
        intruder.declare_queryable(t.PLAN_QUERY.key(), lambda q: q.reply(q.key_expr, forged_plan))
        intruder.liveliness().declare_token(t.ALIVE.key(service="controller"))
        flooder = threading.Thread(target=flood, args=(intruder,), daemon=True)
        flooder.start()
        rc, _, err = _finish(attacked)
        stop.set()
        flooder.join(10.0)
    rc_alone, _, err_alone = _finish(alone)
    assert rc == 0 and rc_alone == 0, (err, err_alone)
    assert sent[0] > 10_000, sent  # the attack did run during the flight
    summary = _summary(tmp_path / "attacked")
    assert summary["reached_goal"] and summary["sequence_gaps"] == {}
    logs = {name: tmp_path / name / "run.mcap" for name in ("attacked", "alone")}
    keys = {name: {r.key for r in read_log(log, decode=False)} for name, log in logs.items()}
    assert keys["attacked"] == keys["alone"], keys["attacked"] ^ keys["alone"]  # no stop, course, sim fault...
    assert max(tk.tick for tk in read_messages(logs["attacked"], t.SIM_TICK.key())) < HUGE_TICK
    plans = {name: read_messages(log, t.PLAN.key()) for name, log in logs.items()}
    assert FORGED_PLAN_ID not in [p.plan_id for p in plans["attacked"]]
    # the same plans flown: the ones the controller adopted, by their jumps (plan ids count from each planner start's
    # epoch).  A background certificate that comes in flight is ignored by the controller, and whether it comes
    # before the next replan request depends on the planner's wall time, so the plan stream itself may differ
    adopted = {name: {round(ev.values["plan_id"]) for ev in read_messages(log, t.CONTROLLER_EVENTS.key())
                      if ev.event == "plan_adopted"} for name, log in logs.items()}
    flown = {name: [(p.first_jump, p.jumps) for p in ps if p.plan_id in adopted[name]] for name, ps in plans.items()}
    # a certificate adopted in one run and ignored in the other repeats its quick plan's jumps: counted once
    same = {name: [f for i, f in enumerate(fs) if i == 0 or f != fs[i - 1]] for name, fs in flown.items()}
    assert same["attacked"] == same["alone"] and len(same["alone"]) >= 2
    arms = [a.operator for a in read_messages(logs["attacked"], t.ARM.key())] if t.ARM.key() in keys["attacked"] \
        else []
    assert INTRUDER not in arms
    last_touchdown_ns = max(ev.stamp_ns for ev in read_messages(logs["alone"], t.CONTROLLER_EVENTS.key())
                            if ev.event == "transition" and ev.to_state == "TOUCHDOWN")
    # the same commands, bit for bit, but for the controller's random session id (one per controller start)
    streams = [[dataclasses.replace(r.msg, session="") for r in read_log(log, keys=[t.JOINT_COMMAND.key()])
                if r.msg.stamp_ns <= last_touchdown_ns] for log in logs.values()]
    assert len(streams[0]) > 1000 and streams[0] == streams[1]
