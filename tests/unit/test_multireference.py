"""Many references per scan (issue #15): the fusion, the kriging and the leave-one-out.

Expected values come from closed forms (one reference: the formulas of the one-reference
correction, written out here again) or from an independent computation (a brute-force
minimisation; Monte-Carlo runs with jointly Gaussian errors drawn from the model's covariance).
"""

import numpy as np
import pytest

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
from errxfer.services.core.correction import TransferConfig, apply, calibrate, initial_state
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
