"""The tracker and the viewer take a message as that of the sensor (target, track) its key names
(`keys.subject`), over real zenoh: a plot of R2 put on radar/R1 (what a feed allowed to put on
radar/R1 alone can send under the router's access control) is refused as `key_mismatch`; before,
the tracker took it and published tracks/R2/raw/... as R2's, and the viewer drew it as R2's.
A plot of R1 on its own key is taken."""

from __future__ import annotations

import dataclasses

from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import RadarPlot, RadarScan, Rejection, TrackState
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.tracker.engine import TrackerEngine
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from errxfer.services.viewer.service import ViewerService, ViewerSettings

from .conftest import running

KEYS = Keys()


def plot(sensor: str, target: str, plot_id: int = 0, t_s: float = 1.0) -> RadarPlot:
    return RadarPlot(
        sensor_id=sensor,
        scan=0,
        plot_id=plot_id,
        t_s=t_s,
        target_id=target,
        range_m=30_000.0,
        bearing_rad=0.5,
        sigma_range_m=100.0,
        sigma_bearing_rad=0.001,
    )


def test_a_plot_of_another_sensor_on_a_feeds_key_is_refused(client: BusSettings, observe) -> None:
    tracker = TrackerService(TrackerSettings(), client)
    watch = observe(f"{KEYS.root}/tracks/**", KEYS.rejected("**"))
    with running(tracker), Node(client, "feed") as feed:
        feed.publish(KEYS.radar("R1"), plot("R2", "FORGED"))
        feed.publish(KEYS.radar("R1"), plot("R1", "T1"))
        assert watch.wait_for(lambda s: len(s) >= 2, 10.0)
        assert tracker.wait_until(lambda: tracker.processed >= 2, 10.0)
    tracks = watch.messages(f"{KEYS.root}/tracks/", KEYS)
    assert [(t.sensor_id, t.target_id) for t in tracks if isinstance(t, TrackState)] == [
        ("R1", "T1")
    ]
    (rejection,) = watch.messages(KEYS.rejected(""), KEYS)
    assert isinstance(rejection, Rejection)
    assert (rejection.reason, rejection.key) == ("key_mismatch", KEYS.radar("R1"))


def test_the_viewer_draws_no_plot_of_another_sensor_on_a_feeds_key(
    client: BusSettings, observe, tmp_path
) -> None:
    settings = ViewerSettings(save=tmp_path / "view.rrd", max_clock_skew_s=None)  # t_s 1 s
    viewer = ViewerService(settings, client)
    watch = observe(KEYS.rejected("viewer"))
    with running(viewer), Node(client, "feed") as feed:
        feed.publish(KEYS.radar("R1"), plot("R2", "FORGED"))
        feed.publish(KEYS.radar("R1"), plot("R1", "T1"))
        assert watch.wait_for(lambda s: len(s) >= 1, 10.0)
        assert viewer.wait_until(lambda: viewer.processed >= 2, 10.0)
    (rejection,) = watch.messages(KEYS.rejected(""), KEYS)
    assert isinstance(rejection, Rejection)
    assert (rejection.reason, rejection.key) == ("key_mismatch", KEYS.radar("R1"))
    assert viewer.seen["radar"] == 1


def test_a_plot_of_a_scan_the_tracker_refuses_costs_itself_alone(client: BusSettings, observe):
    """A scan whose second plot would start a track beyond the tracker's bound (`max_tracks`,
    here 1): that plot is refused (`too_many_tracks`), and the plots after it are tracked; before,
    the refusal cost the rest of the scan."""
    tracker = TrackerService(TrackerSettings(), client)
    tracker.engine = TrackerEngine(dataclasses.replace(tracker.engine.config, max_tracks=1))
    watch = observe(f"{KEYS.root}/tracks/**", KEYS.rejected("**"))
    scan = RadarScan(
        sensor_id="R1",
        scan=0,
        plots=[plot("R1", "T1", 0, 1.0), plot("R1", "X", 1, 1.5), plot("R1", "T1", 2, 2.0)],
    )
    with running(tracker), Node(client, "feed") as feed:
        feed.publish(KEYS.radar_scan("R1"), scan)
        assert watch.wait_for(lambda s: len(s) >= 3, 10.0)
    tracks = watch.messages(f"{KEYS.root}/tracks/", KEYS)
    assert [(t.target_id, t.updates) for t in tracks] == [("T1", 1), ("T1", 2)]
    (rejection,) = watch.messages(KEYS.rejected(""), KEYS)
    assert (rejection.reason, rejection.key) == ("too_many_tracks", KEYS.radar_scan("R1"))
