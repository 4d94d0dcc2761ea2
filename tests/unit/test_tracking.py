import numpy as np
import pytest

from errxfer.services.core.tracking import CvModel, CvTrack, batch_init, batch_predict, batch_update

MODEL = CvModel(accel_sigma_mps2=0.7, initial_speed_sigma_mps=250.0)


def test_process_noise_is_the_discrete_white_noise_acceleration_model():
    dt, q = 2.0, 0.7**2
    block = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    np.testing.assert_allclose(MODEL.process_noise(dt), np.kron(np.eye(2), block))
    np.testing.assert_allclose(MODEL.transition(dt) @ [1.0, 3.0, 2.0, -1.0], [7.0, 3.0, 0.0, -1.0])


def test_batched_filters_equal_filterpys_kalman_filter():
    rng = np.random.default_rng(41)
    m, steps = 7, 30
    z = rng.normal(0, 1e3, (steps, m, 2))
    a = rng.normal(0, 50, (steps, m, 2, 2))
    r = a @ np.swapaxes(a, -1, -2) + np.eye(2) * 10  # any SPD covariance
    dts = rng.uniform(0.5, 3.0, steps)
    tracks = [CvTrack(MODEL, z[0, i], r[0, i], t_s=0.0) for i in range(m)]
    x, p = batch_init(MODEL, z[0], r[0])
    t = 0.0
    for k in range(1, steps):
        t += dts[k]
        x, p = batch_predict(MODEL, x, p, dts[k])
        x, p = batch_update(x, p, z[k], r[k])
        for i, trk in enumerate(tracks):
            trk.predict_to(t)
            trk.update(z[k, i], r[k, i])
    np.testing.assert_allclose(x, np.array([trk.x for trk in tracks]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(p, np.array([trk.P for trk in tracks]), rtol=1e-9, atol=1e-9)


def test_noise_free_straight_line_is_tracked_exactly():
    v = np.array([-150.0, 20.0])
    r = np.eye(2) * 100.0
    trk = CvTrack(MODEL, [20_000.0, 30_000.0], r, t_s=0.0)
    for k in range(1, 120):
        trk.predict_to(float(k))
        trk.update(np.array([20_000.0, 30_000.0]) + v * k, r)
    np.testing.assert_allclose(trk.x[[0, 2]], np.array([20_000.0, 30_000.0]) + v * 119, atol=0.05)
    np.testing.assert_allclose(trk.x[[1, 3]], v, atol=0.05)
    assert trk.updates == 120


def test_filter_is_consistent_when_its_model_is_true():
    """Truth drawn from the filter's own prior and model: the mean state NEES is 4 (χ², 4 dof)."""
    rng = np.random.default_rng(42)
    m, dt = 3000, 1.0
    f, q = MODEL.transition(dt), MODEL.process_noise(dt)
    r = np.diag([400.0, 100.0])
    rs = np.broadcast_to(r, (m, 2, 2))
    z0 = rng.normal(0.0, 1e3, (m, 2))
    x, p = batch_init(MODEL, z0, rs)
    truth = x + np.einsum("mij,mj->mi", np.linalg.cholesky(p), rng.standard_normal((m, 4)))
    for _ in range(25):
        truth = truth @ f.T + rng.multivariate_normal(np.zeros(4), q, m)
        z = truth[:, [0, 2]] + rng.multivariate_normal([0, 0], r, m)
        x, p = batch_predict(MODEL, x, p, dt)
        x, p = batch_update(x, p, z, rs)
    e = x - truth
    nees = np.einsum("mi,mij,mj->m", e, np.linalg.inv(p), e)
    assert nees.mean() == pytest.approx(4.0, rel=0.06)


def test_track_refuses_to_predict_backwards():
    trk = CvTrack(MODEL, [0.0, 0.0], np.eye(2), t_s=10.0)
    with pytest.raises(ValueError, match="back in time"):
        trk.predict_to(9.0)


def test_model_refuses_impossible_tuning():
    with pytest.raises(ValueError, match="accel sigma"):
        CvModel(accel_sigma_mps2=-1.0, initial_speed_sigma_mps=1.0)
