"""Chi-square gates: their coverage by Monte-Carlo, and the clearly-nearest assignment."""

import numpy as np
import pytest

from errxfer.services.core.association import clearly_nearest, gate_threshold, mahalanobis2


def coverage(threshold: float, dof: int, n: int = 200_000) -> float:
    """The share of true measurements (innovations drawn from their own covariance S, a random
    positive-definite one) whose d² is inside the gate."""
    rng = np.random.default_rng(12)
    a = rng.standard_normal((dof, dof))
    s = a @ a.T + dof * np.eye(dof)
    y = rng.multivariate_normal(np.zeros(dof), s, size=n)
    return float(np.mean(mahalanobis2(y, s) <= threshold))


@pytest.mark.parametrize("dof", [2, 3])
@pytest.mark.parametrize("p", [0.9, 0.99, 0.999])
def test_a_gate_keeps_its_stated_share_of_true_measurements(dof, p):
    n = 200_000
    binomial_sigma = np.sqrt(p * (1 - p) / n)
    assert coverage(gate_threshold(p, dof), dof, n) == pytest.approx(p, abs=4 * binomial_sigma)


def test_the_two_channel_closed_form_is_too_tight_for_a_3d_radar():
    p, n = 0.99, 200_000
    two = -2.0 * np.log1p(-p)  # P(χ²(2) <= γ) = 1 - exp(-γ/2)
    assert gate_threshold(p, 2) == pytest.approx(two, rel=1e-12)
    assert coverage(two, 3, n) < p - 10 * np.sqrt(p * (1 - p) / n)  # about 0.97, not 0.99
    assert gate_threshold(p, 3) == pytest.approx(11.3449, abs=1e-4)  # tables: χ²₀.₉₉(3)


def test_a_probability_outside_0_1_or_no_channel_is_refused():
    with pytest.raises(ValueError, match="probability"):
        gate_threshold(1.0, 2)
    with pytest.raises(ValueError, match="degree"):
        gate_threshold(0.99, 0)


def test_the_nearest_is_taken_only_when_it_is_clearly_the_nearest():
    gate, margin = 16.0, 9.2
    assert clearly_nearest([0.5], gate, margin).index == 0  # alone in the gate
    assert clearly_nearest([20.0, 0.5, 12.0], gate, margin).index == 1  # 12 - 0.5 >= 9.2
    near = clearly_nearest([3.0, 0.5, 30.0], gate, margin)  # 3 - 0.5 < 9.2: ambiguous
    assert (near.index, near.in_gate) == (None, 2)
    out = clearly_nearest([20.0, 30.0], gate, margin)
    assert (out.index, out.in_gate) == (None, 0)
    only = clearly_nearest([0.5, 12.0], gate, np.inf)  # inf: a second plot in the gate is enough
    assert (only.index, only.in_gate) == (None, 2)
