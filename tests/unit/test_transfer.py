import warnings

import numpy as np
import pytest

from errxfer.services.core import transfer as tr
from errxfer.services.core.biasmodel import BiasModel
from errxfer.services.core.correction import TransferConfig, apply, calibrate, initial_state
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.core.reference import Reference, stack_references

C = np.array([1.0, 1.0])


def test_eq1_correlation_decays_with_distance():
    rho = tr.correlation_from_distance(np.array([0.0, 500.0, 1000.0]), [1e-3, 2e-3])
    np.testing.assert_allclose(rho[:, 0], np.exp([0.0, -0.5, -1.0]))
    np.testing.assert_allclose(rho[:, 1], np.exp([0.0, -1.0, -2.0]))


def test_eq1_refuses_negative_distance():
    with pytest.raises(ValueError, match=">= 0"):
        tr.correlation_from_distance(-1.0, [1e-3, 1e-3])


def test_correlation_models():
    m = tr.CorrelationModel
    np.testing.assert_allclose(tr.correlation_coefficient(0.64, m.VARIANCE_SHARE), 0.8)
    np.testing.assert_allclose(tr.correlation_coefficient(0.64, m.COEFFICIENT), 0.64)
    with pytest.raises(ValueError, match="rho"):
        tr.correlation_coefficient(1.2, m.COEFFICIENT)


def test_eqs_6_7_11_13_closed_forms_with_bearing_wrap():
    delta = np.array([120.0, np.pi - 0.001])
    systematic = np.array([100.0, -np.pi + 0.001])
    eps = tr.separate(delta, systematic)
    np.testing.assert_allclose(eps, [20.0, -0.002], atol=1e-12)
    sys2 = tr.transfer_systematic([0.5, 2.0], systematic)
    np.testing.assert_allclose(sys2, [50.0, 2 * (-np.pi + 0.001)])
    rand2 = tr.transfer_random([[0.3], [0.5]], eps[:, None])  # one reference: G·ε₁
    np.testing.assert_allclose(rand2, [6.0, -0.001], atol=1e-12)
    z_hat = tr.correct([1000.0, -np.pi + 0.0005], [50.0, 0.0], [6.0, -0.001])
    np.testing.assert_allclose(z_hat, [944.0, -np.pi + 0.0015], atol=1e-12)
    z_wrapped = tr.correct([1000.0, np.pi - 0.0005], [0.0, -0.001], [0.0, 0.0])
    np.testing.assert_allclose(z_wrapped, [1000.0, -np.pi + 0.0005], atol=1e-12)


def test_paper_gain_is_root_rho_times_c():
    np.testing.assert_allclose(tr.paper_gain([0.81, 0.25], [1.0, 2.0]), [0.9, 1.0])


def test_mmse_gain_for_a_consistent_calibrator_is_cross_cov_over_var_v():
    """Cumulative mean of equal-variance samples, scan k: a = 1/k, P⁻ = var v/(k - 1)."""
    var_v, cross = 101.0**2, 0.2 * 100.0 * 100.0
    for k in (2, 5, 50):
        g = tr.mmse_gain([[var_v]], [cross], 1.0, var_v / (k - 1), [1.0 / k])
        assert g[0] == pytest.approx(cross / var_v, rel=1e-12)


def test_mmse_total_gain_minimises_the_corrected_variance():
    var2, cross, var_v, p = 1e4, 0.6e4, 1.01e4, 300.0
    for a in (0.0, 0.1, 0.7):
        g = tr.mmse_gain([[var_v]], [cross], 1.0, p, [a])
        best = tr.corrected_variance(var2, [cross], [[var_v]], *tr.total_gain(g, 1.0, [a]), p)
        for dg in (-0.05, -0.01, 0.01, 0.05):
            other = tr.total_gain(g + dg, 1.0, [a])
            assert tr.corrected_variance(var2, [cross], [[var_v]], *other, p) > best


def test_first_sample_transfers_everything_as_systematic():
    """With no earlier sample (P⁻ = inf, a = 1) T* = C and the variance has no calibration term."""
    g = tr.mmse_gain(np.full((2, 1, 1), 100.0), np.full((2, 1), 50.0), C, np.inf, np.ones((2, 1)))
    np.testing.assert_array_equal(g, [[0.0], [0.0]])
    t, lag = tr.total_gain(g, C, np.ones((2, 1)))
    np.testing.assert_array_equal(lag, [0.0, 0.0])
    var = tr.corrected_variance(
        100.0, np.full((2, 1), 50.0), np.full((2, 1, 1), 101.0), t, lag, np.inf
    )
    np.testing.assert_allclose(var, [100.0 - 100.0 + 101.0] * 2)


@pytest.mark.parametrize("kappa", [0.2, 0.9])
def test_corrected_variance_matches_a_direct_simulation_of_the_error_model(kappa):
    """E = n₂ - T·v + (T - C)·u⁻ drawn directly, with n₂, n₁, g, u⁻ as the model says."""
    rng = np.random.default_rng(21)
    n = 400_000
    s1, s2, sg, p, a, c, g = 100.0, 80.0, 5.0, 400.0, 0.1, 0.9, 0.5
    n1 = rng.standard_normal(n) * s1
    n2 = kappa * s2 / s1 * n1 + np.sqrt(1 - kappa**2) * s2 * rng.standard_normal(n)
    gps = rng.standard_normal(n) * sg
    u = rng.standard_normal(n) * np.sqrt(p)
    v = n1 - gps
    t = c * a + g * (1 - a)
    e = n2 - t * v + (t - c) * u
    predicted = tr.corrected_variance(s2**2, [kappa * s1 * s2], [[s1**2 + sg**2]], [t], c - t, p)
    assert np.var(e) == pytest.approx(float(predicted), rel=0.01)


@pytest.mark.parametrize(
    ("a_shape", "b_shape"),
    [((2, 4, 4), (7, 2, 4)), ((3, 1, 2, 4, 4), (5, 2, 4)), ((4, 4), (6, 4)), ((2, 4, 4), (4,))],
)
def test_solve_shared_equals_one_solve_per_right_hand_side(a_shape, b_shape):
    """A matrix shared by many right-hand sides (a scan's plots) factored once gives each the
    numbers of its own solve."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=a_shape) + 4.0 * np.eye(a_shape[-1])
    b = rng.normal(size=b_shape)
    lead = np.broadcast_shapes(a_shape[:-2], b_shape[:-1])
    aa, bb = np.broadcast_to(a, (*lead, *a_shape[-2:])), np.broadcast_to(b, (*lead, b_shape[-1]))
    want = np.array([np.linalg.solve(aa[i], bb[i]) for i in np.ndindex(lead)]).reshape(bb.shape)
    np.testing.assert_allclose(tr.solve_shared(a, b), want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("m", [1, 3])
def test_optimal_total_gain_of_a_scan_equals_each_plot_alone(m):
    """The scan's KKT matrix, solved once for all its plots' cross-covariances, gives each plot
    the total gains of its own (M + 2) system."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(2, m, m))
    sv = 1e4 * (x @ np.swapaxes(x, -1, -2) + m * np.eye(m))
    cross = rng.uniform(10.0, 90.0, size=(50, 2, m))
    c, prior, w = np.array([1.0, 0.98]), np.array([50.0, 80.0]), rng.uniform(0.05, 0.2, (2, m))
    got = tr.optimal_total_gain(sv, cross, c, prior, w)
    for i in range(50):
        want = tr.optimal_total_gain(sv, cross[i], c, prior, w)
        np.testing.assert_allclose(got[i], want, rtol=1e-12, atol=1e-15)
    if m == 1:  # the closed form (c₁₂ + C·P⁻)/(var v + P⁻)
        closed = (cross[..., 0] + c * prior) / (sv[:, 0, 0] + prior)
        np.testing.assert_allclose(got[..., 0], closed, rtol=1e-12)


def test_a_prior_without_error_leaves_the_lagrange_row_without_a_division():
    """P⁻ = 0 (a bias parameter not declared: its channel's calibration is exact) with a < 1:
    the calibration error costs nothing, λ = 0, so Σ_v·T* = c, without a division by P⁻."""
    sv = np.array([[[4.0, 1.0], [1.0, 3.0]]])
    cross = np.array([[1.5, 0.5]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = tr.optimal_total_gain(sv, cross, 1.0, 0.0, [[0.2, 0.3]])
    np.testing.assert_allclose(t, np.linalg.solve(sv[0], cross[0])[None], rtol=1e-12)


def test_a_3d_bias_model_with_the_mmse_gain_corrects_without_a_warning():
    """A declared bias vector without an elevation parameter leaves that channel's P⁻ at 0; the
    minimum-variance gain then takes T* = Σ_v⁻¹·c there, finite, and no warning is raised."""
    cfg = TransferConfig(BiasModel(), gain=tr.Gain.MMSE, rho=(0.9, 0.7))
    sigma = np.array([100.0, 0.001, 0.0015])
    rng = np.random.default_rng(3)
    state = initial_state(cfg, channels=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(3):
            refs = []
            for i in range(2):
                p = np.array([20_000.0 + 4_000 * i, 30_000.0 + 6_000 * i, 2_000.0])
                z = cartesian_to_polar(p) + np.array([120.0, 0.003, 0.0]) + rng.normal(0, sigma)
                refs.append(Reference(z=z, sigma=sigma, gps_m=p, gps_sigma_m=np.asarray(2.0)))
            state, sc = calibrate(state, stack_references(refs), float(k), cfg)
            assert sc.random is not None
            assert sc.random.prior_var[2] == 0.0
            plots = cartesian_to_polar(np.array([[25_000.0, 35_000.0, 3_000.0]]))
            corr = apply(sc, plots, sigma[None], cfg)
            assert np.all(np.isfinite(corr.z)) and np.all(np.isfinite(corr.variance))
