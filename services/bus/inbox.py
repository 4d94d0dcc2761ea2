"""A bounded, fair hand-off from zenoh's callback threads to a service's own thread.

Zenoh runs a session's subscriber callbacks on the thread that reads the link, one sample after
another, whatever the key (measured with zenoh 1.10: a callback that waits on `radar/R1` holds
`radar/R2`'s samples behind it). The callback therefore never waits here: it only appends the raw
sample to its key's queue. The service thread takes the samples in the order they arrived,
across keys, so that what belongs together stays together under any backlog (a reference's GPS
fixes and the radar plots they register: taken one key at a time in turn, the sparse GPS key
drains ten times faster than a radar's and its history runs past the plots waiting for it);
but no key is taken more than `BURST` times in a row while another key has a sample waiting,
which then goes next, so one key's backlog (a flood) never holds another key's samples for
longer than `BURST` samples each.

The inbox holds at most `capacity` samples over all keys. When it is full, the key with the
longest queue gives a sample up (longest-queue drop): a key that floods loses its own excess, and
a key within its share (capacity / keys with samples queued) never loses one to another key. What
is given up is counted per key (`take_shed`, for the service to announce) and in `dropped`. Which
sample goes is the policy, chosen per service on purpose:

- `shed`: the newest, so that what is kept is each key's stream without holes up to the point
  of overload. For the correction service: its good data is never lost to another feed's flood.
- `ring`: the oldest, for bounded latency. For consumers that want the latest (tracker, viewer).
"""

from __future__ import annotations

import heapq
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Literal

Policy = Literal["shed", "ring"]

BURST = 64  # samples of one key taken in a row while another key has one waiting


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
        self._queues: dict[str, deque[tuple[int, Received]]] = {}  # (arrival number, sample)
        self._heads: list[tuple[int, str]] = []  # heap of each key's oldest: (its number, key)
        self._arrived = 0  # samples numbered in the order they arrived
        self._last: str | None = None  # the key taken last, `_streak` times in a row
        self._streak = 0
        self._by_length: dict[int, set[str]] = {}  # keys by queue length: the longest in O(1)
        self._longest = 0
        self._size = 0
        self._cond = threading.Condition()
        self._closed = False
        self._shed: Counter[str] = Counter()  # per key, since the last `take_shed`
        self.dropped = 0
        self.accepted = 0

    def put(self, item: Received) -> None:
        """Queue a sample under its key, never waiting; when full, the longest queue sheds."""
        with self._cond:
            if self._closed:
                return
            queue = self._queues.get(item.key)
            if queue is None:
                queue = self._queues[item.key] = deque()
            if not queue:
                heapq.heappush(self._heads, (self._arrived, item.key))
            queue.append((self._arrived, item))
            self._arrived += 1
            self._resized(item.key, len(queue) - 1)
            self._size += 1
            self.accepted += 1
            if self._size > self.capacity:
                # The new sample's key first among the longest: a flood pays for itself.
                longest = self._by_length[self._longest]
                victim = item.key if item.key in longest else next(iter(longest))
                self._give_up(victim)
            self._cond.notify()

    def _resized(self, key: str, was: int) -> None:
        """Move key from the keys of queue length `was` to those of its length now."""
        now = len(self._queues[key]) if key in self._queues else 0
        if was:
            self._by_length[was].discard(key)
            if not self._by_length[was]:
                del self._by_length[was]
        if now:
            self._by_length.setdefault(now, set()).add(key)
        if now > self._longest:
            self._longest = now
        while self._longest and self._longest not in self._by_length:
            self._longest -= 1

    def _give_up(self, key: str) -> None:
        queue = self._queues[key]
        if self.policy == "shed":
            queue.pop()
        else:
            queue.popleft()
            if queue:  # a new oldest (the old one's entry in the heap is now stale)
                heapq.heappush(self._heads, (queue[0][0], key))
        self._size -= 1
        self.accepted -= 1
        self.dropped += 1
        self._shed[key] += 1
        if not queue:
            del self._queues[key]
        self._resized(key, len(queue) + 1)

    def _oldest(self) -> tuple[int, str]:
        """The heap's first entry that is still a key's oldest sample (stale ones are dropped)."""
        while True:
            number, key = self._heads[0]
            queue = self._queues.get(key)
            if queue and queue[0][0] == number:
                return number, key
            heapq.heappop(self._heads)

    def _next_key(self) -> str:
        """The key of the oldest sample, unless that key has had `BURST` turns in a row and
        another key has a sample waiting: then the other's oldest. Its heap entry is taken."""
        oldest = self._oldest()
        heapq.heappop(self._heads)
        key = oldest[1]
        if key == self._last and self._streak >= BURST and len(self._queues) > 1:
            key = self._oldest()[1]
            heapq.heappop(self._heads)
            heapq.heappush(self._heads, oldest)  # the held key waits one turn
        self._streak = self._streak + 1 if key == self._last else 1
        self._last = key
        return key

    def get(self, timeout: float) -> Received | None:
        """The next sample in turn, waiting at most `timeout` seconds; None if there is none."""
        items = self.get_many(1, timeout)
        return items[0] if items else None

    def get_many(self, most: int, timeout: float, linger: float = 0.0) -> list[Received]:
        """Up to `most` samples already queued, in the order they arrived (but at most `BURST` of
        one key in a row while another waits), waiting at most `timeout` seconds for the first;
        with `linger`, once one is there and fewer than `most`, `linger` seconds more for others
        to join it (one sleep, not a wake-up per sample): fewer, larger batches downstream."""
        with self._cond:
            if not self._size:
                self._cond.wait(timeout)
            short = 0 < self._size < most
        if linger > 0 and short:
            time.sleep(linger)
        items: list[Received] = []
        with self._cond:
            while len(items) < most and self._size:
                key = self._next_key()
                queue = self._queues[key]
                items.append(queue.popleft()[1])
                self._size -= 1
                if queue:
                    heapq.heappush(self._heads, (queue[0][0], key))
                else:
                    del self._queues[key]
                self._resized(key, len(queue) + 1)
        return items

    def take_shed(self) -> dict[str, int]:
        """Samples given up per key since the last call (and forgets them)."""
        with self._cond:
            shed, self._shed = dict(self._shed), Counter()
            return shed

    def __len__(self) -> int:
        return self._size

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
