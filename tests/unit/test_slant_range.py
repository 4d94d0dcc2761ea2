"""A 2-D radar's slant range: the projection to the ground, the reference's error, the simulator,
and the settings that name it; the bearing offset in a feed's convention; the live ρ."""

from __future__ import annotations

from typing import get_args

import numpy as np
import pytest

from errxfer.schemas import GpsFix, RadarPlot, Scenario
from errxfer.schemas.messages import AzimuthConventionName
from errxfer.services.core.frames import AzimuthConvention, offset_from_bearing
from errxfer.services.core.geometry import ground_position, polar_to_cartesian
from errxfer.services.core.reference import Reference, reference_error
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import has_height, simulate, states_at
from tests.offline import take


def test_a_slant_range_projects_to_the_ground_with_the_height_s_uncertainty():
    r, b, dh, sigma_h = 110_000.0, -2.0, 9_500.0, 400.0
    cov = np.array([[60.0**2, 0.01], [0.01, 0.0008**2]])
    xy, cov_xy = ground_position(r, b, None, cov, height_m=dh, sigma_height_m=sigma_h)
    np.testing.assert_allclose(xy, np.sqrt(r**2 - dh**2) * np.array([np.cos(b), np.sin(b)]))
    rng = np.random.default_rng(4)
    draws = rng.multivariate_normal([r, b], cov, 400_000)
    h = dh + sigma_h * rng.standard_normal(len(draws))
    ground = polar_to_cartesian(np.sqrt(draws[:, 0] ** 2 - h**2), draws[:, 1])
    np.testing.assert_allclose(np.cov(ground.T), cov_xy, rtol=0.02, atol=20.0)
    # a ground range, or no height at all, is the plain polar projection
    plain = polar_to_cartesian(r, b)
    np.testing.assert_array_equal(ground_position(r, b, None, cov, dh, sigma_h, False)[0], plain)
    np.testing.assert_array_equal(ground_position(r, b, None, cov)[0], plain)
    with pytest.raises(ValueError, match="not longer than the height"):
        ground_position(5_000.0, b, None, cov, height_m=dh)


def test_an_unknown_height_widens_the_ground_range_even_at_zero_height():
    r, s = 40_000.0, 3_000.0
    cov = np.diag([50.0**2, 0.001**2])
    _, known = ground_position(r, 0.0, None, cov)
    _, unknown = ground_position(r, 0.0, None, cov, height_m=0.0, sigma_height_m=s)
    rho = np.sqrt(r * r)
    assert unknown[0, 0] == pytest.approx(known[0, 0] + s**4 / (2 * rho**2))  # second order


def test_a_2d_radar_s_reference_error_is_against_its_slant_range():
    p = np.array([60_000.0, 80_000.0, 10_000.0])  # ground 100 km, slant 100.4988 km
    slant = float(np.linalg.norm(p))
    ref = Reference(
        z=np.array([slant + 150.0, np.arctan2(p[1], p[0]) + 0.001]),
        sigma=np.array([50.0, 0.001]),
        gps_m=p,
        gps_sigma_m=np.asarray(2.0),
        gps_sigma_z_m=np.asarray(10.0),
    )
    delta, var = reference_error(ref)
    np.testing.assert_allclose(delta, [150.0, 0.001], atol=1e-9)
    phi = np.arctan2(p[2], 100_000.0)
    want_r = 50.0**2 + 4.0 * np.cos(phi) ** 2 + 100.0 * np.sin(phi) ** 2
    np.testing.assert_allclose(var, [want_r, 0.001**2 + 4.0 / 100_000.0**2])


AIRLINER = {
    "steps": 5,
    "targets": [
        {"id": "T1", "reference": True, "start_m": [0, 120_000], "altitude_m": 10_000},
        {"id": "T2", "start_m": [100_000, 0], "altitude_m": 8_000, "climb_mps": 10},
    ],
    "noise": {"sigma_range_m": 1e-3, "sigma_bearing_rad": 1e-6},  # the contract's least
    "radar": {"z_m": 200.0},
    "gps": {"sigma_m": 1e-3},
}


def test_the_simulator_s_2d_radar_measures_slant_range_at_height_with_mode_c():
    scenario = Scenario.model_validate(AIRLINER | {"feed": {"mode_c": True, "gps_phase_s": 0}})
    assert has_height(scenario)
    m = simulate(scenario, 1, np.random.default_rng(0))
    dh = m.height - 200.0  # type: ignore[operator]
    ground = np.hypot(*np.moveaxis(m.truth[..., :2], -1, 0))
    np.testing.assert_allclose(m.z[0, ..., 0], np.hypot(ground, dh), atol=1e-2)
    messages = feed(scenario, 1)
    plots = [x for x in messages if isinstance(x, RadarPlot)]
    assert {p.altitude_m for p in plots if p.target_id == "T1"} == {10_000.0}
    fixes = [x for x in messages if isinstance(x, GpsFix)]
    assert all(f.z_m is not None and abs(f.z_m - 10_000.0) < 10 for f in fixes)


def test_a_flat_scenario_keeps_its_ground_range_and_its_fixes_without_height():
    flat = Scenario()
    assert not has_height(flat)
    messages = feed(flat, 1)
    assert all(getattr(x, "z_m", None) is None for x in messages)
    assert all(getattr(x, "altitude_m", None) is None for x in messages)


def test_the_correction_takes_the_default_height_for_a_fix_without_one_and_ground_on_request():
    scenario = Scenario.model_validate(AIRLINER | {"feed": {"gps_phase_s": 0}})
    messages = feed(scenario, 2)
    flat_fixes = [
        x.model_copy(update={"z_m": None}) if isinstance(x, GpsFix) else x for x in messages
    ]

    def range_offset(msgs: list, **settings: object) -> float:
        engine = CorrectionEngine(
            CorrectionSettings.from_scenario(scenario, **settings).engine_config()
        )
        for x in msgs:
            if isinstance(x, GpsFix | RadarPlot):
                take(engine, x, 0.0)
        engine.on_tick(1e9)
        return engine.bias_state("R1").range_m

    t = np.arange(5.0)
    ground = np.hypot(*states_at(scenario, t)[:, 0, :2].T)
    excess = np.mean(np.hypot(ground, 10_000.0 - 200.0) - ground)
    assert range_offset(messages) == pytest.approx(0.0, abs=1e-2)
    assert range_offset(flat_fixes, default_altitude_m=10_000.0) == pytest.approx(0.0, abs=1e-2)
    assert range_offset(messages, ground_range=["R1"]) == pytest.approx(excess, abs=1e-2)


@pytest.mark.parametrize(
    ("convention", "want"),
    [("east_ccw_rad", -0.0014), ("east_ccw_deg", np.degrees(-0.0014)), ("north_cw_rad", 0.0014)],
)
def test_a_bearing_offset_in_a_feed_s_convention_flips_and_scales_but_does_not_shift(
    convention, want
):
    assert offset_from_bearing(-0.0014, AzimuthConvention(convention)) == pytest.approx(want)
    assert offset_from_bearing(np.radians(-0.08), AzimuthConvention.NORTH_CW_DEG) == (
        pytest.approx(0.08)
    )


def test_the_wire_names_the_core_s_azimuth_conventions():
    assert set(get_args(AzimuthConventionName)) == {c.value for c in AzimuthConvention}


def test_a_live_correction_defaults_to_no_random_transfer_and_a_scenario_keeps_its_rho():
    assert CorrectionSettings().correlation.rho_pair == (0.0, 0.0)
    assert not CorrectionSettings().transfers_random_error
    coefficient = CorrectionSettings(correlation={"model": "coefficient"})
    assert coefficient.correlation.rho_pair == (0.0, 0.0)
    assert CorrectionSettings(correlation={"alpha_per_m": 1e-4}).transfers_random_error
    assert CorrectionSettings.from_scenario(Scenario()).correlation.rho_pair == (0.9, 0.9)
    assert CorrectionSettings.from_scenario(
        Scenario.model_validate({"correlation": {"rho": 0.5}})
    ).correlation.rho_pair == (0.5, 0.5)
