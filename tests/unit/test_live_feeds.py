"""Feeds as they arrive: 3-D radars and geodetic GPS, through the correction engine."""

import numpy as np
import pymap3d
import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.schemas.codec import Refused
from errxfer.services.core.geometry import polar_to_cartesian
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import heights_at, relative_to_site, states_at
from tests.offline import take

BASE = {
    "steps": 120,
    "correlation": {"rho": 0.9},
    "targets": [
        {
            "id": "T1",
            "reference": True,
            "start_m": [20000, 30000],
            "velocity_mps": [-150, 0],
            "altitude_m": 6000,
            "climb_mps": 5,
        },
        {"id": "T2", "start_m": [20000, 30500], "velocity_mps": [-150, 0], "altitude_m": 6500},
        {"id": "T3", "start_m": [25000, 28000], "velocity_mps": [-100, 60], "altitude_m": 3000},
    ],
}
RADAR_3D = {
    "id": "R1",
    "elevation": True,
    "site": {"x_m": 1000.0, "y_m": -500.0, "z_m": 40.0},
    "bias": {"range_m": 80.0, "bearing_rad": 0.002, "elevation_rad": -0.0015},
}


def run(scenario: Scenario, seed: int = 4) -> tuple[CorrectionEngine, list[CorrectedPlot], list]:
    engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    messages = feed(scenario, seed)
    out: list[CorrectedPlot] = []
    for m in messages:
        if isinstance(m, RadarPlot | GpsFix):
            out += take(engine, m, 0.0)
    return engine, out + engine.on_tick(1e9), messages


def rmse_3d(scenario: Scenario, plots) -> float:
    """Position error in the radar's frame against the truth there, in 3-D."""
    ids = [t.id for t in scenario.targets]
    sensor = scenario.sensor_specs[0]
    err = []
    for p in plots:
        t = np.array([p.t_s])
        truth = np.append(
            states_at(scenario, t)[0, ids.index(p.target_id), :2],
            heights_at(scenario, t)[0, ids.index(p.target_id)],
        )
        rel = relative_to_site(scenario, sensor, truth)
        err.append(polar_to_cartesian(p.range_m, p.bearing_rad, p.elevation_rad) - rel)
    return float(np.sqrt(np.mean(np.sum(np.square(err), axis=-1))))


def test_a_3d_radar_is_corrected_in_range_bearing_and_elevation():
    scenario = Scenario.model_validate({**BASE, "sensors": [RADAR_3D]})
    engine, out, messages = run(scenario)
    state = engine.bias_state("R1")
    assert state.elevation_rad == pytest.approx(-0.0015, abs=1e-4)
    assert state.bearing_rad == pytest.approx(0.002, abs=1e-4)
    assert state.range_m == pytest.approx(80.0, abs=10.0)
    others = [p for p in out if p.target_id != "T1" and p.scan >= 10]
    assert {p.status for p in others} == {"corrected"}
    assert all(len(p.covariance) == 3 and p.elevation_rad is not None for p in others)
    raw = [m for m in messages if isinstance(m, RadarPlot) and m.target_id != "T1" and m.scan >= 10]
    corrected, measured = rmse_3d(scenario, others), rmse_3d(scenario, raw)
    print(f"3-D position RMSE: raw {measured:.1f} m, corrected {corrected:.1f} m")
    assert corrected < 0.6 * measured


def test_a_2d_plot_of_a_3d_radar_is_refused():
    scenario = Scenario.model_validate({**BASE, "sensors": [RADAR_3D]})
    engine, _, messages = run(scenario)
    flat = next(m for m in messages if isinstance(m, RadarPlot))
    flat = flat.model_copy(update={"elevation_rad": None, "sigma_elevation_rad": None, "scan": 999})
    with pytest.raises(Refused) as exc:
        engine.take_plot(flat, 0.0)
    assert exc.value.reason == "dimension_mismatch"


def test_geodetic_gps_gives_the_corrections_of_local_gps():
    """The same plots and fixes, the fixes once geodetic and once in the radar's own ENU (the
    geodetic scenario's radar stands at the origin: its ENU is the common frame)."""
    local = Scenario.model_validate({**BASE, "sensors": [{"id": "R1", "bias": {"range_m": 80}}]})
    origin = (52.0, 4.5, 0.0)
    geodetic = local.model_copy(
        update={"feed": local.feed.model_copy(update={"gps_origin": origin})}
    )
    messages = [m for m in feed(geodetic, 4) if isinstance(m, RadarPlot | GpsFix)]
    assert next(m for m in messages if isinstance(m, GpsFix)).lat_deg is not None

    def as_local(m: RadarPlot | GpsFix) -> RadarPlot | GpsFix:
        if isinstance(m, RadarPlot):
            return m
        x, y, z = pymap3d.geodetic2enu(m.lat_deg, m.lon_deg, m.alt_m, *origin)
        return GpsFix(target_id=m.target_id, t_s=m.t_s, sigma_m=m.sigma_m, x_m=x, y_m=y, z_m=z)

    def corrections(scenario: Scenario, stream: list) -> list[CorrectedPlot]:
        engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
        return [p for m in stream for p in take(engine, m, 0.0)] + engine.on_tick(1e9)

    a = corrections(local, [as_local(m) for m in messages])
    b = corrections(geodetic, messages)
    assert [(p.scan, p.plot_id, p.status) for p in a] == [(p.scan, p.plot_id, p.status) for p in b]
    np.testing.assert_allclose(
        [[p.range_m, p.bearing_rad] for p in a],
        [[p.range_m, p.bearing_rad] for p in b],
        rtol=0,
        atol=1e-6,
    )


def test_geodetic_gps_meets_a_3d_radar_away_from_the_origin_in_its_own_frame():
    radar = {**RADAR_3D, "site": {"x_m": 15000.0, "y_m": -12000.0, "z_m": 40.0}}
    scenario = Scenario.model_validate(
        {**BASE, "sensors": [radar], "feed": {"gps_origin": (64.0, -22.0, 10.0)}}
    )
    engine, out, messages = run(scenario)
    state = engine.bias_state("R1")
    # the radar measures in its own tangent plane, 19 km from the origin: the bias estimates
    # are the injected ones only if the fixes were taken there too
    assert state.bearing_rad == pytest.approx(0.002, abs=1e-4)
    assert state.elevation_rad == pytest.approx(-0.0015, abs=1e-4)
    others = [p for p in out if p.target_id != "T1" and p.scan >= 10]
    raw = [m for m in messages if isinstance(m, RadarPlot) and m.target_id != "T1" and m.scan >= 10]
    assert rmse_3d(scenario, others) < 0.6 * rmse_3d(scenario, raw)
