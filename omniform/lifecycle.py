"""Process lifecycle shared by every omniform process: SIGINT/SIGTERM set a stop event."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

__all__ = ["install_stop_handlers", "stop_on_signals"]


def install_stop_handlers(stop: threading.Event) -> dict[int, Any]:
    """Make SIGINT and SIGTERM set ``stop`` instead of killing the process.

    Only possible in the main thread; elsewhere nothing is installed. Returns the previous
    handlers (signal number -> handler) so that a caller can restore them.
    """

    def handler(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        stop.set()

    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    return previous


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """Within the block, SIGINT and SIGTERM set ``stop`` (main thread only); the previous
    handlers are restored afterwards."""
    previous = install_stop_handlers(stop)
    try:
        yield stop
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)
