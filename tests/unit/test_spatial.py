"""The α fit of eq. (1) from references seen together (issue #15): pairs, likelihood, estimate."""

from __future__ import annotations

import numpy as np
import pytest

from errxfer.services.core.correction import RandomTransfer
from errxfer.services.core.reference import Reference
from errxfer.services.core.spatial import (
    MIN_PAIRS,
    alpha_estimate,
    alpha_fit_init,
    alpha_fit_update,
    pair_samples,
)
from errxfer.services.core.transfer import CorrelationModel

SIGMA = np.array([100.0, 1e-3])
GPS_SIGMA_M = 1.0
POSITIONS_M = np.array([[20_000.0, 30_000.0], [24_000.0, 30_000.0], [20_000.0, 34_000.0]])


def transfer(eps1: np.ndarray, positions_m: np.ndarray) -> RandomTransfer:
    """A scan's RandomTransfer with references on axis -2: ε₁ (*B, M, 2) at `positions_m`."""
    m = positions_m.shape[0]
    r = np.linalg.norm(positions_m, axis=-1)
    var_v = SIGMA**2 + np.stack([np.full(m, GPS_SIGMA_M**2), GPS_SIGMA_M**2 / r**2], axis=-1)
    shape = eps1.shape
    ref = Reference(
        z=np.zeros(shape),
        sigma=np.broadcast_to(SIGMA, shape),
        gps_m=np.broadcast_to(positions_m, (*shape[:-1], 2)),
        gps_sigma_m=np.full(shape[:-1], GPS_SIGMA_M),
    )
    return RandomTransfer(
        reference=ref,
        eps1=eps1,
        var_v=np.broadcast_to(var_v, shape),
        covariance=np.zeros((*shape[:-2], 2, m, m)),  # not the pairs' business
        prior_var=np.zeros(shape),
        weight=np.zeros(shape),
    )


def draw(
    rng: np.random.Generator, scans: int, positions_m: np.ndarray, alpha_per_m: float
) -> np.ndarray:
    """ε₁ (scans, M, 2): radar noise jointly Gaussian with corr √exp(-α·d) (variance share) minus
    independent GPS errors, plus an offset common to the scan (a calibration error)."""
    m = positions_m.shape[0]
    d = np.linalg.norm(positions_m[:, None] - positions_m[None], axis=-1)
    chol = np.linalg.cholesky(np.sqrt(np.exp(-alpha_per_m * d)))
    noise = np.einsum("ij,kjc->kic", chol, rng.standard_normal((scans, m, 2))) * SIGMA
    r = np.linalg.norm(positions_m, axis=-1)
    gps = rng.standard_normal((scans, m, 2)) * GPS_SIGMA_M
    gps[..., 1] /= r
    common = rng.standard_normal((scans, 1, 2)) * SIGMA * 3
    return noise - gps + common


def test_pairs_of_one_scan() -> None:
    eps1 = np.array([[10.0, 3.1], [4.0, -3.1], [-2.0, 0.5]])
    samples = pair_samples(transfer(eps1, POSITIONS_M))
    assert samples is not None
    assert samples.first.tolist() == [0, 0, 1] and samples.second.tolist() == [1, 2, 2]
    np.testing.assert_allclose(samples.distance_m, [4000.0, 4000.0, 4000.0 * np.sqrt(2)])
    np.testing.assert_allclose(samples.diff[:, 0], [6.0, 12.0, 6.0])
    np.testing.assert_allclose(samples.diff[0, 1], 6.2 - 2 * np.pi)  # wrapped
    np.testing.assert_allclose(samples.sigma_product, np.broadcast_to(SIGMA**2, (3, 2)))
    assert pair_samples(transfer(eps1[:1], POSITIONS_M[:1])) is None


def test_two_references_give_the_gaussian_likelihood_of_their_difference() -> None:
    """M = 2: ℓ(α) = -½·(log s² + c²/s²), s² = var vᵢ + var vⱼ - 2·κ·σᵢσⱼ, summed over scans."""
    rng = np.random.default_rng(3)
    eps1 = draw(rng, 5, POSITIONS_M[:2], 1e-4)
    rt = transfer(eps1, POSITIONS_M[:2])
    for model in CorrelationModel:
        fit = alpha_fit_update(alpha_fit_init(2, model), pair_samples(rt))
        rho = np.exp(-fit.alpha_grid_per_m * 4000.0)
        kappa = np.sqrt(rho) if model is CorrelationModel.VARIANCE_SHARE else rho
        for ch in range(2):
            s2 = rt.var_v[0, 0, ch] + rt.var_v[0, 1, ch] - 2 * kappa * SIGMA[ch] ** 2
            c = eps1[:, 0, ch] - eps1[:, 1, ch]
            expected = -0.5 * (5 * np.log(s2) + np.sum(c**2) / s2)
            np.testing.assert_allclose(fit.loglik[ch], expected, rtol=1e-9)
        assert fit.pairs.tolist() == [5, 5]


def test_no_estimate_before_enough_pairs_and_nonfinite_scans_left_out() -> None:
    rng = np.random.default_rng(4)
    fit = alpha_fit_init(2, CorrelationModel.VARIANCE_SHARE)
    fit = alpha_fit_update(
        fit, pair_samples(transfer(draw(rng, 1, POSITIONS_M, 1e-4), POSITIONS_M))
    )
    est = alpha_estimate(fit)
    assert est.pairs == 3 < MIN_PAIRS and np.all(np.isnan(est.alpha_per_m))
    eps1 = draw(rng, 4, POSITIONS_M, 1e-4)
    eps1[1, 2, 0] = np.nan  # one scan's range of one reference lost: that scan's range only
    fit = alpha_fit_update(fit, pair_samples(transfer(eps1, POSITIONS_M)))
    assert fit.pairs.tolist() == [3 + 9, 3 + 12]
    assert np.all(np.isfinite(fit.loglik))
    assert alpha_fit_update(fit, None) is fit


@pytest.mark.parametrize("alpha_per_m", [3e-5, 1e-4, 4e-4])
def test_the_sd_covers_the_error(alpha_per_m: float) -> None:
    """30 independent fits of 300 scans of 4 references 4-5 km apart: the errors' z-scores
    (α̂ - α)/sd spread like N(0, 1) (their sd within [0.7, 1.4], |z| < 4); at α = 1e-4 /m
    every fit is within 20 % of α."""
    positions = np.array([[20_000.0, 30_000.0], [24_000.0, 30_000.0], [20_000.0, 34_000.0],
                          [17_000.0, 27_000.0]])  # fmt: skip
    rng = np.random.default_rng(5)
    z = []
    for _ in range(30):
        rt = transfer(draw(rng, 300, positions, alpha_per_m), positions)
        est = alpha_estimate(
            alpha_fit_update(alpha_fit_init(2, CorrelationModel.VARIANCE_SHARE), pair_samples(rt))
        )
        assert est.pairs == 300 * 6
        if alpha_per_m == 1e-4:
            np.testing.assert_allclose(est.alpha_per_m, alpha_per_m, rtol=0.2)
        z.append((est.alpha_per_m - alpha_per_m) / est.sd_per_m)
    scores = np.array(z)
    assert np.all(np.abs(scores) < 4.0)
    assert 0.7 < np.std(scores) < 1.4
