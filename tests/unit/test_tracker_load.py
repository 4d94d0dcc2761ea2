"""The tracker under many unlabelled plots a scan (clutter, or a feed that makes them up): each
plot is gated against every free track at once (`batch_predict` over each track's own Δt), so a
scan of n plots costs n vectorised gates, not n² filter predictions (before: 300 plots far
apart, 9 s of CPU a scan, 18 s the next, as the tracks piled up)."""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np

from errxfer.schemas.codec import Refused
from errxfer.services.core.association import mahalanobis2
from errxfer.services.core.tracking import CvModel, CvTrack, H, batch_predict
from errxfer.services.tracker.engine import TrackerEngine
from errxfer.services.tracker.service import TrackerSettings

MODEL = CvModel(accel_sigma_mps2=2.0, initial_speed_sigma_mps=300.0)


def test_batch_predict_over_each_filters_own_dt_is_filterpys_predict() -> None:
    rng = np.random.default_rng(3)
    tracks = []
    for _ in range(20):
        r = np.diag(rng.uniform(10.0, 1e4, 2))
        trk = CvTrack(MODEL, rng.normal(0, 1e4, 2), r, rng.uniform(0, 50))
        trk.predict_to(trk.t_s + rng.uniform(0, 5))
        trk.update(trk.x[[0, 2]] + rng.normal(0, 30, 2), r)
        tracks.append(trk)
    t = 60.0
    x, p = batch_predict(
        MODEL,
        np.array([trk.x for trk in tracks]),
        np.array([trk.P for trk in tracks]),
        np.array([t - trk.t_s for trk in tracks]),
    )
    for i, trk in enumerate(tracks):
        want = copy.deepcopy(trk)
        want.predict_to(t)
        np.testing.assert_allclose(x[i], want.x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(p[i], want.P, rtol=1e-12, atol=1e-9)


def test_association_is_the_per_track_gate() -> None:
    """The plot goes to the free track of least Mahalanobis distance, as each track's own
    filterpy prediction gives it: targets a few hundred metres apart, seeded."""
    rng = np.random.default_rng(5)
    engine = TrackerEngine(TrackerSettings().engine_config())
    truth = rng.uniform(0, 3_000.0, (40, 2))
    r = np.eye(2) * 50.0**2
    for scan in range(4):
        picture = engine.pictures.get(("R1", "raw"))
        before = {} if picture is None else {k: copy.deepcopy(t) for k, t in picture.tracks.items()}
        for z0 in truth:
            z = z0 + 20.0 * scan + rng.normal(0, 50.0, 2)
            t_s = scan * 4.0 + float(rng.uniform(0, 0.1))
            free = [(k, t) for k, t in before.items() if t.last_scan < scan and t.filter.t_s <= t_s]
            d2 = []
            for _, trk in free:
                f = copy.deepcopy(trk.filter)
                f.predict_to(t_s)
                d2.append(float(mahalanobis2(z - H @ f.x, H @ f.P @ H.T + r)))
            engine.on_measurement("R1", "raw", scan, t_s, None, z, r)
            picture = engine.pictures[("R1", "raw")]
            if free and min(d2) <= engine.config.gate_chi2:
                best = free[int(np.argmin(d2))][0]
                assert picture.tracks[best].last_scan == scan
                del before[best]


def test_a_scan_of_hundreds_of_unlabelled_plots_costs_milliseconds_each() -> None:
    engine = TrackerEngine(TrackerSettings().engine_config())
    r = np.eye(2) * 100.0
    start = time.process_time()
    for scan in range(3):
        for i in range(300):  # far from every track: each starts one, none is taken
            z = np.array([i * 10_000.0, scan * 1e6])
            engine.on_measurement("R1", "raw", scan, float(scan), None, z, r)
    cpu_s = time.process_time() - start
    assert len(engine.pictures[("R1", "raw")].tracks) == 900
    assert cpu_s < 4.0, f"{cpu_s:.1f} s of CPU for 900 plots"  # before: 27 s


def test_one_junk_scan_number_does_not_keep_every_later_track() -> None:
    """A plot whose scan number is junk (2⁶²: a counter glitch, or a feed's lie), then 50 scans
    of 20 labelled targets, new ones each scan: the tracks that have missed at most
    `max_missed_scans` scans stay (the current scan's and the 3 + 1 before), not all 1,000
    (before: tracks were dropped only on a scan after the latest)."""
    engine = TrackerEngine(TrackerSettings().engine_config())
    r = np.eye(2) * 100.0
    engine.on_measurement("R1", "raw", 2**62, 0.0, "X", np.zeros(2), r)
    for scan in range(50):
        for i in range(20):
            z = np.array([i * 1e4, 0.0])
            engine.on_measurement("R1", "raw", scan, float(scan), f"T{scan}_{i}", z, r)
    kept = engine.pictures[("R1", "raw")].tracks
    assert len(kept) == 20 * (engine.config.max_missed_scans + 2)
    assert "X" not in kept


def test_a_radar_whose_counter_is_reset_is_tracked_on() -> None:
    """Scans 0..19, then the radar reboots and counts from 0 again: its unlabelled targets are
    tracked on (published again once confirmed), and no track of before the reset is left."""
    engine = TrackerEngine(TrackerSettings().engine_config())
    r = np.eye(2) * 25.0
    targets = np.array([[0.0, 0.0], [5_000.0, 0.0], [0.0, 5_000.0]])
    published = []
    for n, scan in enumerate([*range(20), *range(10)]):
        for z in targets + [10.0 * n, 0.0]:
            state = engine.on_measurement("R1", "raw", scan, 4.0 * n, None, z, r)
            published.append((n, state is not None))
    picture = engine.pictures[("R1", "raw")]
    assert len(picture.tracks) == len(targets)
    assert all(trk.last_scan == 9 for trk in picture.tracks.values())
    assert all(ok for n, ok in published if n >= 20 + engine.config.confirm_updates)


def test_a_feed_that_labels_each_plot_anew_fills_its_own_tracks_alone() -> None:
    """One scan that never ends, each plot a new target id: the sensor holds `max_tracks`
    tracks at most, the rest refused (`too_many_tracks`); a target tracked before is still
    updated, and another sensor still starts tracks. Before: a track each, without bound (30,000
    plots, 127 MB; ~4 kB a track)."""
    config = dataclasses.replace(TrackerSettings().engine_config(), max_tracks=50)
    engine = TrackerEngine(config)
    r = np.eye(2) * 100.0
    assert engine.on_measurement("R1", "raw", 5, 1.0, "REAL", np.zeros(2), r) is not None
    reasons = []
    for i in range(200):
        try:
            engine.on_measurement("R1", "raw", 5, 1.0, f"X{i}", np.array([i * 1e3, 0.0]), r)
        except Refused as exc:
            reasons.append(exc.reason)
    assert len(engine.pictures[("R1", "raw")].tracks) == 50
    assert reasons == ["too_many_tracks"] * 151
    state = engine.on_measurement("R1", "raw", 5, 2.0, "REAL", np.array([1.0, 0.0]), r)
    assert state is not None and state.updates == 2
    assert engine.on_measurement("R2", "raw", 0, 1.0, "T1", np.zeros(2), r) is not None
    assert engine.tracks == 51
    engine.on_measurement("R1", "raw", 10, 3.0, "REAL", np.array([2.0, 0.0]), r)
    assert engine.tracks == 2  # the scan moved on: R1's made-up tracks dropped, and counted out


def test_a_label_that_is_the_trackers_own_name_keeps_its_track_and_the_count() -> None:
    """A feed labels 50 plots `R1.raw.0`..`R1.raw.49`, the names the tracker gives unlabelled
    tracks, then 50 unlabelled plots come: each starts a track of its own beside the labelled
    ones, and the count is of the tracks held. Before, each new track replaced a labelled one
    under its name and stayed counted twice: 100 counted, 50 held, and 50 more each round, till
    the count reached `max_all_tracks` and every sensor's new track was refused."""
    engine = TrackerEngine(TrackerSettings().engine_config())
    r = np.eye(2) * 100.0
    for i in range(50):
        engine.on_measurement("R1", "raw", 0, 0.0, f"R1.raw.{i}", np.array([i * 1e4, 0.0]), r)
    for i in range(50):
        engine.on_measurement("R1", "raw", 0, 0.0, None, np.array([i * 1e4, 5e5]), r)
    tracks = engine.pictures[("R1", "raw")].tracks
    assert len(tracks) == engine.tracks == 100
    assert sum(trk.labelled for trk in tracks.values()) == 50
    engine.on_measurement("R1", "raw", 10, 40.0, None, np.array([0.0, 9e5]), r)
    assert len(tracks) == engine.tracks == 1
