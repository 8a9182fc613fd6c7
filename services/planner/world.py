"""The course as the obstacle tracker sees it (issue 18), pure: which box moves count, the world's revision, and what
changed between two revisions.

A box counts as moved when the median of the tracker's last ``MEDIAN_VIEWS`` views puts it more than
``tracker.deadband_m`` from where the planner last took it: the tracker's millimetre noise never replans (a single
view was 3 sigma off every few seconds, and a box taken mid-slide sat 4 mm from where it stopped: real time, 10 noise
revisions in 60 s), a hand's move does, one median later.  Each counted change is one revision; a plan says which
revision it was made with (``Plan.world_rev``) and what changed since the revision its asker flies.

A tracked box is known only to within the deadband (it may stand up to that far from where the planner took it), so
once the tracker has moved one the course keeps that much more edge and clearance margin (``margin_m``): a landing
planned at the bare edge margin of a box 1 cm off fell off its front edge (mppc_dynamic, lockstep).
"""

from __future__ import annotations

import collections
import statistics
from dataclasses import replace

from shared import messages as m
from shared.config import Course, Obstacle
from shared.errors import ConfigError

Change = tuple[int, Obstacle, Obstacle] | str  # (box, before, after), or a note (a new course)
MEDIAN_VIEWS = 9  # tracker views a box's pose is the median of (90 ms at 100 Hz: noise / 2.5, a move seen 50 ms late)


class World:
    """The planner's course with the tracked boxes.  ``course`` is what to plan with, ``rev`` its revision."""

    def __init__(self, course: Course, deadband_m: float) -> None:
        self.course = course
        self.deadband_m = deadband_m
        self.rev = 0
        self._changes: dict[int, list[Change]] = {}
        self._views: dict[int, collections.deque[tuple[float, float, float]]] = {}  # box -> recent (x, h, w)
        self._tracked_from = 0  # the revision of the course as given (a file, or the operator's CourseSpec)

    def reset(self, course: Course, why: str) -> int:
        """A new course (the operator's CourseSpec): a new revision, the tracked poses forgotten."""
        self.course = course
        self._views.clear()
        self._tracked_from = self._bump([why])
        return self._tracked_from

    def update(self, view: m.ObstaclePoses) -> list[str]:
        """Take a tracker view; the changes it made (a new revision), or [] when every box is within the deadband.

        :raises ConfigError: the view names no box of the course, or puts the boxes where the course is invalid
            (overlapping, on the goal): the course stays as it was."""
        obst = list(self.course.obstacles)
        changed: list[Change] = []
        for p in view.poses:
            if not 0 <= p.box < len(obst):
                raise ConfigError("poses.box", f"no such box (the course has {len(obst)} obstacles)", p.box)
            seen = self._views.setdefault(p.box, collections.deque(maxlen=MEDIAN_VIEWS))
            seen.append((p.x_m, p.height_m, p.width_m))
            x, h, w = (statistics.median(v[i] for v in seen) for i in range(3))
            o = obst[p.box]
            if max(abs(x - o.x_m), abs(h - o.height_m), abs(w - o.width_m)) <= self.deadband_m:
                continue
            obst[p.box] = replace(o, x_m=x, height_m=h, width_m=w)
            changed.append((p.box, o, obst[p.box]))
        if not changed:
            return []
        lines = [_describe(c) for c in changed]
        course = replace(self.course, obstacles=obst)
        if self.rev == self._tracked_from:  # the first tracked move: the margins take the deadband in
            course = replace(course, edge_margin_m=course.edge_margin_m + self.deadband_m,
                             clearance_margin_m=course.clearance_margin_m + self.deadband_m)
        try:
            course.validate()
        except ConfigError as exc:
            raise ConfigError("poses", f"the tracked boxes make the course invalid ({'; '.join(lines)}): {exc}",
                              view.seq) from None
        self.course = course
        self._bump(changed)
        return lines

    def _bump(self, changes: list[Change]) -> int:
        self.rev += 1
        self._changes[self.rev] = changes
        return self.rev

    def changes_between(self, old_rev: int, new_rev: int) -> str:
        """What changed after revision ``old_rev`` up to ``new_rev`` ('' if nothing): each box once, from where it was
        to where it is (a box sliding over many revisions is one move)."""
        first: dict[int, Obstacle] = {}
        last: dict[int, Obstacle] = {}
        notes: list[str] = []
        for r in range(old_rev + 1, new_rev + 1):
            for c in self._changes.get(r, []):
                if isinstance(c, str):
                    notes.append(c)
                    continue
                box, before, after = c
                first.setdefault(box, before)
                last[box] = after
        return "; ".join([*notes, *(_describe((b, first[b], last[b])) for b in sorted(last))])


def _describe(c: Change) -> str:
    if isinstance(c, str):
        return c
    box, old, new = c
    what = f"box {box}"
    if new.x_m != old.x_m:
        what += f" moved {old.x_m:.3f} -> {new.x_m:.3f} m"
    if (new.height_m, new.width_m) != (old.height_m, old.width_m):
        what += f" resized {old.height_m:.3f} x {old.width_m:.3f} -> {new.height_m:.3f} x {new.width_m:.3f} m"
    return what
