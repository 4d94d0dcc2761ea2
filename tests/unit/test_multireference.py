"""Many references per scan (issue #15): the fusion, the kriging and the leave-one-out.

Expected values come from closed forms (one reference: the formulas of the one-reference
correction, written out here again) or from an independent computation (a brute-force
minimisation; Monte-Carlo runs with jointly Gaussian errors drawn from the model's covariance).
"""

import numpy as np
import pytest
from scipy.optimize import minimize

from errxfer.services.core import transfer as tr
from errxfer.services.core.biasmodel import BiasModel, BiasModelState, Parameter, jacobian
from errxfer.services.core.calibration import (
    Calibrator,
    CumulativeMean,
    ExponentialForgetting,
    Geometry,
    Prior,
    RandomWalkKalman,
    SlidingWindowMean,
)
from errxfer.services.core.correction import (
    Scan,
    TransferConfig,
    apply,
    calibrate,
    initial_state,
    leave_one_out,
    step,
)
from errxfer.services.core.geometry import cartesian_to_polar, per_channel, plot_to_cartesian
from errxfer.services.core.reference import Reference, reference_error, stack_references

SIGMA = np.array([100.0, 0.001])
RADAR_TO = np.array([30_000.0, 40_000.0])  # a point some 50 km from the radar


# --- one reference: the one-reference correction, exactly ----------------------------------


def one_reference_bias_update(
    cal: BiasModel, state: BiasModelState, delta, variance, geometry: Geometry
) -> tuple[BiasModelState, Prior]:
    """The bias model's one-sample update as the one-reference code had it (matrix products)."""
    h = jacobian(cal.parameters, geometry.z, geometry.rate)
    w = 1.0 / variance
    ht_w = np.swapaxes(h, -1, -2) * w[..., None, :]
    lam = cal.forgetting
    information = lam * state.information + ht_w @ h
    weighted = lam * state.weighted + (ht_w @ np.asarray(delta)[..., None])[..., 0]
    in_use = cal.observable(information, state.in_use)
    p_prior = cal._covariance(lam * state.information, in_use)
    p_post = cal._covariance(information, in_use)
    ht = np.swapaxes(h, -1, -2)
    prior = Prior(
        variance=np.diagonal(h @ p_prior @ ht, axis1=-2, axis2=-1) / lam,
        weight=np.diagonal(h @ p_post @ ht, axis1=-2, axis2=-1) * w,
    )
    return BiasModelState(information, weighted, in_use, state.n + 1), prior


def one_reference_scan(cal: Calibrator, cal_state, ref: Reference, z2, sigma2, dt, cfg):
    """The one-reference calibrate + apply, written out from its closed forms:
    T* = (c₁₂ + C·P⁻)/(var v + P⁻) (C where P⁻ = inf), G* = (T* - C·a)/(1 - a) (0 where a = 1),
    T = C·a + G·(1 - a), var E = σ₂² - 2·T·c₁₂ + T²·var v + (T - C)²·P⁻ + the bias model's
    geometry term."""
    delta, var_v = reference_error(ref)
    geo = Geometry(ref.z, ref.rate)
    if isinstance(cal, BiasModel):
        cal_state, prior = one_reference_bias_update(cal, cal_state, delta, var_v, geo)
    else:
        cal_state, prior = cal.update(cal_state, delta, var_v, dt, geo)
    est, est_var = cal.at(cal_state, geo)
    eps = tr.wrap_channels(delta - est)
    n = z2.shape[-1]
    c = per_channel(cfg.c, n)
    own, own_var = cal.at(cal_state, Geometry(z2))
    systematic, systematic_var = c * own, c**2 * own_var
    if cfg.rho is not None:
        rho = np.broadcast_to(per_channel(cfg.rho, n), z2.shape)
    else:
        d = np.linalg.norm(plot_to_cartesian(z2) - ref.gps_m[:n], axis=-1)
        rho = np.exp(-per_channel(cfg.alpha_per_m, n) * d[..., None])
    kappa = tr.correlation_coefficient(rho, cfg.correlation)
    cross = kappa * ref.sigma * sigma2
    p, a = prior.variance, prior.weight
    if cfg.gain is tr.Gain.PAPER:
        g = np.sqrt(rho) * c
    else:
        t_star = np.where(
            np.isfinite(p),
            (cross + c * np.where(np.isfinite(p), p, 0)) / (var_v + np.where(np.isfinite(p), p, 0)),
            c,
        )
        g = np.where(a < 1, (t_star - c * a) / np.where(a < 1, 1 - a, 1.0), 0.0)
    t = c * a + g * (1 - a)
    lag = t - c
    calib = np.where(lag != 0, lag**2 * np.where(lag != 0, p, 0.0), 0.0)
    var = sigma2**2 - 2 * t * cross + t**2 * var_v + calib
    var = var + np.maximum(systematic_var - c**2 * est_var, 0.0)
    z_hat = tr.wrap_channels(z2 - systematic - g * eps)
    return cal_state, z_hat, var, g * eps


CALIBRATORS = [
    CumulativeMean(),
    ExponentialForgetting(factor=0.9),
    SlidingWindowMean(length=3),
    RandomWalkKalman(q_range_m2_per_s=4.0, q_bearing_rad2_per_s=1e-10),
    BiasModel(),
    BiasModel(parameters=(*BiasModel().parameters, Parameter.RANGE_GAIN, Parameter.TIME_OFFSET)),
]


@pytest.mark.parametrize("calibrator", CALIBRATORS, ids=lambda c: c.kind)
@pytest.mark.parametrize("gain", list(tr.Gain))
@pytest.mark.parametrize("rho", [(0.8, 0.6), None])
def test_one_reference_is_the_one_reference_correction(calibrator, gain, rho):
    """calibrate + apply with M = 1 give the one-reference correction's numbers to 1e-12, scan
    by scan, for every calibrator, both gains, a fixed ρ and ρ = exp(-α·d)."""
    cfg = TransferConfig(
        calibrator=calibrator,
        gain=gain,
        rho=rho,
        alpha_per_m=None if rho is not None else (1e-4, 2e-4),
        c=(1.0, 0.95),
    )
    rng = np.random.default_rng(5)
    bias = np.array([60.0, 0.002])
    state = initial_state(cfg)
    own = calibrator.init((2,))
    for k in range(8):
        ref_xy = RADAR_TO + rng.normal(0, 5_000, 2) + [300.0 * k, 0.0]
        tgt_xy = ref_xy + rng.normal(0, 3_000, (3, 2))
        z1 = cartesian_to_polar(ref_xy) + bias + rng.standard_normal(2) * SIGMA
        z2 = cartesian_to_polar(tgt_xy) + bias + rng.standard_normal((3, 2)) * SIGMA
        sigma2 = np.broadcast_to(SIGMA, (3, 2))
        ref = Reference(
            z=z1,
            sigma=SIGMA,
            gps_m=ref_xy + rng.normal(0, 2.0, 2),
            gps_sigma_m=np.asarray(2.0),
            rate=np.array([30.0, 1e-4]) * (1 + 0.3 * k),
        )
        state, scan_cal = calibrate(state, stack_references([ref]), float(k), cfg)
        corr = apply(scan_cal, z2, sigma2, cfg)
        own, z_hat, var, random = one_reference_scan(
            calibrator, own, ref, z2, sigma2, 0.0 if k == 0 else 1.0, cfg
        )
        np.testing.assert_allclose(corr.z, z_hat, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(corr.variance, var, rtol=1e-12)
        np.testing.assert_allclose(corr.random, random, rtol=1e-9, atol=1e-12)


# --- the kriging: the Lagrange solution against a brute-force minimisation --------------------


def brute_force_variance(gains, joint, c, a):
    """var E of target 2 for gains G, written from the error model: (n₂, v₁..v_M, u⁻) of
    covariance `joint`, δ̄ - b = (1 - a)·u⁻ + Σ aⱼ·vⱼ, εᵢ = vᵢ - (δ̄ - b), E = n₂ - C·(δ̄ - b) -
    Σ Gᵢ·εᵢ."""
    m = len(a)
    calib = np.concatenate([[0.0], a, [1.0 - a.sum()]])
    eps = np.concatenate([np.zeros((m, 1)), np.eye(m), np.zeros((m, 1))], axis=1) - calib
    coef = np.eye(m + 2)[0] - c * calib - gains @ eps
    return coef @ joint @ coef


@pytest.mark.parametrize("prior_var", [0.4, np.inf])
@pytest.mark.parametrize("exclude", [None, 1])
def test_the_kriging_gains_minimise_the_corrected_variance(prior_var, exclude):
    """Three references, a random joint covariance of (n₂, v): the gains `mmse_gain` solves for
    (with reference 1 left out, or not; P⁻ finite, or inf with a = 1) reach the minimum a
    brute-force search over G finds; their total gains satisfy Σ Tᵢ + L = C; and
    `corrected_variance` is the variance the error model gives."""
    rng = np.random.default_rng(8)
    m, c = 3, 0.9
    x = rng.standard_normal((m + 1, m + 1)) + 2 * np.eye(m + 1)
    joint = np.zeros((m + 2, m + 2))
    joint[: m + 1, : m + 1] = x @ x.T
    joint[m + 1, m + 1] = prior_var if np.isfinite(prior_var) else 1.0
    a = np.array([0.1, 0.05, 0.15]) if np.isfinite(prior_var) else np.array([0.5, 0.2, 0.3])
    var2, cross, cov_v = joint[0, 0], joint[0, 1 : m + 1], joint[1 : m + 1, 1 : m + 1]
    onehot = None if exclude is None else np.eye(m)[exclude]
    g = tr.mmse_gain(cov_v, cross, c, prior_var, a, onehot)
    t, lag = tr.total_gain(g, c, a)
    assert t.sum() + lag == pytest.approx(c, abs=1e-12)
    predicted = tr.corrected_variance(var2, cross, cov_v, t, lag, prior_var)
    assert predicted == pytest.approx(brute_force_variance(g, joint, c, a), rel=1e-10)
    free = [i for i in range(m) if i != exclude]

    def objective(y):
        full = np.zeros(m)
        full[free] = y
        return brute_force_variance(full, joint, c, a)

    best = minimize(objective, np.zeros(len(free)), method="BFGS", options={"gtol": 1e-12})
    assert predicted == pytest.approx(best.fun, rel=1e-8)
    if exclude is not None:
        assert g[exclude] == 0.0
        # the minimiser is unique in T (in G only up to the line G + t·a when a = 1)
        full = np.zeros(m)
        full[free] = best.x
        np.testing.assert_allclose(t, tr.total_gain(full, c, a)[0], atol=1e-5)
    for dg in np.eye(m)[free] * 1e-3:
        assert brute_force_variance(g + dg, joint, c, a) > predicted


# --- Monte-Carlo: jointly Gaussian errors from the exponential covariance ---------------------


def radar_noise(rng, points_m, runs, alpha_per_m, model=tr.CorrelationModel.VARIANCE_SHARE):
    """Radar noises (runs, P, 2) of plots at points (P, 2), per channel jointly Gaussian with
    cov κ(exp(-α·dᵢⱼ))·σ², drawn by the Cholesky factor."""
    d = np.linalg.norm(points_m[:, None] - points_m[None], axis=-1)
    out = np.empty((runs, len(points_m), 2))
    for ch in range(2):
        kappa = tr.correlation_coefficient(np.exp(-alpha_per_m * d), model)
        chol = np.linalg.cholesky(kappa * SIGMA[ch] ** 2)
        out[..., ch] = rng.standard_normal((runs, len(points_m))) @ chol.T
    return out


def gps_noise(rng, runs, count, sigma_m):
    return rng.standard_normal((runs, count, 2)) * sigma_m


def references_at(points_m, z, gps_err, gps_sigma_m):
    """The scan's references (runs, M, ...) at points (M, 2) with plots z (runs, M, 2)."""
    runs = z.shape[0]
    return Reference(
        z=z,
        sigma=np.broadcast_to(SIGMA, z.shape),
        gps_m=points_m + gps_err,
        gps_sigma_m=np.full((runs, len(points_m)), gps_sigma_m),
    )


AROUND = RADAR_TO + np.array(
    [[1_500.0, 1_000.0], [-3_000.0, 1_000.0], [0.0, -4_000.0], [5_000.0, 4_000.0]]
)
BIAS = np.array([80.0, -0.002])
PRIOR_SIGMA = np.array([100.0, 0.003])


def test_four_references_around_a_target_beat_the_best_single_one():
    """A target among 4 references at 1.8-6.4 km, ρ(d) = exp(-α·d), α = 1e-4 /m, 20 scans of
    3,000 runs: the kriged correction from all four (mmse) has a lower RMSE in both channels than
    the best of the four one-reference corrections, and its stated variance is its error's."""
    rng = np.random.default_rng(41)
    runs, scans, alpha = 3_000, 20, 1e-4
    cfg = TransferConfig(
        calibrator=CumulativeMean(), gain=tr.Gain.MMSE, rho=None, alpha_per_m=(alpha, alpha)
    )
    points = np.vstack([RADAR_TO, AROUND])
    truth = cartesian_to_polar(points)
    states = [initial_state(cfg, (runs,)) for _ in range(5)]
    err: dict[int, list[np.ndarray]] = {k: [] for k in range(5)}
    var_all = []
    for k in range(scans):
        z = truth + BIAS + radar_noise(rng, points, runs, alpha)
        refs = references_at(AROUND, z[:, 1:], gps_noise(rng, runs, 4, 1.0), 1.0)
        target = Scan(float(k), z[:, :1], np.broadcast_to(SIGMA, (runs, 1, 2)))
        for j, sub in enumerate([slice(0, 4), *[slice(i, i + 1) for i in range(4)]]):
            one = Reference(
                refs.z[:, sub], refs.sigma[:, sub], refs.gps_m[:, sub], refs.gps_sigma_m[:, sub]
            )
            states[j], corr = step(states[j], target, one, cfg)
            if k >= scans // 2:
                err[j].append(corr.z[:, 0] - truth[0])
                if j == 0:
                    var_all.append(corr.variance[:, 0])
    rmse = {j: np.sqrt(np.mean(np.square(e), axis=(0, 1))) for j, e in err.items()}
    best_single = np.min([rmse[j] for j in range(1, 5)], axis=0)
    assert np.all(rmse[0] < 0.9 * best_single), (rmse[0], best_single)
    np.testing.assert_allclose(rmse[0] ** 2, np.mean(var_all, axis=(0, 1)), rtol=0.06)


@pytest.mark.parametrize("calibrator", [CumulativeMean(), BiasModel()], ids=lambda c: c.kind)
@pytest.mark.parametrize("count", [1, 2, 4, 8])
def test_n_far_apart_references_cut_the_bias_variance_n_fold(calibrator, count):
    """N references 40 km apart (ρ ≈ 0 at α = 1e-3 /m), 4 scans of 20,000 runs: the estimate's
    variance is 1/N of one reference's, as the calibrator states (var v / (N·k))."""
    rng = np.random.default_rng(60 + count)
    runs, scans, alpha = 20_000, 4, 1e-3
    cfg = TransferConfig(calibrator=calibrator, rho=None, alpha_per_m=(alpha, alpha))
    angles = np.arange(count) * 2 * np.pi / 8
    points = 60_000.0 * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    truth = cartesian_to_polar(points)
    state = initial_state(cfg, (runs,))
    for k in range(scans):
        z = truth + BIAS + rng.standard_normal((runs, count, 2)) * SIGMA
        refs = references_at(points, z, gps_noise(rng, runs, count, 1.0), 1.0)
        state, _ = calibrate(state, refs, float(k), cfg)
    estimate, stated = calibrator.offsets(state.calibration)
    var_v = SIGMA**2 + np.array([1.0, 1.0 / 60_000.0**2])
    expected = var_v / (count * scans)
    np.testing.assert_allclose(np.var(estimate - BIAS, axis=0), expected, rtol=0.05)
    np.testing.assert_allclose(stated.mean(axis=0), expected, rtol=5e-3)  # the model's prior


def test_correlated_references_fuse_to_the_gls_variance():
    """Four references 1-6 km apart, ρ(d) = exp(-α·d), α = 1e-4 /m: one scan's GLS estimate has
    the variance 1/(1ᵀ·Σ_v⁻¹·1), Σ_v built here from the model (σ², κ·σᵢσⱼ, GPS on the diagonal)."""
    rng = np.random.default_rng(70)
    runs, alpha, gps = 40_000, 1e-4, 30.0
    cfg = TransferConfig(calibrator=CumulativeMean(), rho=None, alpha_per_m=(alpha, alpha))
    truth = cartesian_to_polar(AROUND)
    z = truth + BIAS + radar_noise(rng, AROUND, runs, alpha)
    refs = references_at(AROUND, z, gps_noise(rng, runs, 4, gps), gps)
    state, _ = calibrate(initial_state(cfg, (runs,)), refs, 0.0, cfg)
    estimate, stated = cfg.calibrator.offsets(state.calibration)
    d = np.linalg.norm(AROUND[:, None] - AROUND[None], axis=-1)
    r = np.linalg.norm(AROUND, axis=-1)
    for ch, gps_var in enumerate([np.full(4, gps**2), gps**2 / r**2]):
        cov = np.sqrt(np.exp(-alpha * d)) * SIGMA[ch] ** 2 + np.diag(gps_var)
        gls = 1.0 / np.sum(np.linalg.inv(cov))
        assert np.var(estimate[:, ch] - BIAS[ch]) == pytest.approx(gls, rel=0.03)
        assert stated[0, ch] == pytest.approx(gls, rel=1e-2)
        assert cov[0, 0] / 4 < gls < 0.8 * cov[0, 0]  # correlated: less than 4 independent ones


# --- leave-one-out -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("calibrator", "gain"),
    [
        (CumulativeMean(), tr.Gain.MMSE),
        (
            RandomWalkKalman(
                q_range_m2_per_s=0.0,
                q_bearing_rad2_per_s=0.0,
                initial_sigma_range_m=PRIOR_SIGMA[0],
                initial_sigma_bearing_rad=PRIOR_SIGMA[1],
            ),
            tr.Gain.MMSE,
        ),
        (CumulativeMean(), tr.Gain.PAPER),
    ],
    ids=["cumulative-mmse", "kalman-mmse", "cumulative-paper"],
)
def test_leave_one_out_is_a_true_sample_of_the_correction_error(calibrator, gain):
    """Four references, ρ(d) = exp(-α·d), 15 scans of 2,000 runs on a correct model (each run's
    bias drawn from the Kalman filter's prior): each reference corrected from the other three has
    a mean NEES of the number of channels (2), and its residual against its own GPS has the RMSE
    of its true corrected error within 10 %."""
    rng = np.random.default_rng(90)
    runs, scans, alpha, gps = 2_000, 15, 1e-4, 5.0
    bias = rng.standard_normal((runs, 1, 2)) * PRIOR_SIGMA
    cfg = TransferConfig(calibrator=calibrator, gain=gain, rho=None, alpha_per_m=(alpha, alpha))
    truth = cartesian_to_polar(AROUND)
    state = initial_state(cfg, (runs,))
    nees, residual, true_err = [], [], []
    for k in range(scans):
        z = truth + bias + radar_noise(rng, AROUND, runs, alpha)
        refs = references_at(AROUND, z, gps_noise(rng, runs, 4, gps), gps)
        state, scan_cal = calibrate(state, refs, float(k), cfg)
        loo = leave_one_out(scan_cal, cfg)
        assert loo is not None
        nees.append(loo.nees)
        residual.append(loo.residual)
        true_err.append(tr.wrap_channels(loo.z - truth))
    assert np.mean(nees) == pytest.approx(2.0, rel=0.03)
    rmse_residual = np.sqrt(np.mean(np.square(residual), axis=(0, 1)))
    rmse_true = np.sqrt(np.mean(np.square(true_err), axis=(0, 1)))
    np.testing.assert_allclose(rmse_residual, rmse_true, rtol=0.10)
    assert np.all(rmse_true < 0.8 * SIGMA)  # the others do correct it


@pytest.mark.parametrize(("alpha_model", "low", "high"), [(1e-5, 5.0, np.inf), (1e-3, 0.0, 1.8)])
def test_leave_one_out_nees_leaves_its_value_on_a_wrong_model(alpha_model, low, high):
    """The same references, errors drawn at α = 1e-4 /m, corrected with α ten times too small
    (references taken for more alike than they are: the variance understated, NEES far above 2)
    or ten times too large (overstated: below 2)."""
    rng = np.random.default_rng(91)
    runs, scans, alpha, gps = 1_000, 10, 1e-4, 5.0
    cfg = TransferConfig(
        calibrator=CumulativeMean(),
        gain=tr.Gain.MMSE,
        rho=None,
        alpha_per_m=(alpha_model, alpha_model),
    )
    truth = cartesian_to_polar(AROUND)
    state = initial_state(cfg, (runs,))
    nees = []
    for k in range(scans):
        z = truth + BIAS + radar_noise(rng, AROUND, runs, alpha)
        refs = references_at(AROUND, z, gps_noise(rng, runs, 4, gps), gps)
        state, scan_cal = calibrate(state, refs, float(k), cfg)
        loo = leave_one_out(scan_cal, cfg)
        assert loo is not None
        nees.append(loo.nees)
    assert low < np.mean(nees) < high


def test_leave_one_out_needs_two_references():
    cfg = TransferConfig(calibrator=CumulativeMean())
    ref = references_at(AROUND[:1], cartesian_to_polar(AROUND[:1])[None], np.zeros((1, 1, 2)), 1.0)
    _, scan_cal = calibrate(initial_state(cfg, (1,)), ref, 0.0, cfg)
    assert leave_one_out(scan_cal, cfg) is None


def test_a_reference_left_out_is_not_corrected_from_itself():
    """Moving reference 0's plot changes its leave-one-out correction only through the scan's
    calibration: with the calibration held (a Kalman filter of tiny variance, a ≈ 0), its
    corrected plot moves by exactly what its plot moved."""
    cal = RandomWalkKalman(
        q_range_m2_per_s=0.0,
        q_bearing_rad2_per_s=0.0,
        initial_sigma_range_m=1e-9,
        initial_sigma_bearing_rad=1e-15,
    )
    cfg = TransferConfig(calibrator=cal, gain=tr.Gain.MMSE, rho=None, alpha_per_m=(1e-4, 1e-4))
    truth = cartesian_to_polar(AROUND)
    base = truth + BIAS
    out = []
    for shift in (0.0, 50.0):
        z = base.copy()
        z[0, 0] += shift
        refs = references_at(AROUND, z[None], np.zeros((1, 4, 2)), 1.0)
        _, scan_cal = calibrate(initial_state(cfg, (1,)), refs, 0.0, cfg)
        loo = leave_one_out(scan_cal, cfg)
        assert loo is not None
        out.append(loo.z[0])
    np.testing.assert_allclose(out[1][0] - out[0][0], [50.0, 0.0], atol=1e-6)


def test_an_alpha_not_finite_is_refused():
    """An α fit passes its estimate in; a NaN (no estimate yet) is not an α."""
    with pytest.raises(ValueError, match="finite"):
        TransferConfig(calibrator=CumulativeMean(), rho=None, alpha_per_m=(float("nan"), 1e-4))
