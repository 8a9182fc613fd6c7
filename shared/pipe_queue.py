"""A bounded FIFO that a reader can ``select()`` on: the CAN buses over zenoh (shared/can_zenoh.py, one frame per
message; shared/can_cycle.py, one moteus cycle per message) queue what their zenoh receive thread hands them here,
and each queued item is one byte on a pipe, so ``fileno()`` is readable exactly while items wait (python-can's
asyncio Notifier and the sim's ``select`` on two buses rely on that)."""

from __future__ import annotations

import collections
import contextlib
import os
import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class PipeQueue(Generic[T]):
    """Items in arrival order, at most ``maxsize`` (one more is dropped and counted in :attr:`dropped`)."""

    def __init__(self, maxsize: int) -> None:
        self._items: collections.deque[T] = collections.deque()
        self._max = max(1, maxsize)
        self._lock = threading.Lock()
        self.closed = False
        self.dropped = 0
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)

    def put(self, item: T) -> bool:
        """Queue ``item`` (any thread); False when closed or full (then counted)."""
        with self._lock:
            if self.closed:
                return False
            if len(self._items) >= self._max:
                self.dropped += 1
                return False
            self._items.append(item)
            os.write(self._wfd, b"\x00")
            return True

    def get(self) -> T | None:
        """The oldest item, without waiting (None: none queued)."""
        with self._lock:
            if not self._items:
                return None
            try:
                os.read(self._rfd, 1)
            except BlockingIOError:
                return None
            return self._items.popleft()

    def __bool__(self) -> bool:
        return bool(self._items)

    def fileno(self) -> int:
        """Readable while items are queued."""
        return self._rfd

    def close(self) -> None:
        """Take no more items and drop the queued ones (the pipe stays open until :meth:`close_fds`)."""
        with self._lock:
            self.closed = True
            self._items.clear()

    def close_fds(self) -> None:
        for fd in (self._rfd, self._wfd):
            with contextlib.suppress(OSError):
                os.close(fd)
