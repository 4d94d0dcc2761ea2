"""`errxfer tail`: live messages under a key expression, one JSON line each, as they come.

Each line is `{"key", "encoding", "t_recv", "payload"}`: the payload decoded as JSON when it is
JSON, an Arrow scan as its columnar JSON, else shown as it came (text, undecodable bytes
replaced). A ring inbox keeps the bus from
waiting on a slow terminal: what printing could not keep up with is dropped and counted.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from typing import IO

from errxfer.schemas import codec, columns
from errxfer.services.bus.inbox import Inbox, Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings


@dataclass(frozen=True)
class TailResult:
    shown: int
    dropped: int


def line(item: Received) -> str:
    """One received sample as a JSON line."""
    payload: object
    if item.encoding == columns.ARROW_ENCODING:
        payload = _arrow(item.payload)
    else:
        text = item.payload.decode("utf-8", errors="replace")
        try:
            payload = json.loads(text)
        except ValueError:  # not JSON: shown as it came
            payload = text
    return json.dumps(
        {"key": item.key, "encoding": item.encoding, "t_recv": item.t_recv, "payload": payload}
    )


def _arrow(payload: bytes) -> object:
    """An Arrow scan as its columnar JSON (the rows its checks refuse left out)."""
    for model in columns.COLUMNAR:
        try:
            return json.loads(columns.encode_json(columns.decode_arrow(model, payload)))
        except codec.DecodeError:
            continue
    return payload.decode("utf-8", errors="replace")


def tail(
    bus: BusSettings,
    key: str,
    out: IO[str],
    stop: threading.Event,
    count: int | None = None,
    capacity: int = 10_000,
) -> TailResult:
    """Writes the samples on `{root}/{key}` to `out` until `stop` is set or `count` are shown."""
    inbox = Inbox(capacity, "ring")
    shown = 0
    with Node(bus, "tail") as node:
        node.subscribe(f"{bus.root}/{key}", inbox)
        while not stop.is_set() and (count is None or shown < count):
            item = inbox.get(0.2)
            if item is None:
                continue
            out.write(line(item) + "\n")
            out.flush()
            shown += 1
    return TailResult(shown, inbox.dropped)
