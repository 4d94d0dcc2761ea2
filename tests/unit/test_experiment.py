"""The paper's claims on its own scenario (Section 6), from the Monte-Carlo the CLI runs."""

from pathlib import Path

import numpy as np
import pytest

from errxfer.schemas import Scenario
from errxfer.services.core.metrics import ESTIMATORS
from errxfer.services.experiment.montecarlo import sweep
from errxfer.services.experiment.report import plot, table

RHOS = (0.2, 0.5, 0.9, 0.99)


@pytest.fixture(scope="module")
def default():
    return {r.rho: r for r in sweep(Scenario(), RHOS, runs=200, seed=0)}


@pytest.fixture(scope="module")
def biased():
    s = Scenario.model_validate({"bias": {"range_m": 100.0, "bearing_rad": 0.002}})
    return {r.rho: r for r in sweep(s, RHOS, runs=200, seed=0)}


@pytest.mark.parametrize("rho", RHOS)
def test_corrected_range_error_is_sigma_root_one_minus_rho(default, rho):
    assert default[rho].rmse_range_m["corrected"] == pytest.approx(
        100.0 * np.sqrt(1 - rho), rel=0.03
    )


@pytest.mark.parametrize("rho", RHOS)
def test_raw_errors_are_the_radars(default, rho):
    assert default[rho].rmse_range_m["raw"] == pytest.approx(100.0, rel=0.02)
    assert default[rho].rmse_bearing_rad["raw"] == pytest.approx(0.001, rel=0.02)


def test_correction_improves_at_every_rho_and_more_with_rho(default):
    ratios = [
        default[r].rmse_position_m["corrected"] / default[r].rmse_position_m["raw"] for r in RHOS
    ]
    assert all(q < 1 for q in ratios)
    assert ratios == sorted(ratios, reverse=True)
    assert ratios[-1] < 0.15


def test_filtering_beats_correction_at_low_rho_and_loses_at_very_high_rho(default):
    pos = {r: default[r].rmse_position_m for r in RHOS}
    assert pos[0.2]["kf_raw"] < pos[0.2]["corrected"]
    assert pos[0.5]["kf_raw"] < pos[0.5]["corrected"]
    assert pos[0.99]["corrected"] < pos[0.99]["kf_raw"]
    assert pos[0.9]["corrected"] == pytest.approx(pos[0.9]["kf_raw"], rel=0.05)


def test_correcting_then_filtering_beats_both(default):
    for r in RHOS:
        pos = default[r].rmse_position_m
        assert pos["kf_corrected"] < min(pos["kf_raw"], pos["corrected"])


@pytest.mark.parametrize("rho", RHOS)
def test_corrected_covariance_is_honest(default, rho):
    assert default[rho].nees["corrected"] == pytest.approx(2.0, rel=0.03)


@pytest.mark.parametrize("rho", RHOS)
def test_with_a_bias_correction_beats_filtering_at_every_rho(biased, default, rho):
    pos = biased[rho].rmse_position_m
    assert pos["corrected"] < pos["kf_raw"]
    # The correction removes the bias: its figures barely move, the filter's grow.
    assert pos["corrected"] == pytest.approx(default[rho].rmse_position_m["corrected"], rel=0.02)
    assert pos["kf_raw"] > 2 * default[rho].rmse_position_m["kf_raw"]


def test_under_the_coefficient_model_the_papers_gain_overcorrects_and_mmse_does_not():
    base = Scenario.model_validate({"correlation": {"model": "coefficient"}})
    paper = sweep(base, [0.2], runs=200, seed=0)[0]
    mmse = sweep(base.model_copy(update={"gain": "mmse"}), [0.2], runs=200, seed=0)[0]
    assert paper.rmse_range_m["corrected"] > paper.rmse_range_m["raw"]
    assert mmse.rmse_range_m["corrected"] < mmse.rmse_range_m["raw"]
    # var ratio 1 - κ² = 0.96 under the optimal gain: RMS ratio √0.96 (plus calibration error)
    assert mmse.rmse_range_m["corrected"] / mmse.rmse_range_m["raw"] == pytest.approx(
        0.98, abs=0.01
    )


def test_same_seed_same_figures():
    a = sweep(Scenario(), [0.5], runs=20, seed=7)[0]
    b = sweep(Scenario(), [0.5], runs=20, seed=7)[0]
    c = sweep(Scenario(), [0.5], runs=20, seed=8)[0]
    assert a.rmse_position_m == b.rmse_position_m
    assert a.rmse_position_m != c.rmse_position_m


def test_correlation_from_distance_runs_and_uses_eq1():
    s = Scenario.model_validate({"correlation": {"alpha_per_m": 2e-4}})  # ρ = exp(-0.1) ≈ 0.905
    r = sweep(s, None, runs=100, seed=0)[0]
    assert r.rho is None
    assert r.rmse_range_m["corrected"] == pytest.approx(100 * np.sqrt(1 - np.exp(-0.1)), rel=0.04)


def test_the_experiment_takes_a_scenario_of_sensors_and_refuses_a_3d_radar():

    base = {
        "steps": 20,
        "targets": [
            {"id": "T1", "reference": True, "start_m": [20000, 30000]},
            {"id": "T2", "start_m": [20000, 30500]},
        ],
    }
    flat = Scenario.model_validate({**base, "sensors": [{"id": "R1", "bias": {"range_m": 80}}]})
    (result,) = sweep(flat, [0.9], 5, 0)
    assert result.rho == 0.9
    tall = Scenario.model_validate({**base, "sensors": [{"id": "R1", "elevation": True}]})
    with pytest.raises(ValueError, match="2-D"):
        sweep(tall, [0.9], 5, 0)


EXAMPLE = Path(__file__).parents[2] / "deploy" / "scenarios" / "four-references.toml"


@pytest.fixture(scope="module")
def four():
    """The example scenario, small: 4 references on a square, targets between, beside, beyond."""
    s = Scenario.load(EXAMPLE).model_copy(update={"steps": 150})
    return sweep(s, None, runs=12, seed=0)[0]


def test_four_references_beat_the_best_single_one_and_the_nearest(four):
    pos = four.rmse_position_m
    assert set(four.single_rmse_position_m) == {"A", "B", "C", "D"}
    assert pos["corrected"] < 0.95 * min(four.single_rmse_position_m.values())
    assert pos["corrected"] < 0.95 * pos["nearest"] < pos["raw"]
    assert four.estimators == ("raw", "corrected", "nearest", "kf_raw", "kf_corrected")
    assert four.nees["corrected"] == pytest.approx(2.0, rel=0.1)


def test_leave_one_out_is_truth_free_and_tracks_the_truth(four):
    """Each reference corrected from the others: its error against its own GPS is its error
    against truth plus the independent GPS error, MSE + 2·σ_g²; its NEES is about n = 2; and it
    is within 10 % of the targets' true corrected RMSE (the issue's figure; 5 % here)."""
    loo = four.leave_one_out
    assert loo.rmse_position_m_vs_gps**2 == pytest.approx(
        loo.rmse_position_m_vs_truth**2 + 2 * 1.0**2, rel=0.01
    )
    assert loo.nees == pytest.approx(2.0, rel=0.1)
    assert loo.rmse_position_m_vs_gps == pytest.approx(four.rmse_position_m["corrected"], rel=0.1)
    assert loo.per_step.shape == (150,)


def test_alpha_is_fitted_from_the_references(four):
    assert four.alpha.pairs == 12 * 150 * 6
    np.testing.assert_allclose(four.alpha.alpha_per_m, 1e-4, rtol=0.2)


def test_one_reference_has_no_multi_reference_columns():
    r = sweep(Scenario(steps=10), [0.9], runs=3, seed=0)[0]
    assert r.estimators == ESTIMATORS
    assert r.leave_one_out is None and r.alpha is None and not r.single_rmse_position_m
    assert set(r.to_json()) == {
        "rho", "rmse_position_m", "rmse_range_m", "rmse_bearing_rad", "nees_position"
    }  # fmt: skip


def test_the_report_shows_the_multi_reference_figures(four, tmp_path):
    text = table([four])
    assert "nearest ref" in text and "LOO vs GPS" in text
    assert f"{four.leave_one_out.rmse_position_m_vs_gps:12.2f}" in text
    doc = four.to_json()
    assert doc["leave_one_out"]["nees"] == four.leave_one_out.nees
    assert set(doc["single_reference_rmse_position_m"]) == {"A", "B", "C", "D"}
    plot([four], tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 10_000
