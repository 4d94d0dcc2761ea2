"""`Scenario`: the experiment's input, defaulting to the paper's Section 6.

Two targets in parallel straight constant-velocity motion about 500 m apart, target 1 the reference;
radar at the origin with σ_r = 100 m, σ_θ = 0.001 rad; GPS σ = 1 m in x and y; C = I; 200 scans at
1 s; no bias. A file (JSON or TOML) gives any subset of the fields; the rest keep these defaults.
Any number of targets may be references (each with its own GPS) and each may fly legs (straight
or coordinated turns), so that targets sit between, beside or beyond the references.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from errxfer.schemas.messages import MIN_SIGMA_M, MIN_SIGMA_RAD, Identifier

Probability = Annotated[float, Field(ge=0.0, le=1.0)]
PerChannel = Annotated[tuple[float, float], Field(description="[range channel, bearing channel]")]


DEFAULT_RHO = 0.9


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class SiteSpec(_Model):
    """A radar site in the common local frame (x east, y north, z up), m."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0


class Leg(_Model):
    """A stretch of a target's flight: straight at constant velocity (`turn_rate_rad_per_s` 0) or
    a coordinated turn (constant speed, the heading turning at that rate, counter-clockwise when
    positive), from the velocity the leg starts with: the previous leg's last, or `velocity_mps`
    when given (a change of velocity at the leg's start)."""

    duration_s: float = Field(gt=0, le=1e6, description="how long the leg lasts, s")
    turn_rate_rad_per_s: float = Field(
        default=0.0, ge=-1.0, le=1.0, description="rate of turn, rad/s (0.052: a standard turn)"
    )
    velocity_mps: tuple[float, float] | None = Field(
        default=None, description="(vx, vy) from the leg's start; None keeps the velocity"
    )


class TargetSpec(_Model):
    """A target flying from `start_m` at `velocity_mps`, through its `legs` in turn, and straight
    on after the last (without legs: straight constant-velocity motion throughout)."""

    id: Identifier
    reference: bool = Field(default=False, description="carries GPS: an error reference")
    start_m: tuple[float, float]
    velocity_mps: tuple[float, float] = (0.0, 0.0)
    legs: list[Leg] = Field(
        default_factory=list, max_length=1000, description="the flight after the first scan"
    )
    altitude_m: float = Field(
        default=0.0,
        description="height at the first scan, m: a 2-D radar then measures slant range",
    )
    climb_mps: float = 0.0


class Noise(_Model):
    """The radar's random measurement error sigmas."""

    sigma_range_m: float = Field(default=100.0, ge=MIN_SIGMA_M)
    sigma_bearing_rad: float = Field(default=0.001, ge=MIN_SIGMA_RAD)
    sigma_elevation_rad: float = Field(
        default=0.001, ge=MIN_SIGMA_RAD, description="3-D radars only"
    )


class Bias(_Model):
    """The radar's systematic error, common to every target."""

    range_m: float = 0.0
    bearing_rad: float = Field(default=0.0, ge=-0.5, le=0.5)
    elevation_rad: float = Field(default=0.0, ge=-0.5, le=0.5, description="3-D radars only")
    range_gain: float = Field(
        default=0.0, ge=-0.1, le=0.1, description="range error proportional to range: δr = g·r"
    )
    time_offset_s: float = Field(
        default=0.0,
        ge=-10.0,
        le=10.0,
        description="the radar clock's lead over GPS time, s: a plot stamped t is of t - τ",
    )


class Gps(_Model):
    sigma_m: float = Field(
        default=1.0, ge=MIN_SIGMA_M, description="GPS error sigma in each of x and y, m"
    )
    lever_arm_m: float = Field(
        default=0.0,
        ge=-1000,
        le=1000,
        description=(
            "the GPS antenna this far ahead of the radar's reflecting centre along the heading,"
            " m (the feed's fixes; the radar measures the centre)"
        ),
    )


class Correlation(_Model):
    """How the targets' random errors are correlated, between every pair of targets of a scan: a
    fixed ρ, or ρ = exp(-α·d), eq. (1), d the pair's true distance.

    `model`: `variance_share` (ε₂ = √ρ·ε₁ + √(1-ρ)·w) or `coefficient` (ε₂ = ρ·ε₁ + √(1-ρ²)·w).
    `rho` and `alpha_per_m` take one number for both channels or [range, bearing].
    """

    model: Literal["variance_share", "coefficient"] = "variance_share"
    rho: Probability | tuple[Probability, Probability] | None = None
    alpha_per_m: Annotated[float, Field(ge=0)] | tuple[float, float] | None = None

    @model_validator(mode="after")
    def _one_of(self) -> Correlation:
        if self.rho is not None and self.alpha_per_m is not None:
            raise ValueError("give rho or alpha_per_m, not both")
        if isinstance(self.alpha_per_m, tuple) and min(self.alpha_per_m) < 0:
            raise ValueError(f"alpha_per_m must be >= 0, got {self.alpha_per_m}")
        return self

    @property
    def rho_pair(self) -> tuple[float, float] | None:
        """ρ per channel; ρ = 0.9 when neither ρ nor α is given; None when α is."""
        if self.rho is None and self.alpha_per_m is None:
            return (DEFAULT_RHO, DEFAULT_RHO)
        return _pair(self.rho)

    @property
    def alpha_pair(self) -> tuple[float, float] | None:
        return _pair(self.alpha_per_m)


def _pair(v: float | tuple[float, float] | None) -> tuple[float, float] | None:
    if v is None or isinstance(v, tuple):
        return v
    return (v, v)


class CumulativeCalibrator(_Model):
    """Cumulative mean of the reference error: for a constant bias."""

    kind: Literal["cumulative"] = "cumulative"


class WindowCalibrator(_Model):
    """Mean over the last `length` scans."""

    kind: Literal["window"] = "window"
    length: int = Field(default=50, ge=1, le=100_000)


class ForgettingCalibrator(_Model):
    """Weighted mean with exponential forgetting: memory 1/(1 - factor) scans."""

    kind: Literal["forgetting"] = "forgetting"
    factor: float = Field(default=0.98, gt=0, le=1)


class KalmanCalibrator(_Model):
    """Kalman filter on a random-walk bias."""

    kind: Literal["kalman"] = "kalman"
    q_range_m2_per_s: float = Field(default=1e-2, ge=0)
    q_bearing_rad2_per_s: float = Field(default=1e-12, ge=0)
    initial_sigma_range_m: float = Field(default=1e3, gt=0)
    initial_sigma_bearing_rad: float = Field(default=0.1, gt=0)


GainName = Literal["paper", "mmse"]  # services.core.transfer.Gain's values: the random-error gain

BiasParameterName = Literal[
    "range_offset_m", "bearing_offset_rad", "elevation_offset_rad", "range_gain", "time_offset_s"
]


class BiasModelCalibrator(_Model):
    """Least squares of a declared bias vector: both offsets (the paper's model), and a range
    gain and a time offset if declared, each used once the data resolve it (the variance its
    samples alone leave it, given the others in use, below `observable_ratio` of its prior's)."""

    kind: Literal["bias_model"] = "bias_model"
    parameters: list[BiasParameterName] = Field(
        default=["range_offset_m", "bearing_offset_rad", "range_gain", "time_offset_s"],
        min_length=2,
    )
    initial_sigma: list[Annotated[float, Field(gt=0)]] | None = Field(
        default=None, description="per parameter; defaults 1000 m, 0.1 rad, 0.1 rad, 0.05, 5 s"
    )
    forgetting: float = Field(
        default=1.0, gt=0, le=1, description="memory 1/(1 - forgetting) scans; 1: constant biases"
    )
    observable_ratio: float = Field(
        default=4e-4,
        gt=0,
        lt=1,
        description=(
            "a parameter is used once the data alone bring its variance below this share of its"
            " prior's: 4e-4, a sigma 1/50 of the prior's (a gain to 0.001, a clock offset to 0.1 s)"
        ),
    )

    @model_validator(mode="after")
    def _offsets(self) -> BiasModelCalibrator:
        if not {"range_offset_m", "bearing_offset_rad"} <= set(self.parameters):
            raise ValueError("a bias model declares both offsets (and any other parameters)")
        if self.initial_sigma is not None and len(self.initial_sigma) != len(self.parameters):
            raise ValueError("initial_sigma needs one value per parameter")
        return self


CalibratorSpec = Annotated[
    CumulativeCalibrator
    | WindowCalibrator
    | ForgettingCalibrator
    | KalmanCalibrator
    | BiasModelCalibrator,
    Field(discriminator="kind"),
]


class TrackerSpec(_Model):
    """The constant-velocity Kalman filter's tuning."""

    accel_sigma_mps2: float = Field(
        default=0.3,
        ge=0,
        description=(
            "white-noise acceleration, m/s²; the paper gives no tuning: 0.3 (a gentle,"
            " non-manoeuvring aircraft) puts the filter-vs-correction crossover near ρ = 0.9,"
            " as in its Fig. 3"
        ),
    )
    initial_speed_sigma_mps: float = Field(default=300.0, gt=0)


class SensorSpec(_Model):
    """One radar: its site, random error and systematic error."""

    id: Identifier
    site: SiteSpec = SiteSpec()
    noise: Noise = Noise()
    bias: Bias = Bias()
    elevation: bool = Field(default=False, description="a 3-D radar: plots carry elevation")


class PressureAltitude(_Model):
    """Mode C as a transponder reports it: the pressure altitude of the target's height
    (`services.core.altitude.pressure_altitude_m`) in an atmosphere of sea-level pressure
    `qnh_hpa` and `delta_t_k` off the ISA at sea level (its lapse rate the ISA's), above mean sea
    level `geoid_m` over the ellipsoid, in steps of `step_ft`. A target's height above mean sea
    level is its height (above the ellipsoid, less the map origin's: `feed.gps_origin`, else the
    common frame's z taken above the ellipsoid) plus the origin's, less `geoid_m`."""

    qnh_hpa: float = Field(
        default=1013.25, ge=850, le=1100, description="sea-level pressure (QNH), hPa"
    )
    delta_t_k: float = Field(
        default=0.0, ge=-60, le=60, description="the air's temperature off the ISA's, K"
    )
    geoid_m: float = Field(
        default=0.0,
        ge=-120,
        le=100,
        description="geoid undulation N: mean sea level above the ellipsoid, m",
    )
    step_ft: float = Field(
        default=100.0,
        ge=0,
        le=1000,
        description="reporting step, ft (Mode C 100, Mode S 25; 0: none)",
    )


class FeedSpec(_Model):
    """How the simulator streams the scenario, the way live feeds arrive."""

    labelled: bool = Field(default=True, description="radar plots carry their target_id")
    gps_rate_hz: float = Field(default=10.0, gt=0, le=1000, description="reference GPS fix rate")
    gps_phase_s: float = Field(
        default=0.05, ge=0, description="first GPS fix after the first scan: not aligned with scans"
    )
    clutter_per_scan: float = Field(
        default=0.0, ge=0, le=1000, description="mean clutter plots per scan per sensor (Poisson)"
    )
    clutter_radius_m: float = Field(
        default=2000.0, gt=0, description="clutter within this of a target"
    )
    truth: bool = Field(default=True, description="publish TruthState at each scan")
    rotating: bool = Field(
        default=False,
        description=(
            "a rotating radar: each plot is measured and stamped when the beam, turning clockwise"
            " from north once a scan, passes its target, t_k + (azimuth / 2π)·dt_s, not at t_k"
        ),
    )
    detection_probability: float = Field(
        default=1.0,
        gt=0,
        le=1,
        description="Pd: each target's plot (a reference's too) is in a scan with this probability",
    )
    gps_latency_s: float = Field(
        default=0.0,
        ge=0,
        le=3600,
        description="GPS fixes come this long after their time, behind the plots of that time, s",
    )
    mode_c: bool = Field(
        default=False,
        description=(
            "a 2-D radar's target plots carry the target's altitude (SSR Mode C: its true height,"
            " or with `pressure_altitude` its pressure altitude), for the projection of their"
            " slant range to the ground"
        ),
    )
    pressure_altitude: PressureAltitude | None = Field(
        default=None,
        description=(
            "Mode C as a real transponder gives it: the pressure altitude of the true height"
            " (QNH, temperature, geoid, 100 ft steps); none: the true height"
        ),
    )
    start_s: float = Field(default=0.0, ge=0, description="clock time of the first scan, s")
    gps_origin: (
        tuple[
            Annotated[float, Field(ge=-90, le=90)], Annotated[float, Field(ge=-180, le=180)], float
        ]
        | None
    ) = Field(
        default=None,
        description=(
            "WGS-84 (lat_deg, lon_deg, alt_m) of the common frame's origin: GPS fixes are then"
            " sent geodetically, each radar measures in its own east-north-up frame, and its site"
            " is given to the correction geodetically"
        ),
    )


def _paper_targets() -> list[TargetSpec]:
    return [
        TargetSpec(
            id="T1", reference=True, start_m=(20_000.0, 30_000.0), velocity_mps=(-150.0, 0.0)
        ),
        TargetSpec(id="T2", start_m=(20_000.0, 30_500.0), velocity_mps=(-150.0, 0.0)),
    ]


class Scenario(_Model):
    """The experiment's input; every default is the paper's Section 6."""

    schema_version: Literal[1] = 1
    steps: int = Field(default=200, ge=1, le=1_000_000, description="scans per run")
    dt_s: float = Field(default=1.0, gt=0, description="scan period, s")
    radar: SiteSpec = SiteSpec()
    targets: list[TargetSpec] = Field(
        default_factory=_paper_targets,
        min_length=2,
        max_length=200,
        description="every target, at least one a reference and one not",
    )
    noise: Noise = Noise()
    bias: Bias = Bias()
    gps: Gps = Gps()
    correlation: Correlation = Correlation()
    gain: GainName = "paper"
    c: PerChannel = Field(default=(1.0, 1.0), description="C = diag(C_r, C_θ), eqs. (7)-(9)")
    calibrator: CalibratorSpec = CumulativeCalibrator()
    tracker: TrackerSpec = TrackerSpec()
    sensors: list[SensorSpec] | None = Field(
        default=None,
        min_length=1,
        description="several radars; without it, one radar R1 from `radar`, `noise` and `bias`",
    )
    feed: FeedSpec = FeedSpec()

    @model_validator(mode="after")
    def _targets(self) -> Scenario:
        if self.sensors is not None:
            both = {"radar", "noise", "bias"} & self.model_fields_set
            if both:
                raise ValueError(f"give `sensors` or {sorted(both)}, not both")
            ids = [s.id for s in self.sensors]
            if len(set(ids)) != len(ids):
                raise ValueError(f"sensor ids must be unique, got {ids}")
        if not self.references:
            raise ValueError("at least one target must be a reference")
        if not self.others:
            raise ValueError("at least one target must not be a reference")
        ids = [t.id for t in self.targets]
        if len(set(ids)) != len(ids):
            raise ValueError(f"target ids must be unique, got {ids}")
        return self

    @property
    def sensor_specs(self) -> list[SensorSpec]:
        if self.sensors is not None:
            return self.sensors
        return [SensorSpec(id="R1", site=self.radar, noise=self.noise, bias=self.bias)]

    @property
    def references(self) -> list[TargetSpec]:
        """The targets that carry GPS, in the order of `targets`."""
        return [t for t in self.targets if t.reference]

    @property
    def others(self) -> list[TargetSpec]:
        return [t for t in self.targets if not t.reference]

    @classmethod
    def load(cls, path: Path) -> Scenario:
        """Read a scenario from a JSON or TOML file (by its suffix)."""
        text = path.read_text(encoding="utf-8")
        if path.suffix.lower() == ".toml":
            return cls.model_validate(tomllib.loads(text))
        return cls.model_validate(json.loads(text))
