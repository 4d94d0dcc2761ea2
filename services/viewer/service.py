"""`errxfer view`: everything on the bus, logged to Rerun. The only module that imports rerun.

Entity paths mirror the keys:

    world/radar/{sensor}                  raw plots (x, y in the common frame)
    world/gps/{target}, world/truth/{target}
    world/corrected/{sensor}              corrected plots
    world/tracks/{sensor}/{source}/{target}        track position; .../trail its recent path
    metrics/rmse/{target}/{raw|corrected|kf_raw|kf_corrected}   running RMSE, m
    bias/{sensor}/range_m, bias/{sensor}/range_m_sigma, bias/{sensor}/bearing_rad, ..._sigma,
    bias/{sensor}/azimuth_{convention}[_sigma]     the bearing offset in the sensor's convention
    log/events                            rejections and status changes

The bus is read through a bounded ring (a slow viewer drops its own oldest samples, never slows
the pipeline) and logged in batches at `log_hz`; the bias comes from querying state/** at
`state_hz`. Time is the timeline `t`, the data's own t_s as a duration in seconds.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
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
from errxfer.schemas.keys import Parsed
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
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.sites import MapSites
from errxfer.services.viewer.scoring import Scoreboard

log = logging.getLogger(__name__)

COLOURS = {
    "radar": (160, 160, 160),
    "corrected": (60, 200, 90),
    "gps": (70, 140, 255),
    "truth": (255, 255, 255),
    "raw": (230, 80, 60),
}


class ViewerSettings(MapSites):
    """Where the viewer logs and how often. Sinks combine freely; with none, nothing is kept."""

    model_config = SettingsConfigDict(env_prefix="ERRXFER_VIEW_", extra="ignore", frozen=True)

    save: Path | None = Field(default=None, description="write the recording to this .rrd file")
    connect: str | None = Field(
        default=None, description="stream to a Rerun viewer at this gRPC URL"
    )
    serve_web: bool = Field(default=False, description="serve the web viewer (rerun CLI, no GUI)")
    web_bind: str = Field(default="127.0.0.1", description="address the web viewer binds to")
    web_port: int = Field(default=9090, ge=0, le=65535)
    grpc_port: int = Field(default=9876, ge=0, le=65535)
    spawn: bool = Field(default=False, description="start a local Rerun viewer (a desktop)")
    log_hz: float = Field(default=10.0, gt=0, le=1000, description="batches logged per second")
    state_hz: float = Field(default=2.0, gt=0, le=100, description="bias state queries per second")
    trail: int = Field(default=300, ge=2, description="points kept in a track's trail")
    inbox_capacity: int = Field(
        default=20_000,
        ge=1,
        description="samples queued; when full, the oldest of the longest key drop",
    )
    application_id: str = "errxfer"


def _sqrt(variance: float | None) -> float | None:
    return None if variance is None else float(np.sqrt(variance))


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="map", origin="world"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="position RMSE, m", origin="metrics/rmse"),
                rrb.TimeSeriesView(name="bias", origin="bias"),
                *quality_views(),
                rrb.TextLogView(name="events", origin="log"),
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


class ViewerService(Service):
    name = "viewer"
    policy = "ring"

    def __init__(self, settings: ViewerSettings, bus: BusSettings, instance: str | None = None):
        super().__init__(bus, settings.inbox_capacity, instance)
        self.settings = settings
        self.scores = Scoreboard()
        self.seen: defaultdict[str, int] = defaultdict(int)
        self.rec = rr.RecordingStream(settings.application_id)
        self._web: subprocess.Popen[bytes] | None = None
        self._points: defaultdict[str, list[tuple[float, float, float]]] = defaultdict(list)
        self._tracks: dict[str, tuple[float, np.ndarray]] = {}
        self._trails: dict[str, deque[tuple[float, float]]] = {}
        self._bias: dict[str, BiasState] = {}
        self._events: list[tuple[float, str, str]] = []
        self._status: dict[str, str] = {}
        self._latest_t = 0.0
        self._next_flush = 0.0
        self._next_query = 0.0
        self.web_url: str | None = None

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
        if s.serve_web:
            sinks.append(rr.GrpcSink(self._start_web()))
        if s.spawn:
            self.rec.spawn(port=s.grpc_port, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{s.grpc_port}/proxy"))
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=blueprint())

    def _start_web(self) -> str:
        """The rerun CLI serving the web viewer and its gRPC proxy, bound where told; no GUI."""
        s = self.settings
        exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
        if exe is None:
            raise RuntimeError(
                "the rerun executable is not installed beside the Python interpreter"
            )
        self._web = subprocess.Popen(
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
        grpc = f"rerun+http://{s.web_bind}:{s.grpc_port}/proxy"
        self.web_url = f"http://{s.web_bind}:{s.web_port}/?url={urllib.parse.quote(grpc, safe='')}"
        if not wait_for_web(self.web_url):
            raise RuntimeError(f"the web viewer did not come up on {s.web_bind}:{s.web_port}")
        print(f"errxfer view: open {self.web_url}", flush=True)
        return grpc

    # input -----------------------------------------------------------------------------------
    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        if isinstance(message, RadarScan | CorrectedScan):
            for plot in message.plots:
                self.handle(plot, parsed, received, now)
            return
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
            xy = self.settings.measurement(message)[0]
            self._points[f"world/corrected/{message.sensor_id}"].append((message.t_s, *xy))
            if message.target_id is not None:
                self.scores.score(message.target_id, "corrected", message.t_s, xy)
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
            self._tracks[entity] = (message.t_s, pos)
            self._trails.setdefault(entity, deque(maxlen=self.settings.trail)).append(
                (message.x_m, message.y_m)
            )
            self.scores.score(message.target_id, f"kf_{message.source}", message.t_s, pos)
        elif isinstance(message, BiasState):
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
        """Log what arrived since the last flush, one batch per entity."""
        rec = self.rec
        for entity, pts in self._points.items():
            if not pts:
                continue
            rec.set_time("t", duration=max(p[0] for p in pts))
            kind = entity.split("/")[1]
            rec.log(
                entity,
                rr.Points2D(
                    [p[1:] for p in pts], radii=25.0, colors=COLOURS.get(kind, (200, 200, 200))
                ),
            )
            pts.clear()
        for entity, (t, pos) in self._tracks.items():
            rec.set_time("t", duration=t)
            colour = COLOURS["raw"] if "/raw/" in entity else COLOURS["corrected"]
            rec.log(entity, rr.Points2D([pos], radii=60.0, colors=colour))
            rec.log(f"{entity}/trail", rr.LineStrips2D([list(self._trails[entity])], colors=colour))
        self._tracks.clear()
        for target, est in sorted(self.scores.changed):
            value = self.scores.rmse(target, est)
            if value is not None:
                rec.set_time("t", duration=self._latest_t)
                rec.log(f"metrics/rmse/{target}/{est}", rr.Scalars([value]))
        self.scores.changed.clear()
        for sensor, b in self._bias.items():
            rec.set_time(
                "t", duration=b.last_update_t_s if b.last_update_t_s is not None else self._latest_t
            )
            own = b.sigma_azimuth_offset
            for name, value, sigma in (
                ("range_m", b.range_m, _sqrt(b.variance_range_m2)),
                ("bearing_rad", b.bearing_rad, _sqrt(b.variance_bearing_rad2)),
                # the sensor's own convention, beside the bus's, when it has another
                *(
                    [(f"azimuth_{b.azimuth_convention}", b.azimuth_offset, own)]
                    if b.azimuth_convention != "east_ccw_rad"
                    else []
                ),
            ):
                if sigma is None:  # not calibrated yet
                    continue
                rec.log(f"bias/{sensor}/{name}", rr.Scalars([value]))
                rec.log(f"bias/{sensor}/{name}_sigma", rr.Scalars([sigma]))
            if b.quality is not None:  # as it was when the state was read
                log_quality(rec, b.quality)
        self._bias.clear()
        for t, text, level in self._events:
            rec.set_time("t", duration=t)
            rec.log("log/events", rr.TextLog(text, level=level))
        self._events.clear()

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
        if self._web is not None:
            end_group(self._web)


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
