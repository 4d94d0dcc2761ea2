"""Service lifetime: a stop event set by SIGINT and SIGTERM."""

from __future__ import annotations

import signal
import threading
from types import FrameType


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """An event that SIGINT and SIGTERM set (handlers can only be installed on the main thread;
    elsewhere the caller's event is returned as it is, for the caller to set)."""
    event = stop if stop is not None else threading.Event()

    def handle(signum: int, frame: FrameType | None) -> None:
        event.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handle)
        signal.signal(signal.SIGTERM, handle)
    return event
