"""The correction's sensor table under a flood of made-up sensor ids: its cost follows the
active sensors, a new radar is taken after (and during) the flood, a calibrated sensor stays."""

from __future__ import annotations

import dataclasses
import time

import pytest

from errxfer.schemas.codec import Refused
from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.services.correction import snapshot
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings

T0 = 1000.0


def _engine(**overrides: object) -> CorrectionEngine:
    config = CorrectionSettings(references=["T1"], max_clock_skew_s=None).engine_config()
    return CorrectionEngine(dataclasses.replace(config, **overrides))  # type: ignore[arg-type]


def _plot(sensor: str, scan: int, t_s: float, target: str | None = None) -> RadarPlot:
    return RadarPlot(
        sensor_id=sensor,
        scan=scan,
        plot_id=0,
        t_s=t_s,
        target_id=target,
        range_m=10_000.0,
        bearing_rad=0.1,
        sigma_range_m=20.0,
        sigma_bearing_rad=2e-4,
    )


def _calibrate(engine: CorrectionEngine, sensor: str, t_s: float) -> None:
    """One scan of `sensor` with T1's plot and its GPS: the sensor is calibrated."""
    x, y = 10_000.0 * 0.995004165, 10_000.0 * 0.0998334166
    for dt in (-0.5, 0.0, 0.5):
        engine.take_gps(GpsFix(target_id="T1", t_s=t_s + dt, x_m=x, y_m=y, sigma_m=1.0), t_s)
    engine.take_plot(_plot(sensor, 0, t_s, "T1"), t_s)
    engine.settle(t_s + 2.0)
    assert engine.bias_state(sensor).counters["references"] == 1


def _flood(engine: CorrectionEngine, n: int, t_s: float) -> None:
    for i in range(n):
        engine.take_plot(_plot(f"junk{i}", 0, t_s), t_s + i * 1e-5)


def test_a_flood_of_made_up_ids_leaves_the_table_and_a_new_radar_is_taken(caplog):
    """1,000 made-up ids at a cap of 1,001 beside a calibrated R1: new radars, R9..R13, are
    taken at once (the never calibrated one idle longest leaves for each; before,
    `too_many_sensors` until the state was cleared), every made-up one leaves `evict_after_s`
    after its plot (said in the log once a tick, counted), the calibrated R1 stays, and the
    snapshot keeps R1 and the new ones."""
    engine = _engine(max_sensors=1001, evict_after_s=60.0)
    _calibrate(engine, "R1", T0)
    _flood(engine, 1000, T0 + 1.0)
    assert len(engine.sensors) == 1001
    engine.settle(T0 + 3.0)  # their scans time out; nothing idle long enough yet
    assert len(engine.sensors) == 1001
    with caplog.at_level("WARNING", logger="errxfer.services.correction.engine"):
        for k in range(5):  # the table is full: each new one takes an idle one's place
            engine.take_plot(_plot(f"R{9 + k}", 0, T0 + 3.0), T0 + 3.0)
        assert "R9" in engine.sensors and "junk4" not in engine.sensors
        engine.settle(T0 + 3.5)
        engine.settle(T0 + 62.0)
    assert sorted(engine.sensors) == ["R1", "R10", "R11", "R12", "R13", "R9"]
    assert engine.counters["sensors_evicted"] == 1000
    said = [r.getMessage() for r in caplog.records]  # one line a tick, not one an eviction
    assert len(said) == 2
    assert said[0].startswith("5 sensors never calibrated, idle, left the table (junk0,")
    assert said[1].startswith("995 sensors never calibrated")
    assert len(snapshot.export_state(engine)["sensors"]) == 6
    engine.settle(T0 + 10_000.0)  # R9.. idle and never calibrated: they go too; R1 never
    assert sorted(engine.sensors) == ["R1"]


def test_a_full_table_of_calibrated_or_busy_sensors_refuses_a_new_one():
    """Nothing evictable (a calibrated sensor, one whose scan is still open): the new one is
    refused, with the reason."""
    engine = _engine(max_sensors=2)
    _calibrate(engine, "R1", T0)
    engine.take_plot(_plot("R2", 0, T0 + 1.0), T0 + 1.0)  # its scan open
    with pytest.raises(Refused) as refused:
        engine.take_plot(_plot("R3", 0, T0 + 1.0), T0 + 1.0)
    assert refused.value.reason == "too_many_sensors"
    assert "none evictable" in refused.value.detail


def test_a_tick_costs_the_sensors_with_something_due_not_the_table():
    """10,000 sensors in the table, their scans closed: a tick's CPU (settle, the fresh ones) is
    that of an empty table within a few times, not 10,000 sensors' (before: 10.7 ms a tick
    against 0.03; here the bound is 20 times an empty table's, or 1 ms)."""

    def tick_cpu(engine: CorrectionEngine, now: float) -> float:
        best = float("inf")
        for k in range(20):
            start = time.thread_time()
            engine.settle(now + k * 0.05)
            engine.fresh(now + 100.0)  # none fresh: the search stops at the latest
            best = min(best, time.thread_time() - start)
        return best

    empty, full = _engine(), _engine()
    _flood(full, 10_000, T0)
    full.settle(T0 + 2.0)
    assert not any(rec.open for rec in full.sensors.values())
    assert tick_cpu(full, T0 + 3.0) <= max(20 * tick_cpu(empty, T0 + 3.0), 1e-3)
    assert len(full.sensors) == 10_000


def test_the_fresh_sensors_are_found_whatever_was_refused_last():
    """B's plot at 4 s, then A's repeat of its plot of 0 s refused at 6 s: at 8 s (stale after
    5 s) B is fresh, A is not; a refused batch moves A to the latest, but not its last plot."""
    engine = _engine()
    engine.take_plot(_plot("A", 0, T0), T0)
    engine.take_plot(_plot("B", 0, T0 + 4.0), T0 + 4.0)
    with pytest.raises(Refused):
        engine.take_plot(_plot("A", 0, T0), T0 + 6.0)
    assert engine.fresh(T0 + 8.0) == ["B"]
    assert sorted(engine.fresh(T0 + 4.5)) == ["A", "B"]
    assert engine.fresh(T0 + 20.0) == []
