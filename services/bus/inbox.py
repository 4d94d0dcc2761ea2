"""A bounded hand-off from zenoh's callback threads to a service's own thread.

Zenoh runs subscriber callbacks on its threads; a slow callback stalls the session. The callback
therefore only appends the raw sample here, and the service thread takes it with a timeout, so it
can also notice shutdown and time-outs. Two policies, chosen per service on purpose:

- `block`: lossless; when full, the callback waits, which pushes back on zenoh (and with congestion
  control BLOCK, on the publishers). For the correction service, which must lose nothing.
- `ring`: bounded latency; when full, the oldest sample is dropped and counted. For consumers that
  must never slow the pipeline (tracker, viewer).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Literal

Policy = Literal["block", "ring"]


@dataclass(frozen=True, slots=True)
class Received:
    """One sample as it came off the bus: key, payload bytes, encoding text, receive time (s)."""

    key: str
    payload: bytes
    encoding: str
    t_recv: float


class Inbox:
    def __init__(self, capacity: int, policy: Policy) -> None:
        if capacity < 1:
            raise ValueError(f"inbox capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.policy = policy
        self._items: deque[Received] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.dropped = 0
        self.accepted = 0

    def put(self, item: Received) -> None:
        with self._cond:
            if self.policy == "block":
                while len(self._items) >= self.capacity and not self._closed:
                    self._cond.wait(0.1)
            elif len(self._items) >= self.capacity:
                self._items.popleft()
                self.dropped += 1
            if self._closed:
                return
            self._items.append(item)
            self.accepted += 1
            self._cond.notify_all()

    def get(self, timeout: float) -> Received | None:
        """The oldest item, waiting at most `timeout` seconds; None if there is none."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            if not self._items:
                return None
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def get_many(self, most: int, timeout: float, linger: float = 0.0) -> list[Received]:
        """Up to `most` items already queued, waiting at most `timeout` seconds for the first;
        with `linger`, once one is there and fewer than `most`, `linger` seconds more for others
        to join it (one sleep, not a wake-up per item): fewer, larger batches downstream."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            short = 0 < len(self._items) < most
        if linger > 0 and short:
            time.sleep(linger)
        with self._cond:
            n = min(most, len(self._items))
            items = [self._items.popleft() for _ in range(n)]
            if items:
                self._cond.notify_all()
            return items

    def __len__(self) -> int:
        return len(self._items)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
