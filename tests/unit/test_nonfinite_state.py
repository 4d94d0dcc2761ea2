"""A sensor state that is not finite (what a bug leaves: before 879092d, one sample of a reference
flying over the radar made the bearing variance infinite) costs that sensor's answer alone, and
a snapshot that holds one is not restored as it is.

Before: the `bias_state` queryable and the metrics raised a ValidationError for every sensor as
soon as one sensor's state was not finite, and a snapshot written then, restored, made every
later plot of the sensor an `internal_error`, across restarts.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from errxfer.services.correction import snapshot
from tests import attacks
from tests.unit.test_fuzz import (
    KEYS,
    PART1,
    PART2,
    PART3,
    answered,
    attacked_service,
    feed_through,
    good_plots,
)


def poisoned(svc, sensor_id: str = "R1") -> None:
    """The sensor's bearing variance made infinite, as the overhead fault made it."""
    rec = svc.engine.sensors[sensor_id]
    cal = rec.state.calibration
    variance = np.array(cal.variance_sum, dtype=float)
    variance[1] = np.inf
    rec.state = dataclasses.replace(
        rec.state, calibration=dataclasses.replace(cal, variance_sum=variance)
    )


def calibrated():
    svc, node = attacked_service()
    feed_through(svc, attacks.interleave(PART1 + PART2, [], KEYS))
    svc.tick(PART2[-1].t_s + 10.0)
    return svc, node


def test_a_state_not_finite_costs_its_own_answer_alone():
    svc, _ = calibrated()
    poisoned(svc)
    states = svc.bias_states()
    assert [s.sensor_id for s in states.values()] == ["R2"]
    assert svc.counters["internal_error"] == 1
    assert set(svc.sensor_readings()) == {"R2"}


def test_a_snapshot_not_finite_restores_the_sensor_afresh(tmp_path):
    svc, _ = calibrated()
    poisoned(svc)
    path = tmp_path / "correction-default.json"
    snapshot.save(svc.engine, path)
    assert "Infinity" in path.read_text()  # what json writes, and reads back
    fresh, node = attacked_service()
    assert snapshot.load(fresh.engine, path)
    states = {s.sensor_id: s for s in fresh.bias_states().values()}
    assert set(states) == {"R1", "R2"}
    assert states["R1"].samples == 0  # afresh
    assert states["R2"].samples == json.loads(path.read_text())["sensors"]["R2"]["calibration"]["n"]
    assert fresh.engine.sensors["R1"].next_scan == svc.engine.sensors["R1"].next_scan
    feed_through(fresh, attacks.interleave(PART3, [], KEYS))
    fresh.tick(PART3[-1].t_s + 10.0)
    after = answered(node)
    assert node.rejections == []
    assert {after[k].status for k in good_plots(PART3)} == {"corrected"}
    assert {s.sensor_id for s in fresh.bias_states().values()} == {"R1", "R2"}
