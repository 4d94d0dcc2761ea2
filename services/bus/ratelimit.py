"""Bounded rates for what bad input makes a service say: log lines and Rejections.

A flood of junk must not double itself onto the log or the bus. `Bounded` lets the first `burst`
events of each key (e.g. a rejection reason) through in every window of `interval_s` seconds and
counts the rest; when a window with suppressed events ends, `closed` hands over the count (and the
last event suppressed), for one summary line or message. Over a flood of N events of one key
lasting T seconds, at most burst·(T/interval_s + 1) pass and at most T/interval_s + 1 summaries
follow, whatever N.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Generic, TypeVar

K = TypeVar("K")
E = TypeVar("E")

MAX_KEYS = 4096  # keys tracked at once; beyond, the newest share one window (`OTHER`)


@dataclass(slots=True)
class _Window(Generic[E]):
    start: float
    passed: int = 0
    suppressed: int = 0
    last: E | None = None


@dataclass(frozen=True, slots=True)
class Summary(Generic[K, E]):
    """A window that ended with `suppressed` events of `key` held back, the last one `last`."""

    key: K
    suppressed: int
    last: E | None


class Bounded(Generic[K, E]):
    def __init__(self, burst: int, interval_s: float, other: K) -> None:
        if burst < 1 or interval_s <= 0:
            raise ValueError(f"need burst >= 1 and interval_s > 0, got {burst}, {interval_s}")
        self.burst = burst
        self.interval_s = interval_s
        self.other = other
        self._windows: dict[K, _Window[E]] = {}
        self._lock = threading.Lock()

    def allow(self, key: K, now: float, event: E | None = None) -> bool:
        """True if this event of `key` may go out; else it is counted, and kept as the last."""
        with self._lock:
            window = self._windows.get(key)
            if window is None:
                if len(self._windows) >= MAX_KEYS:
                    key = self.other
                    window = self._windows.get(key)
                if window is None:
                    window = self._windows[key] = _Window(now)
            if window.passed < self.burst:
                window.passed += 1
                return True
            window.suppressed += 1
            window.last = event
            return False

    def closed(self, now: float) -> list[Summary[K, E]]:
        """The windows over by `now` that held events back; windows over are forgotten."""
        out: list[Summary[K, E]] = []
        with self._lock:
            for key in [k for k, w in self._windows.items() if now - w.start >= self.interval_s]:
                window = self._windows.pop(key)
                if window.suppressed:
                    out.append(Summary(key, window.suppressed, window.last))
        return out
