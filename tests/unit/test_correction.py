import re
import sys
from pathlib import Path

import numpy as np
import pytest

from errxfer.services.core.biasmodel import BiasModel
from errxfer.services.core.calibration import CumulativeMean, RandomWalkKalman, SlidingWindowMean
from errxfer.services.core.correction import Scan, Status, TransferConfig, initial_state, step
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.core.reference import Reference, stack_references
from errxfer.services.core.transfer import CorrelationModel, Gain

SIGMA = np.array([100.0, 0.001])
REF_XY = np.array([20_000.0, 30_000.0])
TGT_XY = np.array([20_000.0, 30_500.0])


def reference(err, gps_err=(0.0, 0.0), sigma_g=1.0):
    z = cartesian_to_polar(REF_XY) + np.asarray(err)
    return stack_references(
        [Reference(z=z, sigma=SIGMA, gps_m=REF_XY + np.asarray(gps_err), gps_sigma_m=sigma_g)]
    )


def scan(err, t=0.0):
    z = cartesian_to_polar(TGT_XY) + np.asarray(err)
    return Scan(t_s=t, z=z[None], sigma=SIGMA[None])


def config(**kw):
    return TransferConfig(calibrator=CumulativeMean(), **kw)


def test_two_scans_by_hand_with_the_papers_gain():
    cfg = config(rho=(0.81, 0.64))
    d1, d2 = np.array([30.0, 0.002]), np.array([-10.0, 0.0])
    state = initial_state(cfg)
    state, c1 = step(state, scan([25.0, 0.0015]), reference(d1), cfg)
    # Scan 1: δ̄₁ = δ₁, ε₁ = 0: the whole error is transferred as systematic.
    np.testing.assert_allclose(c1.z[0], cartesian_to_polar(TGT_XY) + [25.0, 0.0015] - d1, atol=1e-9)
    assert c1.status is Status.CORRECTED and c1.reason is None
    state, c2 = step(state, scan([5.0, 0.0], t=1.0), reference(d2), cfg)
    mean = (d1 + d2) / 2
    eps = d2 - mean
    want = cartesian_to_polar(TGT_XY) + [5.0, 0.0] - mean - np.sqrt([0.81, 0.64]) * eps
    np.testing.assert_allclose(c2.z[0], want, atol=1e-9)
    np.testing.assert_allclose(c2.systematic[0], mean, atol=1e-12)
    np.testing.assert_allclose(c2.random[0], np.sqrt([0.81, 0.64]) * eps, atol=1e-12)
    np.testing.assert_allclose(c2.rho[0], [0.81, 0.64])


def test_without_reference_uncorrected_before_calibration_then_bias_only():
    cfg = config()
    state = initial_state(cfg)
    state, c0 = step(state, scan([5.0, 0.0]), None, cfg, missing_reason="gps stale")
    assert c0.status is Status.UNCORRECTED
    assert c0.reason is not None
    assert "gps stale" in c0.reason
    np.testing.assert_array_equal(c0.z, scan([5.0, 0.0]).z)
    np.testing.assert_array_equal(c0.variance, SIGMA[None] ** 2)
    state, _ = step(state, scan([0.0, 0.0]), reference([40.0, 0.001]), cfg)
    _, c2 = step(state, scan([5.0, 0.0], t=1.0), None, cfg, missing_reason="reference gated out")
    assert c2.status is Status.BIAS_ONLY and c2.reason == "reference gated out"
    np.testing.assert_allclose(
        c2.z[0], cartesian_to_polar(TGT_XY) + [5.0, 0.0] - [40.0, 0.001], atol=1e-9
    )
    assert np.all(np.isnan(c2.rho))
    # var = σ² + C²·var δ̄ with var δ̄ = σ² + GPS (one sample)
    var_ref = SIGMA**2 + [1.0, 1.0 / np.sum(REF_XY**2)]
    np.testing.assert_allclose(c2.variance[0], SIGMA**2 + var_ref)


def test_rho_from_distance_uses_the_measured_separation():
    cfg = config(rho=None, alpha_per_m=(1e-3, 2e-3))
    _, c = step(initial_state(cfg), scan([0.0, 0.0]), reference([0.0, 0.0]), cfg)
    d = np.linalg.norm(TGT_XY - REF_XY)
    np.testing.assert_allclose(c.rho[0], np.exp([-1e-3 * d, -2e-3 * d]), rtol=1e-6)


def test_a_scan_before_the_last_update_is_refused():
    cfg = config()
    state, _ = step(initial_state(cfg), scan([0, 0], t=5.0), reference([0, 0]), cfg)
    with pytest.raises(ValueError, match="before the last update"):
        step(state, scan([0, 0], t=4.0), reference([0, 0]), cfg)


def test_config_needs_exactly_one_of_rho_and_alpha():
    with pytest.raises(ValueError, match="exactly one"):
        TransferConfig(calibrator=CumulativeMean(), rho=None)
    with pytest.raises(ValueError, match="exactly one"):
        TransferConfig(calibrator=CumulativeMean(), rho=(0.5, 0.5), alpha_per_m=(1e-3, 1e-3))


CASES = [
    (CumulativeMean(), Gain.PAPER, CorrelationModel.VARIANCE_SHARE, 0.9),
    (CumulativeMean(), Gain.MMSE, CorrelationModel.COEFFICIENT, 0.5),
    (SlidingWindowMean(length=8), Gain.PAPER, CorrelationModel.COEFFICIENT, 0.7),
    (SlidingWindowMean(length=8), Gain.MMSE, CorrelationModel.VARIANCE_SHARE, 0.7),
    (
        RandomWalkKalman(q_range_m2_per_s=1.0, q_bearing_rad2_per_s=1e-10),
        Gain.MMSE,
        CorrelationModel.COEFFICIENT,
        0.95,
    ),
]


@pytest.mark.parametrize(("calibrator", "gain", "model", "rho"), CASES)
def test_reported_variance_is_the_error_variance(calibrator, gain, model, rho):
    """20,000 independent runs of 12 scans with a bias and 30 m GPS: the corrected error's variance
    per channel equals the variance `step` reports, at every scan."""
    rng = np.random.default_rng(31)
    runs, gps_sigma = 20_000, 30.0
    bias = np.array([80.0, -0.002])
    kappa = np.sqrt(rho) if model is CorrelationModel.VARIANCE_SHARE else rho
    cfg = TransferConfig(calibrator=calibrator, gain=gain, correlation=model, rho=(rho, rho))
    state = initial_state(cfg, (runs,))
    truth_ref, truth_tgt = cartesian_to_polar(REF_XY), cartesian_to_polar(TGT_XY)
    for k in range(12):
        n1 = rng.standard_normal((runs, 2)) * SIGMA
        n2 = kappa * n1 + np.sqrt(1 - kappa**2) * rng.standard_normal((runs, 2)) * SIGMA
        g = rng.standard_normal((runs, 2)) * gps_sigma
        ref = stack_references(
            [
                Reference(
                    z=truth_ref + bias + n1,
                    sigma=np.broadcast_to(SIGMA, (runs, 2)),
                    gps_m=REF_XY + g,
                    gps_sigma_m=np.full(runs, gps_sigma),
                )
            ]
        )
        sc = Scan(
            t_s=float(k),
            z=(truth_tgt + bias + n2)[:, None],
            sigma=np.broadcast_to(SIGMA, (runs, 1, 2)),
        )
        state, corr = step(state, sc, ref, cfg)
        err = corr.z[:, 0] - truth_tgt
        np.testing.assert_allclose(err.var(axis=0), corr.variance[:, 0].mean(axis=0), rtol=0.05)
        assert np.all(np.abs(err.mean(axis=0)) <= 4 * np.sqrt(corr.variance[0, 0] / runs))


README = Path(__file__).resolve().parents[2] / "README.md"
CORE = README.parent / "services" / "core"


def method_table() -> list[tuple[str, str]]:
    """(module, function) pairs named in the README's method table: a `file.py` then its names."""
    text = README.read_text(encoding="utf-8")
    rows = text[text.index("| step | equation |") :].split("\n\n")[0].splitlines()[2:]
    pairs = []
    for row in rows:
        module = None
        for token in re.findall(r"`([^`]+)`", row.split("|")[3]):
            if token.endswith(".py"):
                module = token
            else:
                assert module is not None, f"{token} named before its file in {row}"
                pairs.append((module, token))
    return pairs


def test_the_readme_method_table_names_the_functions_a_scan_runs():
    """Every function the table points an equation at runs in `step` (what the streaming
    correction runs as `calibrate` and `apply`) or in making its transfer: with each gain, a
    fixed ρ and ρ = exp(-α·d), a per-channel calibrator and the bias model."""
    pairs = method_table()
    assert len(pairs) >= 12
    for module, _ in pairs:
        assert (CORE / module).is_file(), module
    called: set[tuple[str, str]] = set()

    def profile(frame, event, arg):
        if event == "call" and Path(frame.f_code.co_filename).resolve().parent == CORE:
            called.add((Path(frame.f_code.co_filename).name, frame.f_code.co_name))

    sys.setprofile(profile)  # from the transfer's making on (its constants: `Channels`)
    try:
        configs = [
            config(rho=(0.9, 0.9)),
            TransferConfig(
                calibrator=RandomWalkKalman(), gain=Gain.MMSE, rho=None, alpha_per_m=(1e-4, 1e-4)
            ),
            TransferConfig(calibrator=BiasModel()),
        ]
        for cfg in configs:
            state = initial_state(cfg)
            for k in range(2):
                state, _ = step(state, scan([5.0, 0.0], t=k), reference([30.0, 0.002]), cfg)
    finally:
        sys.setprofile(None)
    assert sorted(set(pairs) - called) == []
