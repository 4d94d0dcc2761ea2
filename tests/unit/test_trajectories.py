"""Real-range cases the correction met in probing, each as a regression test through the real
engine: what a reference's trajectory, its GPS or its radar's feed did, and what must come of it.
"""

from __future__ import annotations

from collections import Counter

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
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
