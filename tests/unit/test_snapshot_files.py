"""A state snapshot (`--state-dir`) that is not one `snapshot.save` wrote: cut short, corrupt,
of another format, or edited by hand with values out of range. Refused whole at start-up, in
one error that names the file and says what to do; before, a file cut short ended start-up
with a bare JSONDecodeError, and a hand-edited `closed_through`, `channels` or calibration was
taken, and every later plot of its sensor failed as `internal_error`. Every calibrator's own
snapshot, after a real stream, is still restored."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from errxfer.schemas import GpsFix, RadarPlot
from errxfer.schemas.scenario import (
    BiasModelCalibrator,
    CumulativeCalibrator,
    ForgettingCalibrator,
    KalmanCalibrator,
    WindowCalibrator,
)
from errxfer.services.correction import snapshot
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from tests.unit.test_correction_engine import SCENARIO, run_engine

MESSAGES = [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]


def saved(tmp_path: Path, settings: CorrectionSettings | None = None) -> tuple[Path, Any]:
    engine, _ = run_engine(SCENARIO, MESSAGES, settings)
    path = tmp_path / "correction-default.json"
    snapshot.save(engine, path)
    return path, json.loads(path.read_text())


def fresh() -> CorrectionEngine:
    return CorrectionEngine(CorrectionSettings.from_scenario(SCENARIO).engine_config())


@pytest.mark.parametrize(
    "calibrator",
    [
        CumulativeCalibrator(),
        WindowCalibrator(length=5),
        ForgettingCalibrator(),
        KalmanCalibrator(),
        BiasModelCalibrator(),
    ],
    ids=lambda c: c.kind,
)
def test_every_calibrators_own_snapshot_is_restored(tmp_path, calibrator):
    settings = CorrectionSettings.from_scenario(SCENARIO, calibrator=calibrator)
    path, doc = saved(tmp_path, settings)
    engine = CorrectionEngine(settings.engine_config())
    assert snapshot.load(engine, path)
    assert snapshot.export_state(engine) == doc


def edited(doc: dict[str, Any], **sensor: object) -> str:
    (sid,) = doc["sensors"]
    return json.dumps({**doc, "sensors": {sid: {**doc["sensors"][sid], **sensor}}})


CASES = {
    "cut short": lambda text, doc: text[: len(text) // 2],
    "empty": lambda text, doc: "",
    "binary": lambda text, doc: "\x00\x7f\x01 not json",
    "a list": lambda text, doc: "[]",
    "format 99": lambda text, doc: json.dumps({**doc, "format": 99}),
    "no gps": lambda text, doc: json.dumps({k: v for k, v in doc.items() if k != "gps"}),
    "closed_through a string": lambda text, doc: edited(doc, closed_through="12"),
    "closed_through 1e30": lambda text, doc: edited(doc, closed_through=10**30),
    "closed_through -5": lambda text, doc: edited(doc, closed_through=-5),
    "7 channels": lambda text, doc: edited(doc, channels=7),
    "a calibration cut short": lambda text, doc: edited(
        doc, calibration={k: [1.0] for k in next(iter(doc["sensors"].values()))["calibration"]}
    ),
    "a count of 1.5": lambda text, doc: edited(doc, counters={"plots": 1.5}),
    "a time in words": lambda text, doc: edited(doc, last_update_s="noon"),
    "a trust level cut short": lambda text, doc: edited(
        doc, trust={"T1": {"t_s": 0.0, "moments": [1.0], "sums": [[0.0]], "noise": [[0.0]], "n": 1}}
    ),
    "a run of refusals in words": lambda text, doc: edited(doc, refused={"T1": ["3", 40.0]}),
    "a run of refusals since never": lambda text, doc: edited(doc, refused={"T1": [3, None]}),
    "a new reference refused 0 times": lambda text, doc: edited(doc, untrusted={"T1": 0}),
}


@pytest.mark.parametrize("case", CASES)
def test_a_snapshot_not_as_written_is_refused_in_one_line(tmp_path, case):
    path, doc = saved(tmp_path)
    path.write_text(CASES[case](path.read_text(), doc))
    engine = fresh()
    with pytest.raises(ValueError, match="move it away to start afresh") as refused:
        snapshot.load(engine, path)
    assert str(path) in str(refused.value)
    assert not engine.sensors  # nothing of it taken


def test_an_unreadable_snapshot_is_refused_in_one_line(tmp_path):
    path, _ = saved(tmp_path)
    path.unlink()
    path.mkdir()  # (a directory where the file is: is_file() is False, nothing to restore)
    assert not snapshot.load(fresh(), path)
    path.rmdir()
    path.write_bytes(b"\xff\xfe\x00")  # not UTF-8
    with pytest.raises(ValueError, match="move it away"):
        snapshot.load(fresh(), path)
