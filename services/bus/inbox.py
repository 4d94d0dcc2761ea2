"""A bounded, fair hand-off from zenoh's callback threads to a service's own thread.

Zenoh runs a session's subscriber callbacks on the thread that reads the link, one sample after
another, whatever the key (measured with zenoh 1.10: a callback that waits on `radar/R1` holds
`radar/R2`'s samples behind it). The callback therefore never waits here: it only appends the raw
sample to its key's queue. The service thread takes them by a virtual clock (Zhang's): each
sample is stamped with its arrival time, or, when its key sends faster than `key_rate` samples
a second, with the time that rate would have let it in (the key's last stamp + 1/key_rate), and
the oldest stamp goes first. Keys within their rate are so taken in the order they arrived, and
what belongs together stays together under any backlog (a reference's GPS fixes and the radar
plots they register: taken one key at a time in turn, the sparse GPS key drains ten times faster
than a radar's, and its history runs past the plots waiting for it). A key that floods has its
stamps run ahead of the clock: every other key's samples go before its excess, which is taken
only with what time is left.

A key's samples are also spaced by their bytes: a sample's stamp is at least its size /
`key_byte_rate` after its key's last, so that a key of large samples (a scan of 10,000 plots is
a megabyte, and may cost the service a quarter of a second) runs ahead of the clock as a key of
many small ones does, and the others' samples go before it.

The inbox holds at most `capacity` samples over all keys. When it is full, the key with the
longest queue gives a sample up (longest-queue drop): a key that floods loses its own excess, and
a key within its share (capacity / keys with samples queued) never loses one to another key. It
holds at most `max_bytes` of payload too: over it, a key above its share of them (max_bytes /
keys queued) gives a sample up, the one holding most bytes when the new sample's key is within
its share. (Counting samples alone, 100,000 of a feed's 4 MB scans could be queued: a feed that
put 1.1 MB scans faster than the service refused them grew it by 1.3 GB in 10 s.) What is given
up is counted per key (`take_shed`, for the service to announce) and in `dropped`. Which sample
goes is the policy, chosen per service on purpose:

- `shed`: the newest, so that what is kept is each key's stream without holes up to the point
  of overload. For the correction service: its good data is never lost to another feed's flood.
- `ring`: the oldest, for bounded latency. For consumers that want the latest (tracker, viewer).
"""

from __future__ import annotations

import heapq
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

from errxfer.services.bus import clock

Policy = Literal["shed", "ring"]

KEY_RATE = 20_000.0  # samples/s a key may send and still be taken in arrival order
KEY_BYTE_RATE = 100e6  # bytes/s a key may send and still be taken in arrival order
MAX_BYTES = 256 * 2**20  # payload bytes the inbox holds over all keys


@dataclass(frozen=True, slots=True)
class Received:
    """One sample as it came off the bus: key, payload bytes, encoding text, receive time (s)."""

    key: str
    payload: bytes
    encoding: str
    t_recv: float


class Inbox:
    def __init__(
        self,
        capacity: int,
        policy: Policy,
        key_rate: float = KEY_RATE,
        max_bytes: int = MAX_BYTES,
        key_byte_rate: float = KEY_BYTE_RATE,
    ) -> None:
        if capacity < 1 or max_bytes < 1 or key_rate <= 0 or key_byte_rate <= 0:
            raise ValueError(
                f"inbox capacity and bytes must be >= 1, rates > 0: {capacity}, {max_bytes},"
                f" {key_rate}, {key_byte_rate}"
            )
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.policy = policy
        self._spacing = 1.0 / key_rate
        self._byte_spacing = 1.0 / key_byte_rate
        self._bytes: Counter[str] = Counter()  # per key with samples queued, their payloads' bytes
        self._held = 0  # payload bytes over all keys
        # per key: (virtual stamp, arrival number, sample); the number breaks ties in arrival order
        self._queues: dict[str, deque[tuple[float, int, Received]]] = {}
        self._heads: list[tuple[float, int, str]] = []  # heap of each key's first: its stamp
        self._stamps: dict[str, float] = {}  # each key's last stamp (forgotten when idle)
        self._arrived = 0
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
        self.put_many((item,))

    def put_many(self, items: Iterable[Received]) -> None:
        """Queue samples in turn, each as `put` would, under one hold of the lock and with one
        wake-up of the taker: what a drain moves at once (zenoh's channel emptied)."""
        with self._cond:
            if self._closed:
                return
            queues, stamps, spacing = self._queues, self._stamps, self._spacing
            held = self._bytes
            for item in items:
                key = item.key
                queue = queues.get(key)
                if queue is None:
                    queue = queues[key] = deque()
                last = stamps.get(key)
                size = len(item.payload)
                if last is None:
                    stamp = item.t_recv
                else:
                    stamp = max(item.t_recv, last + max(spacing, size * self._byte_spacing))
                stamps[key] = stamp
                if not queue:
                    heapq.heappush(self._heads, (stamp, self._arrived, key))
                queue.append((stamp, self._arrived, item))
                self._arrived += 1
                self._resized(key, len(queue) - 1)
                self._size += 1
                held[key] += size
                self._held += size
                self.accepted += 1
                if self._size > self.capacity:
                    # The new sample's key first among the longest: a flood pays for itself.
                    longest = self._by_length[self._longest]
                    self._give_up(key if key in longest else next(iter(longest)))
                while self._held > self.max_bytes and self._size > 1:
                    above = held[key] > self.max_bytes / len(queues)  # (its share of the bytes)
                    self._give_up(key if above else max(held, key=held.__getitem__))
            self._cond.notify()

    def _resized(self, key: str, was: int) -> None:
        """Move key from the keys of queue length `was` to those of its length now; a key alone
        at its length takes its set along (a key alone, growing: no set made per sample)."""
        queue = self._queues.get(key)
        now = len(queue) if queue else 0
        by_length = self._by_length
        if was and now and now not in by_length and len(by_length[was]) == 1:
            by_length[now] = by_length.pop(was)
        else:
            if was:
                keys = by_length[was]
                keys.discard(key)
                if not keys:
                    del by_length[was]
            if now:
                by_length.setdefault(now, set()).add(key)
        longest = max(self._longest, now)
        while longest and longest not in by_length:
            longest -= 1
        self._longest = longest

    def _give_up(self, key: str) -> None:
        queue = self._queues[key]
        if self.policy == "shed":
            item = queue.pop()[2]
        else:
            item = queue.popleft()[2]
            if queue:  # a new first (the old one's entry in the heap is now stale)
                heapq.heappush(self._heads, (queue[0][0], queue[0][1], key))
        self._unheld(key, len(item.payload))
        self._size -= 1
        self.accepted -= 1
        self.dropped += 1
        self._shed[key] += 1
        if not queue:
            del self._queues[key]
        self._resized(key, len(queue) + 1)

    def _unheld(self, key: str, size: int) -> None:
        """A sample of `size` bytes of key's is out of the inbox."""
        self._held -= size
        left = self._bytes[key] - size
        if left > 0:
            self._bytes[key] = left
        else:
            del self._bytes[key]

    def _next_key(self) -> str:
        """The key whose first sample has the oldest stamp; its heap entry is taken (entries
        left behind by a `ring` drop are stale and dropped on the way)."""
        while True:
            _, number, key = heapq.heappop(self._heads)
            queue = self._queues.get(key)
            if queue and queue[0][1] == number:
                return key

    def get(self, timeout: float) -> Received | None:
        """The next sample, waiting at most `timeout` seconds; None if there is none."""
        items = self.get_many(1, timeout)
        return items[0] if items else None

    def get_many(self, most: int, timeout: float, linger: float = 0.0) -> list[Received]:
        """Up to `most` samples already queued, oldest virtual stamp first (the module
        docstring), waiting at most `timeout` seconds for the first;
        with `linger`, once one is there and fewer than `most`, others may join it until the
        oldest has waited `linger` seconds since its arrival (its stamp; one sleep, not a
        wake-up per sample): fewer, larger batches downstream, and no sample held back for
        company longer than `linger`, however long it already waited for the caller."""
        with self._cond:
            if not self._size:
                self._cond.wait(timeout)
            short = 0 < self._size < most
            # the oldest first's stamp (a stale one, left by a `ring` drop, is older: less wait)
            hold = min(linger, linger - (clock.now() - self._heads[0][0])) if short else 0.0
        if hold > 0:
            time.sleep(hold)
        items: list[Received] = []
        with self._cond:
            heads = self._heads
            while len(items) < most and self._size:
                key = self._next_key()
                queue = self._queues[key]
                # The key's samples in a row while its first is still the oldest first of all
                # (its stamp and number before the next key's, the heap's top): the order of one
                # sample a turn, with one turn of the heap and the lengths per run.
                was = len(queue)
                take = min(most - len(items), was)
                stamp, number = heads[0][:2] if heads else (math.inf, 0)
                first = len(items)
                items.append(queue.popleft()[2])
                taken = 1
                while taken < take and (
                    queue[0][0] < stamp or (queue[0][0] == stamp and queue[0][1] < number)
                ):
                    items.append(queue.popleft()[2])
                    taken += 1
                self._size -= taken
                self._unheld(key, sum(len(i.payload) for i in items[first:]))
                if queue:
                    heapq.heappush(heads, (queue[0][0], queue[0][1], key))
                else:
                    del self._queues[key]
                    if self._stamps[key] < items[-1].t_recv:  # caught up with the clock
                        del self._stamps[key]
                self._resized(key, was)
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
