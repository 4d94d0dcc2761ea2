"""Constant-velocity Kalman tracking on converted Cartesian measurements.

State x = [x, ẋ, y, ẏ] (m, m/s), filterpy's ordering. The model is the discrete white-noise
acceleration model (Bar-Shalom, Estimation with Applications to Tracking and Navigation, p. 274):

    x(k+1) = F(Δt)·x(k) + w,   F = I₂ ⊗ [[1, Δt], [0, 1]]
    w ~ N(0, Q),               Q = σ_a²·I₂ ⊗ [[Δt⁴/4, Δt³/2], [Δt³/2, Δt²]]
    z(k)   = H·x(k) + v,       H = [[1, 0, 0, 0], [0, 0, 1, 0]],  v ~ N(0, R)

R is the measurement's own Cartesian covariance: the radar's converted covariance for raw plots,
the corrected covariance for corrected plots. A track starts at its first measurement with the
measurement's covariance in position and `initial_speed_sigma_mps` in each velocity component.

`CvTrack` is a filterpy `KalmanFilter` (the streaming tracker's); `batch_init`, `batch_predict` and
`batch_update` are the same equations on stacks of M filters at once (the Monte-Carlo's), with
filterpy's Joseph-form update P = (I - KH)·P·(I - KH)ᵀ + K·R·Kᵀ. A test holds them equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
POSITION = [0, 2]
VELOCITY = [1, 3]


@dataclass(frozen=True)
class CvModel:
    """Constant-velocity model parameters (defaults live in the Scenario and service settings)."""

    accel_sigma_mps2: float
    initial_speed_sigma_mps: float

    def __post_init__(self) -> None:
        if self.accel_sigma_mps2 < 0 or self.initial_speed_sigma_mps <= 0:
            raise ValueError(
                f"need accel sigma >= 0 and initial speed sigma > 0, got {self.accel_sigma_mps2}, "
                f"{self.initial_speed_sigma_mps}"
            )

    def transition(self, dt_s: float) -> Array:
        f1 = np.array([[1.0, dt_s], [0.0, 1.0]])
        return np.kron(np.eye(2), f1)

    def process_noise(self, dt_s: float) -> Array:
        q: Array = Q_discrete_white_noise(
            dim=2, dt=dt_s, var=self.accel_sigma_mps2**2, block_size=2, order_by_dim=True
        )
        return q

    def initial(self, z_xy: ArrayLike, r_xy: ArrayLike) -> tuple[Array, Array]:
        """x₀ = [z_x, 0, z_y, 0]; P₀ has R in position, the speed sigma² in velocity."""
        z = np.asarray(z_xy, dtype=np.float64)
        r = np.asarray(r_xy, dtype=np.float64)
        x = np.zeros((*z.shape[:-1], 4))
        x[..., POSITION] = z
        p = np.zeros((*z.shape[:-1], 4, 4))
        p[..., 0, 0], p[..., 0, 2] = r[..., 0, 0], r[..., 0, 1]
        p[..., 2, 0], p[..., 2, 2] = r[..., 1, 0], r[..., 1, 1]
        p[..., 1, 1] = p[..., 3, 3] = self.initial_speed_sigma_mps**2
        return x, p


class CvTrack:
    """One constant-velocity track: a filterpy KalmanFilter with the model above."""

    def __init__(self, model: CvModel, z_xy: ArrayLike, r_xy: ArrayLike, t_s: float) -> None:
        self.model = model
        self.kf = KalmanFilter(dim_x=4, dim_z=2)
        self.kf.H = H.copy()
        x, p = model.initial(z_xy, r_xy)
        self.kf.x = x.reshape(4, 1)
        self.kf.P = p
        self.t_s = t_s
        self.updates = 1

    def predict_to(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt < 0:
            raise ValueError(f"cannot predict back in time, from {self.t_s} s to {t_s} s")
        self.kf.predict(F=self.model.transition(dt), Q=self.model.process_noise(dt))
        self.t_s = t_s

    def update(self, z_xy: ArrayLike, r_xy: ArrayLike) -> None:
        self.kf.update(np.asarray(z_xy, dtype=np.float64).reshape(2, 1), R=np.asarray(r_xy))
        self.updates += 1

    @property
    def x(self) -> Array:
        out: Array = self.kf.x[:, 0].copy()
        return out

    @property
    def P(self) -> Array:
        out: Array = self.kf.P.copy()
        return out


def batch_init(model: CvModel, z_xy: Array, r_xy: Array) -> tuple[Array, Array]:
    """M new tracks at once: z (M, 2), R (M, 2, 2) -> x (M, 4), P (M, 4, 4)."""
    return model.initial(z_xy, r_xy)


def batch_predict(model: CvModel, x: Array, p: Array, dt_s: float | Array) -> tuple[Array, Array]:
    """x = F·x, P = F·P·Fᵀ + Q, for x (M, 4), P (M, 4, 4), over one Δt, or each filter over its
    own (dt_s of shape (M,): F and Q of the module's equations, a stack of them)."""
    if np.ndim(dt_s) == 0:
        f = model.transition(float(dt_s))
        return x @ f.T, f @ p @ f.T + model.process_noise(float(dt_s))
    dt = np.asarray(dt_s, dtype=np.float64)
    f = np.tile(np.eye(4), (len(dt), 1, 1))
    f[:, 0, 1] = f[:, 2, 3] = dt
    q = np.zeros_like(f)
    var = model.accel_sigma_mps2**2
    for i in POSITION:  # σ_a²·[[Δt⁴/4, Δt³/2], [Δt³/2, Δt²]] per dimension
        q[:, i, i] = 0.25 * dt**4 * var
        q[:, i, i + 1] = q[:, i + 1, i] = 0.5 * dt**3 * var
        q[:, i + 1, i + 1] = dt**2 * var
    ft = np.swapaxes(f, -1, -2)
    return np.einsum("mij,mj->mi", f, x), f @ p @ ft + q


def position_spread(model: CvModel, p: Array, dt_s: Array) -> Array:
    """tr(H·P(t)·Hᵀ) of M filters predicted over their own Δt, without predicting them: per
    axis, the position variance of F·P·Fᵀ + Q is P_pp + 2·Δt·P_pv + Δt²·P_vv + σ_a²·Δt⁴/4.
    With R, tr(S) bounds the innovation covariance's largest eigenvalue, so that
    d² = yᵀ·S⁻¹·y >= |y|² / tr(S): a filter whose |y|² exceeds γ·tr(S) is out of a gate γ."""
    q = model.accel_sigma_mps2**2 * dt_s**4 / 2  # both axes
    position = p[:, 0, 0] + p[:, 2, 2]
    cross = p[:, 0, 1] + p[:, 2, 3]
    velocity = p[:, 1, 1] + p[:, 3, 3]
    out: Array = position + 2 * dt_s * cross + dt_s**2 * velocity + q
    return out


def batch_update(x: Array, p: Array, z_xy: Array, r_xy: Array) -> tuple[Array, Array]:
    """Kalman update of M filters with z (M, 2), R (M, 2, 2), Joseph form as filterpy does."""
    y = z_xy - x @ H.T
    pht = p @ H.T
    s = H @ pht + r_xy
    k = pht @ np.linalg.inv(s)
    x_new = x + np.einsum("mij,mj->mi", k, y)
    i_kh = np.eye(4) - k @ H
    p_new = i_kh @ p @ np.swapaxes(i_kh, -1, -2) + k @ r_xy @ np.swapaxes(k, -1, -2)
    return x_new, p_new
