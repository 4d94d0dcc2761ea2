"""The declared bias vector: its Jacobian, its observability, and what it buys on a scenario."""

import numpy as np
import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.services.core.biasmodel import BiasModel, Parameter, jacobian
from errxfer.services.core.calibration import Geometry
from errxfer.services.core.geometry import cartesian_to_polar, polar_to_cartesian
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import states_at
from tests.offline import take

ALL = (
    Parameter.RANGE_OFFSET,
    Parameter.BEARING_OFFSET,
    Parameter.RANGE_GAIN,
    Parameter.TIME_OFFSET,
)


def measure(b: np.ndarray, p: np.ndarray, v: np.ndarray, t: float) -> np.ndarray:
    """The model written out, independently of `jacobian`: a plot stamped t of a target at
    p + v·t, with range offset, bearing offset, range gain and a clock τ ahead."""
    r, theta = cartesian_to_polar(p + v * (t - b[3]))
    return np.array([r * (1 + b[2]) + b[0], theta + b[1]])


def test_the_jacobian_is_the_derivative_of_the_measurement():
    p, v = np.array([-30_000.0, 20_000.0]), np.array([200.0, -50.0])
    z = measure(np.zeros(4), p, v, 0.0)
    rate = (measure(np.zeros(4), p, v, 1e-3) - measure(np.zeros(4), p, v, -1e-3)) / 2e-3
    c = jacobian(ALL, z, rate)
    for i in range(4):
        step = np.zeros(4)
        step[i] = 1e-6
        numeric = (measure(step, p, v, 0.0) - measure(-step, p, v, 0.0)) / 2e-6
        np.testing.assert_allclose(c[:, i], numeric, rtol=1e-5, atol=1e-12)


def test_a_gain_at_one_range_is_held_and_used_once_the_range_spreads():
    params = ALL[:3]
    model = BiasModel(parameters=params)
    state = model.init((2,))
    var = np.array([30.0**2, 1e-6])

    def take(state, r):
        z = np.array([r, 0.5])
        return model.update(state, np.array([50.0 + 0.002 * r, 0.0]), var, 1.0, Geometry(z))[0]

    for _ in range(50):  # one range: the gain and the offset are one number
        state = take(state, 30_000.0)
    b, _ = model.estimate(state)
    assert list(state.in_use) == [True, True, False]
    assert b[2] == 0.0
    assert b[0] == pytest.approx(110.0, abs=1.0)  # all of it in the offset, while the gain is held
    for r in np.linspace(20_000.0, 50_000.0, 50):
        state = take(state, r)
    b, _ = model.estimate(state)
    assert list(state.in_use) == [True, True, True]
    # exact data: least squares over every sample, the early ones included, gives the truth
    assert b[2] == pytest.approx(0.002, rel=1e-3)
    assert b[0] == pytest.approx(50.0, abs=1.0)


CROSSING = {
    "steps": 300,
    "noise": {"sigma_range_m": 30.0, "sigma_bearing_rad": 0.0005},
    "bias": {"range_m": 50.0, "bearing_rad": 0.002, "range_gain": 0.01, "time_offset_s": 0.5},
    "correlation": {"rho": 0.9},
    "targets": [
        {"id": "T1", "reference": True, "start_m": [-40000, 20000], "velocity_mps": [200, 0]},
        {"id": "T2", "start_m": [-10000, 45000], "velocity_mps": [0, -150]},
        {"id": "T3", "start_m": [30000, 5000], "velocity_mps": [-100, 100]},
    ],
}


def corrected_run(calibrator: dict) -> tuple[CorrectionEngine, list[CorrectedPlot]]:
    scenario = Scenario.model_validate({**CROSSING, "calibrator": calibrator})
    engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    out: list[CorrectedPlot] = []
    for m in feed(scenario, seed=3):
        if isinstance(m, RadarPlot | GpsFix):
            out += take(engine, m, 0.0)
    return engine, out + engine.on_tick(1e9)


def position_rmse(plots: list[CorrectedPlot]) -> float:
    """Against the truth at each corrected plot's own (corrected) time."""
    scenario = Scenario.model_validate(CROSSING)
    ids = [t.id for t in scenario.targets]
    err = []
    for p in plots:
        assert p.target_id is not None
        truth = states_at(scenario, np.array([p.t_s]))[0][ids.index(p.target_id)][:2]
        err.append(polar_to_cartesian(p.range_m, p.bearing_rad) - truth)
    return float(np.sqrt(np.mean(np.sum(np.square(err), axis=-1))))


def test_range_gain_and_time_offset_are_estimated_and_beat_the_offsets_only_model():
    engine, extended = corrected_run({"kind": "bias_model"})
    params = engine.bias_state("R1").parameters
    assert params is not None
    injected = {"range_gain": 0.01, "time_offset_s": 0.5, "bearing_offset_rad": 0.002}
    for name, value in injected.items():
        assert params[name].observable
        assert params[name].value == pytest.approx(value, rel=0.1), name
    _, offsets = corrected_run({"kind": "cumulative"})
    settled = lambda plots: [p for p in plots if p.scan >= 50]  # noqa: E731
    ext, off = position_rmse(settled(extended)), position_rmse(settled(offsets))
    print(f"position RMSE: bias model {ext:.1f} m, offsets only {off:.1f} m")
    assert ext < 0.7 * off


def test_a_batch_of_runs_gives_what_each_run_gives_alone():
    params = ALL[:3]
    model = BiasModel(parameters=params)
    rng = np.random.default_rng(5)
    ranges = np.stack([np.full(30, 30_000.0), np.linspace(20_000.0, 50_000.0, 30)])  # 2 runs
    var = np.array([30.0**2, 1e-6])
    batch = model.init((2, 2))
    alone = [model.init((2,)), model.init((2,))]
    for k in range(30):
        z = np.stack([ranges[:, k], np.full(2, 0.5)], axis=-1)
        delta = np.stack([50.0 + 0.002 * ranges[:, k], np.zeros(2)], axis=-1)
        delta += rng.normal(0.0, [30.0, 1e-3], (2, 2))
        batch, prior = model.update(batch, delta, var, 1.0, Geometry(z))
        for run in range(2):
            alone[run], p = model.update(alone[run], delta[run], var, 1.0, Geometry(z[run]))
            np.testing.assert_allclose(prior.weight[run], p.weight)
    assert list(batch.in_use[0]) == [True, True, False]  # one range: the gain held
    assert list(batch.in_use[1]) == [True, True, True]
    for run in range(2):
        np.testing.assert_allclose(model.estimate(batch)[0][run], model.estimate(alone[run])[0])


def take_leg(model: BiasModel, p0: np.ndarray, v: np.ndarray, scans: int, dt_s: float):
    """A reference flying straight and level from p0 at v, seen with exact offsets (50 m,
    2 mrad) and no gain or clock offset: the bias model's state after each scan."""
    state = model.init((2,))
    var = np.array([30.0**2, 5e-4**2])
    states = []
    for k in range(scans):
        p = p0 + v * k * dt_s
        z = cartesian_to_polar(p)
        rate = (cartesian_to_polar(p + v * 1e-3) - cartesian_to_polar(p - v * 1e-3)) / 2e-3
        delta = np.array([50.0, 0.002])
        state = model.update(state, delta, var, dt_s, Geometry(z, rate))[0]
        states.append(state)
    return states


@pytest.mark.parametrize("offset_sigma", [1.0, 1e3, 1e5])
def test_one_scan_never_switches_on_a_range_gain_or_a_clock_offset(offset_sigma):
    """At one range and one rate, gain and clock offset are more offsets: the data give them no
    information of their own, however wide the offsets' prior (the old test counted the prior:
    a 1 km offset prior made a gain look resolved to ±1 km after one scan)."""
    model = BiasModel(parameters=ALL, initial_sigma=(offset_sigma, 0.1, 0.05, 5.0))
    (state,) = take_leg(model, np.array([30_000.0, 120_000.0]), np.array([220.0, 0.0]), 1, 4.0)
    assert list(state.in_use) == [True, True, False, False]


@pytest.mark.parametrize("offset_sigma", [1.0, 1e3])
def test_a_radial_leg_never_switches_on_a_clock_offset(offset_sigma):
    """Flying straight at the radar, ṙ = -|v| and θ̇ = 0 all along: τ·ṙ is one more range offset,
    so its conditional information is 0, even when a tight prior on the offset would pin τ
    (the gain, with the range spreading, is resolved)."""
    model = BiasModel(parameters=ALL, initial_sigma=(offset_sigma, 0.1, 0.05, 5.0))
    v = -250.0 * np.array([0.6, 0.8])
    states = take_leg(model, np.array([90_000.0, 120_000.0]), v, 150, 4.0)
    assert all(not s.in_use[3] for s in states)
    assert states[-1].in_use[2]


def test_a_short_straight_level_leg_across_the_line_of_sight_resolves_neither():
    """The first minute of a leg across the line of sight at 120 km: the range spreads by
    100 m and the range rate turns by 27 m/s, too little to resolve a gain or a clock offset
    to a fiftieth of their prior sigmas."""
    model = BiasModel(parameters=ALL)
    states = take_leg(model, np.array([-7_000.0, 120_000.0]), np.array([220.0, 0.0]), 15, 4.0)
    assert all(list(s.in_use) == [True, True, False, False] for s in states)
