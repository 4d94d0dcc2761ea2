"""The wire contract: one pydantic model per message on the bus.

Every message is frozen, forbids unknown fields, rejects NaN and infinities, carries
`schema_version`, and names its units in its field names (`_m`, `_rad`, `_s`, `_mps`, `_m2`).
Frames: a RadarPlot is polar in its radar's local east-north-up frame, x = range·cos(bearing),
y = range·sin(bearing), bearing counter-clockwise from east (the x axis) in (-π, π]; a 3-D
radar's plot adds the elevation above the horizontal plane, and its range is then the slant
range (x = r·cos(el)·cos(bearing), z = r·sin(el)). Feeds that count azimuth clockwise from north,
or in degrees, are converted where they enter (`errxfer import`). GPS and truth positions are
Cartesian in the range's common local frame (x east, y north, z up, metres), each radar's site a
point of that frame; or, for GPS, WGS-84 latitude, longitude and height, which the correction
converts to each radar site's own east-north-up frame.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator

SCHEMA_VERSION: Literal[1] = 1

Identifier = Annotated[
    str,
    StringConstraints(pattern=r"^[A-Za-z0-9_.-]{1,64}$"),
    Field(description="1-64 characters of [A-Za-z0-9_.-]: usable as a zenoh key chunk"),
]
TimeS = Annotated[
    float, Field(ge=0.0, le=1.0e10, description="seconds on the common clock (e.g. Unix time, s)")
]
Metres = Annotated[float, Field(ge=-1.0e8, le=1.0e8)]
RangeM = Annotated[float, Field(ge=0.0, le=1.0e8, description="slant range, m")]
BearingRad = Annotated[
    float, Field(gt=-math.pi, le=math.pi, description="bearing, rad, CCW from x, in (-π, π]")
]
# The smallest sigmas a measurement can truly have: no radar ranges, and no GPS fixes, to better
# than a millimetre, nor measures an angle to better than a microradian (0.2"; the finest
# instrumentation radars hold some 50 µrad). A sigma below is a fault of the feed, and believed,
# it made a sample's information 1e18 and more, which the calibration's solve could not hold
# beside the others' (a singular matrix), and the trust gate refuse every honest sample after it.
MIN_SIGMA_M = 1.0e-3
MIN_SIGMA_RAD = 1.0e-6
SigmaM = Annotated[
    float, Field(ge=MIN_SIGMA_M, le=1.0e6, description="1σ, m: at least 1 mm (`MIN_SIGMA_M`)")
]
SigmaRad = Annotated[
    float,
    Field(ge=MIN_SIGMA_RAD, le=math.pi, description="1σ, rad: at least 1 µrad (`MIN_SIGMA_RAD`)"),
]
ElevationRad = Annotated[
    float, Field(ge=-math.pi / 2, le=math.pi / 2, description="elevation, rad, up from horizontal")
]
AltitudeM = Annotated[
    float, Field(ge=-1.0e4, le=1.0e5, description="height in the common frame (z up), m")
]
AzimuthConventionName = Literal["east_ccw_rad", "east_ccw_deg", "north_cw_rad", "north_cw_deg"]
SpeedMps = Annotated[float, Field(ge=-1.0e5, le=1.0e5)]
Rho = Annotated[float, Field(ge=0.0, le=1.0)]
INT64_MAX = 2**63 - 1  # the wire's integers are 64-bit (an Arrow column's int64)
Count = Annotated[int, Field(ge=0, le=INT64_MAX)]
Matrix2 = tuple[tuple[float, float], tuple[float, float]]
Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]

PlotStatus = Literal["corrected", "bias_only", "uncorrected"]
AltitudeSource = Literal["corrected", "reported"]
TrackSource = Literal["raw", "corrected"]


class Message(BaseModel):
    """Base of every wire message."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    schema_version: Literal[1] = Field(
        default=SCHEMA_VERSION, description="version of this schema; bumped on any breaking change"
    )


class RadarPlot(Message):
    """One detection of one radar in one scan, on `radar/{sensor_id}` (that key's sensor, else
    `key_mismatch`). `t_s` is the time of measurement, near the wall clock (a correction takes
    only plots within its `max_clock_skew_s`, 180 s, of its own clock: `clock_skew`).
    `elevation_rad` and `sigma_elevation_rad` come together or not at all (else `schema`), and
    every plot of a radar has them, or none does (`dimension_mismatch`)."""

    sensor_id: Identifier
    scan: Count = Field(description="scan number, increasing by one per antenna revolution")
    plot_id: Count = Field(description="plot number, unique within the sensor's scan")
    t_s: TimeS
    target_id: Identifier | None = Field(
        default=None, description="target label; only feeds that label their targets give it"
    )
    range_m: RangeM
    bearing_rad: BearingRad
    sigma_range_m: SigmaM = Field(description="1σ of range_m's random error, m")
    sigma_bearing_rad: SigmaRad = Field(description="1σ of bearing_rad's random error, rad")
    elevation_rad: ElevationRad | None = Field(default=None, description="3-D radars only")
    sigma_elevation_rad: SigmaRad | None = Field(
        default=None, description="1σ of elevation_rad's random error, rad (3-D radars only)"
    )
    altitude_m: AltitudeM | None = Field(
        default=None,
        description=(
            "the target's own altitude report (SSR Mode C), m: a pressure altitude (flight"
            " level x 30.48), which the correction turns into a height in the common frame when"
            " the sensor's references report theirs too, else taken as that height; a 2-D"
            " radar's slant range is projected to the ground with it"
        ),
    )

    @model_validator(mode="after")
    def _elevation_with_sigma(self) -> RadarPlot:
        if (self.elevation_rad is None) != (self.sigma_elevation_rad is None):
            raise ValueError("give elevation_rad and sigma_elevation_rad together, or neither")
        return self


class GpsFix(Message):
    """A GPS position of a reference target, on `gps/{target_id}`: local (x_m, y_m, and z_m if
    known) in the common frame, or WGS-84 (lat_deg, lon_deg and alt_m, all three): one frame
    (else `schema`), the same for every fix of a target (`frame_mismatch`). `t_s` is the time of
    the fix, near the wall clock as a RadarPlot's. The correction registers a reference plot by
    interpolating between the fixes around its time, each within `max_gps_age_s` (1 s) of it (or
    one at its very time): send fixes at least that often, and each before the plot, or within
    `max_wait_s` (1 s) after it. Fixes of a target that is not a reference are `not_a_reference`
    (unless the correction runs with `--reference auto`)."""

    target_id: Identifier
    t_s: TimeS
    x_m: Metres | None = None
    y_m: Metres | None = None
    z_m: Metres | None = Field(default=None, description="height in the common frame (3-D)")
    lat_deg: Annotated[float, Field(ge=-90.0, le=90.0)] | None = None
    lon_deg: Annotated[float, Field(gt=-180.0, le=180.0)] | None = None
    alt_m: Annotated[float, Field(ge=-1.0e4, le=1.0e6)] | None = Field(
        default=None, description="height above the WGS-84 ellipsoid, m"
    )
    sigma_m: SigmaM = Field(description="GPS error sigma in each horizontal axis, m")
    sigma_z_m: SigmaM | None = Field(default=None, description="vertical sigma; default sigma_m")

    @model_validator(mode="after")
    def _one_frame(self) -> GpsFix:
        local = (self.x_m, self.y_m)
        geodetic = (self.lat_deg, self.lon_deg, self.alt_m)
        if all(v is not None for v in local) and all(v is None for v in geodetic):
            return self
        if all(v is not None for v in geodetic) and all(v is None for v in (*local, self.z_m)):
            return self
        raise ValueError("give x_m and y_m (and z_m), or lat_deg, lon_deg and alt_m: one frame")

    @property
    def geodetic(self) -> bool:
        return self.lat_deg is not None


class TruthState(Message):
    """A target's true state (simulation only)."""

    target_id: Identifier
    t_s: TimeS
    x_m: Metres
    y_m: Metres
    vx_mps: SpeedMps
    vy_mps: SpeedMps


class CorrectedPlot(Message):
    """A radar plot after error transfer and correction, eq. (13), with its covariance, on
    `corrected/{sensor_id}` (a plot that came one per message). Its plot's measurement is
    range_m + systematic_range_m + random_range_m (so too bearing, wrapped into (-π, π], and
    elevation; t_s + systematic_time_s). `status`: `corrected`, eq. (13), both parts
    subtracted; `bias_only`, the systematic part alone (no usable reference in this scan);
    `uncorrected`, the plot as it came (before the sensor's first calibration); `reason` says
    why when not `corrected`."""

    sensor_id: Identifier
    scan: Count
    plot_id: Count
    t_s: TimeS
    target_id: Identifier | None = None
    range_m: RangeM
    bearing_rad: BearingRad
    elevation_rad: ElevationRad | None = Field(default=None, description="3-D radars only")
    altitude_m: AltitudeM | None = Field(
        default=None,
        description=(
            "the target's height for the ground projection, m in the common frame: its Mode C"
            " corrected by the references' GPS heights (`altitude_source` corrected), or the"
            " report carried through (reported)"
        ),
    )
    altitude_source: AltitudeSource | None = Field(
        default=None, description="`corrected` or `reported`: what altitude_m is (with it only)"
    )
    sigma_altitude_m: SigmaM | None = Field(
        default=None,
        description="1σ of a corrected altitude_m, m (none for a report carried through)",
    )
    covariance: Matrix2 | Matrix3 = Field(
        description=(
            "covariance of (range_m, bearing_rad[, elevation_rad]): [[m², m·rad], [m·rad, rad²]]"
        )
    )
    systematic_range_m: float = Field(description="δ̄₂ subtracted from range, eq. (7)")
    systematic_bearing_rad: float = Field(description="δ̄₂ subtracted from bearing, eq. (7)")
    systematic_elevation_rad: float | None = Field(default=None, description="3-D radars only")
    systematic_time_s: float = Field(
        default=0.0, description="the radar clock's offset subtracted from t_s (bias model only)"
    )
    random_range_m: float = Field(description="ε₂ subtracted from range, eq. (11)")
    random_bearing_rad: float = Field(description="ε₂ subtracted from bearing, eq. (11)")
    random_elevation_rad: float | None = Field(default=None, description="3-D radars only")
    rho_range: Rho | None = Field(default=None, description="ρ_r used; none if no ε₂")
    rho_bearing: Rho | None = Field(default=None, description="ρ_θ used; none if no ε₂")
    rho_elevation: Rho | None = Field(default=None, description="3-D radars only")
    reference_target_id: Identifier | None = Field(
        default=None, description="the reference (the nearest) the random part came from"
    )
    status: PlotStatus
    reason: str | None = Field(default=None, max_length=500, description="why not `corrected`")

    @model_validator(mode="after")
    def _reason_iff_not_corrected(self) -> CorrectedPlot:
        if (self.status == "corrected") == (self.reason is not None):
            raise ValueError("a reason is given exactly when status is not 'corrected'")
        return self


class TrackState(Message):
    """A constant-velocity track's state estimate after an update."""

    sensor_id: Identifier
    source: TrackSource = Field(description="`raw` radar plots or `corrected` plots")
    target_id: Identifier
    t_s: TimeS
    x_m: Metres
    y_m: Metres
    vx_mps: SpeedMps
    vy_mps: SpeedMps
    covariance: Matrix4 = Field(description="covariance of [x_m, vx_mps, y_m, vy_mps]")
    updates: Count
    missed_scans: Count = Field(
        default=0,
        description="scans the track went without an update before this one (0: none missed)",
    )


class BiasParameter(BaseModel):
    """One parameter of a declared bias vector."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    value: float = Field(description="the estimate; held at 0 while not observable")
    variance: float = Field(ge=0.0)
    observable: bool = Field(description="the reference's trajectory so far determines it")


class Quality(Message):
    """A sensor's correction accuracy measured without truth, on `quality/{sensor_id}`: each
    reference of a scan with two or more corrected from the others (leave-one-out), its
    residual against its own GPS, over the last `window_scans` such scans (`samples` residuals).
    NEES is their mean normalised error against the covariance the corrected plots carry (dof
    `dof` each); on a right model it lies in [nees_low, nees_high] with probability 0.95. The
    alarm is raised when it stays out of that band for the configured time."""

    sensor_id: Identifier
    t_s: TimeS = Field(description="time of the last scan with a leave-one-out")
    references: list[Identifier] = Field(
        default_factory=list, max_length=1000, description="the references of that scan"
    )
    window_scans: Count = Field(description="scans the figures are taken over (at most)")
    samples: Count = Field(description="leave-one-out residuals in the window")
    dof: Annotated[int, Field(ge=2, le=3)] = Field(description="channels per residual")
    rmse_range_m: float = Field(ge=0.0, description="RMSE of the residuals in range, m")
    rmse_bearing_rad: float = Field(ge=0.0, description="RMSE in bearing, rad")
    rmse_elevation_rad: float | None = Field(default=None, ge=0.0, description="3-D radars only")
    rmse_position_m: float = Field(
        ge=0.0, description="RMSE in position: range and range times the angles, m"
    )
    nees: float = Field(ge=0.0, description="mean NEES of the residuals")
    nees_low: float = Field(ge=0.0, description="the 95 % band's lower end")
    nees_high: float = Field(ge=0.0, description="the 95 % band's upper end")
    alarm: bool = Field(description="NEES out of its band for the configured time")
    reason: str | None = Field(
        default=None, max_length=500, description="why the alarm is raised (none without one)"
    )

    @model_validator(mode="after")
    def _reason_iff_alarm(self) -> Quality:
        if self.alarm != (self.reason is not None):
            raise ValueError("a reason is given exactly when the alarm is raised")
        return self


AlphaSource = Literal["configured", "initial", "fitted"]


class Alpha(BaseModel):
    """α of eq. (1), ρ = exp(-α·d), per channel, as the correction uses it: `configured` (fixed
    by the configuration), `initial` (to be fitted: the configured start, until enough pairs of
    references are in) or `fitted` (the online fit over `pairs` pairs, with its sd)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    source: AlphaSource
    range_per_m: float | None = Field(ge=0.0, description="none: ρ is fixed instead")
    bearing_per_m: float | None = Field(ge=0.0)
    elevation_per_m: float | None = Field(default=None, ge=0.0, description="3-D radars only")
    sd_range_per_m: float | None = Field(default=None, ge=0.0, description="`fitted` only")
    sd_bearing_per_m: float | None = Field(default=None, ge=0.0)
    sd_elevation_per_m: float | None = Field(default=None, ge=0.0)
    pairs: Count = Field(default=0, description="pairs of references the fit has taken")


class AltitudeOffset(BaseModel):
    """A sensor's Mode C against its references' GPS heights (`services.core.altitude`): a
    report H_p (m) is at the geopotential height (1 + slope)·H_p + offset_m above mean sea
    level, the geometric g(z) = R·z/(R - z) (R = 6 356 766 m), in the common frame less the map
    origin's height; offset_m holds QNH and the geoid, slope the air's temperature off the
    standard's (10 K: 0.035) and QNH's part."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    offset_m: float
    slope: float
    covariance: Matrix2 = Field(description="of (offset_m, slope): [[m², m], [m, 1]]")
    samples: Count = Field(description="reference samples (a GPS height and a Mode C) taken")
    t_s: TimeS | None = Field(description="the time of the latest; none: the prior (a QNH given)")


class BiasState(Message):
    """A sensor's calibration state: the systematic error estimate δ̄₁, eq. (5)."""

    sensor_id: Identifier
    calibrator: str = Field(description="the calibrator's kind, e.g. `cumulative`, `bias_model`")
    reference_target_id: Identifier | None = None
    range_m: float = Field(
        description="the range offset δ̄₁ in the radar's plots, m; 0 before a sample"
    )
    bearing_rad: float = Field(
        description="the bearing offset δ̄₁, rad, counter-clockwise from east"
    )
    variance_range_m2: float | None = Field(ge=0.0, description="none before the first sample")
    variance_bearing_rad2: float | None = Field(ge=0.0, description="none before the first sample")
    elevation_rad: float | None = Field(default=None, description="3-D radars only")
    variance_elevation_rad2: float | None = Field(default=None, ge=0.0)
    samples: Count = Field(description="reference samples the estimate has taken")
    last_update_t_s: TimeS | None = Field(
        default=None, description="t_s of the last scan it calibrated on"
    )
    counters: dict[str, Count] = Field(default_factory=dict, description="service counters")
    stale: bool = Field(default=False, description="no plot from the sensor for a while")
    last_plot_recv_s: TimeS | None = Field(
        default=None, description="receive time of its last plot"
    )
    azimuth_convention: AzimuthConventionName = Field(
        default="east_ccw_rad",
        description=(
            "the sensor's own azimuth convention (as its operator configured the feed); the"
            " bus's, and bearing_rad's, is east_ccw_rad"
        ),
    )
    azimuth_offset: float = Field(
        default=0.0,
        description=(
            "bearing_rad in azimuth_convention: the sign flipped for a clockwise convention, in"
            " degrees for a _deg one"
        ),
    )
    sigma_azimuth_offset: float | None = Field(
        default=None, ge=0.0, description="1σ of azimuth_offset, its unit; none before a sample"
    )
    parameters: dict[str, BiasParameter] | None = Field(
        default=None,
        description=(
            "a declared bias vector (calibrator `bias_model`): range_offset_m, "
            "bearing_offset_rad, range_gain, time_offset_s"
        ),
    )
    references: list[Identifier] = Field(
        default_factory=list, max_length=1000, description="the references the last scan used"
    )
    dropped: dict[Identifier, Annotated[str, Field(max_length=500)]] = Field(
        default_factory=dict,
        description="configured references the last scan did not use, and why",
    )
    noise: dict[Identifier, Annotated[str, Field(max_length=500)]] = Field(
        default_factory=dict,
        description=(
            "references whose errors scatter beyond (or well within) their declared sigmas,"
            " and by how much: a declared sigma_range_m, sigma_bearing_rad or GPS sigma_m wrong"
        ),
    )
    alpha: Alpha | None = Field(default=None, description="α of eq. (1) in use; none: ρ fixed")
    quality: Quality | None = Field(
        default=None, description="the leave-one-out accuracy; none before a scan with two"
    )
    altitude: AltitudeOffset | None = Field(
        default=None,
        description="the references' GPS heights against their Mode C; none before one has both",
    )


class Rejection(Message):
    """A message a service refused, and why."""

    service: Identifier
    key: str = Field(max_length=1000, description="the key expression the message came on")
    reason: Annotated[str, StringConstraints(pattern=r"^[a-z][a-z0-9_]{0,63}$")] = Field(
        description=(
            "machine-readable reason, e.g. `invalid_json`, `wrong_type`, `out_of_range`, `schema`"
            " (a rule across fields); the README's Reliability section lists them"
        )
    )
    detail: str = Field(max_length=2000, description="human-readable explanation")
    payload_prefix: str = Field(max_length=1024, description="start of the payload, decoded")
    payload_bytes: Count
    t_s: TimeS = Field(description="receive time on the service's clock")
    suppressed: Count = Field(
        default=0,
        description="rejections of the same key and reason not published since the previous one",
    )


class RadarScan(Message):
    """Every plot of one scan of one sensor in one message: the batched form of RadarPlot, on
    `radar_scan/{sensor_id}`. Every plot's sensor_id and scan are the scan's (else that plot is
    refused, `schema`), and its plot ids unique (a repeat: `duplicate`); a plot that fails is
    refused alone, the others go on."""

    sensor_id: Identifier
    scan: Count
    plots: list[RadarPlot] = Field(max_length=10_000)

    @model_validator(mode="after")
    def _one_scan(self) -> RadarScan:
        wrong = [
            p.plot_id for p in self.plots if (p.sensor_id, p.scan) != (self.sensor_id, self.scan)
        ]
        if wrong:
            raise ValueError(
                f"plots {wrong[:5]} are not of sensor {self.sensor_id} scan {self.scan}"
            )
        ids = [p.plot_id for p in self.plots]
        if len(set(ids)) != len(ids):
            raise ValueError("plot ids repeat within the scan")
        return self


class CorrectedScan(Message):
    """The corrected plots of one scan of one sensor: the batched form of CorrectedPlot, on
    `corrected_scan/{sensor_id}`. A scan's plots may come in more than one message (those
    corrected at different times): join them by sensor_id, scan and plot_id."""

    sensor_id: Identifier
    scan: Count
    plots: list[CorrectedPlot] = Field(max_length=10_000)


# Loss: what a service will never see, announced ------------------------------------------------
LossCause = Literal["unrecovered", "shed", "scans_skipped"]


class Loss(Message):
    """Samples or scans a service lost for good, announced on `missed/{service}` when found.

    `unrecovered`: a gap in a publisher's samples that zenoh's recovery could not fill (`source`
    is that publisher); `shed`: samples the service's inbox gave up because their key sent more
    than its share; `scans_skipped`: scan numbers `first_scan`..`last_scan` of a sensor that never
    reached the correction (a gap in a feed's scan numbers, or scans sent while the correction
    was down), `key` the sensor's feed key.
    """

    service: Identifier
    instance: str = Field(max_length=200, description="the service instance")
    cause: LossCause
    key: str = Field(
        max_length=1000,
        description="the key the samples were on (the subscription's key expression if unknown)",
    )
    samples: Count = Field(description="samples lost (`scans_skipped`: scans)")
    first_scan: Count | None = Field(default=None, description="`scans_skipped`: the first")
    last_scan: Count | None = Field(default=None, description="`scans_skipped`: the last")
    source: str | None = Field(
        default=None, max_length=200, description="`unrecovered`: the publisher's zenoh id"
    )
    t_s: TimeS = Field(description="when the service found the loss, on its clock")


MESSAGES: tuple[type[Message], ...] = (
    RadarPlot,
    RadarScan,
    GpsFix,
    TruthState,
    CorrectedPlot,
    CorrectedScan,
    TrackState,
    BiasState,
    Quality,
    Rejection,
    Loss,
)
