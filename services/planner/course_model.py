"""The course as the planner sees it: allowed landing segments, edges and the start/goal landings.

Built from :class:`~shared.config.Course` (validated again here: a course built in code may have skipped it) and a
start that must be finite and before the goal, this module derives:

* **segments**: closed x intervals (m) where a landing is allowed, each on one surface (floor or a box top),
  at least ``edge_margin_m`` from every edge and outside every restricted area;
* **edges**: every front edge (foot must clear it at H + Mv) and back edge (knee must clear it at H + Mv).

A measured start that stands on a box (its height nearer the box top than the floor) but lies just off the box's
top in x -- the foot sphere resting on the box's edge, or an estimate a little off -- is taken as the nearest
point of that top, when it is no more than ``edge_margin_m`` outside it (:func:`snap_start`): otherwise the
planner would see a start in front of the box that has to clear it from box height.  Such a start is planned
from the box's height: a landing's measured height is off by up to a few cm (a foot sunk into the soft sim
contact, or resting on the edge), and a start read 2 cm below a top sat in front of that box to the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.planner.jump import Edge
from shared.config import Course, Obstacle
from shared.errors import ConfigError


@dataclass(frozen=True)
class Segment:
    """Allowed landings ``lo_m <= x <= hi_m`` at height ``height_m``; ``obstacle`` is the box index or -1."""

    lo_m: float
    hi_m: float
    height_m: float
    obstacle: int


@dataclass(frozen=True)
class CourseModel:
    """Landing segments and edges of a course, seen from a start landing ``(start_x_m, start_z_m)``."""

    name: str
    start_x_m: float
    start_z_m: float
    goal_x_m: float
    segments: tuple[Segment, ...]
    edges: tuple[Edge, ...]
    course: Course

    def crossed(self, x_from: float, x_to: float) -> tuple[Edge, ...]:
        """Edges strictly between two landings (m), i.e. the ones the jump must clear."""
        return tuple(e for e in self.edges if x_from < e.x_m < x_to)

    def surface_height(self, x: float) -> float:
        """Height (m) of the ground under ``x``: a box top inside ``[front, back]``, else the floor."""
        for o in self.course.obstacles:
            if o.front_m <= x <= o.back_m:
                return o.height_m
        return 0.0

    @property
    def goal_segment(self) -> int:
        """Index of the segment holding the goal."""
        return next(i for i, s in enumerate(self.segments) if s.lo_m <= self.goal_x_m <= s.hi_m)


def _subtract(lo: float, hi: float, holes: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """``[lo, hi]`` minus open intervals ``(a, b)``, as closed intervals in x order."""
    parts = [(lo, hi)]
    for a, b in holes:
        nxt: list[tuple[float, float]] = []
        for p, q in parts:
            if b <= p or a >= q:
                nxt.append((p, q))
                continue
            if a >= p:
                nxt.append((p, a))
            if b <= q:
                nxt.append((b, q))
        parts = nxt
    return [(p, q) for p, q in parts if q >= p]


def snap_start(course: Course, x_m: float, z_m: float) -> float:
    """The start x (m) on the box top a measured start ``(x_m, z_m)`` stands on, if it lies at most
    ``course.edge_margin_m`` outside that top; else ``x_m`` unchanged."""
    top = start_top(course, x_m, z_m)
    return x_m if top is None else min(max(x_m, top.front_m), top.back_m)


def start_top(course: Course, x_m: float, z_m: float) -> Obstacle | None:
    """The obstacle whose top a measured start stands on (above half its height, at most ``edge_margin_m``
    outside its top), or None (the floor)."""
    for o in course.obstacles:
        if z_m > o.height_m / 2.0 and o.front_m - course.edge_margin_m <= x_m <= o.back_m + course.edge_margin_m:
            return o
    return None


def build_course_model(course: Course, start: tuple[float, float] | None = None, slide_m: float = 0.0) -> CourseModel:
    """Derive segments and edges; ``start`` is a measured landing ``(x, z)`` (m), default the course start.

    ``slide_m`` (``planner.landing_slide_m``) is kept free ahead of every landing, on top of the edge margin, where
    the surface ends at a box edge (the back edge of a box top, the front face of the next box): the foot slides
    forward after a touchdown, never back.

    :raises ConfigError: if the course fails the planner's extra validation or the start lies beyond the goal.
    """
    course.validate()
    mh, mv = course.edge_margin_m, course.clearance_margin_m
    obst = sorted(enumerate(course.obstacles), key=lambda io: io[1].x_m)
    sx, sz = course.start_point() if start is None else (float(start[0]), float(start[1]))
    if start is not None:
        if not (math.isfinite(sx) and math.isfinite(sz)):
            raise ConfigError("start", "must be finite", start)
        top = start_top(course, sx, sz)
        if top is not None:  # a foot on a box top stands at its height (a landing reads up to cm low or high)
            sx, sz = min(max(sx, top.front_m), top.back_m), top.height_m
    if sx >= course.goal_x_m:
        raise ConfigError("start", f"must lie before the goal ({course.goal_x_m} m)", sx)
    holes = [(r.x_m - r.half_width_m, r.x_m + r.half_width_m) for r in course.restricted]
    surfaces: list[tuple[float, float, float, int]] = []
    floor_lo = -math.inf
    for i, o in obst:
        surfaces.append((floor_lo, o.front_m - mh - slide_m, 0.0, -1))
        surfaces.append((o.front_m + mh, o.back_m - mh - slide_m, o.height_m, i))
        floor_lo = o.back_m + mh
    surfaces.append((floor_lo, course.goal_x_m, 0.0, -1))
    segments: list[Segment] = []
    for lo, hi, h, k in surfaces:
        lo, hi = max(lo, sx), min(hi, course.goal_x_m)
        if hi <= sx:
            continue
        segments += [Segment(p, q, h, k) for p, q in _subtract(lo, hi, holes) if q > sx]
    edges = [Edge(o.front_m, o.height_m + mv, True, i) for i, o in obst]
    edges += [Edge(o.back_m, o.height_m + mv, False, i) for i, o in obst]
    edges.sort(key=lambda e: e.x_m)
    model = CourseModel(course.name, sx, sz, course.goal_x_m, tuple(segments), tuple(edges), course)
    if not any(s.lo_m <= course.goal_x_m <= s.hi_m for s in segments):
        raise ConfigError("goal_x_m", "is not an allowed landing (edge margin or restricted area)",
                          course.goal_x_m)
    return model
