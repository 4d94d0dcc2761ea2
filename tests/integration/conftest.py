"""Real zenoh on 127.0.0.1: a router on a free port, services in threads, an observer session.

Every session here has multicast scouting off and explicit tcp/127.0.0.1 endpoints (BusSettings
does both). Waits are on events with time-outs.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

import pytest

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.services.bus.inbox import Inbox, Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.demo import free_endpoint

TIMEOUT_S = 30.0


def wait_listening(endpoint: str, timeout_s: float = TIMEOUT_S) -> None:
    """Wait until something accepts TCP connections at `endpoint` (tcp/HOST:PORT), as a router
    started in another process does once it is up (its start-up takes seconds on a busy machine,
    longer than a client's short connect time-out)."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection((host, int(port)), timeout=0.5).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise AssertionError(f"nothing listens at {endpoint} after {timeout_s} s") from None
            time.sleep(0.05)


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = free_endpoint()
    with Node(BusSettings(mode="router", listen=[endpoint], connect=[]), "router", "test") as node:
        node.declare_alive()
        yield endpoint


@pytest.fixture
def client(router: str) -> BusSettings:
    return BusSettings(mode="client", connect=[router])


@contextmanager
def running(*services: Service) -> Iterator[None]:
    """Run services in threads until the block ends; each is ready (subscribed) on entry."""
    stop = threading.Event()
    threads = []
    try:
        for service in services:
            ready = threading.Event()
            thread = threading.Thread(target=service.run, args=(stop, ready), daemon=True)
            thread.start()
            threads.append(thread)
            assert ready.wait(TIMEOUT_S), f"{service.name} did not start"
        yield
    finally:
        stop.set()
        for thread in threads:
            thread.join(TIMEOUT_S)
            assert not thread.is_alive(), "a service did not stop"


class Observer:
    """An independent session that records everything on some key expressions."""

    def __init__(self, node: Node, *key_exprs: str) -> None:
        self.node = node
        self.samples: list[Received] = []
        self._cond = threading.Condition()
        inbox = _Tap(self)
        for k in key_exprs:
            node.subscribe(k, inbox)

    def add(self, item: Received) -> None:
        with self._cond:
            self.samples.append(item)
            self._cond.notify_all()

    def wait_for(
        self, predicate: Callable[[list[Received]], bool], timeout_s: float = TIMEOUT_S
    ) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.samples), timeout_s)

    def on(self, key_prefix: str) -> list[Received]:
        with self._cond:
            return [s for s in self.samples if s.key.startswith(key_prefix)]

    def messages(self, key_prefix: str, keys: Keys) -> list:
        return [codec.decode(keys.schema(s.key), s.payload) for s in self.on(key_prefix)]  # type: ignore[arg-type]


class _Tap(Inbox):
    def __init__(self, observer: Observer) -> None:
        super().__init__(1, "ring")
        self.observer = observer

    def put_many(self, items: Iterable[Received]) -> None:  # (`put` comes here too)
        for item in items:
            self.observer.add(item)


@pytest.fixture
def observe(client: BusSettings) -> Iterator[Callable[..., Observer]]:
    nodes: list[Node] = []

    def make(*key_exprs: str) -> Observer:
        node = Node(client, "observer").__enter__()
        nodes.append(node)
        return Observer(node, *key_exprs)

    yield make
    for node in nodes:
        node.close()
