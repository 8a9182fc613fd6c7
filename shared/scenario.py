"""Scenario files: scripted obstacle motion for a changing world (issue 18), and the pure player that runs them.

A scenario moves boxes of a course over a run, as MPPC's operators moved two Vicon-tracked boxes by hand::

    name = "mppc_dynamic"
    course = "mppc_dynamic"          # the course it is written for (hopper run's default course with it)

    [[move]]
    box = 1                          # index into the course's obstacles
    x_m = 3.05                       # where its centre goes (parkour x, m)
    after_landing = 1                # when jump 1 (1-based) lands ...
    delay_s = 0.05                   # ... and this long after (s, sim time)
    speed_mps = 0.0                  # 0: at once; else it slides there at this speed (m/s)

    [[move]]
    box = 0
    x_m = 1.2
    at_s = 4.0                       # or at this sim time (s from the start of the run)

The sim plays it (:class:`ScenarioPlayer`, fed the sim time and the foot contact of each tick): landings are counted
from the sim's own foot contact (a flight is ``MIN_AIRBORNE_S`` without it), so a lockstep run moves its boxes at
the same sim time every run.  A hand move (``hopper course move``) joins the same player.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from shared.config import MAX_COURSE_X_M, Course, Obstacle, resolve_config_path
from shared.errors import ConfigError
from shared.landings import MIN_AIRBORNE_S
from shared.typed_config import load_toml

MAX_MOVES = 1000
MAX_SPEED_MPS = 10.0


@dataclass(frozen=True)
class Move:
    """One scripted move: box ``box`` to ``x_m`` at ``at_s`` (sim s) or ``delay_s`` after jump ``after_landing``
    lands (1-based); ``speed_mps`` 0 moves it at once."""

    box: int = field(metadata={"min": 0, "max": 1000})
    x_m: float = field(metadata={"min": -MAX_COURSE_X_M, "max": MAX_COURSE_X_M, "unit": "m"})
    at_s: float | None = field(default=None, metadata={"min": 0.0, "max": 3600.0, "unit": "s"})
    after_landing: int | None = field(default=None, metadata={"min": 1, "max": 1000})
    delay_s: float = field(default=0.0, metadata={"min": 0.0, "max": 60.0, "unit": "s"})
    speed_mps: float = field(default=0.0, metadata={"min": 0.0, "max": MAX_SPEED_MPS, "unit": "m/s"})

    def validate(self) -> None:
        if (self.at_s is None) == (self.after_landing is None):
            raise ConfigError("at_s", "give exactly one of at_s (sim time, s) and after_landing (jump, 1-based)",
                              self.at_s)
        if self.at_s is not None and self.delay_s:
            raise ConfigError("delay_s", "applies to after_landing only (at_s is already a time)", self.delay_s)

    def describe(self) -> str:
        when = f"at t = {self.at_s:g} s" if self.at_s is not None else (
            f"{self.delay_s:g} s after landing {self.after_landing}" if self.delay_s else
            f"at landing {self.after_landing}")
        how = "" if self.speed_mps == 0.0 else f" at {self.speed_mps:g} m/s"
        return f"box {self.box} to x = {self.x_m:.3f} m{how}, {when}"


@dataclass(frozen=True)
class Scenario:
    name: str
    course: str = ""  # the course (name or path) it is written for; "" = any course with its boxes
    move: list[Move] = field(default_factory=list)

    def validate(self) -> None:
        if len(self.move) > MAX_MOVES:
            raise ConfigError("move", f"at most {MAX_MOVES} moves", len(self.move))

    def check_course(self, course: Course) -> None:
        """ConfigError naming the move unless every move's box exists and the course stays valid (no overlapping
        boxes, the goal clear) after each move, applied in the order they can happen (timed moves by time, landing
        moves by landing)."""
        n = len(course.obstacles)
        for i, mv in enumerate(self.move):
            if mv.box >= n:
                raise ConfigError(f"move[{i}].box", f"no such box (the course has {n} obstacles)", mv.box)
        for i, mv in enumerate(self.move):
            try:
                moved(course, mv.box, mv.x_m).validate()
            except ConfigError as exc:
                raise ConfigError(f"move[{i}].x_m", f"puts box {mv.box} where the course is invalid: {exc}",
                                  mv.x_m) from None


def moved(course: Course, box: int, x_m: float) -> Course:
    """The course with obstacle ``box`` centred at ``x_m``."""
    obst = list(course.obstacles)
    obst[box] = replace(obst[box], x_m=x_m)
    return replace(course, obstacles=obst)


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """``mppc_dynamic`` or a path -> the TOML path (config/scenarios/)."""
    return resolve_config_path("scenarios", name_or_path)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario file (errors name the file and the field)."""
    return load_toml(Scenario, resolve_scenario_path(name_or_path))


@dataclass(frozen=True)
class Started:
    """A move that began at sim time ``t_s`` from ``from_m``; ``why`` says what started it."""

    box: int
    from_m: float
    to_m: float
    speed_mps: float
    t_s: float
    why: str

    def position(self, t_s: float) -> float:
        if self.speed_mps <= 0.0:
            return self.to_m
        travel = self.speed_mps * max(0.0, t_s - self.t_s)
        d = self.to_m - self.from_m
        return self.to_m if travel >= abs(d) else self.from_m + math.copysign(travel, d)

    def done(self, t_s: float) -> bool:
        return self.position(t_s) == self.to_m


class ScenarioPlayer:
    """Where each box is at each sim time (pure: no clock).  Feed :meth:`step` every tick; it returns the moves that
    began on it.  :meth:`hand` adds a move now (a hand on the box)."""

    def __init__(self, obstacles: list[Obstacle], scenario: Scenario | None = None) -> None:
        self.x_m = [o.x_m for o in obstacles]
        self._waiting = list(scenario.move) if scenario is not None else []
        self._active: dict[int, Started] = {}
        self._landing_at: dict[int, float] = {}  # landing number (1-based) -> sim time
        self.landings = 0
        self._lift_s: float | None = None
        self._airborne = False

    def _count_landing(self, t_s: float, contact: bool) -> None:
        if not contact:
            if self._lift_s is None:
                self._lift_s = t_s
            self._airborne = self._airborne or t_s - self._lift_s >= MIN_AIRBORNE_S
            return
        if self._airborne:
            self.landings += 1
            self._landing_at[self.landings] = t_s
        self._lift_s, self._airborne = None, False

    def step(self, t_s: float, contact: bool) -> list[Started]:
        """Advance to sim time ``t_s`` with the foot's contact; the moves started now."""
        self._count_landing(t_s, contact)
        started: list[Started] = []
        for mv in list(self._waiting):
            if mv.at_s is not None:
                due = mv.at_s
            elif mv.after_landing is not None and mv.after_landing in self._landing_at:
                due = self._landing_at[mv.after_landing] + mv.delay_s
            else:
                continue
            if t_s + 1e-12 >= due:
                self._waiting.remove(mv)
                started.append(self._start(mv.box, mv.x_m, mv.speed_mps, t_s, f"scenario: {mv.describe()}"))
        for box, s in list(self._active.items()):
            self.x_m[box] = s.position(t_s)
            if s.done(t_s):
                del self._active[box]
        return started

    def hand(self, box: int, x_m: float, speed_mps: float, t_s: float, why: str) -> Started:
        """A move by hand, starting at ``t_s``.  :raises ConfigError: no such box."""
        if not 0 <= box < len(self.x_m):
            raise ConfigError("box", f"no such box (the course has {len(self.x_m)} obstacles)", box)
        if not math.isfinite(x_m) or abs(x_m) > MAX_COURSE_X_M:
            raise ConfigError("x_m", f"must be finite, within +-{MAX_COURSE_X_M} m", x_m)
        if not (math.isfinite(speed_mps) and 0.0 <= speed_mps <= MAX_SPEED_MPS):
            raise ConfigError("speed_mps", f"must be within 0 to {MAX_SPEED_MPS} m/s", speed_mps)
        s = self._start(box, x_m, speed_mps, t_s, why)
        self.x_m[box] = s.position(t_s)
        return s

    def _start(self, box: int, x_m: float, speed_mps: float, t_s: float, why: str) -> Started:
        s = Started(box, self.x_m[box], x_m, speed_mps, t_s, why)
        self._active[box] = s
        return s

    @property
    def idle(self) -> bool:
        """No move waits and none is under way: :meth:`step` would change nothing."""
        return not self._waiting and not self._active

    @property
    def pending(self) -> int:
        """Scripted moves not started yet."""
        return len(self._waiting)
