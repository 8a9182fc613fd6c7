"""What the bridge's shell needs from its servos: :class:`ServoTransport` (both servos, one cycle per tick) and
:func:`tick`, one tick of the core through it.  :class:`~.moteus_io.ServoLink` (moteus over CAN) and
:class:`~.fake_servos.FakeServos` (in-process, with fault injection, for fast tests) implement it."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any, Protocol

from services.motor_bridge.core import BridgeCore, Event, ServoCommand, ServoReply
from shared import messages as m

Commands = dict[str, ServoCommand]  # per servo name
Replies = dict[str, ServoReply]
Bound = Callable[[Awaitable[Any]], Awaitable[Any]]  # awaits a cycle; raises TimeoutError when it is too late


class ServoTransport(Protocol):
    """Both servos behind one transport."""

    ids: dict[str, int]  # servo name -> CAN id

    async def cycle(self, commands: Commands, bound: Bound) -> Replies | None:
        """Send each servo its command and return both replies; None if either did not answer (in time)."""
        ...

    def info(self) -> dict[str, float]:
        """Status figures (at least ``cycles``: the cycles answered)."""
        ...

    def dropped_bad(self) -> int:
        """Malformed frames dropped so far."""
        ...

    def close(self) -> None:
        ...


async def tick(core: BridgeCore, link: ServoTransport, bound: Bound, now_ns: int
               ) -> tuple[m.JointState | None, list[Event]]:
    """One bridge tick: the core's commands for ``now_ns`` through one cycle, its replies back into the core; the
    joint state (None without a complete reply) and the tick's events in order."""
    commands, events = core.step(now_ns)
    state, more = core.on_replies(await link.cycle(commands, bound), now_ns)
    return state, events + more
