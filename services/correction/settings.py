"""The correction service's settings: one pydantic-settings model, env prefix ERRXFER_CORRECT_."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from errxfer.schemas.messages import Identifier
from errxfer.schemas.scenario import (
    CalibratorSpec,
    Correlation,
    CumulativeCalibrator,
    GainName,
    Scenario,
)
from errxfer.services.bus.settings import MaxClockSkewS, StrictSettings
from errxfer.services.config import make_transfer_config
from errxfer.services.core.altitude import AltitudeModel
from errxfer.services.core.frames import AzimuthConvention
from errxfer.services.core.plausibility import Bounds
from errxfer.services.core.quality import QualityConfig
from errxfer.services.correction.engine import EngineConfig
from errxfer.services.sites import Sites, scenario_sites

LIVE_RHO = 0.0  # a live correction's ρ unless given: bias correction only
AUTO = "auto"  # in `references`: every target whose GPS arrives is a reference too


class CorrectionSettings(Sites, StrictSettings):
    """How the correction service corrects. Validated once, at start-up."""

    model_config = SettingsConfigDict(env_prefix="ERRXFER_CORRECT_", extra="forbid", frozen=True)

    references: list[Identifier] = Field(
        default_factory=lambda: ["T1"],
        min_length=1,
        description=(
            "reference (GPS-carrying) targets; `auto` among them: every target whose GPS fixes"
            " arrive is a reference too (up to `max_references`), used in the scans of a"
            " labelled feed that have its plot"
        ),
    )
    max_references: int = Field(
        default=64,
        ge=1,
        le=10_000,
        description="references whose GPS the service keeps, configured and `auto` ones",
    )
    sensors: list[Identifier] = Field(
        default_factory=list, description="sensors this instance owns; empty: every sensor"
    )
    gain: GainName = Field(default="paper", description="random-error gain")
    correlation: Correlation = Field(
        default_factory=lambda: Correlation(rho=LIVE_RHO),
        description=(
            "ρ, or α of eq. (1). Live, ρ defaults to 0: no random-error transfer, bias correction"
            " only (with one reference ρ cannot be measured, and a ρ the radar does not have"
            " moves the reference's own noise onto every target). A correlation that gives"
            " neither ρ nor α keeps ρ = 0"
        ),
    )
    calibrator: CalibratorSpec = Field(default_factory=CumulativeCalibrator)
    c: tuple[float, float] = Field(default=(1.0, 1.0), description="C = diag(C_r, C_θ)")
    azimuth: dict[Identifier, AzimuthConvention] = Field(
        default_factory=dict,
        description=(
            "each sensor's own azimuth convention (east_ccw_rad, the bus's, unless given):"
            " BiasState reports the bearing offset in it too"
        ),
    )
    lever_arm_m: dict[Identifier, Annotated[float, Field(ge=-1000, le=1000)]] = Field(
        default_factory=dict,
        description=(
            "each reference's GPS antenna this far ahead of its radar reflecting centre along its"
            " track, m: each fix registered to a plot is moved back by it along the reference's"
            " GPS velocity (30 m is 2 mrad across at 15 km)"
        ),
    )
    gate_probability: float = Field(
        default=0.999,
        gt=0,
        lt=1,
        description="chi-square gate for finding an unlabelled reference (for its 2 or 3 channels)",
    )
    gate_prior_sigma: tuple[
        Annotated[float, Field(ge=0, le=1e4)], Annotated[float, Field(ge=0, le=0.2)]
    ] = Field(
        default=(300.0, 0.3 * math.pi / 180),
        description=(
            "bias sigma (range m, bearing rad; elevation takes the bearing's) the gate allows"
            " before the first calibration: a real radar's first start may be off by a few hundred"
            " metres and a few tenths of a degree (0: the radar covariance alone)"
        ),
    )
    gate_margin: float = Field(
        default=2 * math.log(100.0),
        gt=0,
        description=(
            "an unlabelled reference is the nearest plot in its gate when every other one's d²"
            " exceeds its own by this (2·ln of a likelihood ratio: 9.2 for 100); inf: only a plot"
            " alone in the gate"
        ),
    )
    acquire_scans: int = Field(
        default=3,
        ge=1,
        le=100,
        description=(
            "before the first calibration, an unlabelled reference's gated plot is used once the"
            " gated plots of this many scans (not necessarily consecutive) have errors that agree"
            " with each other: a clutter plot alone in the wide first gate (the bias beyond"
            " `gate_prior_sigma`) never makes the calibration (1: the first gated plot)"
        ),
    )
    trust_gate_probability: float = Field(
        default=0.99999,
        gt=0,
        lt=1,
        description=(
            "chi-square gate on a reference sample's innovation against the recent ones' level:"
            " outside, a GPS jump or a wrong label, not used"
        ),
    )
    trust_memory: float = Field(
        default=10.0,
        ge=2,
        le=10_000,
        description=(
            "reference samples the trust gate's level of the innovations remembers (forgetting"
            " 1 - 1/N): short enough to follow an unmodelled drift, long enough to average noise"
        ),
    )
    max_gps_age_s: float = Field(
        default=1.0, gt=0, description="GPS fixes used within this of a plot"
    )
    max_wait_s: float = Field(
        default=1.0,
        ge=0,
        description="a scan's plots wait for their reference until this long after its last"
        " plot, or, until the next scan's first plot comes, after that scan's due time (its"
        " first plot plus the radar's longest recent scan period, once known) if later; then it"
        " times out, and opens again for a plot of it before the next scan's, or for its"
        " reference's fix that came too late",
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
    evict_after_s: float = Field(
        default=60.0,
        gt=0,
        description=(
            "a sensor never calibrated and without plots this long leaves the table (logged,"
            " counted as sensors_evicted): a flood of made-up sensor ids costs only while it"
            " lasts, and a new radar is taken after it; a calibrated sensor is kept"
        ),
    )
    trust_after: int = Field(
        default=10,
        ge=1,
        description="reference samples after which one outside the gate is not trusted (GPS jump)",
    )
    max_clock_skew_s: MaxClockSkewS = Field(
        default=180.0,
        gt=0,
        description="refuse plots and fixes whose t_s is further than this from the receive time"
        " (the wall clock), s; None (`--max-clock-skew off`) for data on its own clock:"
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
            "once a sample arrives, wait for more before correcting as long as the last batch"
            " took, at most this long: larger vectorised batches, at most this much added"
            " latency (0: none)"
        ),
    )
    inbox_capacity: int = Field(
        default=100_000,
        ge=1,
        description="samples buffered over every key; when full, the key with the longest queue"
        " sheds its newest (announced as a Loss)",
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
    mode_c_offset: bool = Field(
        default=True,
        description=(
            "learn each radar's Mode C offset from its references' GPS heights against their"
            " Mode C (QNH, the air's temperature, the geoid: `services.core.altitude`) and give"
            " the targets' Mode C as heights by it; false: carried through as reported"
        ),
    )
    qnh_hpa: float | None = Field(
        default=None,
        ge=800,
        le=1100,
        description=(
            "the range's sea-level pressure (QNH), hPa, known to sigma_qnh_hpa: Mode C is then a"
            " height before any reference reports (`services.core.altitude`), and a reference"
            " at one height pins the temperature's slope too; none: the offset is learned from"
            " the references alone (a local frame's heights taken above the ellipsoid)"
        ),
    )
    sigma_qnh_hpa: float = Field(
        default=1.0,
        ge=0,
        le=100,
        description="sigma of qnh_hpa, hPa (a METAR's 1 hPa; the season's spread 10-15 hPa)",
    )
    delta_t_k: float = Field(
        default=0.0, ge=-60, le=60, description="the air's temperature off the ISA's, K"
    )
    sigma_delta_t_k: float = Field(
        default=10.0, ge=0, le=60, description="sigma of delta_t_k, K (10 K: 3.5 % of a height)"
    )
    geoid_m: float = Field(
        default=0.0,
        ge=-120,
        le=100,
        description="the geoid's undulation at the range (mean sea level above the ellipsoid), m",
    )
    fit_alpha: bool = Field(
        default=False,
        description=(
            "fit α of eq. (1), ρ = exp(-α·d), per sensor and channel (elevation takes the"
            " bearing's) from the pairs of references seen in the same scan, and use it once the"
            " fit has enough pairs (10); until then the configured ρ or α. Needs two references"
            " in a scan"
        ),
    )
    quality_window_scans: int = Field(
        default=50,
        ge=1,
        le=100_000,
        description=(
            "scans with two or more references whose leave-one-out residuals make the quality"
            " (RMSE, NEES and its 95 % band)"
        ),
    )
    quality_alarm_s: float = Field(
        default=120.0,
        ge=0,
        le=86_400,
        description=(
            "the quality alarm is raised when the NEES stays out of its band this long (on the"
            " scans' clock), s: at least twice the window's duration, so that one window out by"
            " chance (5 % of them) does not raise it"
        ),
    )
    quality_interval_s: float = Field(
        default=1.0,
        ge=0,
        le=3600,
        description="least time between two Quality messages of a sensor (an alarm's change goes"
        " out at once), s",
    )
    min_site_range_m: float = Field(
        default=100.0,
        ge=0,
        le=1.0e5,
        description="a GPS fix within this of a radar site (in the fix's frame; the origin"
        " while some radar has no site) is refused (`at_site`): no reference error there, m",
    )

    def engine_config(self) -> EngineConfig:
        return EngineConfig(
            references=tuple(r for r in self.references if r != AUTO),
            auto_references=AUTO in self.references,
            max_references=self.max_references,
            transfer=make_transfer_config(self.gain, self.correlation, self.calibrator, self.c),
            sites=self.core_sites(),
            gate_probability=self.gate_probability,
            gate_prior_sigma=self.gate_prior_sigma,
            gate_margin=self.gate_margin,
            acquire_scans=self.acquire_scans,
            trust_gate_probability=self.trust_gate_probability,
            trust_memory=self.trust_memory,
            max_gps_age_s=self.max_gps_age_s,
            max_wait_s=self.max_wait_s,
            gps_history=self.gps_history,
            trust_after=self.trust_after,
            stale_after_s=self.stale_after_s,
            evict_after_s=self.evict_after_s,
            reorder_scans=self.reorder_scans,
            ground_range=frozenset(self.ground_range),
            default_altitude_m=self.default_altitude_m,
            sigma_default_altitude_m=self.sigma_default_altitude_m,
            azimuth=dict(self.azimuth),
            lever_arm_m=dict(self.lever_arm_m),
            plausibility=Bounds(
                max_time_jump_s=self.max_time_jump_s,
                max_scan_jump=self.max_scan_jump,
                max_speed_mps=self.max_speed_mps,
                confirm=self.confirm_samples,
                confirm_s=self.confirm_s,
            ),
            min_site_range_m=self.min_site_range_m,
            fit_alpha=self.fit_alpha,
            altitude=(
                AltitudeModel(
                    qnh_hpa=self.qnh_hpa,
                    sigma_qnh_hpa=self.sigma_qnh_hpa,
                    delta_t_k=self.delta_t_k,
                    sigma_delta_t_k=self.sigma_delta_t_k,
                    geoid_m=self.geoid_m,
                )
                if self.mode_c_offset
                else None
            ),
            quality=QualityConfig(
                window_scans=self.quality_window_scans, alarm_s=self.quality_alarm_s
            ),
        )

    @field_validator("correlation")
    @classmethod
    def _live_rho(cls, correlation: Correlation) -> Correlation:
        """A correlation without ρ or α means no random-error transfer live (the paper's
        scenario default of 0.9 is for its experiment, `from_scenario`)."""
        if correlation.rho is None and correlation.alpha_per_m is None:
            return correlation.model_copy(update={"rho": LIVE_RHO})
        return correlation

    @property
    def transfers_random_error(self) -> bool:
        pair = self.correlation.rho_pair
        return pair is None or any(r > 0 for r in pair)

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides: object) -> CorrectionSettings:
        """The correction a simulated scenario calls for: its reference, transfer and sites, on
        the scenario's own clock (no clock-skew check)."""
        values: dict[str, object] = {
            "max_clock_skew_s": None,
            "references": [t.id for t in scenario.references],
            "gain": scenario.gain,
            "correlation": scenario.correlation.model_copy(
                update={"rho": scenario.correlation.rho_pair}
            ),
            "calibrator": scenario.calibrator,
            "c": scenario.c,
            **scenario_sites(scenario),
        }
        return cls.model_validate(values | overrides)
