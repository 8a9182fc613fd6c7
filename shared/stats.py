"""The one percentile / summary-statistics helper of the tree.

Two forms:

* :func:`percentile` / :func:`percentiles` / :func:`summarize` for a list of samples (benchmarks, offline tools):
  linear interpolation between closest ranks, the same as ``numpy.percentile``'s default and
  ``statistics.quantiles(method="inclusive")``;
* :class:`Histogram` for a loop that runs for hours: a bounded, streaming log-linear histogram (16 buckets per
  octave, so a percentile is within 1/32 ≈ 3 % of the true sample; ``count``, ``max`` and ``min`` are exact).
  Recording is one list increment under a lock; a status query sorts nothing.  (The PyPI ``hdrhistogram`` package
  does the same with a fixed value range and a larger, also pure-Python, record path.)

>>> percentile([1.0, 2.0, 3.0, 4.0], 0.5)
2.5
>>> h = Histogram(); h.record_many(range(1, 101)); h.count, h.max
(100, 100)
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = ["Histogram", "Summary", "Windows", "percentile", "percentiles", "summarize"]


def percentiles(values: Iterable[float], qs: Sequence[float]) -> list[float]:
    """Percentiles ``qs`` (fractions in [0, 1]) of ``values`` by linear interpolation; NaN for no values."""
    for q in qs:
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"percentile fraction must be in [0, 1], got {q!r}")
    xs = sorted(values)
    n = len(xs)
    if n == 0:
        return [math.nan for _ in qs]
    out = []
    for q in qs:
        pos = q * (n - 1)
        lo = math.floor(pos)
        hi = min(lo + 1, n - 1)
        out.append(float(xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)))
    return out


def percentile(values: Iterable[float], q: float) -> float:
    """One percentile (``q`` a fraction in [0, 1], e.g. 0.99) of ``values``; NaN for no values."""
    return percentiles(values, (q,))[0]


@dataclass(frozen=True)
class Summary:
    """Count, mean, p50, p99 and max of a set of samples (NaN when there are none), in the samples' unit."""

    n: int
    mean: float
    p50: float
    p99: float
    max: float

    def scaled(self, k: float) -> Summary:
        """The same summary in another unit (e.g. ``k = 1e3`` for s -> ms)."""
        return Summary(self.n, self.mean * k, self.p50 * k, self.p99 * k, self.max * k)


def summarize(values: Iterable[float]) -> Summary:
    xs = list(values)
    if not xs:
        return Summary(0, math.nan, math.nan, math.nan, math.nan)
    p50, p99 = percentiles(xs, (0.5, 0.99))
    return Summary(len(xs), math.fsum(xs) / len(xs), p50, p99, float(max(xs)))


_SUB_BITS = 5                      # mantissa bits: values below 2**5 are exact, above 16 buckets per octave
_HALF = 1 << (_SUB_BITS - 1)
_N_BUCKETS = 64 * _HALF + (1 << _SUB_BITS)  # covers every non-negative 64-bit integer


def _index(v: int) -> int:
    e = v.bit_length() - _SUB_BITS
    if e <= 0:
        return v
    return e * _HALF + (v >> e)


def _bounds(i: int) -> tuple[int, int]:
    """The [lo, hi] integer range of bucket ``i``."""
    if i < (1 << _SUB_BITS):
        return i, i
    e, mant = divmod(i - _HALF, _HALF)
    mant += _HALF
    return mant << e, ((mant + 1) << e) - 1


class Histogram:
    """A streaming histogram of non-negative integer samples (use ns for times), bounded memory, thread-safe.

    ``record`` is called from one loop; ``percentile``/``summary`` may be called from any thread (a status query)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts = [0] * _N_BUCKETS
        self.count = 0
        self.total = 0
        self.max = 0
        self.min = 0

    def record(self, value: int) -> None:
        v = max(0, int(value))
        with self._lock:
            self._counts[_index(v)] += 1
            if self.count == 0 or v < self.min:
                self.min = v
            self.count += 1
            self.total += v
            self.max = max(self.max, v)

    def record_many(self, values: Iterable[int]) -> None:
        for v in values:
            self.record(v)

    def percentiles(self, qs: Sequence[float]) -> list[float]:
        """Percentiles ``qs`` (fractions in [0, 1]) as bucket midpoints clipped to the exact min/max; NaN if empty.

        The rank convention matches :func:`percentiles` (rank ``q * (n - 1)``)."""
        with self._lock:
            counts = list(self._counts)
            n, lo_v, hi_v = self.count, self.min, self.max
        if n == 0:
            return [math.nan for _ in qs]
        out = []
        for q in qs:
            if not 0.0 <= q <= 1.0:
                raise ValueError(f"percentile fraction must be in [0, 1], got {q!r}")
            rank = round(q * (n - 1))  # 0-based rank of the wanted sample
            if rank in (0, n - 1):  # the extremes are exact
                out.append(float(lo_v if rank == 0 else hi_v))
                continue
            seen = 0
            for i, c in enumerate(counts):
                seen += c
                if seen > rank:
                    lo, hi = _bounds(i)
                    out.append(float(min(hi_v, max(lo_v, (lo + hi) / 2.0))))
                    break
        return out

    def percentile(self, q: float) -> float:
        return self.percentiles((q,))[0]

    def summary(self) -> Summary:
        p50, p99 = self.percentiles((0.5, 0.99))
        n = self.count
        return Summary(n, self.total / n if n else math.nan, p50, p99, float(self.max) if n else math.nan)


class Windows:
    """The last ``size`` durations (ns) of each named phase of a loop; :meth:`info` gives their p50 / p99 / max in
    microseconds as ``<phase>_p50_us`` ... (a phase with no sample yet: no keys)."""

    def __init__(self, phases: Iterable[str], size: int) -> None:
        self._samples: dict[str, collections.deque[int]] = {p: collections.deque(maxlen=size) for p in phases}

    def add(self, phase: str, duration_ns: int) -> None:
        self._samples[phase].append(duration_ns)

    def info(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for phase, samples in self._samples.items():
            window = list(samples)
            for name, v in zip(("p50", "p99", "max"), percentiles(window, (0.5, 0.99, 1.0))) if window else ():
                out[f"{phase}_{name}_us"] = v * 1e-3
        return out
