"""Accuracy metrics: root-mean-square error and normalised estimation error squared."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# What every score compares, in the experiment and on the stream: the raw and the corrected plots,
# and the tracks of each.
ESTIMATORS = ("raw", "corrected", "kf_raw", "kf_corrected")


def rmse(error: ArrayLike, axis: int | tuple[int, ...] | None = None, vector: bool = True) -> Array:
    """RMSE = √(mean ‖e‖²): with `vector`, e's last axis is a vector (position: ‖e‖² = e_x² + e_y²)
    and the mean runs over `axis` of the rest (None: all); without it, e is a scalar error."""
    e = np.asarray(error, dtype=np.float64)
    sq = np.sum(e**2, axis=-1) if vector else e**2
    return np.sqrt(np.mean(sq, axis=axis))


def nees(error: ArrayLike, covariance: ArrayLike) -> Array:
    """NEES = eᵀ·P⁻¹·e per sample, e (..., n), P (..., n, n).

    For a consistent estimator its mean is n (a χ² variable with n degrees of freedom).
    """
    e = np.asarray(error, dtype=np.float64)
    p = np.asarray(covariance, dtype=np.float64)
    sol = np.linalg.solve(p, e[..., None])[..., 0]
    return np.einsum("...i,...i->...", e, sol)
