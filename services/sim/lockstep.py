"""When the lockstep sim stops waiting for frames and runs on in real time (:mod:`shared.lockstep`): when the
bridge's liveliness token went while a servo is under command (killed, hung past its lease, or its router gone) --
at once, so that the servos' own watchdogs end the torque ``servos.watchdog_timeout_s`` of sim time after the last
frame -- or, as the last resort, after ``lockstep.stuck_s`` without a frame while no lockstep loop showed its
plan-wait token (``topics.PLAN_WAIT``: it waits on the planner, which is no stall).  Fed from the zenoh callback
threads; call under the sim shell's lock."""

from __future__ import annotations

from shared.lockstep import Peers


class FrameWatch:
    """The peers a lockstep sim's clock depends on: the bridge (by its liveliness token) and the plan waits."""

    def __init__(self, bridge: str) -> None:
        self.bridge = bridge
        self.plan_waits = Peers()  # a plan-wait token's end counts as the last frame (changed_s: monotonic s)
        self.bridge_gone = False  # the bridge's liveliness token went (and has not come back)

    def on_plan_wait(self, name: str, present: bool) -> None:
        self.plan_waits.update(name, present)

    def on_alive(self, name: str, alive: bool) -> None:
        if name == self.bridge:
            self.bridge_gone = not alive

    def orphaned(self, last_frame: float | None, under_command: bool) -> bool:
        """The bridge is gone while a servo is under command, after frames had flowed: without frames the clock
        would stand with the torque on."""
        return self.bridge_gone and last_frame is not None and under_command

    def stalled(self, now: float, last_frame: float | None, stall_s: float) -> bool:
        """Frames have flowed, and for ``stall_s`` (monotonic s) none came and no plan wait was on."""
        if stall_s <= 0.0 or last_frame is None or self.plan_waits:
            return False
        return now - max(last_frame, self.plan_waits.changed_s) >= stall_s
