"""A real range's feeds through the real engine, against truth known in the simulation: what
a radar's first start, its clutter and its scan did, and what must come of it."""

from __future__ import annotations

from collections import Counter

import numpy as np
from scipy.stats import chi2

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import states_at
from tests.offline import take

BIAS_RANGE_M = 2000.0
BIAS_BEARING_RAD = float(np.radians(1.5))


def first_start(clutter_per_scan: float) -> Scenario:
    """A 4-s 2-D radar off by 2 km in range and 1.5° in azimuth (2.6 km across at 100 km, far
    beyond the default bias prior of 300 m and 0.3°), an unlabelled feed with clutter within
    5 km of the targets, a reference at 100 km and a target at 98 km."""
    return Scenario.model_validate(
        {
            "steps": 80,
            "dt_s": 4.0,
            "bias": {"range_m": BIAS_RANGE_M, "bearing_rad": BIAS_BEARING_RAD},
            "noise": {"sigma_range_m": 50.0, "sigma_bearing_rad": 0.001},
            "correlation": {"rho": 0.0},
            "feed": {
                "labelled": False,
                "clutter_per_scan": clutter_per_scan,
                "clutter_radius_m": 5000.0,
                "gps_rate_hz": 1.0,
                "gps_phase_s": 0.0,
                "truth": False,
            },
            "targets": [
                {"id": "T1", "reference": True, "start_m": [60e3, 80e3], "velocity_mps": [-200, 0]},
                {"id": "T2", "start_m": [-90e3, 40e3], "velocity_mps": [0, 220]},
            ],
        }
    )


def through_engine(
    scenario: Scenario, seed: int, **settings: object
) -> tuple[CorrectionEngine, list[CorrectedPlot], dict[tuple[int, int], str | None]]:
    """The feed, labelled for the test and sent unlabelled, through the engine: its state, its
    corrected plots and each plot's true target (None: clutter) by (scan, plot id)."""
    engine = CorrectionEngine(
        CorrectionSettings.from_scenario(scenario, **settings).engine_config()
    )
    labelled = scenario.model_copy(
        update={"feed": scenario.feed.model_copy(update={"labelled": True})}
    )
    truth: dict[tuple[int, int], str | None] = {}
    out: list[CorrectedPlot] = []
    for m in feed(labelled, seed):  # the same draws as unlabelled: the labels only are not sent
        if isinstance(m, RadarPlot):
            truth[(m.scan, m.plot_id)] = m.target_id
            m = m.model_copy(update={"target_id": None})
        if isinstance(m, RadarPlot | GpsFix):  # (truth off)
            out += take(engine, m, now=m.t_s)
    return engine, out + engine.on_tick(now=1e9), truth


def test_a_bias_beyond_the_gate_s_prior_never_makes_a_calibration_of_clutter():
    """The reference is out of the first gate (its bias is beyond the prior), and now and then a
    clutter plot is alone in it. Before, that plot was taken as the reference: the bias
    estimated from 2-4 clutter plots (-910 m .. +873 m, ±0.6°), its plots published `corrected`
    (3-23 a run) and every later one `bias_only` with it, the true reference never found again
    in the gate narrowed around it. Now a first gated plot is used only once the plots of
    `acquire_scans` (3) scans agree: every plot goes out `uncorrected`, saying why."""
    for seed in range(4):
        engine, out, truth = through_engine(first_start(2.0), seed)
        assert {p.status for p in out} == {"uncorrected"}, Counter(p.status for p in out)
        assert sorted((p.scan, p.plot_id) for p in out) == sorted(truth)  # each plot, once
        reasons = Counter(str(p.reason).split(":")[0] for p in out)
        assert set(reasons) <= {
            "not calibrated yet; reference T1 gated out",
            "not calibrated yet; reference T1 acquiring",
            "not calibrated yet; reference T1 ambiguous",
            "not calibrated yet; reference T1",  # scan 0: no GPS fix after its plot yet
        }, reasons
        state = engine.bias_state("R1")
        assert state.variance_range_m2 is None  # never calibrated


def test_the_same_first_start_with_its_bias_inside_the_prior_is_found_and_corrected():
    """The prior widened to 3 km and 2°: the reference is acquired after its third agreeing
    scan, the bias found within 4 sd, and the target's corrected errors are its radar noise
    (the calibration's own error beside it) with a NEES that holds its 2 degrees of freedom."""
    scenario = first_start(2.0)
    engine, out, truth = through_engine(scenario, 1, gate_prior_sigma=(3000.0, 0.035))
    state = engine.bias_state("R1")
    assert state.variance_range_m2 is not None and state.variance_bearing_rad2 is not None
    assert abs(state.range_m - BIAS_RANGE_M) < 4 * np.sqrt(state.variance_range_m2)
    assert abs(state.bearing_rad - BIAS_BEARING_RAD) < 4 * np.sqrt(state.variance_bearing_rad2)
    t2 = [p for p in out if truth[(p.scan, p.plot_id)] == "T2" and p.scan >= 10]
    assert {p.status for p in t2} == {"corrected"} and len(t2) == scenario.steps - 10
    errors = []
    for p in t2:
        x, y = states_at(scenario, np.array([p.t_s]))[0, 1, :2]
        errors.append([p.range_m - np.hypot(x, y), p.bearing_rad - np.arctan2(y, x)])
    e = np.array(errors)
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv([p.covariance for p in t2]), e)
    lo, hi = chi2.ppf([0.005, 0.995], 2 * len(nees)) / len(nees)
    assert lo < np.mean(nees) < hi, np.mean(nees)
    # corrected: the radar's noise alone (ρ = 0), within the calibration's own error
    assert np.sqrt(np.mean(e[:, 0] ** 2)) < 50.0 * 1.25
    assert np.sqrt(np.mean(e[:, 1] ** 2)) < 0.001 * 1.25
