"""Mode C is a pressure altitude: the ISA written out here (ICAO Doc 7488), the simulator's
reports by it, the correction's offset learned from a reference's GPS height against its Mode C,
and the tracker's ground positions with it, before and after."""

from __future__ import annotations

import numpy as np
import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario, TruthState
from errxfer.schemas.columns import (
    CorrectedScanColumns,
    decode_arrow,
    decode_json,
    encode_arrow,
    encode_json,
)
from errxfer.services.core.altitude import (
    AltitudeModel,
    altitude_at,
    altitude_prior,
    altitude_update,
    isa_pressure_altitude_m,
    pressure_altitude_m,
)
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.tracker.engine import TrackerEngine
from errxfer.services.tracker.service import TrackerSettings
from tests.offline import take

# the ISA, written out: sea level 1013.25 hPa and 288.15 K, -6.5 K/km, g0, R of dry air
P0, T0, L, G0, R = 1013.25, 288.15, 0.0065, 9.80665, 287.05287
N = G0 / (R * L)
RE = 6_356_766.0
FT = 0.3048


def pressure(z_m: np.ndarray, qnh: float = P0, dt: float = 0.0) -> np.ndarray:
    """Hydrostatic pressure at geopotential z (troposphere) over a sea level of qnh hPa and
    T0 + dt, the lapse rate L: p = qnh·(1 - L·z/(T0 + dt))^(g0/(R·L))."""
    return qnh * (1.0 - L * z_m / (T0 + dt)) ** N


def reads(height_msl_m: np.ndarray, qnh: float = P0, dt: float = 0.0) -> np.ndarray:
    """What an altimeter on 1013.25 reads at a geometric height: the ISA's height of the
    pressure there, T0/L·(1 - (p/P0)^(1/n)), z the geopotential R·h/(R + h)."""
    z = RE * height_msl_m / (RE + height_msl_m)
    return T0 / L * (1.0 - (pressure(z, qnh, dt) / P0) ** (1.0 / N))


def test_the_isa_s_pressure_altitude_is_its_height_of_a_pressure_and_the_datum_moves_it():
    z = np.linspace(0.0, 11_000.0, 23)
    np.testing.assert_allclose(isa_pressure_altitude_m(pressure(z)), z, rtol=0, atol=1e-6)
    above = np.linspace(11_000.0, 20_000.0, 10)  # isothermal at 216.65 K
    p = pressure(np.array(11_000.0)) * np.exp(-G0 * (above - 11_000.0) / (R * 216.65))
    np.testing.assert_allclose(isa_pressure_altitude_m(p), above, rtol=0, atol=1e-6)
    h = np.linspace(0.0, 10_500.0, 22)
    for qnh, dt in ((P0, 0.0), (990.0, 0.0), (1030.0, -10.0), (990.0, 15.0)):
        np.testing.assert_allclose(pressure_altitude_m(h, qnh, dt), reads(h, qnh, dt), atol=1e-6)
    # QNH 990 hPa: 195 m high at sea level, and by the linear law H = (z - c0)/a (c0 the height
    # of H = 0, T0/L·(1 - a), a = (P0/QNH)^(1/n)) 173 m at 5 km; 10 K warm: 3.4 % low
    assert pressure_altitude_m(np.array([0.0]), 990.0)[0] == pytest.approx(195.4, abs=0.1)
    a = (P0 / 990.0) ** (1 / N)
    z = pressure_altitude_m(np.array([5000.0]))[0]  # the ISA's reading: the geopotential
    high = pressure_altitude_m(np.array([5000.0]), 990.0)[0] - z
    assert high == pytest.approx((z - T0 / L * (1 - a)) / a - z, abs=1e-6)
    assert high == pytest.approx(173.3, abs=0.1)
    warm = pressure_altitude_m(np.array([10_000.0]), P0, 10.0)[0]  # z·T0/(T0 + ΔT)
    assert warm == pytest.approx(RE * 1e4 / (RE + 1e4) * T0 / (T0 + 10.0), abs=1e-6)
    assert (10_000.0 - warm) / 10_000.0 == pytest.approx(0.0351, abs=1e-4)


def test_the_offset_model_of_a_known_atmosphere_is_exact_in_the_troposphere():
    """The prior of a known QNH, temperature and geoid (`altitude_prior`: b and s from the
    linear law) turns a pressure altitude into its height above the ellipsoid less the map
    origin's within 0.3 m to 11 km, over atmospheres from 960 to 1045 hPa and ±20 K."""
    rng = np.random.default_rng(5)
    h = np.linspace(0.0, 10_800.0, 37)
    for _ in range(40):
        qnh, dt = rng.uniform(960.0, 1045.0), rng.uniform(-20.0, 20.0)
        geoid, h0 = rng.uniform(-60.0, 60.0), rng.uniform(0.0, 1500.0)
        model = AltitudeModel(qnh_hpa=qnh, delta_t_k=dt, geoid_m=geoid)
        got, _ = altitude_at(altitude_prior(model, h0), model, reads(h, qnh, dt))
        np.testing.assert_allclose(got, h + geoid - h0, rtol=0, atol=0.3)


def draw_atmosphere(rng: np.random.Generator, qnh: float) -> tuple[float, float, float]:
    """QNH, ΔT ~ N(0, 10 K) (the model's prior), the geoid."""
    return qnh, rng.normal(0.0, 10.0), rng.uniform(-50.0, 50.0)


@pytest.mark.parametrize("known", [False, True], ids=["qnh-unknown", "qnh-known"])
def test_a_reference_s_offset_gives_the_targets_heights_as_sure_as_they_say(known):
    """A reference flying level at 2-10 km, 30 samples of its 3 m GPS height and its Mode C
    (100 ft steps); a target's Mode C at 0.5-10.5 km as a height by the offset: over 600
    atmospheres drawn from the prior (ΔT ~ N(0, 10 K); QNH unknown, 960-1045 hPa, or known
    to 1 hPa), the errors over the sigmas' closed form have a mean square of 1 (0.75-1.25)
    and nothing worse than 4.5 sd."""
    rng = np.random.default_rng(11)
    normalised = []
    for _ in range(600):
        told = rng.uniform(960.0, 1045.0)
        qnh, dt, geoid = draw_atmosphere(rng, told + (rng.normal(0.0, 1.0) if known else 0.0))
        model = AltitudeModel(qnh_hpa=told if known else None, geoid_m=geoid if known else 0.0)
        state = altitude_prior(model)
        h_ref = rng.uniform(2000.0, 10_000.0)
        for k in range(30):
            gps = h_ref + geoid + rng.normal(0.0, 3.0)
            mode_c = np.round(reads(np.array(h_ref), qnh, dt) / (100 * FT)) * 100 * FT
            state = altitude_update(state, float(mode_c), gps, 9.0, 4.0 * k, model)
        h = rng.uniform(500.0, 10_500.0)
        mode_c = np.round(reads(np.array([h]), qnh, dt) / (100 * FT)) * 100 * FT
        got, var = altitude_at(state, model, mode_c)
        normalised.append((got[0] - (h + geoid)) / np.sqrt(var[0]))
    e = np.array(normalised)
    assert 0.75 < np.mean(e**2) < 1.25, np.mean(e**2)
    assert np.max(np.abs(e)) < 4.5


def test_a_reference_that_climbs_pins_the_slope_one_at_one_height_cannot():
    """One level reference leaves the slope at its prior sd (10 K: 3.47 %); climbing 4 km it
    is known to under 0.5 %, and a target 4 km from the reference's last height is known to
    its reports' rounding and GPS."""
    qnh, dt, geoid = 990.0, 15.0, 40.0
    model = AltitudeModel()
    for climb, most in ((0.0, None), (20.0, 0.005)):
        state = altitude_prior(model)
        rng = np.random.default_rng(2)
        for k in range(200):
            h = 5000.0 + climb * k
            mode_c = np.round(reads(np.array(h), qnh, dt) / (100 * FT)) * 100 * FT
            state = altitude_update(
                state, float(mode_c), h + geoid + rng.normal(0, 3.0), 9.0, k, model
            )
        sd_slope = np.sqrt(state.p[1, 1])
        if most is None:
            assert sd_slope == pytest.approx(10.0 / T0, rel=0.01)
        else:
            assert sd_slope < most
            true_slope = (P0 / qnh) ** (1 / N) * (T0 + dt) / T0 - 1.0
            assert abs(state.x[1] - true_slope) < 4 * sd_slope


def test_the_simulator_s_mode_c_is_the_pressure_altitude_of_the_true_height_in_steps():
    """A flat scenario's heights above the ellipsoid (a geodetic one's: above it less the
    origin's) reach mean sea level less the geoid; the report is in 100 ft steps."""
    atmosphere = {"qnh_hpa": 1030.0, "delta_t_k": -10.0, "geoid_m": 40.0}
    for origin in (None, (48.0, 11.0, 500.0)):
        scenario = tracked_range(0.0, atmosphere, origin)
        plots = [m for m in feed(scenario, 1) if isinstance(m, RadarPlot)]
        for p in plots:
            tg = next(t for t in scenario.targets if t.id == p.target_id)
            h = tg.altitude_m + tg.climb_mps * p.t_s + (origin[2] if origin else 0.0) - 40.0
            step = 100 * FT
            assert p.altitude_m == pytest.approx(
                step * np.round(reads(np.array(h), 1030.0, -10.0) / step), abs=1e-6
            )
        assert len(plots) == 3 * scenario.steps


def tracked_range(
    reference_climb_mps: float,
    pressure_altitude: dict | None,
    origin: tuple[float, float, float] | None = None,
) -> Scenario:
    """A 2-D radar (40 m antenna, 300 m and 5 mrad off, 20 m and 0.3 mrad noise, 4 s scans):
    a reference at 60 km and 6 km (level, or climbing through 6 km), a target at 50 km and
    10 km up, one at 40 km climbing from 2 km; Mode C as given."""
    ref_height = 6000.0 - 160.0 * reference_climb_mps
    feed_spec: dict = {"gps_rate_hz": 1.0, "gps_phase_s": 0.0, "mode_c": True}
    if pressure_altitude is not None:
        feed_spec["pressure_altitude"] = pressure_altitude
    if origin is not None:
        feed_spec["gps_origin"] = origin
    return Scenario.model_validate(
        {
            "steps": 80,
            "dt_s": 4.0,
            "correlation": {"rho": 0.0},
            "sensors": [
                {
                    "id": "R1",
                    "site": {"z_m": 40.0},
                    "bias": {"range_m": 300.0, "bearing_rad": 0.005},
                    "noise": {"sigma_range_m": 20.0, "sigma_bearing_rad": 3e-4},
                }
            ],
            "feed": feed_spec,
            "targets": [
                {
                    "id": "T1",
                    "reference": True,
                    "start_m": [-20e3, 60e3],
                    "velocity_mps": [150, 0],
                    "altitude_m": ref_height,
                    "climb_mps": reference_climb_mps,
                },
                {
                    "id": "T2",
                    "start_m": [50e3, -10e3],
                    "velocity_mps": [-20, 200],
                    "altitude_m": 10_000.0,
                },
                {
                    "id": "T3",
                    "start_m": [-40e3, -20e3],
                    "velocity_mps": [150, 50],
                    "altitude_m": 2000.0,
                    "climb_mps": 5.0,
                },
            ],
        }
    )


def tracked(
    scenario: Scenario, seed: int, **settings: object
) -> tuple[dict[str, tuple[float, float]], list[CorrectedPlot]]:
    """The feed through the correction and its corrected plots through the tracker: each
    target's track RMSE (m, horizontal) and mean NEES (x, vx, y, vy) against truth after the
    first 10 scans, and the corrected plots."""
    engine = CorrectionEngine(
        CorrectionSettings.from_scenario(scenario, **settings).engine_config()
    )
    sites = TrackerSettings.from_scenario(scenario, accel_sigma_mps2=0.5)
    tracker = TrackerEngine(sites.engine_config())
    messages = feed(scenario, seed)
    truth = {(m.target_id, m.t_s): m for m in messages if isinstance(m, TruthState)}
    out: list[CorrectedPlot] = []
    for m in messages:
        if isinstance(m, RadarPlot | GpsFix):
            out += take(engine, m, now=m.t_s)
    out += engine.on_tick(1e9)
    squared: dict[str, list[float]] = {}
    nees: dict[str, list[float]] = {}
    for p in out:
        if p.target_id == "T1" or p.status != "corrected":
            continue
        z, cov = sites.measurement(p)
        state = tracker.on_measurement(p.sensor_id, "corrected", p.scan, p.t_s, p.target_id, z, cov)
        if state is None or p.scan < 10:
            continue
        t = truth[(str(p.target_id), p.t_s)]
        e = np.array(
            [state.x_m - t.x_m, state.vx_mps - t.vx_mps, state.y_m - t.y_m, state.vy_mps - t.vy_mps]
        )
        squared.setdefault(str(p.target_id), []).append(float(e[0] ** 2 + e[2] ** 2))
        nees.setdefault(str(p.target_id), []).append(
            float(e @ np.linalg.solve(np.asarray(state.covariance), e))
        )
    return {
        k: (float(np.sqrt(np.mean(v))), float(np.mean(nees[k]))) for k, v in squared.items()
    }, out


WARM_LOW = {"qnh_hpa": 990.0, "delta_t_k": 15.0, "geoid_m": 40.0}


def test_pressure_mode_c_put_a_high_target_s_track_off_and_the_reference_s_offset_takes_it_back():
    """QNH 990 hPa, 15 K warm, the geoid 40 m: the target at 50 km and 10 km up reports 390 m
    low. Carried through (the base), its track is 75 m off (18 m with true heights) and its
    NEES 35; with the offset learned from a reference climbing through 3.6-8.4 km, its track is
    as good as with true heights (within 15 %) and its NEES holds (< 3: 4 dof, the turns'
    process noise aside); the low target's as well."""
    truth, _ = tracked(tracked_range(15.0, None), 1)
    before, out = tracked(tracked_range(15.0, WARM_LOW), 1, mode_c_offset=False)
    after, fixed = tracked(tracked_range(15.0, WARM_LOW), 1)
    assert {p.altitude_source for p in out if p.altitude_m is not None} == {"reported"}
    assert {p.sigma_altitude_m for p in out} == {None}
    assert before["T2"][0] > 3 * truth["T2"][0] and before["T2"][1] > 15
    for target in ("T2", "T3"):
        assert after[target][0] < 1.15 * truth[target][0], (target, after, truth)
        assert after[target][1] < 3.0, (target, after)
    t2 = [p for p in fixed if p.target_id == "T2" and p.scan >= 40]
    assert {p.altitude_source for p in t2} == {"corrected"}
    errors = [(p.altitude_m - 10_000.0) / p.sigma_altitude_m for p in t2]  # type: ignore[operator]
    assert np.sqrt(np.mean(np.square(errors))) < 1.5


def test_a_level_reference_with_the_qnh_given_corrects_every_height_and_without_says_how_well():
    """A reference level at 6 km: with the QNH given (`qnh_hpa`, `geoid_m`) its one height
    pins the temperature's slope, and both targets' tracks are as good as with true heights;
    without, the 10 km target's track is better than carried through (the offset at 6 km) but
    the slope's 4 km is left, and each corrected altitude says so: its sigma, 3.5 % of the 3.9
    km of pressure altitude between (10 K), 132 m, covers the error of 15 K, 211 m (within 2 sd),
    where the base took 30 m."""
    truth, _ = tracked(tracked_range(0.0, None), 1)
    before, _ = tracked(tracked_range(0.0, WARM_LOW), 1, mode_c_offset=False)
    given, _ = tracked(tracked_range(0.0, WARM_LOW), 1, qnh_hpa=990.0, geoid_m=40.0)
    learned, out = tracked(tracked_range(0.0, WARM_LOW), 1)
    for target in ("T2", "T3"):
        assert given[target][0] < 1.15 * truth[target][0], (target, given, truth)
    assert learned["T2"][0] < 0.7 * before["T2"][0]
    t2 = [p for p in out if p.target_id == "T2" and p.scan >= 10]
    sigma = np.array([p.sigma_altitude_m for p in t2])
    assert np.all(np.abs(sigma - 0.0347 * 4000.0) < 15.0)
    error = np.array([p.altitude_m for p in t2]) - 10_000.0
    assert np.all(np.abs(error) < 2.0 * sigma) and np.all(np.abs(error) > 150.0)


def test_the_bias_state_reports_the_offset_and_a_given_qnh_corrects_before_any_reference():
    scenario = tracked_range(0.0, WARM_LOW)
    engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    for m in feed(scenario, 2):
        if isinstance(m, RadarPlot | GpsFix):
            take(engine, m, now=m.t_s)
    state = engine.bias_state("R1").altitude
    assert state is not None and state.samples == scenario.steps
    # at the reference's 6 km: its Mode C's height, g((1 + s)·H_p + b), within 3 sd and a step
    h_p = float(reads(np.array(6000.0 - 40.0), 990.0, 15.0))
    z = (1 + state.slope) * h_p + state.offset_m
    h = np.array([1.0, h_p])
    sd = np.sqrt(h @ np.asarray(state.covariance) @ h)
    assert abs(RE * z / (RE - z) - 6000.0) < 3 * sd + 15.0
    # with a QNH given, the prior: corrected from the first scan, before the reference's GPS
    engine = CorrectionEngine(
        CorrectionSettings.from_scenario(scenario, qnh_hpa=990.0).engine_config()
    )
    out = []
    for m in feed(scenario, 2):
        if isinstance(m, RadarPlot):
            out += take(engine, m, now=m.t_s)
    first = [p for p in out if p.target_id == "T2"]
    assert first and {p.altitude_source for p in first} == {"corrected"}
    prior = engine.bias_state("R1").altitude
    assert prior is not None and prior.samples == 0 and prior.t_s is None


def test_corrected_altitudes_cross_the_wire_with_a_plot_without_one_beside():
    """A scan whose plots have Mode C but one: that row has no altitude, no source, no sigma;
    the others `corrected` with theirs; Arrow and JSON give the same messages back."""
    scenario = tracked_range(0.0, WARM_LOW)
    engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    batches = []
    for m in feed(scenario, 3):
        if isinstance(m, GpsFix):
            engine.take_gps(m, m.t_s)
        elif isinstance(m, RadarPlot):
            if m.target_id == "T3":
                m = m.model_copy(update={"altitude_m": None})
            engine.take_plot(m, m.t_s)
        batches += engine.settle(m.t_s)
    mixed = [b for b in batches if len(b) > 1 and b.scan > 2]
    assert mixed
    for batch in mixed:
        rows = batch.messages()
        for p in rows:
            assert isinstance(p, CorrectedPlot)
            if p.target_id == "T3":
                assert (p.altitude_m, p.altitude_source, p.sigma_altitude_m) == (None,) * 3
            else:
                assert p.altitude_source == "corrected" and p.sigma_altitude_m is not None
        for decode, encode in ((decode_arrow, encode_arrow), (decode_json, encode_json)):
            assert decode(CorrectedScanColumns, encode(batch)).messages() == rows


def test_a_garbled_report_is_not_taken_and_an_offset_that_moved_is_taken_anew():
    """A level reference's 60 samples, one report garbled by 500 ft: not taken (the estimate
    as without it); a step of 300 m that stays (another aircraft on the code, an altimeter
    reset): the first 4 refused, the 5th taken, the estimate started again at the new offset."""
    model = AltitudeModel()
    rng = np.random.default_rng(4)
    h_ref = 6000.0
    mode_c = float(np.round(reads(np.array(h_ref), 990.0, 15.0) / (100 * FT)) * 100 * FT)
    gps = h_ref + 40.0 + rng.normal(0.0, 3.0, 80)
    clean = garbled = altitude_prior(model)
    for k in range(60):
        clean = altitude_update(clean, mode_c, gps[k], 9.0, 4.0 * k, model)
        wrong = mode_c + (500 * FT if k == 30 else 0.0)
        garbled = altitude_update(garbled, wrong, gps[k], 9.0, 4.0 * k, model)
        assert garbled.refused == (1 if k == 30 else 0)
    np.testing.assert_allclose(garbled.x, clean.x, rtol=0, atol=0.5)
    state = clean
    for k in range(60, 80):
        state = altitude_update(state, mode_c, gps[k] + 300.0, 9.0, 4.0 * k, model)
        assert state.refused == (k - 59 if k < 64 else 0)
    height, var = altitude_at(state, model, [mode_c])
    assert abs(height[0] - (h_ref + 40.0 + 300.0)) < 4 * np.sqrt(var[0])
    assert state.samples == 80 - 64
