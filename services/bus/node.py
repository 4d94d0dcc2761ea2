"""A service's presence on the bus: one session, its liveliness token, publishers, subscriptions,
queryables, and the rejections it answers bad input with.

Use it as a context manager: everything it declared is undeclared and the session closed on exit,
so no process hangs at exit with a callback subscriber left open.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import Any, Literal

import zenoh
import zenoh.ext as zx

from schemas import codec
from schemas.keys import Keys
from schemas.messages import Message, Rejection
from services.bus.inbox import Inbox, Received
from services.bus.session import open_session
from services.bus.settings import BusSettings

log = logging.getLogger(__name__)

PUBLISHER_CACHE = 256
BATCH_KINDS = frozenset({"radar_scan", "corrected_scan"})  # one sample holds a whole scan


class Node:
    """One service instance on the bus, e.g. Node(settings, "correction")."""

    def __init__(
        self,
        settings: BusSettings,
        service: str,
        instance: str | None = None,
        counters: Counter[str] | None = None,
        outputs: Literal["block", "drop"] = "block",
    ) -> None:
        self.settings = settings
        self.keys = Keys(settings.root)
        self.service = service
        self.instance = instance or uuid.uuid4().hex[:8]
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        # key -> (Publisher or AdvancedPublisher, its counter)
        self._publishers: OrderedDict[str, tuple[Any, str]] = OrderedDict()
        self._encodings: dict[type[Message], zenoh.Encoding] = {}
        self._lock = threading.Lock()
        self._congestion = (
            zenoh.CongestionControl.BLOCK if outputs == "block" else zenoh.CongestionControl.DROP
        )

    # lifetime -------------------------------------------------------------------------------
    def __enter__(self) -> Node:
        self._session = open_session(self.settings)
        return self

    def declare_alive(self) -> None:
        """Declare alive/{service}/{instance}: once it has subscribed, the service is ready."""
        token = self.session.liveliness().declare_token(
            self.keys.alive(self.service, self.instance)
        )
        self._declared.append(token)

    def token(self, key: str) -> zenoh.LivelinessToken:
        """A liveliness token on key, undeclared with the node or by `drop`."""
        token = self.session.liveliness().declare_token(key)
        self._declared.append(token)
        return token

    def drop(self, entity: Any) -> None:
        """Undeclare something this node declared (a token, a subscriber)."""
        if entity in self._declared:
            self._declared.remove(entity)
        _undeclare(entity)

    def wait_alive(
        self, key_expr: str, count: int, timeout_s: float, exactly: bool = False
    ) -> bool:
        """Wait (on liveliness events) until at least (or exactly) `count` tokens are alive."""
        alive: set[str] = set()
        changed: set[str] = set()  # tokens an event spoke of: events win over the seed
        cond = threading.Condition()

        def on_change(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            with cond:
                changed.add(key)
                if sample.kind == zenoh.SampleKind.PUT:
                    alive.add(key)
                else:
                    alive.discard(key)
                cond.notify_all()

        sub = self.session.liveliness().declare_subscriber(key_expr, on_change)
        try:
            # Seed with a query of the tokens alive now (a subscriber's history comes
            # asynchronously, and "none yet" must not pass for "none"); a token that an event
            # has already spoken of keeps the event's word.
            current = self.alive(key_expr, timeout_s=min(timeout_s, 2.0))
            with cond:
                alive.update(k for k in current if k not in changed)
                done = (lambda: len(alive) == count) if exactly else (lambda: len(alive) >= count)
                return cond.wait_for(done, timeout_s)
        finally:
            _undeclare(sub)

    def wait_for_services(self, names: tuple[str, ...], timeout_s: float) -> None:
        """Wait until a service of each name is alive; TimeoutError if one is not in time."""
        for name in names:
            if not self.wait_alive(self.keys.alive(name), 1, timeout_s):
                raise TimeoutError(f"no {name} service came alive within {timeout_s} s")

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        if self._session is None:
            return
        for pub, _ in self._publishers.values():
            _undeclare(pub)
        self._publishers.clear()
        for entity in reversed(self._declared):
            _undeclare(entity)
        self._declared.clear()
        self._session.close()
        self._session = None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the node is not open: use it as a context manager")
        return self._session

    # receiving -------------------------------------------------------------------------------
    def subscribe(self, key_expr: str, inbox: Inbox) -> None:
        """Samples on key_expr go, raw, into the inbox; the callback does nothing else."""

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.put(
                Received(
                    str(sample.key_expr),
                    sample.payload.to_bytes(),
                    str(sample.encoding),
                    time.time(),
                )
            )

        if not self.settings.recovery:
            self._declared.append(self.session.declare_subscriber(key_expr, on_sample))
            return
        sub = zx.declare_advanced_subscriber(
            self.session,
            key_expr,
            on_sample,
            recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None),
            history=(
                zx.HistoryConfig(detect_late_publishers=True, max_age=self.settings.history_s)
                if self.settings.history_s > 0
                else None
            ),
            subscriber_detection=True,
        )
        self._declared.append(sub)
        self._declared.append(sub.sample_miss_listener(self._on_miss))

    def _on_miss(self, miss: zx.Miss) -> None:
        """A gap that recovery could not fill: counted and logged, never silent."""
        self.counters["missed"] += miss.nb
        log.warning("%s missed %d samples from %s", self.service, miss.nb, miss.source)

    def answer(self, key_expr: str, provide: Callable[[], Mapping[str, Message]]) -> None:
        """A queryable on key_expr: replies with every (key, message) that `provide` returns whose
        key the query's key expression intersects. `provide` runs on a zenoh thread."""

        def on_query(query: zenoh.Query) -> None:
            try:
                asked = query.key_expr
                for key, message in provide().items():
                    if asked.intersects(zenoh.KeyExpr(key)):
                        query.reply(
                            key, codec.encode(message), encoding=self._encoding(type(message))
                        )
            except Exception:  # a failing answer must not kill zenoh's thread
                log.exception("answering %s failed", query.key_expr)

        self._declared.append(self.session.declare_queryable(key_expr, on_query))

    def query(self, selector: str, inbox: Inbox, timeout_s: float = 1.0) -> None:
        """Ask the queryables on selector; their replies arrive in the inbox like samples."""

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                s = reply.ok
                inbox.put(
                    Received(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.time())
                )

        self.session.get(selector, on_reply, timeout=timeout_s)

    def query_now(self, selector: str, timeout_s: float = 2.0) -> list[tuple[str, bytes]]:
        """Blocking query: the (key, payload) of every reply within the timeout."""
        out = []
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return out

    def alive(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens alive on key_expr."""
        replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)

    def wait_subscribed(self, key: str, timeout_s: float) -> bool:
        """Wait (on zenoh's matching status) until some subscriber matches key."""
        matched = threading.Event()
        pub = self.session.declare_publisher(key)
        listener = pub.declare_matching_listener(
            lambda status: matched.set() if status.matching else None
        )
        try:
            # The stub says bool; zenoh 1.10 returns a MatchingStatus.
            status: Any = pub.matching_status
            return bool(getattr(status, "matching", status)) or matched.wait(timeout_s)
        finally:
            _undeclare(listener)
            _undeclare(pub)

    # sending ---------------------------------------------------------------------------------
    def publish(self, key: str, message: Message) -> None:
        """Put one message on key, with the node's congestion control for its outputs.

        `block` (feeds, the default): nothing is dropped, and a congested path slows the sender.
        `drop` (a service's outputs): a slow consumer loses its own samples at its own link and
        never slows the service; the service's own rate is far below what the router moves.
        """
        pub, counter = self._publisher(key, self._encoding(type(message)))
        pub.put(codec.encode(message))
        self.counters[counter] += 1

    def publish_raw(self, key: str, payload: bytes, encoding: str) -> None:
        """Put a payload as it is (a recording's), with its own encoding."""
        pub, counter = self._publisher(key, zenoh.Encoding(encoding))
        pub.put(payload, encoding=zenoh.Encoding(encoding))
        self.counters[counter] += 1

    def _publisher(self, key: str, encoding: zenoh.Encoding) -> tuple[Any, str]:
        """The key's publisher, declared on first use (the least recently used go first), and
        the counter of what it publishes."""
        with self._lock:
            entry = self._publishers.get(key)
            if entry is None:
                parsed = self.keys.parse(key)
                counter = f"published.{parsed.kind if parsed else key}"
                entry = self._publishers[key] = (self._declare_publisher(key, encoding), counter)
                if len(self._publishers) > PUBLISHER_CACHE:
                    _undeclare(self._publishers.popitem(last=False)[1][0])
            else:
                self._publishers.move_to_end(key)
            return entry

    def _declare_publisher(self, key: str, encoding: zenoh.Encoding) -> Any:
        if not self.settings.recovery:
            return self.session.declare_publisher(
                key, encoding=encoding, congestion_control=self._congestion
            )
        return zx.declare_advanced_publisher(
            self.session,
            key,
            encoding=encoding,
            congestion_control=self._congestion,
            cache=zx.CacheConfig(max_samples=self._cache_size(key)),
            sample_miss_detection=zx.MissDetectionConfig(
                heartbeat=self.settings.heartbeat_s, sporadic_heartbeat=None
            ),
            publisher_detection=True,
        )

    def _cache_size(self, key: str) -> int:
        parsed = self.keys.parse(key)
        if parsed is not None and parsed.kind in BATCH_KINDS:
            return self.settings.recovery_cache_batches
        return self.settings.recovery_cache

    def reject(self, received: Received, reason: str, detail: str) -> Rejection:
        """Log, count and publish a Rejection of one received sample on rejected/{service}."""
        self.counters[f"rejected.{reason}"] += 1
        self.counters["rejected"] += 1
        log.warning(
            "%s rejected a sample on %s: %s: %s", self.service, received.key, reason, detail
        )
        rejection = Rejection(
            service=self.service,
            key=received.key[:1000],
            reason=reason,
            detail=detail[:2000],
            payload_prefix=codec.prefix(received.payload),
            payload_bytes=len(received.payload),
            t_s=received.t_recv,
        )
        self.publish(self.keys.rejected(self.service), rejection)
        return rejection

    def _encoding(self, model: type[Message]) -> zenoh.Encoding:
        enc = self._encodings.get(model)
        if enc is None:
            enc = self._encodings[model] = zenoh.Encoding(codec.encoding(model))
        return enc


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception:  # already gone with its session: nothing left to release
        log.debug("undeclare of %r failed", entity, exc_info=True)
