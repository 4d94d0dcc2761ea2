"""Service lifetime: a stop event set by SIGINT and SIGTERM, and a publisher's pace."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from types import FrameType
from typing import TypeVar

T = TypeVar("T")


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


def paced(
    items: Iterable[T], t_s: Callable[[T], float], speed: float | None, stop: threading.Event
) -> Iterator[T]:
    """Items at their own pace: the k-th when the wall clock has run (t_k - t_0) / `speed` since
    the first, t_k = `t_s(item)`; `speed` None: at once. Ends early when `stop` is set."""
    start: tuple[float, float] | None = None
    for item in items:
        if speed is not None:
            start = start or (time.monotonic(), t_s(item))
            due = start[0] + (t_s(item) - start[1]) / speed
            # (a wait longer than the platform's longest is one of those: no OverflowError)
            if stop.wait(min(threading.TIMEOUT_MAX, max(0.0, due - time.monotonic()))):
                return
        elif stop.is_set():
            return
        yield item
