"""The simulator with many references (issue #15): trajectories, jointly Gaussian errors, feeds."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.schemas.scenario import Scenario
from errxfer.services.core.correction import RandomTransfer
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.core.reference import Reference, reference_error
from errxfer.services.core.spatial import (
    alpha_estimate,
    alpha_fit_init,
    alpha_fit_update,
    pair_samples,
)
from errxfer.services.core.transfer import CorrelationModel, wrap_channels
from errxfer.services.simulator import scenario as scenario_module
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import (
    reference_indices,
    semidefinite_cholesky,
    simulate,
    states_at,
)

# four references on a 4 km square around a target X, and a target Y beyond them
SQUARE: list[dict[str, Any]] = [
    {"id": "A", "reference": True, "start_m": (18_000.0, 28_000.0)},
    {"id": "B", "reference": True, "start_m": (22_000.0, 28_000.0)},
    {"id": "C", "reference": True, "start_m": (18_000.0, 32_000.0)},
    {"id": "D", "reference": True, "start_m": (22_000.0, 32_000.0)},
    {"id": "X", "start_m": (20_000.0, 30_000.0)},
    {"id": "Y", "start_m": (26_000.0, 30_000.0)},
]


def test_a_scenario_has_one_or_more_references_and_one_or_more_others() -> None:
    with pytest.raises(ValidationError, match="at least one target must be a reference"):
        Scenario(targets=[{"id": "A", "start_m": (1, 2)}, {"id": "B", "start_m": (3, 4)}])
    with pytest.raises(ValidationError, match="must not be a reference"):
        Scenario(targets=[{**t, "reference": True} for t in SQUARE])
    s = Scenario(targets=SQUARE)
    assert [t.id for t in s.references] == ["A", "B", "C", "D"]
    assert reference_indices(s) == [0, 1, 2, 3]
    with pytest.raises(ValidationError, match="turn_rate_rad_per_s"):
        Scenario(targets=[*SQUARE[:2], {"id": "Z", "start_m": (0, 1), "legs": [
            {"duration_s": 10, "turn_rate_rad_per_s": 2.0}]}])  # fmt: skip


def test_legs_straight_and_coordinated_turn() -> None:
    """A half turn at ω from v = (-150, 0) takes π/ω s, keeps the speed, reverses the velocity and
    moves the target 2·|v|/ω to its left (counter-clockwise; heading west: south); then a leg at
    a new velocity from its start, then straight on."""
    omega, speed = 0.05, 150.0
    half = np.pi / omega
    target = {
        "id": "T",
        "start_m": (1000.0, 2000.0),
        "velocity_mps": (-speed, 0.0),
        "legs": [
            {"duration_s": 10.0},
            {"duration_s": half, "turn_rate_rad_per_s": omega},
            {"duration_s": 20.0, "velocity_mps": (0.0, 50.0)},
        ],
    }
    s = Scenario(targets=[SQUARE[0], target])
    t = np.array([-5.0, 10.0, 10.0 + half / 2, 10.0 + half, 20.0 + half, 30.0 + half, 40.0 + half])
    x = states_at(s, t)[:, 1]
    r = speed / omega
    expected = [
        [1750.0, 2000.0, -speed, 0.0],
        [-500.0, 2000.0, -speed, 0.0],
        [-500.0 - r, 2000.0 - r, 0.0, -speed],
        [-500.0, 2000.0 - 2 * r, 0.0, 50.0],  # the next leg's velocity from its start
        [-500.0, 2000.0 - 2 * r + 500.0, 0.0, 50.0],
        [-500.0, 2000.0 - 2 * r + 1000.0, 0.0, 50.0],
        [-500.0, 2000.0 - 2 * r + 1500.0, 0.0, 50.0],
    ]
    np.testing.assert_allclose(x, expected, atol=1e-6)
    tt = np.linspace(0.0, 9.99 + half, 2001)  # the velocity is the position's derivative
    xs = states_at(s, tt)[:, 1]
    np.testing.assert_allclose(np.gradient(xs[:, 0], tt), xs[:, 2], atol=0.05)
    np.testing.assert_allclose(np.hypot(xs[:, 2], xs[:, 3]), speed)


def test_one_reference_draws_are_todays() -> None:
    """One reference, one other target: n_ref = σ·w_ref, n₂ = κ·n_ref + √(1-κ²)·σ·w₂ from the same
    draws (the paper's Section 6 numbers are unchanged), the GPS after them."""
    s = Scenario(steps=5, correlation={"rho": 0.5})
    rng = np.random.default_rng(11)
    m = simulate(s, 3, rng)
    rng = np.random.default_rng(11)
    sigma = np.array([100.0, 1e-3])
    w = rng.standard_normal((3, 5, 2, 2)) * sigma
    gps = rng.standard_normal((3, 5, 2))
    kappa = np.sqrt(0.5)
    noise = np.stack([w[:, :, 0], kappa * w[:, :, 0] + np.sqrt(1 - kappa**2) * w[:, :, 1]], 2)
    polar = cartesian_to_polar(m.truth[..., :2])
    np.testing.assert_allclose(m.z, wrap_channels(polar + noise), rtol=1e-12)
    np.testing.assert_allclose(m.gps_xy[:, :, 0], m.truth[None, :, 0, :2] + gps)


@pytest.mark.parametrize(
    ("correlation", "model"),
    [({"alpha_per_m": 1e-4}, "variance_share"), ({"rho": 0.6}, "coefficient")],
)
def test_errors_are_jointly_gaussian_over_every_pair(correlation: dict, model: str) -> None:
    """Over 6000 runs of one scan, the errors' sample covariance is κ(ρ(d_ij))·σ² between every
    pair: ρ = exp(-α·d) of the true distance or the fixed ρ, κ = √ρ or ρ (within 4 sd)."""
    s = Scenario(steps=1, targets=SQUARE, correlation={**correlation, "model": model})
    m = simulate(s, 6000, np.random.default_rng(12))
    err = wrap_channels(m.z[:, 0] - cartesian_to_polar(m.truth[0, :, :2]))  # (runs, T, 2)
    p = np.array([t["start_m"] for t in SQUARE])
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    rho = np.exp(-1e-4 * d) if "alpha_per_m" in correlation else np.where(d > 0, 0.6, 1.0)
    kappa = np.sqrt(rho) if model == "variance_share" else rho
    for ch, sigma in enumerate((100.0, 1e-3)):
        sample = np.corrcoef(err[..., ch].T)
        sd = (1 - kappa**2) / np.sqrt(6000)  # of a sample correlation
        assert np.all(np.abs(sample - kappa) <= 4 * sd + 1e-12)
        np.testing.assert_allclose(np.std(err[..., ch], axis=0), sigma, rtol=0.04)


def test_a_perfect_correlation_copies_the_noise() -> None:
    a = np.ones((2, 3, 3))
    chol = semidefinite_cholesky(a)
    np.testing.assert_array_equal(chol[..., 0], 1.0)
    np.testing.assert_array_equal(chol[..., 1:], 0.0)
    rng = np.random.default_rng(13)
    b = rng.standard_normal((4, 4))
    spd = b @ b.T + np.eye(4)
    np.testing.assert_allclose(semidefinite_cholesky(spd), np.linalg.cholesky(spd), rtol=1e-12)


def test_the_feed_streams_every_references_gps_and_every_targets_plots() -> None:
    s = Scenario(steps=4, targets=SQUARE, feed={"gps_rate_hz": 2.0})
    messages = feed(s, 14)
    fixes = [m for m in messages if isinstance(m, GpsFix)]
    plots = [m for m in messages if isinstance(m, RadarPlot)]
    by_ref = {t["id"]: [f for f in fixes if f.target_id == t["id"]] for t in SQUARE[:4]}
    assert {k: len(v) for k, v in by_ref.items()} == {k: 7 for k in "ABCD"}  # 0.05 s to 3.05 s
    assert {f.target_id for f in fixes} == set("ABCD")
    assert sorted(str(p.target_id) for p in plots if p.scan == 0) == list("ABCDXY")
    a = np.array([[f.x_m, f.y_m] for f in by_ref["A"]])
    b = np.array([[f.x_m, f.y_m] for f in by_ref["B"]])
    err = np.r_[a - SQUARE[0]["start_m"], b - SQUARE[1]["start_m"]]
    assert np.all(np.abs(err) < 5.0) and np.std(err[:7] - err[7:]) > 0.1  # each its own error


def test_alpha_fitted_from_a_simulated_scenario_within_20_percent() -> None:
    """Four references on a 4 km square, flying, α = 1e-4 /m: after 300 scans the fit is within
    20 % of α in both channels, and within 3 of its sd."""
    targets = [{**t, "velocity_mps": (-150.0, 40.0)} for t in SQUARE]
    s = Scenario(steps=300, targets=targets, correlation={"alpha_per_m": 1e-4})
    m = simulate(s, 1, np.random.default_rng(15))
    refs = reference_indices(s)
    fit = alpha_fit_init(2, CorrelationModel.VARIANCE_SHARE)
    sigma = np.broadcast_to([100.0, 1e-3], (len(refs), 2))
    for k in range(s.steps):
        ref = Reference(
            z=m.z[0, k, refs], sigma=sigma, gps_m=m.gps_xy[0, k], gps_sigma_m=np.ones(len(refs))
        )
        delta, var_v = reference_error(ref)
        eps1 = delta - delta.mean(axis=0)  # any common calibration: it cancels in the pairs
        zeros = np.zeros_like(delta)
        rt = RandomTransfer(ref, eps1, var_v, np.zeros((2, 4, 4)), zeros[0], zeros)
        fit = alpha_fit_update(fit, pair_samples(rt))
    est = alpha_estimate(fit)
    assert est.pairs == 300 * 6
    np.testing.assert_allclose(est.alpha_per_m, 1e-4, rtol=0.2)
    assert np.all(np.abs(est.alpha_per_m - 1e-4) < 3 * est.sd_per_m)


def test_the_errors_are_drawn_in_chunks_of_scans_with_the_same_numbers(monkeypatch) -> None:
    """The T×T correlation factors are made a few scans at a time (memory bounded by
    CHUNK_ELEMENTS), drawing the same numbers as all at once."""
    s = Scenario(steps=7, targets=SQUARE, correlation={"alpha_per_m": 1e-4})
    whole = simulate(s, 2, np.random.default_rng(16))
    monkeypatch.setattr(scenario_module, "CHUNK_ELEMENTS", 3 * 2 * len(SQUARE) ** 2)  # 3 scans
    chunked = simulate(s, 2, np.random.default_rng(16))
    np.testing.assert_array_equal(chunked.z, whole.z)
