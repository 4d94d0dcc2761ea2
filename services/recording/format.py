"""The recording file: JSON lines, a header and then one sample a line, in receive order.

    {"errxfer_recording": 1, "root": "errxfer"}
    {"t_s": 1765616400.123456, "key": "errxfer/radar/R1", "encoding": "application/json;...",
     "payload": "{...}"}

`t_s` is the receive time (wall clock, s) of a recorded sample, or the data time of an imported
one; `payload` is the payload as text (every errxfer message is UTF-8 JSON), or `payload_b64`
for bytes that are not UTF-8 (bad input is recorded as it came). Pure: no IO but the file.
"""

from __future__ import annotations

import base64
import json
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

FORMAT = 1
MAX_T_S = 1.0e10  # the messages' times' bound (`TimeS`): a replay paced by a time beyond waits
# a concrete key, as a sample's is: chunks, none empty, none with a wildcard (`*`, `$*`) or
# what zenoh forbids in a key (`?`, `#`); a replayed wildcard would reach every key it matches
CONCRETE_KEY = re.compile(r"[^/*$?#]+(?:/[^/*$?#]+)*")


@dataclass(frozen=True, slots=True)
class Record:
    t_s: float
    key: str
    encoding: str
    payload: bytes


class RecordingError(ValueError):
    """A file that is not a recording, or a line of one that cannot be read."""


def header(root: str) -> str:
    return json.dumps({"errxfer_recording": FORMAT, "root": root})


def to_line(record: Record) -> str:
    line: dict[str, object] = {"t_s": record.t_s, "key": record.key, "encoding": record.encoding}
    try:
        line["payload"] = record.payload.decode("utf-8")
    except UnicodeDecodeError:
        line["payload_b64"] = base64.b64encode(record.payload).decode("ascii")
    return json.dumps(line, ensure_ascii=False)


def from_line(text: str, where: str) -> Record:
    try:
        line = json.loads(text)
        payload = (
            line["payload"].encode("utf-8")
            if "payload" in line
            else base64.b64decode(line["payload_b64"], validate=True)
        )
        t_s = float(line["t_s"])
        if not 0.0 <= t_s <= MAX_T_S:  # (NaN too)
            raise ValueError(f"t_s {t_s} is not a time of 0..{MAX_T_S:g} s")
        key = str(line["key"])
        if not CONCRETE_KEY.fullmatch(key):
            raise ValueError(f"key {key[:100]!r} is not a concrete key")
        return Record(t_s, key, str(line["encoding"]), payload)
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise RecordingError(f"{where}: not a recorded sample ({exc!r})") from None


def write(out: IO[str], root: str, records: Iterable[Record]) -> int:
    """A whole recording; returns the samples written."""
    out.write(header(root) + "\n")
    n = 0
    for record in records:
        out.write(to_line(record) + "\n")
        n += 1
    return n


def read(path: Path) -> tuple[str, Iterator[Record]]:
    """The recording's root and its samples, read lazily (a recording may be large)."""
    f = path.open(encoding="utf-8")
    first = f.readline()
    try:
        head = json.loads(first)
        if head.get("errxfer_recording") != FORMAT:
            raise ValueError(f"format {head.get('errxfer_recording')!r}")
        root = str(head["root"])
        if not CONCRETE_KEY.fullmatch(root):
            raise ValueError(f"root {root[:100]!r} is not a concrete key")
    except (ValueError, KeyError, AttributeError) as exc:
        f.close()
        raise RecordingError(f"{path}:1: not an errxfer recording ({exc})") from None

    def samples() -> Iterator[Record]:
        with f:
            for number, text in enumerate(f, start=2):
                if text.strip():
                    record = from_line(text, where := f"{path}:{number}")
                    if not record.key.startswith(root + "/"):  # (all that the recorder takes)
                        key = record.key[:100]
                        raise RecordingError(
                            f"{where}: not a recorded sample (key {key!r} is"
                            f" not under the recording's root {root!r})"
                        )
                    yield record

    return root, samples()
