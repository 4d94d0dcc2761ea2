"""The correction's state on disk: written atomically, read back at start-up.

The state worth keeping across a restart is each sensor's calibration, last update, closed scans,
reference, counters, trust level per reference, clock epochs and α fit, and each reference's GPS
history and epochs; scans still open are not kept (a graceful stop flushes them first). Every
piece of it is a frozen dataclass or a named tuple of arrays, numbers and enums, written and
read by one codec (`plain`, `from_plain`) that its own field types drive. The document is format 2;
format 1 (one trust level per sensor, before several references) is read too, its level taken
as each reference's.

The file is `{state_dir}/correction-{instance}.json`; it is written to a temporary file beside it,
flushed to disk, and renamed over the old one, so that a crash (even SIGKILL) leaves either the
old snapshot or the new one, never half of one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from errxfer.services.core.calibration import ForgettingState
from errxfer.services.core.correction import SensorState, initial_state
from errxfer.services.core.registration import Fix, GpsHistory
from errxfer.services.core.spatial import AlphaFit, alpha_fit_init
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.plausibility import Epoch, Source
from errxfer.services.correction.scans import SensorRecord

log = logging.getLogger(__name__)
FORMAT = 2
READS = (1, 2)


# one codec for frozen dataclasses and named tuples of arrays, numbers and enums ----------------
def plain(obj: Any) -> Any:
    """A dataclass (or a named tuple) as JSON-able data, its fields by name: arrays and tuples
    as lists, enums as their values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if _named(type(obj)):
        return {k: plain(v) for k, v in zip(obj._fields, obj, strict=True)}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, tuple | list):
        return [plain(v) for v in obj]
    return obj


def _named(cls: Any) -> bool:
    """Whether `cls` is a named tuple (its fields named, `_fields`)."""
    return isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields")


def from_plain(cls: type, data: dict[str, Any]) -> Any:
    """The dataclass (or named tuple) `cls` back from `plain` data, each field rebuilt as its
    type says."""
    hints = typing.get_type_hints(cls)
    return cls(**{k: _value(hints.get(k, Any), v) for k, v in data.items()})


def _value(hint: Any, v: Any) -> Any:
    if v is None:
        return None
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return _value(next(a for a in typing.get_args(hint) if a is not type(None)), v)
    if origin is tuple:
        return tuple(v)
    if isinstance(hint, type) and issubclass(hint, Enum):
        return hint(v)
    if isinstance(hint, type) and (dataclasses.is_dataclass(hint) or _named(hint)):
        return from_plain(hint, v)
    if isinstance(v, list):  # an array (whatever its annotation says)
        a = np.asarray(v)
        return a if a.dtype == np.bool_ else a.astype(np.float64)
    return v


# the engine's state --------------------------------------------------------------------------
def export_state(engine: CorrectionEngine) -> dict[str, Any]:
    """The engine's state worth keeping, as plain data."""
    cal = engine.config.transfer.calibrator
    return {
        "format": FORMAT,
        "calibrator": cal.kind,
        "references": list(engine.config.references),
        "sensors": {
            sid: {
                "calibration": plain(rec.state.calibration),
                "last_update_s": rec.state.last_update_s,
                "channels": rec.channels,
                "closed_through": rec.next_scan - 1,
                "last_reference": rec.last_reference,
                "counters": dict(rec.counters),
                "trust": {ref: plain(level) for ref, level in rec.trust.items()},
                "epochs": plain(rec.source.epochs),
                "alpha_fit": None if rec.alpha_fit is None else plain(rec.alpha_fit),
            }
            for sid, rec in engine.sensors.items()
        },
        "gps": {ref: plain(list(h)) for ref, h in engine.gps.histories.items()},
        "gps_epochs": {ref: plain(s.epochs) for ref, s in engine.gps.sources.items()},
    }


def import_state(engine: CorrectionEngine, doc: dict[str, Any]) -> None:
    """Restore what `export_state` gave; refuse a snapshot of another configuration."""
    config = engine.config
    cal = config.transfer.calibrator
    if doc.get("format") not in READS or doc.get("calibrator") != cal.kind:
        raise ValueError(f"snapshot of calibrator {doc.get('calibrator')!r}, not {cal.kind!r}")
    if sorted(doc.get("references", [])) != sorted(config.references):
        got, wanted = doc.get("references"), list(config.references)
        raise ValueError(f"snapshot of references {got}, not {wanted}")
    template = type(cal.init((2,)))
    for sid, s in doc["sensors"].items():
        state = SensorState(from_plain(template, s["calibration"]), s["last_update_s"])
        trust = s.get("trust")
        if not _finite([s["calibration"], trust]):
            # A state a bug made (a reference over the radar made the bearing variance
            # infinite, before 879092d): kept, it would fail every later plot of the sensor.
            log.warning("snapshot: the calibration of %s is not finite: it starts afresh", sid)
            state, trust = initial_state(config.transfer, channels=s["channels"]), None
        rec = SensorRecord(
            sid,
            state,
            channels=s["channels"],
            closed_through=s["closed_through"],
            last_reference=s["last_reference"],
            source=Source([from_plain(Epoch, e) for e in s.get("epochs", [])]),
        )
        rec.counters.update(s["counters"])
        if doc["format"] == 1:  # one level for the sensor: each reference's
            trust = {} if trust is None else dict.fromkeys(config.references, trust)
        rec.trust = {ref: from_plain(ForgettingState, t) for ref, t in (trust or {}).items()}
        if config.fit_alpha:  # the fit kept (its pair counts are integers), or a new one
            kept = s.get("alpha_fit")
            fit = from_plain(AlphaFit, kept) if kept is not None else None
            rec.alpha_fit = (
                alpha_fit_init(rec.channels, config.transfer.correlation)
                if fit is None
                else dataclasses.replace(fit, pairs=fit.pairs.astype(np.int64))
            )
        engine.sensors[sid] = rec
    kept = [r for r in doc["gps"] if r in config.references or config.auto_references]
    for ref in kept[: config.max_references]:  # an `auto` one's only when still taken
        history = engine.gps.histories.setdefault(ref, GpsHistory(config.gps_history))
        for f in doc["gps"][ref]:
            history.add(from_plain(Fix, f))
    for ref, epochs in doc.get("gps_epochs", {}).items():
        if ref in engine.gps.histories:
            engine.gps.sources[ref] = Source([from_plain(Epoch, e) for e in epochs])


def _finite(data: Any) -> bool:
    """Whether every number in plain data (`plain`'s) is finite."""
    if isinstance(data, dict):
        return all(_finite(v) for v in data.values())
    if isinstance(data, list):
        return all(_finite(v) for v in data)
    return not isinstance(data, float) or math.isfinite(data)


# the file ------------------------------------------------------------------------------------
def path_for(state_dir: Path, instance: str | None) -> Path:
    return state_dir / f"correction-{instance or 'default'}.json"


def save(engine: CorrectionEngine, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(export_state(engine), f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load(engine: CorrectionEngine, path: Path) -> bool:
    """Restore the engine from path if there is a snapshot; False if there is none."""
    if not path.is_file():
        return False
    import_state(engine, json.loads(path.read_text(encoding="utf-8")))
    log.info("restored %d sensors from %s", len(engine.sensors), path)
    return True
