"""`errxfer view`: everything on the bus, logged to Rerun. The only module that imports rerun.

Entity paths mirror the keys:

    world/radar/{sensor}                  raw plots (x, y in the common frame)
    world/gps/{target}, world/truth/{target}
    world/labels/{target}                 each target's label at its latest position
    world/corrected/{sensor}              corrected plots; .../ellipses their 1σ position ellipses
    world/tracks/{sensor}/{source}/{target}        track position; .../trail its recent path
    world/sites/{sensor}, world/scale     the radar sites (labelled), a labelled scale bar
    geo/{radar|corrected|gps|sites}/{id}  WGS-84 positions, when the map has a `gps_origin`
    metrics/rmse/{target}/{raw|corrected|kf_raw|kf_corrected|floor}   running RMSE, m, of each
                                          target but the references; floor: its random-error
                                          floor (a simulation's `Scene`)
    bias/{channel}/{sensor}/{estimate|plus_sigma|minus_sigma|injected}   a panel per channel
                                          in its unit (`scene.CHANNELS`): range_m, bearing_mrad,
                                          elevation_mrad, range_gain_ppm, clock_offset_s, and
                                          azimuth_{convention} in the sensor's own
    log/events                            rejections and status changes

The bus is read through a bounded ring (a slow viewer drops its own oldest samples, never slows
the pipeline) and logged in batches at `log_hz`; the bias comes from querying state/** at
`state_hz`. Time is the timeline `t`, the data's own t_s as a duration in seconds: in a live
view within `max_clock_skew_s` of the wall clock (`_check_time`), so that no stamp stretches it.

The layout (`blueprint`): the map fitted to the scene's extent (or to the first data and the
sites), showing the last `map_window_s`; a MapView of the WGS-84 positions when there is a map
origin; the RMSE, a panel per bias channel (each added as its channel first arrives) and the
events beside it. A further panel is one more view in `blueprint`'s list.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from collections import defaultdict, deque
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from errxfer.schemas import codec
from errxfer.schemas.codec import Refused
from errxfer.schemas.keys import Parsed, subject
from errxfer.schemas.messages import (
    BiasState,
    CorrectedPlot,
    CorrectedScan,
    GpsFix,
    Message,
    Quality,
    RadarPlot,
    RadarScan,
    Rejection,
    TrackState,
    TruthState,
)
from errxfer.services.bus import clock
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings, MaxClockSkewS, StrictSettings
from errxfer.services.core.frames import map_to_geodetic
from errxfer.services.core.plausibility import Bounds, Epoch, Implausible, Sample, Source
from errxfer.services.core.skew import off_clock, skew_detail
from errxfer.services.sites import MapSites
from errxfer.services.viewer.scene import (
    Channel,
    Extent,
    Scene,
    ellipses,
    estimates,
    extent_of,
    fit,
    scale_bar,
)
from errxfer.services.viewer.scoring import Recent, Scoreboard

log = logging.getLogger(__name__)

COLOURS = {
    "radar": (230, 80, 60),
    "corrected": (60, 200, 90),
    "gps": (70, 140, 255),
    "truth": (110, 110, 110),
    "sites": (255, 200, 0),
    "labels": (110, 110, 110),  # grey: readable on the viewer's dark and light themes
}
# the RMSE series of every target: name and colour by estimator
SERIES = {
    "raw": ("raw", (230, 80, 60)),
    "corrected": ("corrected", (60, 200, 90)),
    "kf_raw": ("KF raw", (240, 160, 60)),
    "kf_corrected": ("KF corrected", (60, 170, 230)),
    "floor": ("floor (theory)", (110, 110, 110)),
}
BIAS_SERIES = {
    "estimate": ("estimate", (60, 200, 90)),
    "plus_sigma": ("+1σ", (40, 110, 60)),
    "minus_sigma": ("-1σ", (40, 110, 60)),
    "injected": ("injected", (230, 80, 60)),
}
POINT = rr.Radius.ui_points(2.5)
# A 2-D view's y axis points down: `world` (east, north) is drawn mirrored, so north is up
NORTH_UP = rr.Transform3D(scale=(1.0, -1.0, 1.0))
LABEL_SOURCES = ("truth", "gps", "tracks")  # a target's label follows the first it has
# What is drawn at its own time t_s, checked (`_check_time`); a BiasState is drawn at the time of
# the scan it was calibrated on (a plot's the correction took: old, for a silent sensor), checked
# against the timeline alone, and a Rejection at the latest time drawn
TIMED = (RadarPlot, CorrectedPlot, GpsFix, TruthState, TrackState, Quality)
Timed = RadarPlot | CorrectedPlot | GpsFix | TruthState | TrackState | Quality
CONFIRM, CONFIRM_S = 3, 1.0  # a clock change: 3 samples in a row, over 1 s (the correction's)
# The timeline holds a duration in int64 nanoseconds: up to 2^63 ns, 9.22e9 s (the contract
# allows t_s up to 1e10 s; one past this made every later flush fail, and nothing more was drawn)
TIMELINE_MAX_S = (2**63 - 1) / 1e9
Clock = tuple[str, ...]  # a clock's name: its kind of message, then its sensor or target (...)


class ViewerSettings(MapSites, StrictSettings):
    """Where the viewer logs and how often. Sinks combine freely; with none, nothing is kept."""

    model_config = SettingsConfigDict(env_prefix="ERRXFER_VIEW_", extra="forbid", frozen=True)

    save: Path | None = Field(default=None, description="write the recording to this .rrd file")
    connect: str | None = Field(
        default=None, description="stream to a Rerun viewer at this gRPC URL"
    )
    serve_web: bool = Field(default=False, description="serve the web viewer (rerun CLI, no GUI)")
    web_bind: str = Field(default="127.0.0.1", description="address the web viewer binds to")
    web_port: int = Field(
        default=9090, ge=1, le=65535, description="port of the web viewer's page (serve_web)"
    )
    grpc_port: int = Field(
        default=9876,
        ge=1,
        le=65535,
        description="port of the gRPC proxy the web viewer (serve_web) or spawned viewer reads",
    )
    spawn: bool = Field(default=False, description="start a local Rerun viewer (a desktop)")
    log_hz: float = Field(default=10.0, gt=0, le=1000, description="batches logged per second")
    state_hz: float = Field(default=2.0, gt=0, le=100, description="bias state queries per second")
    trail: int = Field(default=300, ge=2, description="points kept in a track's trail")
    max_entities: int = Field(
        default=10_000,
        ge=1,
        description="targets, tracks and sensors kept (trails, labels, scores, statuses); past"
        " it the one seen longest ago goes",
    )
    map_window_s: float = Field(
        default=60.0, gt=0, le=86_400, description="the map shows the plots of the last this, s"
    )
    inbox_capacity: int = Field(
        default=20_000,
        ge=1,
        description="samples queued; when full, the oldest of the longest key drop",
    )
    max_clock_skew_s: MaxClockSkewS = Field(
        default=180.0,
        gt=0,
        description="refuse plots, fixes, tracks and truth whose t_s is further than this from"
        " the receive time (the wall clock), s (`clock_skew`): one such stamp would stretch the"
        " live view's timeline for good; None (`--max-clock-skew off`) for data on its own"
        " clock: simulations (the demo) and replays of old recordings",
    )
    max_time_jump_s: float = Field(
        default=30.0,
        gt=0,
        le=86_400,
        description="a plot, fix, track or truth whose t_s steps further than this from the"
        " latest of its sensor's or target's (plus the time it was silent) is refused"
        " (`time_jump`), unless 3 in a row over 1 s confirm a clock change, as the correction's"
        " `max_time_jump_s`, s",
    )
    application_id: str = "errxfer"


def blueprint(
    extent_m: Extent | None = None,
    channels: list[Channel] | None = None,
    geodetic: bool = False,
    window_s: float = 60.0,
) -> rrb.Blueprint:
    """The map (within `extent_m`, the last `window_s` of plots; and the WGS-84 map when
    `geodetic`) beside the RMSE, a panel per bias channel and the events."""
    recent = rrb.VisibleTimeRange(
        "t",
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    bounds = None
    if extent_m is not None:
        x0, y0, x1, y1 = extent_m
        bounds = rrb.VisualBounds2D(x_range=(x0, x1), y_range=(-y1, -y0))  # north up: `NORTH_UP`
    plane = rrb.Spatial2DView(
        name="map, m",
        origin="/",
        contents=["+ /world/**"],
        visual_bounds=bounds,
        time_ranges=recent,
    )
    maps: rrb.Container | rrb.View = plane
    if geodetic:
        maps = rrb.Vertical(plane, rrb.MapView(name="map, WGS-84", origin="geo"))
    bias = [rrb.TimeSeriesView(name=c.title, origin=f"bias/{c.path}") for c in channels or []]
    return rrb.Blueprint(
        rrb.Horizontal(
            maps,
            rrb.Vertical(
                rrb.TimeSeriesView(name="position RMSE, m", origin="metrics/rmse"),
                rrb.Grid(*bias, *quality_views()),
                rrb.TextLogView(name="events", origin="log"),
                row_shares=[2, 3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def quality_views() -> list[rrb.TimeSeriesView]:
    """The leave-one-out quality's views: RMSE in position, and NEES with its 95 % band."""
    return [
        rrb.TimeSeriesView(
            name="leave-one-out RMSE, m", origin="quality", contents="$origin/*/rmse_position_m"
        ),
        rrb.TimeSeriesView(
            name="NEES and its 95 % band", origin="quality", contents="$origin/*/nees/**"
        ),
    ]


def log_quality(rec: rr.RecordingStream, quality: Quality) -> None:
    """A sensor's Quality under quality/{sensor}, as its key: the leave-one-out RMSE in
    position (m), and the mean NEES with the two ends of its band."""
    rec.set_time("t", duration=quality.t_s)
    base = f"quality/{quality.sensor_id}"
    rec.log(f"{base}/rmse_position_m", rr.Scalars([quality.rmse_position_m]))
    for name, value in (
        ("nees", quality.nees),
        ("nees_low", quality.nees_low),
        ("nees_high", quality.nees_high),
    ):
        rec.log(f"{base}/nees/{name}", rr.Scalars([value]))


def on_timeline(t_s: float) -> None:
    """Refuse a time past what the timeline holds (`off_timeline`)."""
    if t_s > TIMELINE_MAX_S:
        raise Refused("off_timeline", f"t_s {t_s} is past the timeline's {TIMELINE_MAX_S} s")


def _clock_of(message: RadarPlot | CorrectedPlot | GpsFix | TruthState | TrackState) -> Clock:
    """The clock whose recent times a message's time must fit (`time_jump`): its sensor's plots,
    its sensor's corrected plots, its sensor's tracks of one source, its target's fixes, its
    target's truth; each comes every scan or fix, so that a step between two is the clock's,
    even in a replay faster than the wall clock (the bound's slack is the time between
    receipts). A Quality comes at most once a second of the service's clock, however many
    scans of data time that is: it is judged by its sensor's corrected plots' clock, which
    it does not move (`ViewerService._check_time`)."""
    if isinstance(message, TrackState):
        return ("TrackState", message.sensor_id, message.source)
    if isinstance(message, GpsFix | TruthState):
        return (type(message).__name__, message.target_id)
    return (type(message).__name__, message.sensor_id)


class ViewerService(Service):
    name = "viewer"
    policy = "ring"

    def __init__(
        self,
        settings: ViewerSettings,
        bus: BusSettings,
        instance: str | None = None,
        scene: Scene | None = None,
        web: WebViewer | None = None,
    ):
        """`web`: a web viewer its caller started and will end (the demo's, which outlives the
        pipeline); with `serve_web` and none given, the service serves its own, from setup to
        finish (a busy port is refused here, before anything starts)."""
        super().__init__(bus, settings.inbox_capacity, instance)
        self.settings = settings
        self.scene = scene or Scene()
        self._extent = None if self.scene.extent_m is None else fit(self.scene.extent_m)
        self._channels: dict[str, Channel] = {}
        # what is kept per target, track or sensor: the most recently seen `max_entities`
        room = settings.max_entities
        self._styled: Recent[str, None] = Recent(room * (len(SERIES) + len(BIAS_SERIES)))
        self._label_rank: Recent[str, int] = Recent(room)
        self._references: Recent[str, None] = Recent(room)  # named as a plot's reference
        self._corrected: Recent[str, None] = Recent(room)  # targets with a corrected plot
        self._sinks = False
        self._ellipses: defaultdict[str, list[tuple[float, np.ndarray, np.ndarray]]] = defaultdict(
            list
        )
        self.scores = Scoreboard(targets=room)
        self.seen: defaultdict[str, int] = defaultdict(int)
        self.rec = rr.RecordingStream(settings.application_id)
        self._web = web
        self._own_web = False
        self._points: defaultdict[str, list[tuple[float, float, float]]] = defaultdict(list)
        self._tracks: dict[str, tuple[float, np.ndarray, deque[tuple[float, float]]]] = {}
        self._trails: Recent[str, deque[tuple[float, float]]] = Recent(room)
        self._bias: dict[str, BiasState] = {}
        self._events: list[tuple[float, str, str]] = []
        self._status: Recent[str, str] = Recent(room)
        # each sensor's, target's and track's clock epochs (`services.core.plausibility`)
        self._clocks: Recent[Clock, Source] = Recent(room)
        self._bounds = Bounds(settings.max_time_jump_s, 2**62, math.inf, CONFIRM, CONFIRM_S)
        # the view's times in a replay (`_off_view`): the earliest, the latest and its receipt
        self._span: tuple[float, float, float] | None = None
        self._latest_t = 0.0
        self._next_flush = 0.0
        self._next_query = 0.0
        if settings.serve_web and web is None:
            self._web, self._own_web = WebViewer(settings), True

    # setup -----------------------------------------------------------------------------------
    def subscriptions(self) -> list[str]:
        return [self.keys.everything()]

    def setup(self, node: Node) -> None:
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        s = self.settings
        if s.save is not None:
            s.save.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(s.save)))
        if s.connect is not None:
            sinks.append(rr.GrpcSink(s.connect))
        if self._web is not None:
            if self._own_web:
                self._web.start()
            sinks.append(rr.GrpcSink(self._web.grpc_url))
        if s.spawn:
            self.rec.spawn(port=s.grpc_port, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{s.grpc_port}/proxy"))
        if sinks:
            self._sinks = True
            self.rec.set_sinks(*sinks, default_blueprint=self._blueprint())
        self.rec.log("world", NORTH_UP, static=True)
        self._draw_sites()
        if self._extent is not None:
            self._draw_scale(self._extent)

    def _blueprint(self) -> rrb.Blueprint:
        s = self.settings
        geodetic = s.gps_origin is not None
        return blueprint(self._extent, list(self._channels.values()), geodetic, s.map_window_s)

    def _draw_sites(self) -> None:
        """Each known site, labelled, on the map (and on the WGS-84 map with an origin)."""
        s = self.settings
        for sensor in sorted(s.sites.keys() | s.geodetic_sites.keys()):
            site = s.local_site(sensor)
            if site is not None:
                self.rec.log(
                    f"world/sites/{sensor}",
                    rr.Points2D(
                        [site[:2]],
                        radii=rr.Radius.ui_points(6.0),
                        colors=COLOURS["sites"],
                        labels=[sensor],
                        show_labels=True,
                    ),
                    static=True,
                )
            geodetic = s.geodetic_sites.get(sensor)
            if geodetic is not None and s.gps_origin is not None:
                self.rec.log(
                    f"geo/sites/{sensor}",
                    rr.GeoPoints(
                        lat_lon=[geodetic[:2]],
                        radii=rr.Radius.ui_points(6.0),
                        colors=COLOURS["sites"],
                    ),
                    static=True,
                )

    def _draw_scale(self, extent: Extent) -> None:
        bar, label = scale_bar(extent)
        self.rec.log(
            "world/scale",
            rr.LineStrips2D(
                [bar], colors=COLOURS["labels"], labels=[label], show_labels=True, radii=POINT
            ),
            static=True,
        )

    # input -----------------------------------------------------------------------------------
    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        """Draw a message as its key's (`subject`): a plot of R2 put on radar/R1 is refused."""
        if subject(message) != parsed.chunks:
            what = "/".join(subject(message))
            raise Refused("key_mismatch", f"{type(message).__name__} of {what} on {received.key}")
        if isinstance(message, RadarScan | CorrectedScan):
            for plot in message.plots:  # a bad plot costs itself, not its scan
                try:
                    self.handle(plot, parsed, received, now)
                except Refused as exc:
                    self.node.reject(received, exc.reason, f"plot {plot.plot_id}: {exc.detail}")
            return
        if isinstance(message, TIMED):
            self._check_time(message, received)
        self.seen[parsed.kind] += 1
        t = getattr(message, "t_s", None)
        if isinstance(t, float):
            self._latest_t = max(self._latest_t, t)
        if isinstance(message, RadarPlot):
            xy = self.settings.measurement(message)[0]
            self._points[f"world/radar/{message.sensor_id}"].append((message.t_s, *xy))
            if message.target_id is not None:
                self.scores.score(message.target_id, "raw", message.t_s, xy)
        elif isinstance(message, CorrectedPlot):
            xy, cov = self.settings.measurement(message)
            self._points[f"world/corrected/{message.sensor_id}"].append((message.t_s, *xy))
            self._ellipses[message.sensor_id].append((message.t_s, xy, cov))
            if message.reference_target_id is not None:
                self._references[message.reference_target_id] = None
            target = message.target_id
            if target is not None:
                if target not in self._corrected:  # shown from now: what it had so far too
                    self.scores.changed |= {k for k in self.scores.sums if k[0] == target}
                self._corrected[target] = None
                self.scores.score(target, "corrected", message.t_s, xy)
            self._status_change(message)
        elif isinstance(message, GpsFix):
            x, y = self.settings.fix_xy(message)
            self._points[f"world/gps/{message.target_id}"].append((message.t_s, x, y))
            self.scores.add_gps(message.target_id, message.t_s, x, y, message.sigma_m)
        elif isinstance(message, TruthState):
            self._points[f"world/truth/{message.target_id}"].append(
                (message.t_s, message.x_m, message.y_m)
            )
            self.scores.add_truth(message.target_id, message.t_s, message.x_m, message.y_m)
        elif isinstance(message, TrackState):
            entity = f"world/tracks/{message.sensor_id}/{message.source}/{message.target_id}"
            pos = np.array([message.x_m, message.y_m])
            trail = self._trails.touch(entity, lambda: deque(maxlen=self.settings.trail))
            trail.append((message.x_m, message.y_m))
            self._tracks[entity] = (message.t_s, pos, trail)
            self.scores.score(message.target_id, f"kf_{message.source}", message.t_s, pos)
        elif isinstance(message, BiasState):
            if message.last_update_t_s is not None:  # (drawn at it: a plot's the correction took)
                on_timeline(message.last_update_t_s)
            if message.quality is not None:  # drawn at its own time: judged as a Quality's
                try:
                    self._check_time(message.quality, received)
                except Refused as exc:  # the state is drawn without it
                    self.node.reject(received, exc.reason, f"its quality: {exc.detail}")
                    message = message.model_copy(update={"quality": None})
            self._bias[message.sensor_id] = message
        elif isinstance(message, Quality):
            log_quality(self.rec, message)
        elif isinstance(message, Rejection):
            self._events.append(
                (
                    self._latest_t,
                    f"{message.service} rejected {message.key}: {message.reason}: {message.detail}",
                    "WARN",
                )
            )

    def _check_time(self, message: Timed, received: Received) -> None:
        """Refuse a time the timeline should not take: off the wall clock (`services.core.skew`)
        in a live view; in any, past what the timeline holds (`TIMELINE_MAX_S`), or a step from
        the recent times of its clock's (`_clock_of`; `services.core.plausibility`, its time
        alone: the correction's `time_jump`, so that a replay's forged stamp is refused too; a
        clock change, confirmed, is followed). A clock's first time must fit the view's times
        (`_off_view`), not taken on its word; a Quality, which names a scan its sensor's
        corrected plots had, is judged by their clock, and kept by none."""
        t_s = message.t_s
        skew = self.settings.max_clock_skew_s
        if skew is not None and off_clock(t_s, at := clock.wall(received.t_recv), skew):
            raise Refused("clock_skew", skew_detail(t_s, skew, at))
        on_timeline(t_s)
        sample = Sample(t_s, received.t_recv)
        if isinstance(message, Quality):
            corrected = self._clocks.get(("CorrectedPlot", message.sensor_id))
            if corrected is not None and corrected.epochs:
                epochs = corrected.epochs
            else:
                epochs = [off] if (off := self._off_view(sample)) is not None else []
            misfits = [why for e in epochs if (why := e.misfit(sample, self._bounds)) is not None]
            if epochs and len(misfits) == len(epochs):
                raise Refused(*misfits[0])
            return
        clock_of = _clock_of(message)
        source = self._clocks.get(clock_of)
        if source is None:  # a new clock: one it does not fit refuses it (and 3 confirm it)
            off = self._off_view(sample)
            source = Source() if off is None else Source([off])
        self._clocks[clock_of] = source
        try:
            admission = source.admit(sample, self._bounds)
        except Implausible as exc:
            raise Refused(exc.reason, exc.detail) from None
        source.commit(admission)
        if source.epochs[0].count > 1:  # two of its samples agree: the view's times hold it
            lo, hi, hi_recv = self._span or (t_s, t_s, sample.recv_s)
            self._span = (min(lo, t_s), *((t_s, sample.recv_s) if t_s > hi else (hi, hi_recv)))

    def _off_view(self, s: Sample) -> Epoch | None:
        """None if s fits the view's times, else the nearest of them (an epoch, that s does not
        fit): in a live view the wall clock at its receipt; in a replay the times the view's
        clocks agree on (each two of a clock's samples that agree), from the earliest to the
        latest (and on while the view is silent), each within `max_time_jump_s` (a pipeline's
        outputs lag its inputs, many scans in a replay faster than the wall clock); with none
        yet (a replay's first clock), any. So a sensor's or target's forged first stamp no
        longer sets its clock, the good ones after it refused until three confirm them."""
        if self.settings.max_clock_skew_s is not None:
            nearest = Sample(clock.wall(s.recv_s), s.recv_s)
        elif self._span is None or self._span[0] <= s.t_s <= self._span[1]:
            return None
        else:
            lo, hi, hi_recv = self._span
            nearest = Sample(lo, hi_recv) if s.t_s < lo else Sample(hi, hi_recv)
        epoch = Epoch.of(nearest)
        return None if epoch.misfit(s, self._bounds) is None else epoch

    def _status_change(self, plot: CorrectedPlot) -> None:
        before = self._status.get(plot.sensor_id)
        if before != plot.status:
            self._status[plot.sensor_id] = plot.status
            why = f": {plot.reason}" if plot.reason else ""
            self._events.append(
                (plot.t_s, f"{plot.sensor_id}: {before or 'start'} -> {plot.status}{why}", "INFO")
            )

    # output ----------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        if now >= self._next_query:
            self._next_query = now + 1.0 / self.settings.state_hz
            self.node.query(self.keys.state(), self.inbox, timeout_s=1.0)
        if now >= self._next_flush:
            self._next_flush = now + 1.0 / self.settings.log_hz
            self.flush()

    def flush(self) -> None:
        """Log what arrived since the last flush, one batch per entity; with no sink, drop it
        (a Rerun stream without a sink keeps all it is given, for good: `errxfer view` with no
        sink grew by 32 MB a million points)."""
        if not self._sinks:
            for batch in (self._points, self._ellipses, self._tracks, self._bias):
                batch.clear()
            self._events.clear()
            self.scores.changed.clear()
            return
        self._flush_map()
        self._flush_rmse()
        self._flush_bias()
        for t, text, level in self._events:
            self.rec.set_time("t", duration=t)
            self.rec.log("log/events", rr.TextLog(text, level=level))
        self._events.clear()

    def _flush_map(self) -> None:
        rec, origin = self.rec, self.settings.gps_origin
        if self._extent is None and any(self._points.values()):
            self._fit_to_data()
        for entity, pts in self._points.items():
            if not pts:
                continue
            rec.set_time("t", duration=max(p[0] for p in pts))
            _, kind, name = entity.split("/")
            xy = np.array([p[1:] for p in pts])
            rec.log(entity, rr.Points2D(xy, radii=POINT, colors=COLOURS.get(kind)))
            if kind in LABEL_SOURCES:
                self._label(name, kind, xy[-1])
            if origin is not None:
                ground = np.column_stack([xy, np.zeros(len(xy))])
                lat_lon = map_to_geodetic(ground, origin)[:, :2]
                rec.log(
                    f"geo/{kind}/{name}",
                    rr.GeoPoints(lat_lon=lat_lon, radii=POINT, colors=COLOURS.get(kind)),
                )
        for sensor, items in self._ellipses.items():
            if not items:
                continue
            times, centres, covariances = (np.array(a) for a in zip(*items, strict=True))
            rec.set_time("t", duration=float(times.max()))
            rec.log(
                f"world/corrected/{sensor}/ellipses",
                rr.LineStrips2D(
                    list(ellipses(centres, covariances)),
                    colors=COLOURS["corrected"],
                    radii=rr.Radius.ui_points(0.75),
                ),
            )
        self._points.clear()  # (each entity's key too: made-up ones would stay for good)
        self._ellipses.clear()
        for entity, (t, pos, trail) in self._tracks.items():
            if "/corrected/" in entity:
                self._label(entity.rsplit("/", 1)[1], "tracks", pos)
            rec.set_time("t", duration=t)
            colour = COLOURS["radar"] if "/raw/" in entity else COLOURS["corrected"]
            rec.log(entity, rr.Points2D([pos], radii=rr.Radius.ui_points(4.0), colors=colour))
            rec.log(f"{entity}/trail", rr.LineStrips2D([np.array(trail)], colors=colour))
        self._tracks.clear()

    def _label(self, target: str, source: str, xy_m: np.ndarray) -> None:
        """A target's label at its latest position (static: one label that moves), from its
        truth, else its GPS, else its corrected track."""
        rank = LABEL_SOURCES.index(source)
        if self._label_rank.touch(target, lambda: rank) < rank:
            return
        self._label_rank[target] = rank
        self.rec.log(
            f"world/labels/{target}",
            rr.Points2D(
                [xy_m], radii=0.0, labels=[target], show_labels=True, colors=COLOURS["labels"]
            ),
            static=True,
        )

    def _fit_to_data(self) -> None:
        """No scene: the map fitted to the sites and the first batch of data, once."""
        s = self.settings
        xy = [p[1:] for pts in self._points.values() for p in pts]
        xy += [
            tuple(s.map_site_m(sensor)[:2]) for sensor in s.sites.keys() | s.geodetic_sites.keys()
        ]
        self._extent = fit(extent_of(xy))
        self._draw_scale(self._extent)
        if self._sinks:
            self.rec.send_blueprint(self._blueprint())

    def _style(self, entity: str, name: str, colour: tuple[int, int, int]) -> None:
        """A series' name and colour, logged once (static)."""
        if entity not in self._styled:
            self._styled[entity] = None
            self.rec.log(entity, rr.SeriesLines(names=[name], colors=[colour]), static=True)

    def _flush_rmse(self) -> None:
        """Each target's running RMSE per estimator, and its floor: the scene's targets but its
        references; without a scene, each target once the correction has corrected a plot of
        it, but any with GPS or named a plot's reference."""
        references = self.scene.references | self.scores.gps.keys() | self._references.keys()
        shown = self._corrected if not self.scene.references else None
        targets: dict[str, float] = {}  # logged: the time of their latest
        for target, est in sorted(self.scores.changed):
            value = self.scores.rmse(target, est)
            if value is None or target in references or (shown is not None and target not in shown):
                continue
            entity = f"metrics/rmse/{target}/{est}"
            name, colour = SERIES[est]
            self._style(entity, f"{target} {name}", colour)
            t = self.scores.sums[target, est].t_s  # at its latest scored estimate
            self.rec.set_time("t", duration=t)
            self.rec.log(entity, rr.Scalars([value]))
            targets[target] = max(targets.get(target, t), t)
        self.scores.changed.clear()
        for target in sorted(targets.keys() & self.scene.floor_m.keys()):
            entity = f"metrics/rmse/{target}/floor"
            name, colour = SERIES["floor"]
            self._style(entity, f"{target} {name}", colour)
            self.rec.set_time("t", duration=targets[target])
            self.rec.log(entity, rr.Scalars([self.scene.floor_m[target]]))

    def _flush_bias(self) -> None:
        """Each sensor's calibrated channels, a panel each in its unit: the estimate, ±1σ, and
        in a simulation the injected value."""
        new = False
        for sensor, b in self._bias.items():
            t = b.last_update_t_s if b.last_update_t_s is not None else self._latest_t
            self.rec.set_time("t", duration=t)
            injected = self.scene.injected.get(sensor, {})
            for key, (channel, value, sigma) in estimates(b).items():
                if channel.path not in self._channels:
                    self._channels[channel.path] = channel
                    new = True
                series = {
                    "estimate": value,
                    "plus_sigma": value + sigma,
                    "minus_sigma": value - sigma,
                }
                if key in injected:
                    series["injected"] = injected[key]
                for part, v in series.items():
                    entity = f"bias/{channel.path}/{sensor}/{part}"
                    name, colour = BIAS_SERIES[part]
                    self._style(entity, f"{sensor} {name}", colour)
                    self.rec.log(entity, rr.Scalars([v * channel.scale]))
            if b.quality is not None:  # as it was when the state was read
                log_quality(self.rec, b.quality)
        self._bias.clear()
        if new and self._sinks:
            self.rec.send_blueprint(self._blueprint())

    def finish(self) -> None:
        """The last state of every sensor, what is still buffered, then the sinks."""
        for key, payload in self.node.query_now(self.keys.state(), timeout_s=1.0):
            try:
                state = codec.decode(BiasState, payload)
            except codec.Refused:
                log.warning("a bad BiasState on %s", key)
                continue
            self._bias[state.sensor_id] = state
        self.flush()
        self.close_sinks()

    def close_sinks(self) -> None:
        try:
            self.rec.flush(timeout_sec=5.0)
        except Exception:  # a gRPC sink with no viewer listening: nothing more can be sent
            log.warning("the Rerun sinks did not flush", exc_info=True)
        self.rec.disconnect()
        if self._web is not None and self._own_web:
            self._web.close()

    @property
    def web_url(self) -> str | None:
        return None if self._web is None else self._web.url


class PortInUse(RuntimeError):
    """A port the web viewer is to bind is taken."""


class WebViewer:
    """The rerun CLI serving the web viewer and its gRPC proxy where the settings say, no GUI:
    `start` once, `close` ends its whole process group. Its ports are checked when it is made:
    a busy one raises `PortInUse` naming it and its setting."""

    def __init__(self, settings: ViewerSettings) -> None:
        self.settings = s = settings
        for port, field in ((s.web_port, "web_port"), (s.grpc_port, "grpc_port")):
            if not port_free(s.web_bind, port):
                variable = f"ERRXFER_VIEW_{field.upper()}"
                flag = "--" + field.replace("_", "-")
                raise PortInUse(
                    f"port {port} on {s.web_bind} is in use: the web viewer cannot serve there"
                    f" (choose another with {flag} or {variable})"
                )
        self.grpc_url = f"rerun+http://{s.web_bind}:{s.grpc_port}/proxy"
        self.url = (
            f"http://{s.web_bind}:{s.web_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"
        )
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> WebViewer:
        s = self.settings
        exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
        if exe is None:
            raise RuntimeError(
                "the rerun executable is not installed beside the Python interpreter"
            )
        self.process = subprocess.Popen(
            [
                exe,
                "--serve-web",
                "--bind",
                s.web_bind,
                "--port",
                str(s.grpc_port),
                "--web-viewer-port",
                str(s.web_port),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            # `rerun` is a Python wrapper that starts the real server: a group of their own, so
            # that both end with the viewer (ending the wrapper alone left the server running)
            start_new_session=True,
        )
        if not wait_for_web(self.url):
            self.close()
            raise RuntimeError(f"the web viewer did not come up on {s.web_bind}:{s.web_port}")
        print(f"errxfer view: open {self.url}", flush=True)
        return self

    def close(self) -> None:
        if self.process is not None:
            end_group(self.process)

    def __enter__(self) -> WebViewer:
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.close()


def port_free(host: str, port: int) -> bool:
    """Whether a TCP port can be bound on host just now."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def end_group(process: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    """End a process started in a session of its own and every process of its group: SIGTERM,
    then SIGKILL for whatever is still there after `timeout_s`, waiting at most `timeout_s`
    again. The group's exited members that are this process's children are reaped on the way
    (the leader; and, where this process is PID 1, as in a container, the orphaned server):
    a zombie still counts in its group."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            process.poll()
            try:
                while os.waitpid(-process.pid, os.WNOHANG)[0]:
                    pass
            except ChildProcessError:  # none of the group is a child of ours (any longer)
                pass
            try:
                os.killpg(process.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.05)


def wait_for_web(url: str, timeout_s: float = 15.0) -> bool:
    """Poll the web viewer's address until it answers, for at most timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url.split("?")[0], timeout=1.0):
                return True
        except OSError:
            time.sleep(0.1)
    return False
