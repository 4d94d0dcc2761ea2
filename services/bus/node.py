"""A service's presence on the bus: one session, its liveliness token, publishers, subscriptions,
queryables, the rejections it answers bad input with, and the losses it announces.

What bad input makes a node say is bounded (`services.bus.ratelimit`): per reason, the first
LOG_BURST log lines in each LOG_INTERVAL_S seconds, then one summary line with the count; per key
and reason, the first REJECTION_BURST Rejections in each REJECTION_INTERVAL_S seconds, then one
Rejection carrying the count of those `suppressed`. Every loss is announced as a `Loss` on
missed/{service} (`lost`, published by `flush`, which the service loop calls), at most one per
cause, key and source each FLUSH_S seconds.

Use it as a context manager: everything it declared is undeclared and the session closed on exit,
so no process hangs at exit with a callback subscriber left open.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import zenoh
import zenoh.ext as zx

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import Loss, LossCause, Message, Rejection
from errxfer.services.bus import clock
from errxfer.services.bus.inbox import Inbox, Received
from errxfer.services.bus.metrics import Metrics
from errxfer.services.bus.ratelimit import Bounded
from errxfer.services.bus.session import open_session
from errxfer.services.bus.settings import BusError, BusSettings

log = logging.getLogger(__name__)
#: Each long-running service's start-up line (`announce`), at INFO: shown by default
#: (`services.cli.logs`).
startup = logging.getLogger("errxfer.startup")

PUBLISHER_CACHE = 256
BATCH_KINDS = frozenset({"radar_scan", "corrected_scan"})  # one sample holds a whole scan
LOG_BURST, LOG_INTERVAL_S = 5, 10.0  # log lines per reason per interval, then a summary
REJECTION_BURST, REJECTION_INTERVAL_S = 5, 1.0  # Rejections per key and reason per interval
FLUSH_S = 0.25  # how often summaries and losses go out
SOURCES = 4096  # publishers whose key a node remembers (to name the key of a gap)
CHANNEL = 16_384  # samples zenoh holds per subscription for its drain thread (then the link waits)
HISTORY_TIMEOUT_S = 10.0  # longest a starting subscriber waits for the publishers' caches
HISTORY_POLL_S = 0.001  # how often the drain looks for replies and samples while it waits
DRAIN_BATCH = 256  # samples a drain moves into the inbox at once, at most (Service.batch_max)


@dataclass(frozen=True, slots=True)
class _Refusal:
    """What a Rejection says of one sample (its payload's start, not the payload: memory)."""

    key: str
    reason: str
    detail: str
    payload_prefix: str
    payload_bytes: int
    t_recv: float

    def rejection(self, service: str, suppressed: int) -> Rejection:
        return Rejection(
            service=service,
            key=self.key[:1000],
            reason=self.reason,
            detail=self.detail[:2000],
            payload_prefix=self.payload_prefix,
            payload_bytes=self.payload_bytes,
            t_s=clock.wall(self.t_recv),
            suppressed=suppressed,
        )


class Node:
    """One service instance on the bus, e.g. Node(settings, "correction")."""

    def __init__(
        self,
        settings: BusSettings,
        service: str,
        instance: str | None = None,
        counters: Counter[str] | None = None,
        outputs: Literal["block", "drop"] = "block",
        metrics: Metrics | None = None,
        serve_metrics: bool = False,
    ) -> None:
        """`metrics`: the service's (the node's counters and inboxes, unless given);
        `serve_metrics`: serve them on `metrics_port` (a long-running service; never a one-shot
        command such as `errxfer alive`, which shares the environment's settings)."""
        self.settings = settings
        self.keys = Keys(settings.root)
        self.service = service
        self.instance = instance or uuid.uuid4().hex[:8]
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        # key -> (Publisher or AdvancedPublisher, its counter, the encoding it was declared with)
        self._publishers: OrderedDict[str, tuple[Any, str, str]] = OrderedDict()
        self._encodings: dict[type[Message], zenoh.Encoding] = {}
        self._raw_encodings: dict[str, zenoh.Encoding] = {}
        self._lock = threading.Lock()
        self._congestion = (
            zenoh.CongestionControl.BLOCK if outputs == "block" else zenoh.CongestionControl.DROP
        )
        self._logs: Bounded[str, None] = Bounded(LOG_BURST, LOG_INTERVAL_S, "other")
        self._rejections: Bounded[tuple[str, str], _Refusal] = Bounded(
            REJECTION_BURST, REJECTION_INTERVAL_S, ("other", "other")
        )
        self._next_log_check = 0.0
        self._next_flush = 0.0
        self._inboxes: list[Inbox] = []
        self._drains: list[threading.Thread] = []
        self._sources: dict[str, str] = {}  # publisher id -> the key its samples came on
        # (cause, key, source) -> samples, and the scan ranges, waiting for `flush`
        self._losses: Counter[tuple[LossCause, str, str | None]] = Counter()
        self._scan_losses: list[tuple[str, int, int]] = []
        self.metrics = metrics or Metrics(
            lambda: dict(self.counters), lambda: sum(len(i) for i in self._inboxes)
        )
        self._serve_metrics = serve_metrics
        self.metrics_url: str | None = None

    # lifetime -------------------------------------------------------------------------------
    def __enter__(self) -> Node:
        port = self.settings.metrics_port
        if self._serve_metrics and port is not None:
            self.metrics_url = self.metrics.serve(self.settings.metrics_host, port)
        try:
            self._session = open_session(self.settings)
        except BaseException:
            self.metrics.close()
            raise
        return self

    def announce(self, serves: str) -> None:
        """The start-up line: who this is, what it joined (mode, endpoints), where its metrics
        are, and what it serves."""
        s = self.settings
        joined = f"{s.mode}, connect {', '.join(s.connect) or '-'}"
        if s.listen:
            joined += f", listen {', '.join(s.listen)}"
        if s.zenoh_config is not None:
            joined += f", config {s.zenoh_config}"
        metrics = f"; metrics {self.metrics_url}" if self.metrics_url else ""
        startup.info(
            "errxfer %s %s: %s, root %s%s; %s",
            self.service,
            self.instance,
            joined,
            s.root,
            metrics,
            serves,
            extra={"service": self.service, "instance": self.instance},
        )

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
        """Wait until a service of each name is alive; BusError if one is not in time."""
        for name in names:
            if not self.wait_alive(self.keys.alive(name), 1, timeout_s):
                raise BusError(f"no {name} service came alive within {timeout_s:g} s")

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self.metrics.close()
        if self._session is None:
            return
        for pub, *_ in self._publishers.values():
            _undeclare(pub)
        self._publishers.clear()
        for entity in reversed(self._declared):
            _undeclare(entity)
        self._declared.clear()
        for drain in self._drains:
            drain.join(5.0)
        self._drains.clear()
        self._session.close()
        self._session = None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the node is not open: use it as a context manager")
        return self._session

    # receiving -------------------------------------------------------------------------------
    def subscribe(self, key_expr: str, inbox: Inbox) -> None:
        """Samples on key_expr go, raw, into the inbox, and nothing else happens to them here.

        Zenoh calls a subscriber's Python callback on the thread that reads the link, one sample
        after another whatever the key, and each call must take the GIL from the service's own
        thread: under a flood the link is then read a few thousand samples a second, and every
        key's samples queue in the transport behind the flood's. So zenoh puts the samples in
        its own channel (no Python on its thread), and a drain thread per subscription moves
        whatever has arrived, in one go, into the inbox, which never waits (it sheds, per key,
        and `flush` announces what it shed).

        With `recovery`, a starting subscriber catches up (`history_s`): it asks every
        publisher's cache on key_expr once, and the samples that arrive meanwhile wait until the
        caches have answered; then each publisher's cached samples go in, in their order, and
        the stream after them, a sample already in (by its publisher's sequence number) not
        again (`_drain`). This is our query, not zenoh's `history`: in zenoh-ext (1.10) a sample
        that arrived while the history was being fetched made the subscriber ask that
        publisher again, and one that came between the end of the first query and the end of
        that one went out first, the history before it dropped as duplicates, without a `Miss`
        (a correction restarted mid-stream lost its backlog about one start in fifteen). Gaps
        after a publisher's first sample are zenoh's to recover (heartbeats), or announce."""
        if inbox not in self._inboxes:
            self._inboxes.append(inbox)
        channel: zenoh.handlers.FifoChannel[zenoh.Sample] = zenoh.handlers.FifoChannel(CHANNEL)
        history: Any = None
        if not self.settings.recovery:
            sub: Any = self.session.declare_subscriber(key_expr, channel)
        else:
            sub = zx.declare_advanced_subscriber(
                self.session,
                key_expr,
                channel,
                recovery=zx.RecoveryConfig(heartbeat=True, periodic_queries=None),
                subscriber_detection=True,
            )
            self._declared.append(
                sub.sample_miss_listener(lambda miss: self._on_miss(miss, key_expr))
            )
            if self.settings.history_s > 0:  # asked once subscribed: no sample falls between
                history = self.session.get(
                    f"{key_expr}/@adv/**?_time=[now(-{self.settings.history_s:g}s)..]",
                    zenoh.handlers.FifoChannel(CHANNEL),
                    target=zenoh.QueryTarget.ALL,
                    consolidation=zenoh.ConsolidationMode.NONE,
                    accept_replies=zenoh.ReplyKeyExpr.ANY,
                    timeout=HISTORY_TIMEOUT_S,
                )
        self._declared.append(sub)
        drain = threading.Thread(
            target=self._drain,
            args=(sub.handler, inbox, history),
            name=f"drain {key_expr}",
            daemon=True,
        )
        drain.start()
        self._drains.append(drain)

    def _drain(self, channel: Any, inbox: Inbox, history: Any) -> None:
        """Until the subscriber is undeclared: the history first (`_catch_up`), then wait for a
        sample and move all that are there (up to DRAIN_BATCH) into the inbox at once: one hold
        of its lock and one wake-up of the loop for them all."""
        last: dict[str, int] = {}  # publisher id -> sequence number of its latest sample in
        try:
            if history is not None:
                self._catch_up(channel, history, inbox, last)
            while True:
                samples = [channel.recv()]
                while len(samples) < DRAIN_BATCH:
                    sample = channel.try_recv()
                    if sample is None:
                        break
                    samples.append(sample)
                inbox.put_many(self._received(samples, last))
        except zenoh.ZError:  # the channel is closed: its subscriber is gone
            return

    def _catch_up(self, channel: Any, history: Any, inbox: Inbox, last: dict[str, int]) -> None:
        """Until every cache has answered (or HISTORY_TIMEOUT_S), the samples that arrive wait
        (moved out of zenoh's channel, which must not fill: the replies come on the same link);
        then the cached samples, each publisher's in its order, and those that waited."""
        cached: list[zenoh.Sample] = []
        waiting: list[zenoh.Sample] = []
        answered = False
        while not answered:
            try:
                reply = history.try_recv()
                while reply is not None:
                    if reply.ok is not None:
                        cached.append(reply.ok)
                    reply = history.try_recv()
            except zenoh.ZError:  # the query is over
                answered = True
            _take_all(channel, waiting)
            if not answered:
                time.sleep(HISTORY_POLL_S)
        cached.sort(key=_in_order)
        inbox.put_many(self._received([*cached, *waiting], last))

    def _received(self, samples: list[zenoh.Sample], last: dict[str, int]) -> list[Received]:
        """The samples as they go into the inbox, received now, but a sample whose publisher's
        sample of that sequence number (or a later one) is in already: history and stream
        overlap."""
        now = clock.now()
        sources = self._sources
        out = []
        for sample in samples:
            key = str(sample.key_expr)
            info = sample.source_info
            if info is not None:  # the publisher's id: to drop a repeat, and to name a gap's key
                source, sn = str(info.source_id), info.source_sn
                if sn <= last.get(source, -1):
                    continue
                if len(last) >= SOURCES:
                    last.clear()
                last[source] = sn
                if len(sources) >= SOURCES:
                    sources.clear()
                sources[source] = key
            out.append(Received(key, sample.payload.to_bytes(), str(sample.encoding), now))
        return out

    def _on_miss(self, miss: zx.Miss, key_expr: str) -> None:
        """A gap that recovery could not fill: counted, logged and announced, never silent."""
        self.counters["missed"] += miss.nb
        source = str(miss.source)
        key = self._sources.get(source, key_expr)
        self.say(
            "missed",
            logging.WARNING,
            "%s missed %d samples on %s",
            self.service,
            miss.nb,
            key,
            cause="unrecovered",
            key=key,
        )
        self.lost("unrecovered", key, miss.nb, source=source)

    # losses, and what bad input makes a node say ---------------------------------------------
    def lost(self, cause: LossCause, key: str, samples: int, source: str | None = None) -> None:
        """Announce (at the next `flush`) samples lost for good on key. Any thread."""
        with self._lock:
            self._losses[(cause, key, source)] += samples

    def lost_scans(self, key: str, first_scan: int, last_scan: int) -> None:
        """Announce (at the next `flush`) scans first..last of key's sensor, never seen."""
        with self._lock:
            self._scan_losses.append((key, first_scan, last_scan))

    def say(
        self,
        topic: str,
        level: int,
        msg: str,
        *args: object,
        exc_info: bool = False,
        **fields: object,
    ) -> None:
        """Log, at a bounded rate per topic (e.g. a rejection reason); the rest are counted and
        summarised in one line when the interval ends. `fields` go on the record (a JSON log
        line's keys: `reason`, `key`)."""
        now = clock.now()
        self._log_summaries(now)
        if self._logs.allow(topic, now):
            log.log(level, msg, *args, exc_info=exc_info, extra={"service": self.service, **fields})

    def _log_summaries(self, now: float) -> None:
        if now < self._next_log_check:
            return
        self._next_log_check = now + FLUSH_S
        for summary in self._logs.closed(now):
            log.warning(
                "%s: %d more %s messages in %g s, not logged",
                self.service,
                summary.suppressed,
                summary.key,
                LOG_INTERVAL_S,
                extra={
                    "service": self.service,
                    "topic": summary.key,
                    "suppressed": summary.suppressed,
                },
            )

    def flush(self) -> None:
        """Publish what is due (every FLUSH_S seconds): the losses found, what the inboxes shed,
        the Rejections held back (one per key and reason, with their count), log summaries.
        Called by the service loop; publishes on the calling thread."""
        now = clock.now()
        if now < self._next_flush:
            return
        self._next_flush = now + FLUSH_S
        for inbox in self._inboxes:
            for key, n in inbox.take_shed().items():
                self.counters["shed"] += n
                self.say(
                    "shed",
                    logging.WARNING,
                    "%s shed %d samples of %s",
                    self.service,
                    n,
                    key,
                    cause="shed",
                    key=key,
                )
                self.lost("shed", key, n)
        with self._lock:
            losses, self._losses = self._losses, Counter()
            scans, self._scan_losses = self._scan_losses, []
        where = self.keys.missed(self.service)
        for (cause, key, source), n in losses.items():
            self.publish(where, self._loss(cause, key, n, now, source=source))
        for key, first, last in scans:
            loss = self._loss("scans_skipped", key, last - first + 1, now, first, last)
            self.publish(where, loss)
        for summary in self._rejections.closed(now):
            if summary.last is not None:  # the last held back stands for the others
                rejection = summary.last.rejection(self.service, summary.suppressed - 1)
                self.publish(self.keys.rejected(self.service), rejection)
        self._log_summaries(now)

    def _loss(
        self,
        cause: LossCause,
        key: str,
        samples: int,
        now: float,
        first_scan: int | None = None,
        last_scan: int | None = None,
        source: str | None = None,
    ) -> Loss:
        self.counters[f"announced.{cause}"] += samples
        return Loss(
            service=self.service,
            instance=self.instance,
            cause=cause,
            key=key[:1000],
            samples=samples,
            first_scan=first_scan,
            last_scan=last_scan,
            source=source,
            t_s=clock.wall(now),
        )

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
                    Received(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), clock.now())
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
        pub, counter, _ = self._publisher(key, self._encoding(type(message)))
        pub.put(codec.encode(message))
        self.counters[counter] += 1

    def publish_raw(self, key: str, payload: bytes, encoding: str) -> None:
        """Put a payload as it is (a recording's, one encoded already), with its encoding."""
        self.publish_many(key, [payload], encoding)

    def publish_many(self, key: str, payloads: Iterable[bytes], encoding: str) -> None:
        """Put payloads as they are, in turn, on one key, with their encoding: one look-up of
        the key's publisher for all (a scan's corrected plots, one message each). The encoding
        goes with each put only when it is not the one the publisher was declared with (a
        quarter of a put's cost on the caller's thread)."""
        enc = self._raw_encodings.get(encoding)
        if enc is None:
            if len(self._raw_encodings) >= PUBLISHER_CACHE:
                self._raw_encodings.clear()
            enc = self._raw_encodings[encoding] = zenoh.Encoding(encoding)
        pub, counter, declared = self._publisher(key, enc)
        other = {} if encoding == declared else {"encoding": enc}
        n = 0
        for payload in payloads:
            pub.put(payload, **other)
            n += 1
        self.counters[counter] += n

    def _publisher(self, key: str, encoding: zenoh.Encoding) -> tuple[Any, str, str]:
        """The key's publisher, declared on first use with `encoding` (the least recently used
        go first), the counter of what it publishes, and the encoding it was declared with."""
        with self._lock:
            entry = self._publishers.get(key)
            if entry is None:
                parsed = self.keys.parse(key)
                counter = f"published.{parsed.kind if parsed else key}"
                pub = self._declare_publisher(key, encoding)
                entry = self._publishers[key] = (pub, counter, str(encoding))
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

    def reject(self, received: Received, reason: str, detail: str, exc_info: bool = False) -> None:
        """Count, log and publish a Rejection of one received sample on rejected/{service}; the
        log and the Rejections at a bounded rate (`exc_info`: with the traceback being handled)."""
        self.counters[f"rejected.{reason}"] += 1
        self.counters["rejected"] += 1
        self.say(
            reason,
            logging.WARNING,
            "%s rejected a sample on %s: %s: %s",
            self.service,
            received.key,
            reason,
            detail,
            exc_info=exc_info,
            reason=reason,
            key=received.key,
        )
        refusal = _Refusal(
            received.key,
            reason,
            detail,
            codec.prefix(received.payload),
            len(received.payload),
            received.t_recv,
        )
        if self._rejections.allow((received.key, reason), clock.now(), refusal):
            self.publish(self.keys.rejected(self.service), refusal.rejection(self.service, 0))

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


def _take_all(channel: Any, into: list[zenoh.Sample]) -> None:
    """Move what zenoh's channel holds now into a list (ZError once its subscriber is gone)."""
    sample = channel.try_recv()
    while sample is not None:
        into.append(sample)
        sample = channel.try_recv()


def _in_order(sample: zenoh.Sample) -> tuple[str, int]:
    """A cached sample's place: by publisher, then its sequence number."""
    info = sample.source_info
    return ("", 0) if info is None else (str(info.source_id), info.source_sn)
