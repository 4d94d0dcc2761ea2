"""The correction's state on disk: written atomically, read back at start-up.

The state worth keeping across a restart is each sensor's calibration, last update, closed scans,
reference, counters, trust gate per reference (its level, its run of refusals in progress: a
restart during a spoof must not take the spoofed reference back), clock epochs and α fit, and
each reference's GPS history and epochs; scans still open are not kept (a graceful stop flushes
them first). Every piece of it is a frozen dataclass or a named tuple of arrays, numbers and
enums, written and read by one codec (`plain`, `from_plain`) that its own field types drive. The
document is format 2; format 1 (one trust level per sensor, before several references) is read
too, its level taken as each reference's; a trust level from before it had a trend (a forgotten
mean) is read as a level with no trend.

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

from errxfer.services.core.correction import SensorState, initial_state
from errxfer.services.core.plausibility import Epoch, Source
from errxfer.services.core.registration import Fix, GpsHistory
from errxfer.services.core.spatial import AlphaFit, alpha_fit_init
from errxfer.services.core.trend import TrendState
from errxfer.services.correction.engine import CorrectionEngine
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
                "refused": {ref: list(run) for ref, run in rec.refused.items()},
                "untrusted": dict(rec.untrusted),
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
    if doc.get("format") not in READS:
        raise ValueError(f"snapshot of format {doc.get('format')!r}, not one of {READS}")
    if doc.get("calibrator") != cal.kind:
        raise ValueError(f"snapshot of calibrator {doc.get('calibrator')!r}, not {cal.kind!r}")
    if sorted(doc.get("references", [])) != sorted(config.references):
        got, wanted = doc.get("references"), list(config.references)
        raise ValueError(f"snapshot of references {got}, not {wanted}")
    template = type(cal.init((2,)))
    for sid, s in doc["sensors"].items():
        _check_sensor(sid, s, cal, doc["format"])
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
            source=Source([_epoch(e) for e in s.get("epochs", [])]),
        )
        rec.counters.update(s["counters"])
        if doc["format"] == 1:  # one level for the sensor: each reference's
            trust = {} if trust is None else dict.fromkeys(config.references, trust)
        rec.trust = {ref: _level(t, s["last_update_s"]) for ref, t in (trust or {}).items()}
        if trust is not None:  # a run of refusals goes with the level it is judged by
            rec.refused = {ref: (n, float(t)) for ref, (n, t) in s.get("refused", {}).items()}
            rec.untrusted = dict(s.get("untrusted", {}))
        if config.fit_alpha:  # the fit kept (its pair counts are integers), or a new one
            kept = s.get("alpha_fit")
            fit = from_plain(AlphaFit, kept) if kept is not None else None
            rec.alpha_fit = (
                alpha_fit_init(rec.channels, config.transfer.correlation)
                if fit is None
                else dataclasses.replace(fit, pairs=fit.pairs.astype(np.int64))
            )
        engine.adopt(rec)
    kept = [r for r in doc["gps"] if r in config.references or config.auto_references]
    for ref in kept[: config.max_references]:  # an `auto` one's only when still taken
        history = engine.gps.histories.setdefault(ref, GpsHistory(config.gps_history))
        for f in doc["gps"][ref]:
            history.add(from_plain(Fix, f))
    for ref, epochs in doc.get("gps_epochs", {}).items():
        if ref in engine.gps.histories:
            engine.gps.sources[ref] = Source([_epoch(e) for e in epochs])


def _epoch(data: dict[str, Any]) -> Epoch:
    """A clock epoch; one of a snapshot before `scan_t_s` takes its latest data time for it (its
    periods were measured from that)."""
    return from_plain(Epoch, {"scan_t_s": data["t_s"], **data})


def _check_sensor(sid: str, s: dict[str, Any], cal: Any, fmt: int) -> None:
    """A sensor's entry as `export_state` writes it, or ValueError: 2 or 3 channels, a
    calibration of the shapes a new one of the calibrator `cal` has with those channels, whole
    numbers where they are counted. A hand-edited value that is not would otherwise be taken,
    and fail every later plot of the sensor."""
    channels = s.get("channels")
    if channels not in (2, 3):
        raise ValueError(f"sensor {sid}: channels {channels!r}, not 2 or 3")
    if not _same_shape(s.get("calibration"), plain(cal.init((channels,)))):
        raise ValueError(f"sensor {sid}: a calibration not of {s['channels']} channels' shapes")
    through = s.get("closed_through")
    if type(through) is not int or not -1 <= through < 2**62:
        raise ValueError(f"sensor {sid}: closed_through {through!r}, not a scan number")
    counters = s.get("counters")
    if not isinstance(counters, dict) or any(
        type(n) is not int or n < 0 for n in counters.values()
    ):
        raise ValueError(f"sensor {sid}: counters not whole numbers")
    last = s.get("last_update_s")
    if last is not None and not isinstance(last, int | float):
        raise ValueError(f"sensor {sid}: last_update_s {last!r}, not a time")
    _check_trust(sid, s, channels, fmt)


def _check_trust(sid: str, s: dict[str, Any], channels: int, fmt: int) -> None:
    """The trust gate's state as `export_state` writes it, or ValueError: each level of the
    sensor's channels (`TrendState`'s shapes), each run of refusals a count >= 1 and the time it
    began, each new reference's refusals a count >= 1 (format 1: one level, the sensor's). A
    level or a run that is not would make the gate judge every later sample of the reference
    by it."""
    trust, refused, untrusted = s.get("trust"), s.get("refused", {}), s.get("untrusted", {})
    if trust is not None and not isinstance(trust, dict):
        raise ValueError(f"sensor {sid}: trust levels not by reference")
    level = plain(TrendState.empty(channels))
    levels = {} if trust is None else {"": trust} if fmt == 1 else trust
    for ref, t in levels.items():
        # (a forgotten mean's, from before the level had a trend, is read as it was)
        if not isinstance(t, dict) or ("weight_sum" not in t and not _same_shape(t, level)):
            raise ValueError(
                f"sensor {sid}: reference {ref}'s trust level not of {channels} channels"
            )
    if not isinstance(refused, dict) or not all(
        isinstance(run, list)
        and len(run) == 2
        and _count(run[0])
        and _number(run[1])
        and math.isfinite(run[1])
        for run in refused.values()
    ):
        raise ValueError(f"sensor {sid}: runs of refusals not [count, since t_s]")
    if not isinstance(untrusted, dict) or not all(_count(n) for n in untrusted.values()):
        raise ValueError(f"sensor {sid}: refusals of new references not counts")


def _count(v: Any) -> bool:
    return type(v) is int and 1 <= v < 2**62


def _same_shape(got: Any, want: Any) -> bool:
    """Whether plain data `got` has the structure of `want`: the same keys, lists of the same
    lengths, numbers where numbers are (a null where either is, the value not judged)."""
    if isinstance(want, dict):
        return (
            isinstance(got, dict)
            and got.keys() == want.keys()
            and all(_same_shape(got[k], want[k]) for k in want)
        )
    if isinstance(want, list):
        return (
            isinstance(got, list)
            and len(got) == len(want)
            and all(_same_shape(g, w) for g, w in zip(got, want, strict=True))
        )
    if got is None or want is None:
        return True
    if _number(want):
        return _number(got)
    return type(got) is type(want)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _level(data: dict[str, Any], last_update_s: float | None) -> TrendState:
    """A reference's trust level (`TrendState`); a snapshot from before the level had a trend
    holds the forgotten mean (A, B, m: `ForgettingState`), read as a level with no trend."""
    if "weight_sum" not in data:
        return from_plain(TrendState, data)
    weight_sum = np.asarray(data["weight_sum"], dtype=np.float64).reshape(-1)
    return TrendState.constant(
        0.0 if last_update_s is None else last_update_s,
        float(weight_sum[0]) if weight_sum.size else 0.0,
        np.asarray(data["variance_sum"], dtype=np.float64),
        np.asarray(data["mean"], dtype=np.float64),
        int(data["n"]),
    )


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
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(doc, dict):
            raise ValueError("not a JSON object")
        import_state(engine, doc)
    except (OSError, ValueError, TypeError, KeyError, AttributeError, IndexError) as exc:
        # (a file cut short, corrupt, of another version or configuration, edited by hand):
        # refused whole, the service not started on half of it, in one line that says so
        engine.sensors.clear()
        raise ValueError(
            f"the snapshot {path} cannot be restored: {exc!r}; move it away to start afresh"
        ) from exc
    log.info("restored %d sensors from %s", len(engine.sensors), path)
    return True
