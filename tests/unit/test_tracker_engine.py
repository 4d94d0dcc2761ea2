import numpy as np
import pytest

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import RadarPlot, TrackState
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.tracking import CvModel
from errxfer.services.tracker.engine import TrackerConfig, TrackerEngine
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from tests.unit.test_fuzz import StandInNode

KEYS = Keys()

R = np.eye(2) * 100.0
CONFIG = TrackerConfig(CvModel(0.3, 300.0), gate_chi2=13.82, max_missed_scans=2, confirm_updates=3)


def line(t):
    return np.array([20_000.0 - 150.0 * t, 30_000.0])


def test_labelled_plots_make_one_track_per_target_published_at_once():
    eng = TrackerEngine(CONFIG)
    a = b = None
    for k in range(10):
        a = eng.on_measurement("R1", "raw", k, float(k), "T2", line(k), R)
        b = eng.on_measurement("R1", "raw", k, float(k), "T3", line(k) + [0, 5000], R)
        assert a is not None
        assert b is not None
    assert a is not None
    assert b is not None
    assert (a.target_id, b.target_id, a.updates) == ("T2", "T3", 10)
    assert abs(a.vx_mps + 150.0) < 1.0
    assert sorted(eng.pictures[("R1", "raw")].tracks) == ["T2", "T3"]


def test_unlabelled_plots_associate_by_nearest_in_gate_and_confirm_after_three_updates():
    eng = TrackerEngine(CONFIG)
    out = [eng.on_measurement("R1", "corrected", k, float(k), None, line(k), R) for k in range(5)]
    assert out[:2] == [None, None]
    assert all(s is not None and s.target_id == "R1.corrected.0" for s in out[2:])
    # a far plot starts its own track instead of joining
    assert eng.on_measurement("R1", "corrected", 5, 5.0, None, line(5) + [0, 3000], R) is None
    assert len(eng.pictures[("R1", "corrected")].tracks) == 2


def test_each_track_takes_at_most_one_plot_per_scan():
    eng = TrackerEngine(CONFIG)
    for k in range(3):
        eng.on_measurement("R1", "raw", k, float(k), None, line(k), R)
    eng.on_measurement("R1", "raw", 3, 3.0, None, line(3), R)
    eng.on_measurement("R1", "raw", 3, 3.0, None, line(3) + [5, 5], R)  # same scan: a second track
    assert len(eng.pictures[("R1", "raw")].tracks) == 2


def test_a_track_is_dropped_after_the_configured_missed_scans():
    eng = TrackerEngine(CONFIG)
    eng.on_measurement("R1", "raw", 0, 0.0, "T2", line(0), R)
    eng.on_measurement("R1", "raw", 3, 3.0, "T9", line(3) + [0, 9000], R)  # scans 1, 2 missed: kept
    assert "T2" in eng.pictures[("R1", "raw")].tracks
    eng.on_measurement("R1", "raw", 4, 4.0, "T9", line(4) + [0, 9000], R)  # 3 missed: dropped
    assert "T2" not in eng.pictures[("R1", "raw")].tracks


def test_a_state_counts_the_scans_its_track_went_without_an_update():
    eng = TrackerEngine(CONFIG)
    missed = {}
    for k in (0, 1, 3, 4, 7):  # gaps: none, none, scan 2, none, scans 5 and 6 (kept: 2 allowed)
        state = eng.on_measurement("R1", "raw", k, float(k), "T2", line(k), R)
        assert state is not None
        missed[k] = state.missed_scans
    assert missed == {0: 0, 1: 0, 3: 1, 4: 0, 7: 2}
    # unlabelled, associated by the gate: the same count
    for k in (0, 1, 2):
        eng.on_measurement("R2", "raw", k, float(k), None, line(k), R)
    state = eng.on_measurement("R2", "raw", 4, 4.0, None, line(4), R)
    assert state is not None and state.target_id == "R2.raw.0" and state.missed_scans == 1


@pytest.mark.parametrize(
    ("dt_s", "dscan"),
    [(3600.0, 0), (-3600.0, 0), (0.5, 1_000_000)],
    ids=["an hour ahead", "an hour back", "a scan far ahead"],
)
def test_a_forged_plot_is_refused_and_its_targets_track_goes_on(dt_s, dscan):
    """The tracker as deployed (its service, the default bounds) takes a radar feed's plots of
    T2 and T3, one scan a second, received as stamped; one plot of T2 (scan 10) forged an hour
    ahead, an hour back or a million scans ahead comes beside them. It is refused (`time_jump`,
    `scan_jump`), and both tracks go on, one update a scan, none at the forged time. Before,
    the one ahead was tracked and published at its time, T2's next plots dropped as older than
    its track until it was dropped and started anew, and the forged scan dropped both tracks."""
    svc = TrackerService(TrackerSettings(), BusSettings())
    node = StandInNode()
    svc._node = node  # type: ignore[assignment]
    t0 = 1_000_000.0

    def plot(scan: int, t_s: float, target: str, plot_id: int, k: int) -> RadarPlot:
        shift = 0.0 if target == "T2" else 0.1  # (each where it is at scan k)
        return RadarPlot(
            sensor_id="R1",
            scan=scan,
            plot_id=plot_id,
            t_s=t_s,
            range_m=20_000.0 - 100.0 * k,
            bearing_rad=0.5 + shift,
            sigma_range_m=20.0,
            sigma_bearing_rad=1e-3,
            target_id=target,
        )

    scans = 30
    for k in range(scans):
        t = t0 + k
        plots = [plot(k, t, "T2", 0, k), plot(k, t, "T3", 1, k)]
        if k == 10:
            plots.append(plot(k + dscan, t + dt_s, "T2", 2, k))
        for p in plots:
            svc.take(Received(KEYS.radar("R1"), codec.encode(p), codec.DEFAULT_ENCODING, t), t)
    states = [m for _, m in node.published if isinstance(m, TrackState)]
    assert [r.reason for r in node.rejections] == ["scan_jump" if dscan else "time_jump"]
    for target in ("T2", "T3"):
        mine = [s for s in states if s.target_id == target]
        assert [s.t_s for s in mine] == [t0 + k for k in range(scans)]
        assert [s.updates for s in mine] == list(range(1, scans + 1))
