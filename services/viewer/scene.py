"""What the viewer draws besides the bus, without Rerun: what a simulation tells it beforehand
(`Scene`), the bias channels and their units, and the map's geometry (its fitted extent, its
scale bar and the covariance ellipses)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from errxfer.schemas.messages import BiasState

Array = NDArray[np.float64]

Extent = tuple[float, float, float, float]  # x_min, y_min, x_max, y_max, m


@dataclass(frozen=True)
class Scene:
    """What a simulation knows that the bus does not say (the demo builds it from its scenario):
    the extent of its targets and sites (m), its reference targets (left out of the RMSE
    panel), the bias it injects per sensor and channel (SI units, `CHANNELS`' keys), and each
    other target's random-error floor (m, `services.simulator.theory`)."""

    extent_m: Extent | None = None
    references: frozenset[str] = frozenset()
    injected: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    floor_m: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Channel:
    """A bias channel's panel: entity `bias/{path}/{sensor}/...`, its title, and its display
    unit per SI unit (`scale`)."""

    path: str
    title: str
    scale: float = 1.0


CHANNELS = {
    "range_m": Channel("range_m", "range offset, m"),
    "bearing_rad": Channel("bearing_mrad", "bearing offset, mrad", 1e3),
    "elevation_rad": Channel("elevation_mrad", "elevation offset, mrad", 1e3),
    "range_gain": Channel("range_gain_ppm", "range gain, ppm", 1e6),
    "time_offset_s": Channel("clock_offset_s", "clock offset, s"),
}


def estimates(state: BiasState) -> dict[str, tuple[Channel, float, float]]:
    """A bias state's calibrated channels: key -> (channel, estimate, 1σ), SI units; the
    offsets once calibrated, a declared range gain or clock offset once observable, and the
    bearing in the sensor's own azimuth convention (its unit) when that is not the bus's."""
    out: dict[str, tuple[Channel, float, float]] = {}
    for key, value, variance in (
        ("range_m", state.range_m, state.variance_range_m2),
        ("bearing_rad", state.bearing_rad, state.variance_bearing_rad2),
        ("elevation_rad", state.elevation_rad, state.variance_elevation_rad2),
    ):
        if value is not None and variance is not None:
            out[key] = (CHANNELS[key], value, math.sqrt(variance))
    for key, p in (state.parameters or {}).items():
        if key in CHANNELS and key not in ("range_m", "bearing_rad") and p.observable:
            out[key] = (CHANNELS[key], p.value, math.sqrt(p.variance))
    own = state.azimuth_convention
    if own != "east_ccw_rad" and state.sigma_azimuth_offset is not None:
        channel = Channel(f"azimuth_{own}", f"bearing offset, {own}")
        out[channel.path] = (channel, state.azimuth_offset, state.sigma_azimuth_offset)
    return out


def fit(extent: Extent, margin: float = 0.1, least_m: float = 1000.0) -> Extent:
    """An extent widened on every side by `margin` of its larger span (at least `least_m`)."""
    x0, y0, x1, y1 = extent
    pad = max(margin * max(x1 - x0, y1 - y0), least_m)
    return (x0 - pad, y0 - pad, x1 + pad, y1 + pad)


def extent_of(points_m: ArrayLike) -> Extent:
    """The bounding box of points (N, 2)."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    (x0, y0), (x1, y1) = p.min(axis=0), p.max(axis=0)
    return (float(x0), float(y0), float(x1), float(y1))


def scale_bar(extent: Extent) -> tuple[Array, str]:
    """A horizontal bar of a round length (1, 2 or 5 × 10ⁿ m, the largest at most a fifth of
    the extent's width) in the extent's lower left corner, and its label."""
    x0, y0, x1, y1 = extent
    most = (x1 - x0) / 5.0
    if most <= 0:
        raise ValueError(f"an empty extent: {extent}")
    power = 10.0 ** math.floor(math.log10(most))
    length = max(m * power for m in (1.0, 2.0, 5.0) if m * power <= most)
    left, height = x0 + 0.05 * (x1 - x0), y0 + 0.05 * (y1 - y0)
    label = f"{length / 1000:g} km" if length >= 1000 else f"{length:g} m"
    return np.array([[left, height], [left + length, height]]), label


def ellipses(centres_m: ArrayLike, covariances_m2: ArrayLike, points: int = 25) -> Array:
    """The 1σ ellipses {c + L·u : |u| = 1}, L·Lᵀ = P, of positions (N, 2) with covariances
    (N, 2, 2), as closed polylines (N, points, 2): (x - c)ᵀ·P⁻¹·(x - c) = 1 on each."""
    c = np.asarray(centres_m, dtype=np.float64)
    p = np.asarray(covariances_m2, dtype=np.float64)
    values, vectors = np.linalg.eigh(p)
    root = vectors * np.sqrt(np.clip(values, 0.0, None))[..., None, :]  # L = V·√Λ
    angle = np.linspace(0.0, 2.0 * np.pi, points)
    unit = np.stack([np.cos(angle), np.sin(angle)])  # (2, points)
    return c[:, None, :] + np.einsum("nij,jk->nki", root, unit)
