"""Run small dense linear algebra on one BLAS thread.

SLSQP's tiny LAPACK calls get 30-40x slower when OpenBLAS spreads them over threads on a busy 2-core machine
(measured: a seed-course polish 172 ms instead of 4 ms). OpenBLAS (>= 0.3.27) offers a per-thread setting,
``openblas_set_num_threads_local``; this module finds the OpenBLAS builds bundled with numpy and scipy and sets
it for the calling thread only. Where no such library is found it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import scipy


@functools.cache
def _setters() -> tuple[ctypes._CFuncPtr, ...]:  # type: ignore[name-defined]
    """``openblas_set_num_threads_local`` of every bundled OpenBLAS that has it."""
    out = []
    for pkg in (np, scipy):
        libs = Path(pkg.__file__ or "").resolve().parent.parent / f"{pkg.__name__}.libs"
        for path in sorted(libs.glob("*openblas*.so*")):
            try:
                fn = ctypes.CDLL(str(path)).openblas_set_num_threads_local
            except (OSError, AttributeError):
                continue
            fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
            out.append(fn)
    return tuple(out)


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Within the block, BLAS calls of this thread use one thread; the previous settings are restored."""
    previous = [fn(1) for fn in _setters()]
    try:
        yield
    finally:
        for fn, n in zip(_setters(), previous):
            fn(n)
