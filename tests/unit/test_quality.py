"""The quality monitor: leave-one-out RMSE, mean NEES and its chi-square band, the alarm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from errxfer.services.core.quality import (
    CHI2_1_MEDIAN,
    QualityConfig,
    QualityState,
    ScatterState,
    nees_band,
    scan_residuals,
    scatter_band,
    scatter_scale,
    scatter_update,
    update,
)


def test_band_of_one_sample_of_two_dof_is_the_exponential_quantiles() -> None:
    """χ² of 2 dof is exponential of mean 2: its quantile is -2·ln(1 - p)."""
    lo, hi = nees_band(1, 2)
    assert lo == pytest.approx(-2 * math.log(0.975), rel=1e-12)
    assert hi == pytest.approx(-2 * math.log(0.025), rel=1e-12)


def test_band_of_two_samples_divides_the_four_dof_quantiles_by_two() -> None:
    """χ² of 4 dof: CDF 1 - e^(-x/2)·(1 + x/2), solved here by bisection."""
    for p, got in zip((0.025, 0.975), nees_band(2, 2), strict=True):
        x = brentq(lambda x, p=p: 1 - math.exp(-x / 2) * (1 + x / 2) - p, 1e-9, 100.0)
        assert got == pytest.approx(x / 2, rel=1e-9)


def test_band_narrows_round_the_dof_as_samples_grow() -> None:
    lo, hi = nees_band(2000, 3)
    assert lo < 3 < hi
    # the normal approximation of χ²: mean n, sd √(2n/K)
    assert hi - 3 == pytest.approx(1.96 * math.sqrt(2 * 3 / 2000), rel=0.02)


def draws(rng: np.random.Generator, m: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """M residuals (range m, bearing rad) of stated sd (20 m, 1e-3 rad), drawn `scale` times it,
    and their NEES against the stated variance."""
    sd = np.array([20.0, 1e-3])
    e = rng.normal(size=(m, 2)) * sd * scale
    return e, np.sum(np.square(e / sd), axis=-1)


def test_window_rmse_and_nees_are_the_last_scans_sums() -> None:
    rng = np.random.default_rng(1)
    config = QualityConfig(window_scans=7, alarm_s=5.0)
    state, kept = QualityState(), []
    for k in range(20):
        m = 2 + k % 3
        e, nees = draws(rng, m, 1.0)
        r = rng.uniform(5e3, 5e4, size=m)
        kept.append((e, nees, r))
        state, q = update(state, scan_residuals(float(k), e, nees, r), config)
    e = np.concatenate([x[0] for x in kept[-7:]])
    nees = np.concatenate([x[1] for x in kept[-7:]])
    r = np.concatenate([x[2] for x in kept[-7:]])
    assert q.samples == len(e)
    np.testing.assert_allclose(q.rmse, np.sqrt(np.mean(e**2, axis=0)), rtol=1e-12)
    position = np.hypot(e[:, 0], r * e[:, 1])
    assert q.rmse_position_m == pytest.approx(np.sqrt(np.mean(position**2)), rel=1e-12)
    assert q.nees == pytest.approx(np.mean(nees), rel=1e-12)
    assert q.band == nees_band(len(e), 2)


def run(scale: float, scans: int, config: QualityConfig, seed: int = 3) -> list:
    rng = np.random.default_rng(seed)
    state, out = QualityState(), []
    for k in range(scans):
        e, nees = draws(rng, 4, scale)
        state, q = update(state, scan_residuals(float(k), e, nees, np.full(4, 2e4)), config)
        out.append(q)
    return out


def test_a_correct_model_stays_quiet() -> None:
    """With alarm_s twice the window's duration, a window out of its band by chance (5 % of
    them) does not alarm: the next window's samples would have to be out too."""
    for seed in range(3):
        qs = run(1.0, 2000, QualityConfig(window_scans=50, alarm_s=100.0), seed=seed)
        assert not any(q.alarm for q in qs)
    inside = np.mean([q.band[0] <= q.nees <= q.band[1] for q in qs[50:]])
    assert inside > 0.85  # 95 % nominal; neighbouring windows share their samples


def test_too_optimistic_a_model_raises_the_alarm_after_alarm_s_and_says_why() -> None:
    config = QualityConfig(window_scans=20, alarm_s=12.0)
    qs = run(1.6, 200, config)  # errors 1.6 times what the covariance says: NEES ≈ 2·2.56
    first = next(i for i, q in enumerate(qs) if q.alarm)
    out = next(i for i, q in enumerate(qs) if q.nees > q.band[1])
    assert first - out == 12  # one scan per second of the scans' clock
    assert all(q.alarm for q in qs[first:])
    reason = qs[-1].reason
    assert reason is not None
    assert "above its band" in reason and "too optimistic" in reason
    assert f"[{qs[-1].band[0]:.2f}, {qs[-1].band[1]:.2f}]" in reason


def test_too_pessimistic_a_model_alarms_below_and_the_alarm_clears_when_it_comes_back() -> None:
    config = QualityConfig(window_scans=10, alarm_s=5.0)
    rng = np.random.default_rng(5)
    state = QualityState()
    seen = []
    for k in range(120):
        e, nees = draws(rng, 3, 0.5 if k < 60 else 1.0)
        state, q = update(state, scan_residuals(float(k), e, nees, np.full(3, 1e4)), config)
        seen.append(q)
    assert seen[59].alarm
    assert seen[59].reason is not None and "too pessimistic" in seen[59].reason
    assert not seen[-1].alarm and seen[-1].reason is None


def test_bad_shapes_and_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="residual"):
        scan_residuals(0.0, np.zeros((2, 2)), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="window"):
        QualityConfig(window_scans=0)
    with pytest.raises(ValueError, match="probability"):
        QualityConfig(probability=1.0)


# -- a reference's scatter against its declared noise -----------------------------------------
def test_scatter_band_is_where_the_median_of_w_chi2_1_is_with_probability_p() -> None:
    """P(median <= x) = P(at least j of W below x) = P(Bin(W, F(x)) >= j), F the χ²₁ CDF
    1 - 2Q(√x) = erf(√(x/2)): at the band's ends (times χ²₁'s median) it is (1 ∓ p)/2."""
    from scipy.stats import binom

    for window, p in [(21, 0.99999), (11, 0.99), (31, 0.9999)]:
        j, median = (window + 1) // 2, CHI2_1_MEDIAN
        assert math.erf(math.sqrt(median / 2)) == pytest.approx(0.5, abs=1e-15)
        for end, want in zip(scatter_band(window, p), ((1 - p) / 2, (1 + p) / 2), strict=True):
            f = math.erf(math.sqrt(end * median / 2))
            assert binom.sf(j - 1, window, f) == pytest.approx(want, rel=1e-9)
    with pytest.raises(ValueError, match="odd"):
        scatter_band(20, 0.99)


def _scatter(errors: np.ndarray, declared: np.ndarray, window: int = 21) -> np.ndarray | None:
    state = ScatterState()
    for delta in errors:
        state = scatter_update(state, delta, np.square(declared), window)
    return scatter_scale(state, window)


def test_scatter_is_the_real_variance_over_the_declared_whatever_the_bias() -> None:
    """Errors of a bias (a constant, a slow ramp) plus noise 10 times the declared σ in range,
    the declared in bearing: ŝ near 100 in range and 1 in bearing, out of the band and in it;
    a GPS step of 50 σ in the window, and a bearing across ±π, leave ŝ in the band (the median
    moves one place, the difference is wrapped). None until 21 differences are in."""
    rng = np.random.default_rng(11)
    declared = np.array([5.0, 2e-4])
    k = np.arange(200)[:, None]
    bias = np.array([150.0, math.pi - 1e-4]) + k * np.array([0.5, 0.0])  # 0.1 σ a sample
    real = np.array([50.0, 2e-4])
    errors = bias + rng.standard_normal((200, 2)) * real
    errors[:, 1] = (errors[:, 1] + math.pi) % (2 * math.pi) - math.pi  # across ±π
    lo, hi = scatter_band(21, 0.99999)
    assert _scatter(errors[:21], declared) is None
    scale = _scatter(errors, declared)
    assert scale is not None
    assert scale[0] > hi and 40 < scale[0] < 250  # ~100: the median of 21 is within ±60 %
    assert lo < scale[1] < hi
    right = bias + rng.standard_normal((200, 2)) * declared
    right[150:, 0] += 50 * declared[0]  # a step: one large difference, then none
    right[:, 1] = (right[:, 1] + math.pi) % (2 * math.pi) - math.pi
    scale = _scatter(right[:160], declared)
    assert scale is not None and np.all((lo < scale) & (scale < hi))
    too_large = bias + rng.standard_normal((200, 2)) * declared / 10  # declared 10 times real
    scale = _scatter(too_large, declared)
    assert scale is not None and np.all(scale < lo)
