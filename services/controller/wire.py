"""The core's outputs as bus messages (:mod:`shared.messages`): the command, a replan request, an event (its
non-finite values left out: the wire forbids them) and the state snapshot of the state query."""

from __future__ import annotations

import math

from services.controller.command import Command
from services.controller.core import ControllerCore, Event
from services.controller.plans import ReplanAsk
from shared import messages as m


def command_message(cmd: Command, stamp_ns: int, seq: int, source_seq: int, session: str) -> m.JointCommand:
    return m.JointCommand(stamp_ns=stamp_ns, seq=seq, hip=cmd.hip, knee=cmd.knee, state=cmd.state, jump=cmd.jump,
                          source_seq=source_seq, session=session)


def replan_message(r: ReplanAsk, stamp_ns: int, seq: int) -> m.ReplanRequest:
    return m.ReplanRequest(stamp_ns=stamp_ns, seq=seq, request_id=r.request_id, x_m=r.x_m, z_m=r.z_m,
                           next_jump=r.next_jump, world_rev=r.world_rev)


def event_message(ev: Event, stamp_ns: int, seq: int) -> m.ControllerEvent:
    return m.ControllerEvent(stamp_ns=stamp_ns, seq=seq, event=ev.event, from_state=ev.from_state,
                             to_state=ev.to_state, jump=ev.jump,
                             values={k: v for k, v in ev.values.items() if math.isfinite(v)}, detail=ev.detail)


def state_message(core: ControllerCore, stamp_ns: int, last_label: str, counts: dict[str, float]
                  ) -> m.ControllerEvent:
    """The snapshot: ``from_state`` = the machine's state, ``to_state`` = the last command's label, the core's
    snapshot values with the shell's ``counts``."""
    return m.ControllerEvent(stamp_ns=stamp_ns, seq=0, event="state", from_state=core.state.value,
                             to_state=last_label, jump=core.k, values={**core.snapshot(), **counts},
                             detail=core.hold_reason)
