"""The obstacle tracker's pure core: what an observer of the boxes reports, and when (no clock, no network).

Each view of the boxes (``ObstaclePoses``, stamped when seen) comes out ``tracker.latency_s`` later on the same clock
(the stamps': sim time in a sim run), each box's x with Gaussian noise of ``tracker.noise_m`` from a seeded generator,
so a lockstep run sees the same noise every time.  The view keeps the stamp of when it was seen: a consumer knows its
age.  Out-of-order or non-finite views are dropped and counted.
"""

from __future__ import annotations

import collections
import math
import random

from shared import messages as m
from shared.config import Tracker


class TrackerCore:
    """Feed :meth:`observe` every view of the boxes; it returns the views due for publishing, oldest first."""

    def __init__(self, settings: Tracker) -> None:
        self.settings = settings
        self._latency_ns = round(settings.latency_s * 1e9)
        self._rng = random.Random(settings.seed)
        self._queue: collections.deque[m.ObstaclePoses] = collections.deque()
        self._last_ns: int | None = None
        self._seq = 0
        self.dropped = 0

    def observe(self, view: m.ObstaclePoses) -> list[m.ObstaclePoses]:
        """Take a view (stamped when seen); the noisy views whose latency has passed by its stamp."""
        if (self._last_ns is not None and view.stamp_ns < self._last_ns) or not all(
                math.isfinite(p.x_m) for p in view.poses):
            self.dropped += 1
            return []
        self._last_ns = view.stamp_ns
        noise = self.settings.noise_m
        self._queue.append(m.ObstaclePoses(stamp_ns=view.stamp_ns, seq=0, source="tracker", poses=tuple(
            m.ObstaclePose(p.box, p.x_m + (self._rng.gauss(0.0, noise) if noise > 0.0 else 0.0), p.height_m,
                           p.width_m) for p in view.poses)))
        out = []
        while self._queue and self._queue[0].stamp_ns + self._latency_ns <= view.stamp_ns:
            seen = self._queue.popleft()
            self._seq += 1
            out.append(m.ObstaclePoses(stamp_ns=seen.stamp_ns, seq=self._seq, source="tracker", poses=seen.poses))
        return out

    @property
    def queued(self) -> int:
        """Views seen and not yet due."""
        return len(self._queue)
