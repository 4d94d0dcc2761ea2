"""The random-error floor against closed forms of the converged correction."""

from __future__ import annotations

import numpy as np
import pytest

from errxfer.schemas import Scenario
from errxfer.services.simulator.theory import floor_rmse_m


def _paper_path() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T2's position (x, y) and T1's range over the paper's 200 scans."""
    t = np.arange(200.0)
    x = 20_000.0 - 150.0 * t
    return x, np.full_like(x, 30_500.0), np.hypot(x, 30_000.0)


@pytest.mark.parametrize("rho", [0.2, 0.9, 0.99])
def test_the_paper_gain_s_floor_is_the_shared_share_s_remainder(rho):
    """G = √ρ, κ = √ρ: var E = σ²·(1 - ρ) + ρ·σ_g² per channel (σ_g² in range, σ_g²/r₁² in
    bearing), and the position's variance σ_r² + r₂²·σ_θ²."""
    x, y, r1 = _paper_path()
    var_r = 100.0**2 * (1 - rho) + rho * 1.0
    var_b = 0.001**2 * (1 - rho) + rho * 1.0 / r1**2
    want = np.sqrt(np.mean(var_r + (x**2 + y**2) * var_b))
    got = floor_rmse_m(Scenario(correlation={"rho": rho}))
    assert got == {"T2": pytest.approx(want, rel=1e-12)}


def test_the_mmse_gain_s_floor_for_a_correlation_coefficient():
    """G* = κ·σ²/(σ² + σ_g²): var E = σ² - κ²σ⁴/(σ² + σ_g²), per channel."""
    x, y, r1 = _paper_path()
    kappa = 0.5
    var_r = 1e4 - kappa**2 * 1e8 / (1e4 + 1.0)
    s2 = 0.001**2
    var_b = s2 - kappa**2 * s2**2 / (s2 + 1.0 / r1**2)
    want = np.sqrt(np.mean(var_r + (x**2 + y**2) * var_b))
    got = floor_rmse_m(Scenario(gain="mmse", correlation={"model": "coefficient", "rho": kappa}))
    assert got["T2"] == pytest.approx(want, rel=1e-12)


def test_the_floor_is_below_the_raw_error_and_leaves_out_the_reference():
    s = Scenario()
    floor = floor_rmse_m(s)
    assert set(floor) == {"T2"}
    raw = np.sqrt(100.0**2 + (36_000.0 * 0.001) ** 2)
    assert floor["T2"] < raw / 2
