from typing import Any

import numpy as np
import pytest

from errxfer.services.core.calibration import (
    Calibrator,
    CumulativeMean,
    ExponentialForgetting,
    RandomWalkKalman,
    SlidingWindowMean,
)

SIGMA = np.array([100.0, 0.001])
BIAS = np.array([57.0, -0.0021])
ALL: list[Calibrator[Any]] = [
    CumulativeMean(),
    SlidingWindowMean(length=40),
    ExponentialForgetting(factor=0.97),
    RandomWalkKalman(
        q_range_m2_per_s=0.05,
        q_bearing_rad2_per_s=1e-11,
        initial_sigma_range_m=1e3,
        initial_sigma_bearing_rad=0.1,
    ),
]
IDS = [type(c).kind for c in ALL]


def feed(calibrator, deltas, variance):
    state = calibrator.init(deltas.shape[1:])
    priors = []
    for d in deltas:
        state, prior = calibrator.update(state, d, variance, 1.0)
        priors.append(prior)
    return state, priors


@pytest.mark.parametrize("calibrator", ALL, ids=IDS)
def test_converges_to_an_injected_bias_within_three_sigma(calibrator):
    rng = np.random.default_rng(11)
    deltas = BIAS + rng.standard_normal((600, 2)) * SIGMA
    state, _ = feed(calibrator, deltas, SIGMA**2)
    est, var = calibrator.estimate(state)
    assert np.all(np.abs(est - BIAS) <= 3 * np.sqrt(var))
    assert calibrator.count(state) == 600


@pytest.mark.parametrize("calibrator", ALL, ids=IDS)
def test_reported_variance_is_the_error_variance_over_many_channels(calibrator):
    """4,000 independent channels: the empirical variance of δ̄ - b matches what D reports."""
    rng = np.random.default_rng(12)
    n = 4000
    deltas = BIAS + rng.standard_normal((150, n, 2)) * SIGMA
    state, _ = feed(calibrator, deltas, np.broadcast_to(SIGMA**2, (n, 2)))
    est, var = calibrator.estimate(state)
    err_var = np.var(est - BIAS, axis=0)
    if isinstance(calibrator, RandomWalkKalman):
        # The filter's P also holds the random walk it assumes (q > 0); the bias here is constant.
        assert np.all(err_var <= var.mean(axis=0) * 1.06)
        assert np.all(err_var >= var.mean(axis=0) * 0.5)
    else:
        np.testing.assert_allclose(err_var, var.mean(axis=0), rtol=0.06)


@pytest.mark.parametrize("calibrator", ALL, ids=IDS)
def test_each_update_is_a_blend_of_the_prior_estimate_and_the_sample(calibrator):
    rng = np.random.default_rng(13)
    deltas = rng.standard_normal((90, 2)) * SIGMA
    state = calibrator.init((2,))
    for k, d in enumerate(deltas):
        before, _ = calibrator.estimate(state)
        state, prior = calibrator.update(state, d, SIGMA**2, 1.0)
        after, _ = calibrator.estimate(state)
        a = prior.weight
        if isinstance(calibrator, SlidingWindowMean):
            kept = deltas[max(0, k - calibrator.length + 1) : k]  # the samples that stay
            before = kept.mean(axis=0) if len(kept) else np.zeros(2)
        if k == 0 and not isinstance(calibrator, RandomWalkKalman):
            assert np.all(a == 1.0)
            assert np.all(np.isinf(prior.variance))
        np.testing.assert_allclose(after, (1 - a) * before + a * d, rtol=1e-12, atol=1e-15)


def test_cumulative_mean_is_the_mean():
    deltas = np.random.default_rng(1).standard_normal((77, 2)) * SIGMA
    state, _ = feed(CumulativeMean(), deltas, SIGMA**2)
    est, var = CumulativeMean().estimate(state)
    np.testing.assert_allclose(est, deltas.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(var, SIGMA**2 / 77, rtol=1e-12)


def test_window_mean_is_the_mean_of_the_last_samples():
    cal = SlidingWindowMean(length=10)
    deltas = np.random.default_rng(2).standard_normal((33, 2))
    state, priors = feed(cal, deltas, np.ones(2))
    est, var = cal.estimate(state)
    np.testing.assert_allclose(est, deltas[-10:].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(var, np.full(2, 1 / 10), rtol=1e-12)
    np.testing.assert_allclose(priors[-1].variance, np.full(2, 1 / 9), rtol=1e-12)


def test_forgetting_is_the_exponentially_weighted_mean():
    lam = 0.9
    cal = ExponentialForgetting(factor=lam)
    deltas = np.random.default_rng(3).standard_normal((50, 2))
    variances = np.random.default_rng(4).uniform(0.5, 2.0, (50, 2))
    state = cal.init((2,))
    for d, v in zip(deltas, variances, strict=True):
        state, _ = cal.update(state, d, v, 1.0)
    w = lam ** np.arange(49, -1, -1)[:, None]
    est, var = cal.estimate(state)
    np.testing.assert_allclose(est, (w * deltas).sum(0) / w.sum(0), rtol=1e-12)
    np.testing.assert_allclose(var, (w**2 * variances).sum(0) / w.sum(0) ** 2, rtol=1e-12)


def test_kalman_with_no_process_noise_is_the_inverse_variance_weighted_mean_with_its_prior():
    p0 = np.array([500.0**2, 0.05**2])
    cal = RandomWalkKalman(
        q_range_m2_per_s=0.0,
        q_bearing_rad2_per_s=0.0,
        initial_sigma_range_m=500.0,
        initial_sigma_bearing_rad=0.05,
    )
    deltas = np.random.default_rng(5).standard_normal((40, 2)) * SIGMA
    variances = np.random.default_rng(6).uniform(0.5, 2.0, (40, 2)) * SIGMA**2
    state = cal.init((2,))
    for d, v in zip(deltas, variances, strict=True):
        state, _ = cal.update(state, d, v, 2.5)
    info = 1 / p0 + (1 / variances).sum(0)
    est, var = cal.estimate(state)
    np.testing.assert_allclose(est, (deltas / variances).sum(0) / info, rtol=1e-9)
    np.testing.assert_allclose(var, 1 / info, rtol=1e-9)


def test_kalman_tracks_a_drifting_bias_with_an_honest_variance():
    """3,000 independent random-walk biases: after 300 scans the normalised error variance is 1."""
    q = np.array([4.0, 1e-10])
    cal = RandomWalkKalman(
        q_range_m2_per_s=4.0,
        q_bearing_rad2_per_s=1e-10,
        initial_sigma_range_m=1e3,
        initial_sigma_bearing_rad=0.1,
    )
    rng = np.random.default_rng(7)
    n = 3000
    bias = rng.standard_normal((n, 2)) * np.array([1e3, 0.1])  # drawn from the filter's prior
    state = cal.init((n, 2))
    for _ in range(300):
        bias = bias + rng.standard_normal((n, 2)) * np.sqrt(q)
        delta = bias + rng.standard_normal((n, 2)) * SIGMA
        state, _ = cal.update(state, delta, SIGMA**2, 1.0)
    est, var = cal.estimate(state)
    z2 = (est - bias) ** 2 / var
    np.testing.assert_allclose(z2.mean(axis=0), [1.0, 1.0], atol=0.08)


@pytest.mark.parametrize("calibrator", ALL, ids=IDS)
def test_memory_does_not_grow_with_the_number_of_samples(calibrator):
    def size(state):
        return (
            sum(np.asarray(v).nbytes for v in vars(state).values())
            if hasattr(state, "__dict__")
            else sum(np.asarray(getattr(state, f)).nbytes for f in state.__slots__)
        )

    rng = np.random.default_rng(8)
    s10, _ = feed(calibrator, rng.standard_normal((10, 2)), np.ones(2))
    s1000, _ = feed(calibrator, rng.standard_normal((1000, 2)), np.ones(2))
    assert size(s10) == size(s1000)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ExponentialForgetting(factor=0.0),
        lambda: ExponentialForgetting(factor=1.5),
        lambda: SlidingWindowMean(length=0),
        lambda: RandomWalkKalman(q_range_m2_per_s=-1.0, q_bearing_rad2_per_s=0.0),
        lambda: RandomWalkKalman(initial_sigma_range_m=0.0, initial_sigma_bearing_rad=1.0),
    ],
)
def test_impossible_parameters_raise(make):
    with pytest.raises(ValueError, match="must"):
        make()


def test_kalman_refuses_a_negative_time_step():
    cal = RandomWalkKalman()
    with pytest.raises(ValueError, match="time step"):
        cal.update(cal.init((2,)), np.zeros(2), np.ones(2), -1.0)


@pytest.mark.parametrize("channels", [2, 3])
def test_process_variance_is_what_a_gap_adds_to_the_prior(channels):
    """The trust gate widens by the calibrator's own process noise over a gap: for the random
    walk, the P⁻ - P its update reports; for the constant-bias operators, nothing."""
    kalman = RandomWalkKalman(
        q_range_m2_per_s=0.05,
        q_bearing_rad2_per_s=1e-11,
        initial_sigma_range_m=1e3,
        initial_sigma_bearing_rad=0.1,
    )
    state = kalman.init((channels,))
    var = np.full(channels, 1e-6)
    var[0] = 100.0**2
    state, _ = kalman.update(state, np.zeros(channels), var, 0.0)
    _, prior = kalman.update(state, np.zeros(channels), var, 7.0)
    added = prior.variance - kalman.estimate(state)[1]
    np.testing.assert_allclose(kalman.process_variance(7.0, channels), added, rtol=1e-9)
    for constant in ALL[:3]:
        assert not np.any(constant.process_variance(7.0, channels))
