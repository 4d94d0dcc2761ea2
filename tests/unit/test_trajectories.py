"""Real-range cases the correction met in probing, each as a regression test through the real
engine: what a reference's trajectory, its GPS or its radar's feed did, and what must come of it.
"""

from __future__ import annotations

import contextlib
import re
from collections import Counter

import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.schemas.codec import Refused
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from tests.offline import take

THREE = Scenario.model_validate(
    {
        "steps": 60,
        "dt_s": 4.0,
        "bias": {"range_m": 150.0, "bearing_rad": 0.002},
        "noise": {"sigma_range_m": 30.0, "sigma_bearing_rad": 0.0005},
        "correlation": {"rho": 0.0},
        "targets": [
            {"id": "T1", "reference": True, "start_m": [60000, 20000], "velocity_mps": [-200, 0]},
            {"id": "T3", "reference": True, "start_m": [55000, 35000], "velocity_mps": [-180, 20]},
            {"id": "T4", "reference": True, "start_m": [45000, 25000], "velocity_mps": [-170, -20]},
            {"id": "T2", "start_m": [50000, 30000], "velocity_mps": [-150, 50]},
        ],
        "feed": {"truth": False},
    }
)


def corrected(messages: list) -> tuple[CorrectionEngine, list[CorrectedPlot]]:
    engine = CorrectionEngine(CorrectionSettings.from_scenario(THREE).engine_config())
    out: list[CorrectedPlot] = []
    for m in messages:
        out += take(engine, m, now=m.t_s)
    return engine, out + engine.on_tick(now=1e9)


def test_a_reference_whose_gps_stops_among_several_keeps_its_plots_out():
    """T3's GPS silent for 80 s of 240: before, every plot of T3 in that time was lost without a
    word (a dropped reference's plot was neither corrected nor rejected); now each goes out as
    a target's, corrected from T1 and T4, and T3 is a reference again when its GPS is back."""
    messages = [
        m
        for m in feed(THREE, seed=1)
        if not (isinstance(m, GpsFix) and m.target_id == "T3" and 80.0 < m.t_s < 160.0)
    ]
    engine, out = corrected(messages)
    plots = [m for m in messages if isinstance(m, RadarPlot)]
    answered = {(p.scan, p.plot_id) for p in out}
    assert answered == {(p.scan, p.plot_id) for p in plots}  # every plot, once
    assert len(out) == len(plots)
    silent = [p for p in out if p.target_id == "T3" and 84.0 <= p.t_s <= 156.0]
    assert len(silent) == 19 and {p.status for p in silent} == {"corrected"}
    assert {p.reference_target_id for p in silent} <= {"T1", "T4"}
    assert Counter(p.status for p in out if p.scan > 0) == {"corrected": 4 * 59}
    assert engine.bias_state("R1").references == ["T1", "T3", "T4"]


def _clock(
    kind: str, offset_s: float = 2.0, steps: int = 145, distance_m: float = 20000.0
) -> Scenario:
    """A reference passing 20 km (`distance_m`) from the radar at 200 m/s (closest at scan 72),
    a target beside it, a radar clock `offset_s` ahead of GPS: a bias `cumulative` does not
    model, whose reference error drifts over the pass (the bearing's by up to τ·v/d = 0.02
    rad)."""
    return Scenario.model_validate(
        {
            "steps": steps,
            "correlation": {"rho": 0.9},
            "calibrator": {"kind": kind},
            "targets": [
                {
                    "id": "T1",
                    "reference": True,
                    "start_m": [distance_m, 14500],
                    "velocity_mps": [0, -200],
                },
                {"id": "T2", "start_m": [distance_m + 1000, 14000], "velocity_mps": [0, -200]},
            ],
            "sensors": [
                {
                    "id": "R1",
                    "noise": {"sigma_range_m": 20.0, "sigma_bearing_rad": 0.0002},
                    "bias": {"range_m": 80.0, "bearing_rad": 0.002, "time_offset_s": offset_s},
                }
            ],
            "feed": {"truth": False},
        }
    )


def _run(scenario: Scenario, messages: list) -> tuple[CorrectionEngine, list[CorrectedPlot]]:
    engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    out: list[CorrectedPlot] = []
    for m in messages:
        with contextlib.suppress(Refused):  # the jump's first fixes: implausible_speed
            out += take(engine, m, now=m.t_s)
    return engine, out + engine.on_tick(now=1e9)


@pytest.mark.parametrize("kind", ["cumulative", "kalman", "bias_model"])
def test_an_unmodelled_clock_offset_is_followed_not_locked_out(kind):
    """Before, the trust gate's level (a forgotten mean) lagged the drift, a sample refused left
    it behind, and every later one was refused: 124 of 145 plots `bias_only` under each of
    these. The level as a line follows the drift: every plot after the first is corrected."""
    scenario = _clock(kind)
    engine, out = _run(scenario, feed(scenario, seed=3))
    assert Counter(p.status for p in out) == {"uncorrected": 1, "corrected": 144}
    assert "reference_untrusted" not in engine.bias_state("R1").counters


def test_a_clock_offset_curving_faster_than_the_level_is_said_with_the_calibrator_for_it(caplog):
    """A 3 s radar clock on a reference passing 10 km off: under `cumulative` its error curves
    off the level's line within its memory (the bearing's by up to τ·v/d = 0.06 rad), the gate
    refuses it as it would a step, and holds it out from t = 66 s (as it must: the memory that
    would follow it, 4, lets a 200 m GPS step back in after 13 s). Said once, with the
    calibrator that models it; before, the reason named none."""
    scenario = _clock("cumulative", offset_s=3.0, distance_m=10000.0)
    with caplog.at_level("WARNING", logger="errxfer.services.correction.finding"):
        engine, _ = _run(scenario, list(feed(scenario, seed=3)))
    state = engine.bias_state("R1")
    assert state.counters["reference_held_out"] == 1
    held = [r.getMessage() for r in caplog.records if "in a row since" in r.getMessage()]
    assert len(held) == 1 and "since t=66.000 s" in held[0]
    assert "`bias_model` with time_offset_s, range_gain models them" in held[0]
    assert "`bias_model`" in state.dropped["T1"]


def test_a_clock_offset_under_bias_model_is_followed_while_its_time_offset_converges():
    """The same 3 s clock and pass under `bias_model`: each update moves the estimate at the
    reference by τ̂·θ̇, which its path curves, and the trust gate's level moves with it as a line
    (`Trust.after`), so the reference is never refused and the clock is found. Before, the level
    moved by a constant kept the slope the innovations had before the time offset came in, ran
    off them, and held the reference out from t = 20 s: 125 of 145 plots `bias_only`."""
    scenario = _clock("bias_model", offset_s=3.0, distance_m=10000.0)
    engine, out = _run(scenario, list(feed(scenario, seed=3)))
    assert Counter(p.status for p in out) == {"uncorrected": 1, "corrected": 144}
    state = engine.bias_state("R1")
    assert "reference_untrusted" not in state.counters
    assert state.parameters is not None
    tau = state.parameters["time_offset_s"]
    assert abs(tau.value - 3.0) < 4 * tau.variance**0.5


def _jumped(scenario: Scenario, jump_m: float) -> list[RadarPlot | GpsFix]:
    """The scenario's feed (seed 3), T1's fixes `jump_m` east from t = 40 s on."""
    return [
        m.model_copy(update={"x_m": (m.x_m or 0.0) + jump_m})
        if isinstance(m, GpsFix) and m.t_s >= 40
        else m
        for m in feed(scenario, seed=3)
        if isinstance(m, RadarPlot | GpsFix)
    ]


@pytest.mark.parametrize("jump_m", [200.0, 1000.0])
def test_a_gps_jump_that_persists_stays_out_and_is_said(jump_m, caplog):
    """T1's fixes 200 m (10 σ of the range) or 1 km east from t = 40 s on, 160 scans: never taken
    back (before a refused run's own time widened the gate, the 200 m step got in after 23 s);
    held out once it has been refused `trust_after` (10) times in a row: counted once, a
    warning once, and the reason says since when."""
    scenario = _clock("cumulative", offset_s=0.0, steps=200)
    messages = _jumped(scenario, jump_m)
    with caplog.at_level("WARNING", logger="errxfer.services.correction.finding"):
        engine, out = _run(scenario, messages)
    after = Counter(p.status for p in out if p.t_s >= 41.0)  # (at 40 the fix before it serves)
    assert after == {"bias_only": 159}
    state = engine.bias_state("R1")
    assert state.counters["reference_held_out"] == 1
    assert re.search(r"1(59|60) samples in a row since t=4[01].000 s", state.dropped["T1"])
    held = [r for r in caplog.records if "in a row since" in r.getMessage()]
    assert len(held) == 1 and "10 samples in a row" in held[0].getMessage()


def test_a_restart_during_a_gps_jump_keeps_its_run_of_refusals(tmp_path):
    """The 200 m step of the test above, the service restarted 20 s into it (its snapshot
    written and read back): the run of refusals, and with it the level's variance frozen at its
    first, come back with the level, so the step stays out and the run goes on counting from
    t=40 s, said once. Before, the snapshot kept the level but not the run: the restored gate
    judged the step with the line's variance grown over those 20 s, took it back, and 135 of
    the 159 plots went out corrected by it."""
    import json

    from errxfer.services.correction import snapshot

    scenario = _clock("cumulative", offset_s=0.0, steps=200)
    messages = _jumped(scenario, 200.0)
    cut = next(i for i, m in enumerate(messages) if isinstance(m, RadarPlot) and m.t_s >= 60)
    first, out = _run(scenario, messages[:cut])
    doc = json.loads(json.dumps(snapshot.export_state(first)))
    second = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    snapshot.import_state(second, doc)
    assert second.sensors["R1"].refused == first.sensors["R1"].refused
    for m in messages[cut:]:
        with contextlib.suppress(Refused):
            out += take(second, m, now=m.t_s)
    out += second.on_tick(now=1e9)
    after = Counter(p.status for p in out if p.t_s >= 41.0)
    assert after == {"bias_only": 159}
    state = second.bias_state("R1")
    assert re.search(r"1(59|60) samples in a row since t=4[01].000 s", state.dropped["T1"])
    assert state.counters["reference_held_out"] == 1  # said once, not again after the restart
