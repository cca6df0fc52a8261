"""A ring of one: the latest message of a subscription, waited on with a timeout.

Zenoh delivers samples on its own threads; a robot's loop wants only the newest one (an old
camera frame is worthless once a newer one exists) and must never block forever. ``Latest`` is
filled from a subscriber callback (``put`` overwrites, counting what it drops) and drained by
``take(timeout)``, which waits on a condition variable: no polling, no unbounded queue that could
stall the session.
"""

from __future__ import annotations

import threading
import time
from typing import Generic, TypeVar

__all__ = ["Latest"]

T = TypeVar("T")


class Latest(Generic[T]):
    """One slot holding the newest item and the wall time it arrived."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._stamp = 0.0
        self._closed = False
        self.received = 0
        self.overwritten = 0

    def put(self, item: T) -> None:
        """Store ``item`` (replacing an unread one, which is counted as overwritten)."""
        with self._cond:
            if self._item is not None:
                self.overwritten += 1
            self._item = item
            self._stamp = time.perf_counter()
            self.received += 1
            self._cond.notify_all()

    def take(self, timeout: float) -> tuple[T, float] | None:
        """The newest item and its arrival time (``time.perf_counter``), or None after
        ``timeout`` seconds (or at once when closed and empty)."""
        deadline = time.monotonic() + max(0.0, timeout)
        with self._cond:
            while self._item is None and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None
                self._cond.wait(left)
            if self._item is None:
                return None
            item, stamp = self._item, self._stamp
            self._item = None
            return item, stamp

    def close(self) -> None:
        """Wake every waiter; later ``take`` calls return at once when the slot is empty."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
