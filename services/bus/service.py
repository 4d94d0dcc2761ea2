"""The one loop every subscribing service runs: inbox -> decode -> handle, with a periodic tick.

A subclass names its subscriptions and inbox policy and implements `handle` (one decoded message)
and optionally `tick`. A columnar scan's refused rows are answered here, each with its Rejection,
and its good rows handled. Bad input never escapes: a payload that does not decode, or that `handle`
refuses with `codec.Refused`, is answered with a Rejection, counted, and the loop carries on; an
exception in `handle` or `tick` costs that message or that tick, logged with its traceback. What
all this says is bounded (`Node.say`, `Node.reject`), and what is lost is announced (`Node.flush`,
after each batch). The inbox is fair (`services.bus.inbox`): samples are taken in the order they
arrived, a key's excess over its rate after every other key's, so a flood on one key delays that
key, not the others.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import ClassVar, Literal

from errxfer.schemas import codec, columns
from errxfer.schemas.columns import Columns
from errxfer.schemas.keys import SCHEMAS, Keys, Parsed
from errxfer.schemas.messages import Message
from errxfer.services.bus import clock
from errxfer.services.bus.inbox import Inbox, Policy, Received
from errxfer.services.bus.metrics import Metrics, SensorReading
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings

KEY_CACHE = 4096  # keys whose parse and schema a service remembers


class Service(ABC):
    name: ClassVar[str]
    policy: ClassVar[Policy]
    tick_s: ClassVar[float] = 0.05
    batch_max: ClassVar[int] = 256  # samples taken per loop: what is queued, never waited for
    outputs: ClassVar[Literal["block", "drop"]] = "drop"  # a slow consumer never slows a service
    # once a sample is in, let more join it (`Inbox.get_many`) until it has waited as long as
    # the last pass took, at most this long: a pass's fixed cost (a tick) is shared by the
    # samples that came meanwhile, and a sample waits at most as long again as the work it
    # waits for (one that came during the last pass has waited already: none more)
    linger_s: float = 0.0
    # schemas of messages that come one per sample and are taken a run at a time (`take_rows`):
    # the samples in a row on one key decoded together and handled together
    row_models: ClassVar[frozenset[type[Message]]] = frozenset()

    def __init__(self, bus: BusSettings, inbox_capacity: int, instance: str | None = None) -> None:
        self.bus = bus
        self.keys = Keys(bus.root)
        self.instance = instance
        self.inbox = Inbox(inbox_capacity, self.policy)
        self.processed = 0
        self.counters: Counter[str] = Counter()  # the node's, kept after it closes
        self.metrics = Metrics(
            lambda: dict(self.counters), lambda: len(self.inbox), self.sensor_readings
        )
        self._progress = threading.Condition()
        self._node: Node | None = None
        self._keys: dict[str, tuple[Parsed | None, type[Message] | None]] = {}  # parse, schema

    @property
    def node(self) -> Node:
        if self._node is None:
            raise RuntimeError(f"{self.name} is not running")
        return self._node

    @abstractmethod
    def subscriptions(self) -> list[str]:
        """Key expressions to subscribe to."""

    def setup(self, node: Node) -> None:  # noqa: B027 (an optional hook)
        """Declare anything else (queryables) once the node is open."""

    def describe(self) -> str:
        """What the service serves, for its start-up line (the keys it reads, by default)."""
        return f"reads {', '.join(self.subscriptions())}"

    def sensor_readings(self) -> Mapping[str, SensorReading]:
        """Per-sensor counters for the metrics (none, unless the service keeps them). Called
        from the metrics endpoint's thread."""
        return {}

    @abstractmethod
    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        """Act on one decoded message; raise `Refused` to reject it. `now` is its arrival time."""

    def handle_columns(
        self, message: Columns, parsed: Parsed, received: Received, now: float
    ) -> None:
        """Act on a columnar scan's good rows; by default `handle` of its row-wise scan."""
        self.handle(message.row_wise(), parsed, received, now)

    def tick(self, now: float) -> None:  # noqa: B027 (an optional hook)
        """Called after each batch of samples, and at least every `tick_s` seconds."""

    def finish(self) -> None:  # noqa: B027 (an optional hook)
        """Called once on shutdown, before the session closes."""

    def run(self, stop: threading.Event, ready: threading.Event | None = None) -> None:
        with self.opened():
            if ready is not None:
                ready.set()
            linger = 0.0
            while not stop.is_set():
                items = self.inbox.get_many(self.batch_max, self.tick_s, linger)
                started = time.perf_counter()
                self.serve(items)
                if items:
                    linger = min(self.linger_s, time.perf_counter() - started)
                with self._progress:
                    self.processed += len(items)
                    self._progress.notify_all()
            self.finish()

    @contextmanager
    def opened(self) -> Iterator[Node]:
        """The service's node, open, subscribed, set up and announced, for the loop (`run`) or
        a caller that hands it samples itself (`serve`, in-process benchmarks); closed after."""
        with Node(
            self.bus,
            self.name,
            self.instance,
            self.counters,
            self.outputs,
            metrics=self.metrics,
            serve_metrics=True,
        ) as node:
            self._node = node
            for key_expr in self.subscriptions():
                node.subscribe(key_expr, self.inbox)
            self.setup(node)
            # A long-running loop: what start-up made (modules, settings, state loaded) is
            # moved out of the collector's generations, so that a full collection scans only
            # what the service made since (tens of ms of pause otherwise, measured at 2,000
            # plots/s), the garbage of start-up collected first.
            gc.collect()
            gc.freeze()
            node.declare_alive()
            node.announce(self.describe())
            try:
                yield node
            finally:
                gc.unfreeze()  # (a process that goes on, a test's, collects them again)
                self.inbox.close()
                self._node = None

    def serve(self, items: list[Received]) -> None:
        """One pass of the loop: each sample taken (`take`; the samples in a row on one key of
        a `row_models` schema together, `take_rows`), then the tick, then what the pass said
        and lost flushed. The service's clock (`clock.now`): a sample's own arrival time, or
        the clock's time when there is none, so that a backlog is not mistaken for a silence."""
        node = self.node
        n, i = len(items), 0
        while i < n:
            item = items[i]
            parsed, model = self._known(item.key)
            if parsed is None or model is None or model not in self.row_models:
                self.take(item, item.t_recv)
                i += 1
                continue
            key, j = item.key, i + 1
            while j < n and items[j].key == key:
                j += 1
            self.take_rows(items[i:j], parsed, model)
            i = j
        try:
            self.tick(items[-1].t_recv if items else clock.now())
        except Exception:  # a bug costs a tick, not the service
            node.say("tick", logging.ERROR, "%s failed in its tick", self.name, exc_info=True)
            node.counters["internal_error"] += 1
        node.flush()

    def _known(self, key: str) -> tuple[Parsed | None, type[Message] | None]:
        """A key's parse and schema (None: not a key of a known kind), remembered."""
        known = self._keys.get(key)
        if known is None:
            parsed = self.keys.parse(key)
            kind = parsed.kind if parsed is not None else None
            known = (parsed, SCHEMAS[kind][0] if kind in SCHEMAS else None)
            if len(self._keys) >= KEY_CACHE:  # bounded, whatever keys arrive
                self._keys.clear()
            self._keys[key] = known
        return known

    def take(self, item: Received, now: float) -> None:
        """One raw sample: decoded by its key's schema, then `handle`d; refused ones rejected
        (one of a `row_models` schema: `take_rows` of it alone)."""
        node = self.node
        parsed, model = self._known(item.key)
        if parsed is None or model is None:
            node.counters["received"] += 1
            node.reject(item, "unknown_key", f"{item.key} is not a key this service reads")
            return
        if model in self.row_models:
            return self.take_rows([item], parsed, model)
        node.counters["received"] += 1
        try:
            message = columns.decode_sample(model, item.payload, item.encoding)
            if isinstance(message, Columns):
                for row in message.refused:  # a bad row costs itself, not its scan
                    node.reject(item, row.reason, f"plot {row.plot_id}: {row.detail}")
                self.handle_columns(message, parsed, item, now)
            else:
                self.handle(message, parsed, item, now)
        except codec.Refused as exc:
            node.reject(item, exc.reason, exc.detail)
        except Exception as exc:  # a bug must cost one message, not the service
            node.reject(item, "internal_error", repr(exc), exc_info=True)

    def take_rows(self, items: list[Received], parsed: Parsed, model: type[Message]) -> None:
        """Samples in a row on one key of a `row_models` schema (plots that come one per
        message), decoded together (`codec.decode_many`: each as `decode` would alone), each
        that does not decode rejected alone, the others `handle_rows`d together."""
        node = self.node
        node.counters["received"] += len(items)
        payloads = [i.payload for i in items]
        messages, failed = codec.decode_many(model, payloads, [i.encoding for i in items])
        came = items
        if failed:
            for index, exc in failed:
                node.reject(items[index], exc.reason, exc.detail)
            out = {index for index, _ in failed}
            came = [item for index, item in enumerate(items) if index not in out]
        if not messages:
            return
        try:
            self.handle_rows(messages, parsed, came)
        except Exception as exc:  # a bug must cost these messages, not the service
            for item in came:
                node.reject(item, "internal_error", repr(exc), exc_info=True)

    def handle_rows(
        self, messages: list[Message], parsed: Parsed, received: list[Received]
    ) -> None:
        """Act on messages of one key (`take_rows`); each refused rejects its own sample alone.
        By default `handle` of each in turn, at its arrival."""
        for message, item in zip(messages, received, strict=True):
            try:
                self.handle(message, parsed, item, item.t_recv)
            except codec.Refused as exc:
                self.node.reject(item, exc.reason, exc.detail)
            except Exception as exc:  # a bug must cost one message, not the service
                self.node.reject(item, "internal_error", repr(exc), exc_info=True)

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait (on the loop's progress, not a sleep) until predicate() holds; False on time-out."""
        with self._progress:
            return self._progress.wait_for(predicate, timeout_s)
