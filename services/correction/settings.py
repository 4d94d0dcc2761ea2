"""The correction service's settings: one pydantic-settings model, env prefix ERRXFER_CORRECT_."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from schemas.messages import Identifier
from schemas.scenario import CalibratorSpec, Correlation, CumulativeCalibrator, Scenario
from services.core.association import gate_threshold
from services.core.frames import Site
from services.core.scenario import geodetic_site, make_transfer_config
from services.correction.engine import EngineConfig
from services.correction.plausibility import Bounds


class CorrectionSettings(BaseSettings):
    """How the correction service corrects. Validated once, at start-up."""

    model_config = SettingsConfigDict(env_prefix="ERRXFER_CORRECT_", extra="ignore", frozen=True)

    references: list[Identifier] = Field(
        default_factory=lambda: ["T1"], min_length=1, description="reference (GPS-carrying) targets"
    )
    sensors: list[Identifier] = Field(
        default_factory=list, description="sensors this instance owns; empty: every sensor"
    )
    gain: Literal["paper", "mmse"] = Field(default="paper", description="random-error gain")
    correlation: Correlation = Field(default_factory=Correlation, description="ρ, or α of eq. (1)")
    calibrator: CalibratorSpec = Field(default_factory=CumulativeCalibrator)
    c: tuple[float, float] = Field(default=(1.0, 1.0), description="C = diag(C_r, C_θ)")
    sites: dict[Identifier, tuple[float, float] | tuple[float, float, float]] = Field(
        default_factory=dict,
        description="radar sites (x, y[, z]) in the common frame, m; others at (0, 0, 0)",
    )
    geodetic_sites: dict[
        Identifier,
        tuple[
            Annotated[float, Field(ge=-90, le=90)], Annotated[float, Field(ge=-180, le=180)], float
        ],
    ] = Field(
        default_factory=dict,
        description=(
            "radar sites (lat_deg, lon_deg, alt_m), WGS-84: GPS fixes given geodetically are"
            " converted to each site's own east-north-up frame"
        ),
    )
    gate_probability: float = Field(
        default=0.999, gt=0, lt=1, description="chi-square gate for finding an unlabelled reference"
    )
    gate_prior_sigma: tuple[float, float] = Field(
        default=(0.0, 0.0),
        description=(
            "bias sigma (m, rad) the gate allows before the first calibration; 0: the radar"
            " covariance alone (widen it for a large known bias, at the cost of ambiguity)"
        ),
    )
    max_gps_age_s: float = Field(
        default=1.0, gt=0, description="GPS fixes used within this of a plot"
    )
    max_wait_s: float = Field(
        default=1.0, ge=0, description="longest a plot waits for its reference (one scan period)"
    )
    reorder_scans: int = Field(
        default=0,
        ge=0,
        le=100,
        description="plots of a scan arriving after up to this many later scans began are still"
        " corrected as if in order; later ones are refused as late (a wider window delays the"
        " decisions that wait for a scan's end)",
    )
    stale_after_s: float = Field(
        default=5.0, gt=0, description="a sensor without plots this long is stale (state kept)"
    )
    trust_after: int = Field(
        default=10,
        ge=1,
        description="reference samples after which one outside the gate is not trusted (GPS jump)",
    )
    max_clock_skew_s: float | None = Field(
        default=180.0,
        gt=0,
        description="refuse plots and fixes whose t_s is further than this from the receive time"
        " (the service's clock), s; None (`--max-clock-skew off`) for data on its own clock:"
        " simulations (`from_scenario`) and replays of old recordings",
    )
    state_dir: Path | None = Field(
        default=None, description="keep a snapshot of the state here, restored at start-up"
    )
    snapshot_interval_s: float = Field(default=5.0, gt=0, description="snapshot period, s")
    gps_history: int = Field(
        default=600, ge=2, le=1_000_000, description="fixes kept per reference"
    )
    scan_outputs: bool = Field(
        default=False,
        description=(
            "publish CorrectedScan on corrected_scan/{sensor} for every sensor, not CorrectedPlot"
            " for those that send plots one by one: a message per scan (or part of a scan: a scan"
            " may come in more than one) is far cheaper than one per plot at high rates"
        ),
    )
    batch_linger_s: float = Field(
        default=0.001,
        ge=0,
        le=0.1,
        description=(
            "once a sample arrives, wait this long for more before correcting: larger"
            " vectorised batches, at most this much added latency (0: none)"
        ),
    )
    inbox_capacity: int = Field(
        default=100_000, ge=1, description="samples buffered before pushing back"
    )
    max_time_jump_s: float = Field(
        default=30.0,
        gt=0,
        le=86_400,
        description="a plot or fix whose t_s steps further than this from its source's latest"
        " (plus the time the source was silent) is refused (`time_jump`), unless"
        " `confirm_samples` in a row confirm a clock change, s",
    )
    max_scan_jump: int = Field(
        default=10,
        ge=1,
        le=1_000_000,
        description="a plot's scan may run this many scans ahead of its sensor's latest, beyond"
        " what the time since then at the sensor's scan period allows; further is refused"
        " (`scan_jump`), as is a scan number that goes back while time goes on, unless"
        " `confirm_samples` in a row confirm a counter reset",
    )
    max_speed_mps: float = Field(
        default=1500.0,
        gt=0,
        le=1.0e5,
        description="a reference's fix implying a faster move from its latest (plus 5 GPS"
        " sigmas) is refused (`implausible_speed`), m/s",
    )
    confirm_samples: int = Field(
        default=3,
        ge=1,
        le=100,
        description="consecutive refused samples of a source that agree with each other and"
        " make it a new epoch (a restart, a clock change, a counter reset, a relocation)",
    )
    confirm_s: float = Field(
        default=1.0,
        ge=0,
        le=3600,
        description="the samples confirming a new epoch must arrive over at least this long, s:"
        " a burst of forged samples is never taken for a clock change",
    )
    min_site_range_m: float = Field(
        default=100.0,
        ge=0,
        le=1.0e5,
        description="a GPS fix within this of a radar site (in the fix's frame; the origin"
        " while some radar has no site) is refused (`at_site`): no reference error there, m",
    )

    @field_validator("max_clock_skew_s", mode="before")
    @classmethod
    def _off(cls, value: object) -> object:
        """`off` (a flag's or a variable's word for None) turns the clock-skew check off."""
        return (
            None if isinstance(value, str) and value.strip().lower() in ("off", "none") else value
        )

    def engine_config(self) -> EngineConfig:
        return EngineConfig(
            references=tuple(self.references),
            transfer=make_transfer_config(self.gain, self.correlation, self.calibrator, self.c),
            sites={
                s: Site(local_m=self.sites.get(s), geodetic=self.geodetic_sites.get(s))
                for s in self.sites.keys() | self.geodetic_sites.keys()
            },
            gate_chi2=gate_threshold(self.gate_probability),
            gate_prior_sigma=self.gate_prior_sigma,
            max_gps_age_s=self.max_gps_age_s,
            max_wait_s=self.max_wait_s,
            gps_history=self.gps_history,
            trust_after=self.trust_after,
            stale_after_s=self.stale_after_s,
            reorder_scans=self.reorder_scans,
            plausibility=Bounds(
                max_time_jump_s=self.max_time_jump_s,
                max_scan_jump=self.max_scan_jump,
                max_speed_mps=self.max_speed_mps,
                confirm=self.confirm_samples,
                confirm_s=self.confirm_s,
            ),
            min_site_range_m=self.min_site_range_m,
        )

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides: object) -> CorrectionSettings:
        """The correction a simulated scenario calls for: its reference, transfer and sites, on
        the scenario's own clock (no clock-skew check)."""
        values: dict[str, object] = {
            "max_clock_skew_s": None,
            "references": [scenario.reference.id],
            "gain": scenario.gain,
            "correlation": scenario.correlation,
            "calibrator": scenario.calibrator,
            "c": scenario.c,
            "sites": {s.id: (s.site.x_m, s.site.y_m, s.site.z_m) for s in scenario.sensor_specs},
            "geodetic_sites": {s.id: geodetic_site(scenario, s) for s in scenario.sensor_specs}
            if scenario.feed.gps_origin is not None
            else {},
        }
        return cls.model_validate(values | overrides)
