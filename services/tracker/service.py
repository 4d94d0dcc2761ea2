"""`errxfer track`: raw and corrected plots in, constant-velocity tracks out."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from errxfer.schemas.codec import Refused
from errxfer.schemas.keys import Parsed, subject
from errxfer.schemas.messages import (
    CorrectedPlot,
    CorrectedScan,
    Message,
    RadarPlot,
    RadarScan,
)
from errxfer.schemas.scenario import Scenario
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings, StrictSettings
from errxfer.services.core.association import gate_threshold
from errxfer.services.core.tracking import CvModel
from errxfer.services.sites import MapSites, scenario_sites
from errxfer.services.tracker.engine import TrackerConfig, TrackerEngine


class TrackerSettings(MapSites, StrictSettings):
    """The tracker's tuning. Validated once, at start-up."""

    model_config = SettingsConfigDict(env_prefix="ERRXFER_TRACK_", extra="forbid", frozen=True)

    accel_sigma_mps2: float = Field(default=0.3, ge=0, description="white-noise acceleration, m/s²")
    initial_speed_sigma_mps: float = Field(
        default=300.0, gt=0, description="a new track's speed sigma"
    )
    gate_probability: float = Field(default=0.999, gt=0, lt=1, description="association gate")
    max_missed_scans: int = Field(
        default=3, ge=0, description="scans without an update before a drop"
    )
    confirm_updates: int = Field(
        default=3, ge=1, description="updates before an unlabelled track shows"
    )
    inbox_capacity: int = Field(
        default=10_000,
        ge=1,
        description="samples queued; when full, the oldest of the longest key drop",
    )
    max_time_jump_s: float = Field(
        default=30.0,
        gt=0,
        le=86_400,
        description="a plot whose t_s steps further than this from its sensor's (raw or"
        " corrected) latest, plus the time it was silent, is refused (`time_jump`), unless 3 in a"
        " row over 1 s confirm a clock change, as the correction's `max_time_jump_s`, s",
    )
    max_scan_jump: int = Field(
        default=10,
        ge=1,
        description="a scan number further ahead of its sensor's latest than the time since allows"
        " at its scan period, plus this, or one that goes back while time goes on, is refused"
        " (`scan_jump`), as the correction's `max_scan_jump`",
    )

    def engine_config(self) -> TrackerConfig:
        return TrackerConfig(
            model=CvModel(self.accel_sigma_mps2, self.initial_speed_sigma_mps),
            gate_chi2=gate_threshold(self.gate_probability, 2),  # x, y
            max_missed_scans=self.max_missed_scans,
            confirm_updates=self.confirm_updates,
            max_time_jump_s=self.max_time_jump_s,
            max_scan_jump=self.max_scan_jump,
        )

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides: object) -> TrackerSettings:
        values: dict[str, object] = {
            "accel_sigma_mps2": scenario.tracker.accel_sigma_mps2,
            "initial_speed_sigma_mps": scenario.tracker.initial_speed_sigma_mps,
            **scenario_sites(scenario),
        }
        return cls.model_validate(values | overrides)


class TrackerService(Service):
    """Thin adapter: subscribe -> `TrackerEngine` -> publish. Never slows the pipeline (`ring`)."""

    name = "tracker"
    policy = "ring"

    def __init__(self, settings: TrackerSettings, bus: BusSettings, instance: str | None = None):
        super().__init__(bus, settings.inbox_capacity, instance)
        self.settings = settings
        self.engine = TrackerEngine(settings.engine_config())

    def subscriptions(self) -> list[str]:
        k = self.keys
        return [k.radar(), k.radar_scan(), k.corrected(), k.corrected_scan()]

    def describe(self) -> str:
        return f"{super().describe()}; publishes {self.keys.tracks()}"

    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        """Track a plot (or each of a scan's) as its sensor's, that sensor the one its key names:
        a feed that may put on radar/R1 alone must not make tracks of R2."""
        if subject(message) != parsed.chunks:
            what = "/".join(subject(message))
            raise Refused("key_mismatch", f"{type(message).__name__} of {what} on {received.key}")
        if isinstance(message, RadarScan | CorrectedScan):
            for plot in message.plots:  # a plot refused costs itself, not its scan
                try:
                    self.handle(plot, parsed, received, now)
                except Refused as exc:
                    self.node.reject(received, exc.reason, f"plot {plot.plot_id}: {exc.detail}")
            return
        if not isinstance(message, RadarPlot | CorrectedPlot):
            raise Refused("unexpected_schema", f"{type(message).__name__} on {received.key}")
        source = "raw" if isinstance(message, RadarPlot) else "corrected"
        z, r = self.settings.measurement(message)
        state = self.engine.on_measurement(
            message.sensor_id,
            source,
            message.scan,
            message.t_s,
            message.target_id,
            z,
            r,
            received.t_recv,
        )
        if state is not None:
            self.node.publish(
                self.keys.tracks(state.sensor_id, state.source, state.target_id), state
            )
