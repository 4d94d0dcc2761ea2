"""The tracker's association over its picture's stacked tracks (`Stack`) against the brute
force (every free track gathered and predicted, as before): the same tracks, states and
refusals over seeded streams of targets, clutter, labels taken from unlabelled tracks, a radar
counter reset and plots of wide and narrow covariance; and a plot costs about the same beside
10,000 made-up tracks as beside a few hundred (before: 27 ms a plot, 140 times as much)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from errxfer.schemas.codec import Refused
from errxfer.services.core.association import mahalanobis2, nearest_in_gate
from errxfer.services.core.tracking import H, batch_predict
from errxfer.services.tracker.engine import Picture, Track, TrackerEngine
from errxfer.services.tracker.service import TrackerSettings


class BruteForce(TrackerEngine):
    """Every free track of the picture, in its order, predicted to t_s and gated."""

    def _associate(self, picture: Picture, scan, t_s, target_id, z, r) -> Track | None:
        if target_id is not None:
            return picture.tracks.get(target_id)
        free = [
            trk
            for trk in picture.tracks.values()
            if not trk.labelled and trk.last_scan < scan and trk.filter.t_s <= t_s
        ]
        if not free:
            return None
        x, p = batch_predict(
            self.config.model,
            np.array([trk.filter.kf.x[:, 0] for trk in free]),
            np.array([trk.filter.kf.P for trk in free]),
            np.array([t_s - trk.filter.t_s for trk in free]),
        )
        i = nearest_in_gate(mahalanobis2(z - x @ H.T, H @ p @ H.T + r), self.config.gate_chi2)
        return None if i is None else free[i]


def stream(seed: int):
    """(sensor, scan, t_s, target_id, z, R): 40 targets 300 m to 3 km apart, clutter, and a
    reset of the radar's counter at scan 18."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, 3e4, (40, 2))
    velocity = rng.normal(0, 150, (40, 2))
    for n in range(30):
        scan = n if n < 18 else n - 18
        t0 = 4.0 * n
        for k in rng.permutation(40):
            if rng.random() < 0.1:
                continue  # a missed detection
            sigma = rng.choice([20.0, 100.0, 2_000.0])
            t_s = t0 + float(rng.uniform(0, 3.9))
            z = start[k] + velocity[k] * t_s + rng.normal(0, sigma, 2)
            label = None
            if rng.random() < 0.05:  # a label, sometimes one the tracker gave
                label = f"R1.raw.{rng.integers(0, 60)}" if rng.random() < 0.5 else f"L{k}"
            yield "R1", scan, t_s, label, z, np.eye(2) * sigma**2
        for _ in range(rng.integers(0, 15)):  # clutter, some of it earlier than the scan
            z = rng.uniform(0, 3e4, 2)
            yield "R1", scan, t0 + float(rng.uniform(-2, 4)), None, z, np.eye(2) * 1e4


def outcome(engine: TrackerEngine, item) -> object:
    try:
        return engine.on_measurement(item[0], "raw", *item[1:])
    except Refused as exc:
        return exc.reason


@pytest.mark.parametrize("seed", range(3))
def test_the_stacked_gate_associates_as_the_brute_force(seed: int) -> None:
    config = TrackerSettings().engine_config()
    config = type(config)(**{**config.__dict__, "max_tracks": 400})
    fast, brute = TrackerEngine(config), BruteForce(config)
    published = 0
    for item in stream(seed):
        got, want = outcome(fast, item), outcome(brute, item)
        assert got == want, item
        published += got is not None
        picture, reference = fast.pictures[("R1", "raw")], brute.pictures[("R1", "raw")]
        assert list(picture.tracks) == list(reference.tracks)
        assert picture.stack.rows.count(None) == picture.stack.holes
    assert published > 300
    for tid, trk in picture.tracks.items():
        np.testing.assert_array_equal(trk.filter.x, reference.tracks[tid].filter.x)


def cpu_per_plot(tracks: int) -> float:
    """CPU a plot of a real target takes in the scan after `tracks` made-up ones, 1 km apart."""
    engine = TrackerEngine(TrackerSettings().engine_config())
    rng = np.random.default_rng(tracks)
    r = np.eye(2) * 100.0
    grid = np.stack(np.meshgrid(np.arange(100), np.arange(100)), -1).reshape(-1, 2) * 1e3
    for z in grid[:tracks]:
        engine.on_measurement("R1", "raw", 0, 0.0, None, z, r)
    start = time.process_time()
    for z in grid[:200]:
        engine.on_measurement("R1", "raw", 1, 4.0, None, z + rng.normal(0, 10, 2), r)
    cpu = (time.process_time() - start) / 200
    taken = [trk for trk in engine.pictures[("R1", "raw")].tracks.values() if trk.last_scan == 1]
    assert len(taken) == 200  # each real plot took its track
    return cpu


def test_a_plot_beside_the_10000_track_bound_costs_about_as_much_as_beside_a_few() -> None:
    few = min(cpu_per_plot(200) for _ in range(3))
    many = cpu_per_plot(10_000)
    assert many < 5 * few, f"{many * 1e3:.2f} ms a plot at 10,000 tracks, {few * 1e3:.2f} at 200"
