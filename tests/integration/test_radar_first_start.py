"""A real radar's first start, through the correction service over real zenoh on 127.0.0.1.

A 3-D radar (σ_r 20 m, σ_θ = σ_φ = 0.4 mrad) sees airliners 100-150 km out at 4 s scans, the
reference's GPS at 1 Hz; its bias is what a radar's first start brings: 150 m in range, 0.08° in
azimuth, and in the drift case a range gain and a clock offset besides.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from errxfer.schemas import BiasState, CorrectedPlot, GpsFix, RadarPlot, Scenario, codec
from errxfer.schemas.keys import Keys
from errxfer.services.bus.node import Node
from errxfer.services.core.geometry import plot_to_cartesian
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import states_at
from errxfer.services.simulator.service import key_of
from tests.integration.conftest import TIMEOUT_S, running

KEYS = Keys()
BIAS = {"range_m": 150.0, "bearing_rad": float(np.deg2rad(0.08))}
STRAIGHT: list[
    dict[str, Any]
] = [  # the reference flies straight and level across the line of sight at 120 km
    {"id": "T1", "reference": True, "start_m": [-30000, 120000], "velocity_mps": [220, 0]},
    {"id": "T2", "start_m": [20000, 100000], "velocity_mps": [-200, 50]},
    {"id": "T3", "start_m": [-60000, 130000], "velocity_mps": [0, -230]},
]
CROSSING: list[
    dict[str, Any]
] = [  # the reference passes the radar at 100 km: its range rate goes from -130 to +130 m/s
    {"id": "T1", "reference": True, "start_m": [-60000, 100000], "velocity_mps": [250, 0]},
    {"id": "T2", "start_m": [20000, 120000], "velocity_mps": [-200, 50]},
    {"id": "T3", "start_m": [-60000, 140000], "velocity_mps": [0, -230]},
]


def radar(targets: list[dict[str, Any]], bias: dict[str, float], **extra: Any) -> Scenario:
    """The scenario: a 3-D radar at the origin, airliners at 10 km, no correlated random error
    (ρ = 0: the plots' errors are independent), `extra` over the rest."""
    spec: dict[str, Any] = {
        "steps": 75,
        "dt_s": 4.0,
        "sensors": [
            {
                "id": "R1",
                "elevation": True,
                "noise": {
                    "sigma_range_m": 20.0,
                    "sigma_bearing_rad": 4e-4,
                    "sigma_elevation_rad": 4e-4,
                },
                "bias": bias,
            }
        ],
        "targets": [{**t, "altitude_m": 10000.0} for t in targets],
        "correlation": {"rho": 0.0},
        "feed": {"gps_rate_hz": 1.0},
    }
    return Scenario.model_validate(spec | extra)


def stream(
    client, observe, settings: CorrectionSettings, messages: list, steps: int
) -> tuple[list[CorrectedPlot], BiasState]:
    """Publish the feed's plots and fixes to a correction service; its corrected plots, every
    one of them, and its BiasState, queried over the bus once the last scan is closed."""
    watch = observe(KEYS.corrected("**"))
    correction = CorrectionService(settings, client)

    def closed() -> bool:
        rec = correction.engine.sensors.get("R1")
        return rec is not None and rec.closed_through >= steps - 1 and correction.engine.idle()

    with running(correction), Node(client, "feeder") as feeder:
        assert feeder.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
        for m in messages:
            if isinstance(m, RadarPlot | GpsFix):
                feeder.publish(key_of(KEYS, m), m)
        assert correction.wait_until(closed, TIMEOUT_S), "the last scan did not close"
        state = codec.decode(BiasState, feeder.query_now(KEYS.state("R1"))[0][1])
        n = sum(state.counters.get(s, 0) for s in ("corrected", "bias_only", "uncorrected"))
        assert watch.wait_for(lambda s: len(s) >= n), f"got {len(watch.samples)} of {n}"
    return watch.messages(KEYS.corrected(""), KEYS), state


def horizontal_rmse(scenario: Scenario, plots: list[CorrectedPlot], until_s: float) -> float:
    """Of the targets other than the reference, against the truth at each corrected plot's
    own (corrected) time, over the plots up to `until_s`."""
    ids = [t.id for t in scenario.targets]
    references = {t.id for t in scenario.references}
    err = []
    for p in plots:
        if p.target_id is None or p.target_id in references or p.t_s > until_s:
            continue
        assert p.target_id is not None
        truth = states_at(scenario, np.array([p.t_s]))[0][ids.index(p.target_id)][:2]
        z = np.array([p.range_m, p.bearing_rad, p.elevation_rad])
        err.append(plot_to_cartesian(z)[:2] - truth)
    return float(np.sqrt(np.mean(np.sum(np.square(err), axis=-1))))


def test_an_unlabelled_feed_with_a_first_start_bias_is_acquired_and_corrected(client, observe):
    """Unlabelled plots and clutter, a bias of 150 m and 0.08°, the default settings: the gate's
    bias prior finds the reference in the first scans that it is clearly the nearest in, then
    narrows; the estimate is the true bias (no clutter plot taken for the reference)."""
    scenario = radar(
        STRAIGHT,
        BIAS,
        feed={"gps_rate_hz": 1.0, "labelled": False, "clutter_per_scan": 2.0},
    )
    settings = CorrectionSettings.from_scenario(scenario)
    plots, state = stream(client, observe, settings, feed(scenario, 1), scenario.steps)
    status = Counter(p.status for p in plots)
    share = status["corrected"] / len(plots)
    print(f"unlabelled, 150 m / 0.08°: {share:.1%} corrected, {dict(status)}")
    assert share >= 0.85
    assert state.counters.get("reference_untrusted", 0) == 0
    assert state.variance_range_m2 is not None
    assert state.variance_bearing_rad2 is not None
    assert abs(state.range_m - BIAS["range_m"]) < 4 * np.sqrt(state.variance_range_m2)
    assert abs(state.bearing_rad - BIAS["bearing_rad"]) < 4 * np.sqrt(state.variance_bearing_rad2)


def test_the_bias_model_waits_for_the_data_and_is_not_worse_than_offsets_only(client, observe):
    """Offsets are all there is, the reference flies straight and level: over the first five
    minutes the bias model holds its range gain and clock offset until the data resolve them
    (the gain never, here) and corrects as well as the offsets-only cumulative mean."""
    rmse = {}
    for kind in ("cumulative", "bias_model"):
        scenario = radar(STRAIGHT, BIAS, calibrator={"kind": kind})
        settings = CorrectionSettings.from_scenario(scenario)
        plots, state = stream(client, observe, settings, feed(scenario, 1), scenario.steps)
        rmse[kind] = horizontal_rmse(scenario, plots, until_s=300.0)
    print(f"first 5 min, horizontal RMSE: {rmse}")
    assert state.parameters is not None
    assert not state.parameters["range_gain"].observable  # the range hardly spreads
    tau = state.parameters["time_offset_s"]  # the range rate turns from -55 to +63 m/s
    assert not tau.observable or np.sqrt(tau.variance) <= 0.1  # used only once resolved
    assert rmse["bias_model"] <= 1.02 * rmse["cumulative"]


DRIFT = {**BIAS, "range_gain": 0.002, "time_offset_s": 0.5}


def test_a_drifting_bias_is_tracked_and_a_gps_jump_is_still_caught(client, observe):
    """Offsets only (the default cumulative mean) on a feed with a range gain and a clock offset,
    the reference crossing at 100 km for 8 minutes: the unmodelled error drifts by about 130 m in
    range and 0.4 mrad in bearing. No sample is refused for it; a GPS jump of 500 m (12 σ in
    bearing) between two fixes is."""
    scenario = radar(CROSSING, DRIFT, steps=120)
    settings = CorrectionSettings.from_scenario(scenario)
    messages = feed(scenario, 2)
    plots, state = stream(client, observe, settings, messages, scenario.steps)
    alarms = state.counters.get("reference_untrusted", 0)
    print(f"drifting bias: {alarms} trust-gate alarms, {dict(Counter(p.status for p in plots))}")
    assert alarms == 0
    assert {p.status for p in plots if p.scan >= 1} == {"corrected"}

    t_jump = 4.0 * 60  # scan 60: the fixes around it 500 m off, and only those
    jumped = [
        m.model_copy(update={"x_m": (m.x_m or 0.0) + 500.0})
        if isinstance(m, GpsFix) and abs(m.t_s - t_jump) < 1.5
        else m
        for m in messages
    ]
    plots, state = stream(client, observe, settings, jumped, scenario.steps)
    assert state.counters.get("reference_untrusted", 0) == 1
    at_jump = [p for p in plots if p.scan == 60]
    assert {p.status for p in at_jump} == {"bias_only"}
    assert "GPS jump" in (at_jump[0].reason or "")
    assert {p.status for p in plots if p.scan >= 1 and p.scan != 60} == {"corrected"}
