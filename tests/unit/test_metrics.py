import numpy as np
import pytest

from errxfer.services.core.metrics import nees, rmse


def test_rmse_of_vectors_and_scalars():
    e = np.array([[3.0, 4.0], [0.0, 0.0]])
    assert rmse(e) == pytest.approx(np.sqrt(25 / 2))
    np.testing.assert_allclose(rmse(e, axis=()), [5.0, 0.0])
    assert rmse([1.0, -3.0], vector=False) == pytest.approx(np.sqrt(5.0))


def test_rmse_per_step_pools_runs_and_targets():
    e = np.zeros((4, 3, 2, 2))  # runs, steps, targets, xy
    e[:, 1] = [1.0, 0.0]
    np.testing.assert_allclose(rmse(e, axis=(0, 2)), [0.0, 1.0, 0.0])


def test_nees_closed_form_and_chi_square_mean():
    assert nees([1.0, 2.0], np.diag([1.0, 4.0])) == pytest.approx(2.0)
    rng = np.random.default_rng(51)
    p = np.array([[4.0, 1.2], [1.2, 1.0]])
    e = rng.multivariate_normal([0, 0], p, 200_000)
    assert nees(e, p).mean() == pytest.approx(2.0, rel=0.01)
