"""Chi-square gating and nearest-neighbour association.

A measurement z with predicted value ẑ and innovation covariance S is in the gate when
d² = (z - ẑ)ᵀ·S⁻¹·(z - ẑ) <= γ. For 2 degrees of freedom P(d² <= γ) = 1 - exp(-γ/2), so
γ = -2·ln(1 - P): 9.21 for P = 0.99, 13.82 for 0.999, 18.42 for 0.9999.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def gate_threshold(probability: float) -> float:
    """γ for a 2-dof gate that keeps a true measurement with the given probability."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    return float(-2.0 * np.log1p(-probability))


def mahalanobis2(innovation: ArrayLike, covariance: ArrayLike) -> Array:
    """d² = yᵀ·S⁻¹·y, y (..., n), S (..., n, n)."""
    y = np.asarray(innovation, dtype=np.float64)
    s = np.asarray(covariance, dtype=np.float64)
    return np.einsum("...i,...i->...", y, np.linalg.solve(s, y[..., None])[..., 0])


@dataclass(frozen=True, slots=True)
class GateResult:
    """The index of the one measurement in the gate, or None with how many were in it."""

    index: int | None
    in_gate: int
    d2: Array


def single_in_gate(d2: ArrayLike, threshold: float) -> GateResult:
    """The measurement in the gate when exactly one is; a second one makes it ambiguous."""
    d = np.asarray(d2, dtype=np.float64)
    inside = np.flatnonzero(d <= threshold)
    return GateResult(int(inside[0]) if len(inside) == 1 else None, len(inside), d)


def nearest_in_gate(d2: ArrayLike, threshold: float) -> int | None:
    """The measurement of smallest d², if it is in the gate."""
    d = np.asarray(d2, dtype=np.float64)
    if d.size == 0:
        return None
    i = int(np.argmin(d))
    return i if d[i] <= threshold else None
