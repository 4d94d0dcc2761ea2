"""The trust gate's level as a local linear trend (`services.core.trend`) against closed forms
and an independent weighted least-squares fit."""

from __future__ import annotations

import numpy as np
import pytest

from errxfer.services.core.calibration import ExponentialForgetting
from errxfer.services.core.trend import TrendState, predict, shifted, update

LAM = 0.9


def _fed(times: list[float], values: np.ndarray, variances: np.ndarray) -> TrendState:
    state = TrendState.empty(values.shape[1])
    for t, v, var in zip(times, values, variances, strict=True):
        state = update(state, v, var, t, LAM)
    return state


def test_a_ramp_is_followed_with_no_lag_and_a_step_is_as_far_off_as_itself():
    """Noise-free samples on ν = 3 + 2·t in range, -1e-3·t in bearing: the line predicts the
    next sample exactly (the forgotten mean lags it by the slope times (N - 1) samples)."""
    times = [0.0, 1.0, 2.5, 3.0, 4.0, 6.0]
    values = np.array([[3.0 + 2.0 * t, -1e-3 * t] for t in times])
    state = _fed(times, values, np.full((len(times), 2), 1.0))
    m, _ = predict(state, 7.0)
    assert m.tolist() == pytest.approx([17.0, -7e-3], rel=1e-12)
    mean = ExponentialForgetting(LAM).init((2,))
    for v in values:
        mean = ExponentialForgetting(LAM).update(mean, v, np.ones(2), 0.0)[0]
    assert abs(mean.mean[0] - 17.0) > 5.0  # the constant level's lag
    # a shift of every sample moves the line by it
    assert predict(shifted(state, np.array([1.0, 1e-3])), 7.0)[0].tolist() == pytest.approx(
        [16.0, -8e-3], rel=1e-12
    )


def test_a_shift_by_a_line_is_the_trend_of_the_samples_less_that_line():
    """Every sample less c + e·(t - t_a): the same as the line fed the shifted samples, at any
    time it is predicted (the sums are linear in the samples), whatever t_a."""
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.5, 1.5, 9)).tolist()
    values = rng.normal(size=(9, 2))
    variances = rng.uniform(0.5, 2.0, size=(9, 2))
    c, e, t_a = np.array([2.0, -1e-3]), np.array([0.5, 2e-4]), times[-3]
    moved = shifted(_fed(times, values, variances), c, e, t_a)
    less = values - (c + e * (np.array(times)[:, None] - t_a))
    want = _fed(times, less, variances)
    for t in (times[-1], times[-1] + 2.0, times[0]):
        assert predict(moved, t)[0] == pytest.approx(predict(want, t)[0], rel=1e-9, abs=1e-12)
        assert predict(moved, t)[1] == pytest.approx(predict(want, t)[1], rel=1e-12)


def test_the_prediction_and_its_variance_are_the_weighted_least_squares_ones():
    """Against numpy's solve of the weighted normal equations with the weights λ^(k-i) and
    the estimator's variance gᵀ (Xᵀ W Σ W X) g computed from the design matrix itself."""
    rng = np.random.default_rng(7)
    times = np.cumsum(rng.uniform(0.5, 1.5, 12)).tolist()
    values = rng.normal(size=(12, 3))
    variances = rng.uniform(0.5, 2.0, size=(12, 3))
    state = _fed(times, values, variances)
    t = times[-1] + 1.3
    m, var = predict(state, t)
    x = np.column_stack([np.ones(12), np.array(times) - t])  # about t: the value is the intercept
    w = LAM ** np.arange(11, -1, -1)
    for c in range(3):
        normal = x.T @ (w[:, None] * x)
        g = np.linalg.solve(normal, np.array([1.0, 0.0]))
        assert m[c] == pytest.approx(g @ (x.T @ (w * values[:, c])), rel=1e-9)
        assert var[c] == pytest.approx(g @ (x.T @ ((w**2 * variances[:, c])[:, None] * x)) @ g)


def test_one_sample_or_one_time_is_the_forgotten_mean():
    """With every sample at one time no rate can be told: the constant level, the forgotten
    mean of `ExponentialForgetting`, of variance B/A²; before any sample, 0 and inf."""
    assert predict(TrendState.empty(2), 1.0)[1].tolist() == [np.inf, np.inf]
    values = np.array([[1.0, 2.0], [3.0, 0.0], [2.0, 2.0]])
    variances = np.array([[1.0, 4.0], [2.0, 1.0], [1.0, 1.0]])
    state = _fed([5.0, 5.0, 5.0], values, variances)
    cal = ExponentialForgetting(LAM)
    mean = cal.init((2,))
    for v, var in zip(values, variances, strict=True):
        mean = cal.update(mean, v, var, 0.0)[0]
    m, var_m = predict(state, 9.0)
    assert m.tolist() == pytest.approx(cal.estimate(mean)[0].tolist(), rel=1e-12)
    assert var_m.tolist() == pytest.approx(cal.estimate(mean)[1].tolist(), rel=1e-12)
