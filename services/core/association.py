"""Chi-square gating and nearest-neighbour association.

A measurement z with predicted value ẑ and innovation covariance S (n channels) is in the gate
when d² = (z - ẑ)ᵀ·S⁻¹·(z - ẑ) <= γ. For a true measurement d² ~ χ²(n), so the gate that keeps it
with probability P is γ = F⁻¹_χ²(n)(P): for P = 0.999, 13.82 with n = 2 (where the closed form
-2·ln(1 - P) holds) and 16.27 with n = 3 (a 3-D radar's range, bearing and elevation).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

Array = NDArray[np.float64]


@cache
def gate_threshold(probability: float, dof: int) -> float:
    """γ for a `dof`-channel gate that keeps a true measurement with the given probability."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    if dof < 1:
        raise ValueError(f"a gate needs at least one degree of freedom, got {dof}")
    return float(chi2.ppf(probability, dof))


def mahalanobis2(innovation: ArrayLike, covariance: ArrayLike) -> Array:
    """d² = yᵀ·S⁻¹·y, y (..., n), S (..., n, n)."""
    y = np.asarray(innovation, dtype=np.float64)
    s = np.asarray(covariance, dtype=np.float64)
    return np.einsum("...i,...i->...", y, np.linalg.solve(s, y[..., None])[..., 0])


@dataclass(frozen=True, slots=True)
class GateResult:
    """The index of the measurement chosen, or None with how many were in the gate."""

    index: int | None
    in_gate: int
    d2: Array


def clearly_nearest(d2: ArrayLike, threshold: float, margin: float) -> GateResult:
    """The measurement of smallest d² in the gate, when it is alone there or clearly the nearest:
    every other one's d² exceeds its own by at least `margin`.

    With one innovation covariance S for every candidate, d²_j - d²_i = 2·ln(L_i / L_j), the
    log-likelihood ratio of "i is the target" over "j is": a margin of 2·ln(100) = 9.2 takes the
    nearest only when it is a hundred times likelier than the runner-up. Otherwise the choice is
    ambiguous (index None), never a guess; margin inf: exactly one in the gate."""
    if margin <= 0:
        raise ValueError(f"margin must be > 0, got {margin}")
    d = np.asarray(d2, dtype=np.float64)
    inside = np.flatnonzero(d <= threshold)
    if len(inside) == 0:
        return GateResult(None, 0, d)
    order = inside[np.argsort(d[inside])]
    best = int(order[0])
    if len(order) == 1 or d[order[1]] - d[best] >= margin:
        return GateResult(best, len(inside), d)
    return GateResult(None, len(inside), d)


def nearest_in_gate(d2: ArrayLike, threshold: float) -> int | None:
    """The measurement of smallest d², if it is in the gate."""
    d = np.asarray(d2, dtype=np.float64)
    if d.size == 0:
        return None
    i = int(np.argmin(d))
    return i if d[i] <= threshold else None
