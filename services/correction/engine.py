"""The correction service's logic, without IO: messages in, corrected plots out.

One `SensorState` per sensor (the core's), a bounded GPS history per reference target, and the
scans still open. For each sensor's scan:

1. Find the reference's plot: by target_id when the feed labels its plots (at once), otherwise, when
   the scan is complete, by gating the scan's plots against the reference's GPS position at the
   plot time, with the radar covariance plus the bias estimate's, or the configured bias prior
   before the first calibration (chi-square; a second plot in the gate that is not clearly
   farther makes it ambiguous, so clutter never enters the calibration).
2. Register the GPS to the reference plot's time (`registration`), then the core's `calibrate`.
3. Every other plot of the scan, pending or arriving later, goes through the core's `apply`.

Without a usable reference the scan's plots go out `bias_only` (or `uncorrected` before any
calibration) with the reason; so does a scan whose reference error steps outside the chi-square
gate around the recent samples' level, once `trust_after` samples are in (a GPS jump is not
trusted; a slow drift is tracked). A
scan is complete when a plot of a scan `reorder_scans` + 1 later arrives (plots of a scan that
arrive after later scans began, within that window, are corrected as if in order), or at once
for a `RadarScan`; none of its plots waits longer than `max_wait_s` (on the service's clock)
for its reference. Scans are calibrated in order. A plot for a scan already closed is refused as
late, a repeated one as a duplicate; scan numbers skipped between two closed scans are counted
(`scans_skipped`). A sensor without plots for `stale_after_s` is stale; its state is kept. The
state worth keeping across a restart goes in and out through `export_state` and `import_state`.

What enters is plausible first (`plausibility`): a plot's time and scan number against its
radar's recent plots, a fix's time and the speed it implies against its reference's recent
fixes, and no fix at a radar site; only what is accepted enters the state and its snapshot. A
scan whose calibration or correction raises is contained: its plots go out with the reason, the
plot that caused it is rejected (`rejected`, for the service to answer), and later scans flow.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import TypeAdapter

from schemas.codec import Refused
from schemas.messages import (
    BiasParameter,
    BiasState,
    CorrectedPlot,
    GpsFix,
    RadarPlot,
    RadarScan,
)
from services.core.association import clearly_nearest, gate_threshold, mahalanobis2
from services.core.calibration import ExponentialForgetting, ForgettingState
from services.core.correction import (
    Correction,
    ScanCalibration,
    SensorState,
    TransferConfig,
    apply,
    at_reference,
    calibrate,
    initial_state,
)
from services.core.frames import (
    ORIGIN,
    AzimuthConvention,
    Frame,
    Site,
    geodetic_to_ecef,
    offset_from_bearing,
)
from services.core.geometry import diagonal_covariance, per_channel
from services.core.reference import Reference, polar_rate, reference_error
from services.core.registration import Added, Fix, GpsHistory, Registered, Verdict
from services.core.transfer import wrap_channels
from services.correction.plausibility import UNBOUNDED, Bounds, Sample, Source


def _plain(state: Any) -> dict[str, Any]:
    """A calibrator state (a frozen dataclass of arrays and a count) as JSON-able data."""
    return {
        f.name: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v)
        for f in dataclasses.fields(state)
        for v in [getattr(state, f.name)]
    }


def _from_plain(cls: type, data: dict[str, Any]) -> Any:
    def array(v: list[Any]) -> np.ndarray:
        a = np.asarray(v)
        return a if a.dtype == np.bool_ else a.astype(np.float64)

    return cls(**{k: (array(v) if isinstance(v, list) else v) for k, v in data.items()})


def summary(reasons: list[str], most: int = 3) -> str:
    """Reasons joined, the first `most` of them and a count of the rest (a reason stays short)."""
    head = "; ".join(reasons[:most])
    return head + (f"; and {len(reasons) - most} more" if len(reasons) > most else "")


@dataclass(frozen=True)
class EngineConfig:
    """What the correction needs to know. Its defaults live in one place, `CorrectionSettings`
    (which documents every field and builds this with `engine_config`)."""

    references: tuple[str, ...]
    transfer: TransferConfig
    sites: dict[str, Site]
    gate_probability: float
    gate_prior_sigma: tuple[float, float]
    gate_margin: float
    trust_gate_probability: float
    trust_memory: float
    max_gps_age_s: float
    max_wait_s: float
    gps_history: int
    trust_after: int
    stale_after_s: float
    reorder_scans: int
    max_sensors: int = 10_000
    ground_range: frozenset[str] = frozenset()  # 2-D sensors whose range is not slant range
    default_altitude_m: float = 0.0  # the reference's height when its GPS fix has none
    sigma_default_altitude_m: float = 0.0
    azimuth: dict[str, AzimuthConvention] = field(default_factory=dict)  # sensor -> its own
    plausibility: Bounds = UNBOUNDED
    min_site_range_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.references:
            raise ValueError("name at least one reference target")
        if self.max_gps_age_s <= 0 or self.max_wait_s < 0:
            raise ValueError("max GPS age and max wait must be positive")
        for p in (self.gate_probability, self.trust_gate_probability):
            gate_threshold(p, 2)  # a probability in (0, 1)
        if self.gate_margin <= 0 or min(self.gate_prior_sigma) < 0:
            raise ValueError("the gate's margin must be > 0 and its prior sigmas >= 0")

    def site(self, sensor_id: str) -> Site:
        return self.sites.get(sensor_id, ORIGIN)

    def convention(self, sensor_id: str) -> AzimuthConvention:
        return self.azimuth.get(sensor_id, AzimuthConvention.EAST_CCW_RAD)


@dataclass
class OpenScan:
    scan: int
    opened_at: float
    pending: list[RadarPlot] = field(default_factory=list)
    seen: set[int] = field(default_factory=set)
    reference: RadarPlot | None = None
    labelled: bool = False
    complete: bool = False
    calibration: ScanCalibration | None = None
    reference_id: str | None = None


@dataclass(frozen=True)
class Trust:
    """The trust gate's verdict on a reference sample: why it is not used (None: it is), the
    level of the innovations with it taken in, and the estimate δ̄ its innovation was taken from."""

    reason: str | None
    level: ForgettingState
    estimate: np.ndarray

    def after(self, calibration: ScanCalibration) -> ForgettingState:
        """The level once the sample is used: shifted by what the update moved the estimate at
        this geometry, so that it stays the level of the innovations against the estimate in
        use (a parameter switched on moves the estimate at once; the level moves with it)."""
        assert calibration.estimate is not None
        shift = calibration.estimate - self.estimate
        return dataclasses.replace(self.level, mean=self.level.mean - shift)


@dataclass
class SensorRecord:
    state: SensorState
    channels: int = 2  # 3 for a radar whose plots carry elevation
    open: dict[int, OpenScan] = field(default_factory=dict)
    last_plot_recv_s: float | None = None
    closed_through: int = -1
    last_reference: str | None = None
    counters: Counter[str] = field(default_factory=Counter)
    trust: ForgettingState | None = None  # the level of the innovations used, for the trust gate
    source: Source = field(default_factory=Source)  # its recent clock and scan counter

    @property
    def next_scan(self) -> int:
        """The service's number for a scan after every scan the sensor has had."""
        return max([self.closed_through, *self.open]) + 1


class CorrectionEngine:
    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.sensors: dict[str, SensorRecord] = {}
        self.gps: dict[str, GpsHistory] = {
            r: GpsHistory(config.gps_history) for r in config.references
        }
        # (sensor, first, last) of scan numbers skipped, for the service to announce and clear
        self.skipped: list[tuple[str, int, int]] = []
        self.gps_sources: dict[str, Source] = {r: Source() for r in config.references}
        # plots refused only when their scan was calibrated (the reference that made it fail)
        self.rejected: list[tuple[RadarPlot, Refused]] = []
        cal = config.transfer.calibrator
        self._trust_level = ExponentialForgetting(1.0 - 1.0 / config.trust_memory)
        # the reference's rates (from its GPS velocity) enter only a time offset's Jacobian
        self._rates = cal.needs_rates

    # inputs ----------------------------------------------------------------------------------
    # `take_*` file a message; `on_tick` calibrates what it can and returns the corrected plots.
    # A service takes everything already queued, then ticks once: each scan's pending plots are
    # then corrected together, in one vectorised `apply`. `on_*` do both, for one message.

    def take_gps(self, fix: GpsFix, now: float) -> None:
        """File a fix of a reference; refused at a radar site, or when its time or the speed it
        implies does not fit the reference's recent fixes (`plausibility`)."""
        history = self.gps.get(fix.target_id)
        if history is None:
            raise Refused("not_a_reference", f"GPS of {fix.target_id}, not a configured reference")
        if fix.geodetic:
            assert fix.lat_deg is not None
            assert fix.lon_deg is not None
            assert fix.alt_m is not None
            x, y, z = geodetic_to_ecef(fix.lat_deg, fix.lon_deg, fix.alt_m).tolist()
            frame = Frame.ECEF
        else:
            assert fix.x_m is not None
            assert fix.y_m is not None
            x, y, z = fix.x_m, fix.y_m, float("nan") if fix.z_m is None else fix.z_m
            frame = Frame.LOCAL
        first = next(iter(history), None)
        if first is not None and first.frame is not frame:
            raise Refused("frame_mismatch", f"a fix in frame {frame}, after fixes in {first.frame}")
        near = self._at_site(np.array([x, y, z]), frame, self._sites_in_use())
        if near is not None:
            raise Refused("at_site", f"GPS fix of {fix.target_id} {near}")
        source = self.gps_sources[fix.target_id]
        admission = source.admit(Sample(fix.t_s, now, None, (x, y, z), fix.sigma_m), self._bounds)
        added = history.add(Fix(fix.t_s, x, y, fix.sigma_m, z, fix.sigma_z_m, frame))
        if added is Added.DUPLICATE:
            raise Refused("duplicate", f"GPS fix of {fix.target_id} at {fix.t_s} s again")
        if added is Added.TOO_OLD:
            raise Refused("out_of_order", f"GPS fix at {fix.t_s} s is older than the history kept")
        source.commit(admission)
        if admission.index != 0 and len(source.epochs) > 1:
            # The reference switched epochs (a confirmed clock change or relocation, or back
            # from one): the fixes that do not fit this one are the other's, and no plot of
            # this one may be registered to them.
            epoch, kept = source.epochs[0], GpsHistory(self.config.gps_history)
            for f in history:
                s = Sample(f.t_s, epoch.recv_s, None, (f.x_m, f.y_m, f.z_m), f.sigma_m)
                if epoch.misfit(s, self._bounds) is None:
                    kept.add(f)
            self.gps[fix.target_id] = kept

    def take_scan(self, scan: RadarScan, now: float) -> list[tuple[RadarPlot, Refused]]:
        """File a whole scan (complete by definition); returns the plots refused one by one."""
        refused = []
        filed = set()
        for plot in scan.plots:
            try:
                filed.add(self.take_plot(plot, now))
            except Refused as exc:
                refused.append((plot, exc))
        rec = self.sensors.get(scan.sensor_id)
        for k in filed:
            if rec is not None and k in rec.open:
                rec.open[k].complete = True
        return refused

    def on_gps(self, fix: GpsFix, now: float) -> list[CorrectedPlot]:
        self.take_gps(fix, now)
        return self.on_tick(now)

    def on_plot(self, plot: RadarPlot, now: float) -> list[CorrectedPlot]:
        self.take_plot(plot, now)
        return self.on_tick(now)

    def on_scan(
        self, scan: RadarScan, now: float
    ) -> tuple[list[CorrectedPlot], list[tuple[RadarPlot, Refused]]]:
        refused = self.take_scan(scan, now)
        return self.on_tick(now), refused

    def on_tick(self, now: float) -> list[CorrectedPlot]:
        out: list[CorrectedPlot] = []
        for sensor_id, rec in self.sensors.items():
            if rec.open:
                out += self._advance(rec, sensor_id, now)
        return out

    def take_plot(self, plot: RadarPlot, now: float) -> int:
        """File one plot in its open scan (a later scan completes the earlier ones); refused when
        its time or scan number does not fit the sensor's recent plots (`plausibility`).
        Returns the service's number of its scan (the plot's own, unless the radar's counter
        was reset or jumped)."""
        rec = self._sensor(plot.sensor_id, 2 if plot.elevation_rad is None else 3)
        admission = rec.source.admit(Sample(plot.t_s, now, plot.scan), self._bounds, rec.next_scan)
        k = rec.source.scan_of(admission)
        if k <= rec.closed_through:
            raise Refused(
                "late",
                f"scan {plot.scan} of {plot.sensor_id} is closed (through {rec.closed_through})",
            )
        scan = rec.open.get(k)
        if scan is not None and plot.plot_id in scan.seen:
            raise Refused(
                "duplicate", f"plot {plot.plot_id} of scan {plot.scan} of {plot.sensor_id} again"
            )
        rec.source.commit(admission)
        for j, open_scan in rec.open.items():
            if j < k - self.config.reorder_scans:
                open_scan.complete = True
        if scan is None:
            scan = rec.open[k] = OpenScan(k, opened_at=now)
        scan.seen.add(plot.plot_id)
        rec.counters["plots"] += 1
        rec.last_plot_recv_s = now
        scan.labelled |= plot.target_id is not None
        is_reference = plot.target_id in self.config.references
        if is_reference and scan.reference is None and scan.calibration is None:
            scan.reference = plot
        else:
            scan.pending.append(plot)
        return k

    def idle(self) -> bool:
        """No plot is waiting for its reference."""
        return not any(
            s.pending or (s.reference is not None and s.calibration is None)
            for r in self.sensors.values()
            for s in r.open.values()
        )

    # snapshots: the state worth keeping across a restart, as plain data ---------------------
    def export_state(self) -> dict[str, Any]:
        """Each sensor's calibration, last update, closed scans, reference and counters, and the
        GPS histories; scans still open are not kept (a graceful stop flushes them first)."""
        cal = self.config.transfer.calibrator
        return {
            "format": 1,
            "calibrator": cal.kind,
            "references": list(self.config.references),
            "sensors": {
                sid: {
                    "calibration": _plain(rec.state.calibration),
                    "last_update_s": rec.state.last_update_s,
                    "channels": rec.channels,
                    "closed_through": max([rec.closed_through, *rec.open]),
                    "last_reference": rec.last_reference,
                    "counters": dict(rec.counters),
                    "trust": None if rec.trust is None else _plain(rec.trust),
                    "epochs": rec.source.export(),
                }
                for sid, rec in self.sensors.items()
            },
            "gps": {ref: [dataclasses.asdict(f) for f in h] for ref, h in self.gps.items()},
            "gps_epochs": {ref: source.export() for ref, source in self.gps_sources.items()},
        }

    def import_state(self, doc: dict[str, Any]) -> None:
        """Restore what `export_state` gave; refuse a snapshot of another configuration."""
        cal = self.config.transfer.calibrator
        if doc.get("format") != 1 or doc.get("calibrator") != cal.kind:
            raise ValueError(f"snapshot of calibrator {doc.get('calibrator')!r}, not {cal.kind!r}")
        if sorted(doc.get("references", [])) != sorted(self.config.references):
            got, wanted = doc.get("references"), list(self.config.references)
            raise ValueError(f"snapshot of references {got}, not {wanted}")
        template = type(cal.init((2,)))
        for sid, s in doc["sensors"].items():
            state = SensorState(_from_plain(template, s["calibration"]), s["last_update_s"])
            rec = SensorRecord(
                state,
                channels=s["channels"],
                closed_through=s["closed_through"],
                last_reference=s["last_reference"],
                source=Source.restore(s.get("epochs", [])),
            )
            rec.counters.update(s["counters"])
            if s.get("trust") is not None:
                rec.trust = _from_plain(ForgettingState, s["trust"])
            self.sensors[sid] = rec
        for ref, fixes in doc["gps"].items():
            history = self.gps.setdefault(ref, GpsHistory(self.config.gps_history))
            for f in fixes:
                history.add(Fix(**{**f, "frame": Frame(f["frame"])}))
        for ref, epochs in doc.get("gps_epochs", {}).items():
            self.gps_sources[ref] = Source.restore(epochs)

    # state for the queryable -----------------------------------------------------------------
    def stale(self, sensor_id: str, now: float) -> bool:
        """No plot of the sensor for `stale_after_s` (its state is kept all the same)."""
        last = self.sensors[sensor_id].last_plot_recv_s
        return last is None or now - last > self.config.stale_after_s

    def bias_state(self, sensor_id: str, now: float | None = None) -> BiasState:
        rec = self.sensors[sensor_id]
        cal = self.config.transfer.calibrator
        est, var = cal.offsets(rec.state.calibration)
        known = cal.count(rec.state.calibration) > 0
        parameters = {
            name: BiasParameter(value=p.value, variance=p.variance, observable=p.observable)
            for name, p in cal.parameters_state(rec.state.calibration).items()
        } or None
        convention = self.config.convention(sensor_id)
        return BiasState(
            sensor_id=sensor_id,
            calibrator=cal.kind,
            azimuth_convention=convention.value,
            azimuth_offset=float(offset_from_bearing(est[1], convention)),
            sigma_azimuth_offset=(
                float(abs(offset_from_bearing(np.sqrt(var[1]), convention))) if known else None
            ),
            reference_target_id=rec.last_reference,
            range_m=float(est[0]),
            bearing_rad=float(est[1]),
            variance_range_m2=float(var[0]) if known else None,
            variance_bearing_rad2=float(var[1]) if known else None,
            elevation_rad=float(est[2]) if rec.channels == 3 and len(est) > 2 else None,
            variance_elevation_rad2=(
                float(var[2]) if known and rec.channels == 3 and len(var) > 2 else None
            ),
            samples=cal.count(rec.state.calibration),
            last_update_t_s=rec.state.last_update_s,
            counters=dict(rec.counters),
            stale=now is not None and self.stale(sensor_id, now),
            last_plot_recv_s=rec.last_plot_recv_s,
            parameters=parameters,
        )

    # the scan machine ------------------------------------------------------------------------
    def _sensor(self, sensor_id: str, channels: int) -> SensorRecord:
        rec = self.sensors.get(sensor_id)
        if rec is None:
            if len(self.sensors) >= self.config.max_sensors:
                raise Refused("too_many_sensors", f"already {len(self.sensors)} sensors")
            state = initial_state(self.config.transfer, channels=channels)
            rec = self.sensors[sensor_id] = SensorRecord(state, channels)
        elif rec.channels != channels:
            kind = {2: "2-D", 3: "3-D"}
            raise Refused(
                "dimension_mismatch",
                f"a {kind[channels]} plot of {sensor_id}, a {kind[rec.channels]} radar",
            )
        return rec

    @property
    def _bounds(self) -> Bounds:
        return self.config.plausibility

    def _sites_in_use(self) -> list[tuple[str, Site]]:
        """The configured sites, and the origin while some radar has none (or none is given)."""
        sites = list(self.config.sites.items())
        if not sites or any(s not in self.config.sites for s in self.sensors):
            sites.append(("a radar at the origin", ORIGIN))
        return sites

    def _at_site(
        self, position_m: np.ndarray, frame: Frame, sites: list[tuple[str, Site]]
    ) -> str | None:
        """Where a position (x, y, z; z NaN if unknown) in `frame` lies within
        `min_site_range_m` of one of the sites (a receiver's fix at (0, 0) or at the antenna:
        no reference error can be had there), or None. Sites not given in that frame are
        skipped."""
        for name, site in sites:
            try:
                p = site.local(position_m, frame)
            except ValueError:
                continue
            r = float(np.hypot(p[0], p[1]) if np.isnan(p[2]) else np.linalg.norm(p))
            if r < self.config.min_site_range_m:
                return f"{r:.1f} m from {name} (within {self.config.min_site_range_m:g} m)"
        return None

    def _advance(self, rec: SensorRecord, sensor_id: str, now: float) -> list[CorrectedPlot]:
        """Calibrate and flush open scans in order; stop at the first that must still wait.
        A scan that fails (any exception: a bug, an input no check foresaw) is contained: its
        plots go out with the reason, or are rejected, and it is closed, so later scans flow.
        Scans time out and close in order: a scan number ahead of the others (forged, or a plot
        early) never closes before them, which would make their plots late."""
        out: list[CorrectedPlot] = []
        earlier_open = False
        for k in sorted(rec.open):
            scan = rec.open[k]
            timed_out = not earlier_open and now - scan.opened_at >= self.config.max_wait_s
            try:
                if scan.calibration is None and not self._try_calibrate(
                    rec, sensor_id, scan, timed_out
                ):
                    break
                out += self._emit(rec, sensor_id, scan, scan.pending)
            except Exception as exc:
                out += self._contain(rec, sensor_id, scan, exc)
                timed_out = True
            scan.pending = []
            earlier_open |= not (scan.complete or timed_out)
            if not earlier_open:
                del rec.open[k]
                if rec.closed_through >= 0 and k > rec.closed_through + 1:
                    # Scan numbers never seen: lost in transit (e.g. beyond the publishers'
                    # history across a restart), or scans without a plot. Reported, never silent.
                    rec.counters["scans_skipped"] += k - rec.closed_through - 1
                    self.skipped.append((sensor_id, rec.closed_through + 1, k - 1))
                rec.closed_through = k
        return out

    def _contain(
        self, rec: SensorRecord, sensor_id: str, scan: OpenScan, exc: Exception
    ) -> list[CorrectedPlot]:
        """A scan whose calibration or correction raised: counted; its plots go out
        `bias_only` (or `uncorrected`) with the reason, its reference plot is rejected, and if
        even that fails, every plot of it is rejected."""
        rec.counters["internal_error"] += 1
        reason = f"internal error in scan {scan.scan}: {exc!r}"[:400]
        refusal = Refused("internal_error", reason)
        if scan.reference is not None and scan.calibration is None:
            self.rejected.append((scan.reference, refusal))
        try:
            if scan.calibration is None:
                rec.state, scan.calibration = calibrate(
                    rec.state, None, 0.0, self.config.transfer, reason
                )
            return self._emit(rec, sensor_id, scan, scan.pending)
        except Exception:
            self.rejected += [(p, refusal) for p in scan.pending]
            return []

    def _try_calibrate(
        self, rec: SensorRecord, sensor_id: str, scan: OpenScan, timed_out: bool
    ) -> bool:
        """Set the scan's calibration, or return False if it should wait for more data."""
        done = scan.complete or timed_out
        if scan.reference is not None:
            ref_plot: RadarPlot | None = scan.reference
            reg = self._register(scan.reference)
            if reg.verdict is Verdict.WAIT and not timed_out:
                return False
            reason = f"reference {scan.reference.target_id}: {reg.detail}"
        elif scan.labelled:
            if not done:
                return False
            ref_plot, reg = None, Registered(Verdict.NONE)
            reason = summary(
                [f"no plot of reference {r} in scan {scan.scan}" for r in self.config.references]
            )
        else:
            if not done:
                return False
            found = self._gate(rec, sensor_id, scan, timed_out)
            if found is None:
                return False
            ref_plot, reg, reason = found
        reference = None
        near = None
        if ref_plot is not None and reg.verdict is Verdict.OK:
            assert reg.position_m is not None
            site = [(f"the site of {sensor_id}", self.config.site(sensor_id))]
            near = self._at_site(reg.position_m, reg.frame, site)
        if ref_plot is not None and near is not None:  # defended at intake too (`take_gps`)
            reason = f"reference {ref_plot.target_id}: GPS {near}"
            self.rejected.append((ref_plot, Refused("at_site", reason)))
        elif ref_plot is not None and reg.verdict is Verdict.OK:
            built = self._reference(sensor_id, rec.channels, ref_plot, reg)
            if isinstance(built, str):
                reason = f"reference {ref_plot.target_id}: {built}"
            else:
                reference = built
        if ref_plot is not None and reference is not None:
            trust = self._outside_gate(rec, reference, ref_plot.t_s)
            if trust.reason is not None:
                rec.counters["reference_untrusted"] += 1
                rec.state, scan.calibration = calibrate(
                    rec.state, None, 0.0, self.config.transfer, trust.reason
                )
                return True
            try:
                rec.state, scan.calibration = calibrate(
                    rec.state, reference, ref_plot.t_s, self.config.transfer
                )
            except ValueError as exc:  # a reference earlier than the last calibration
                rec.state, scan.calibration = calibrate(
                    rec.state, None, ref_plot.t_s, self.config.transfer, str(exc)
                )
            else:
                scan.reference_id = rec.last_reference = ref_plot.target_id
                rec.counters["references"] += 1
                rec.trust = trust.after(scan.calibration)
        else:
            rec.state, scan.calibration = calibrate(
                rec.state, None, 0.0, self.config.transfer, reason
            )
        return True

    def _outside_gate(self, rec: SensorRecord, reference: Reference, t_s: float) -> Trust:
        """Whether a reference sample is trusted, or why not (a GPS jump, a wrong label).

        The sample's innovation ν = δ - δ̄ (the estimate before the update, at this plot's
        geometry, of variance var v + var δ̄) is compared with the level m of the innovations of
        the samples used lately: their mean with exponential forgetting over `trust_memory`
        samples, of variance var m. Whatever bias the calibrator leaves unmodelled (a gain, a
        clock offset: a drift d(t)) moves ν slowly, and m follows it; a GPS jump is a step of
        many σ between consecutive samples. So the gate is

            d² = Σ (ν - m)² / (var v + var δ̄ + var m + q·Δt) <= γ

        with q·Δt the calibrator's own process noise since its last sample, γ the chi-square
        quantile of `trust_gate_probability`. A sample used shifts m by what its update moved δ̄
        (`Trust.after`); a sample not used leaves m as it was, so a jump that persists stays out.
        The gate applies once `trust_after` samples are in."""
        est, est_var = at_reference(
            self.config.transfer, rec.state.calibration, reference.z, reference.rate
        )
        delta, var_v = reference_error(reference)
        innovation, var = wrap_channels(delta - est), var_v + est_var
        level = rec.trust or self._trust_level.init((rec.channels,))
        cal = self.config.transfer.calibrator
        if cal.count(rec.state.calibration) == 0:  # no estimate yet: no innovation
            return Trust(None, level, est)
        taken = Trust(None, self._trust_level.update(level, innovation, var, 0.0)[0], est)
        if cal.count(rec.state.calibration) < self.config.trust_after or rec.trust is None:
            return taken
        m, var_m = self._trust_level.estimate(level)
        last = rec.state.last_update_s
        drift = cal.process_variance(0.0 if last is None else max(t_s - last, 0.0), rec.channels)
        d2 = float(np.sum(np.square(innovation - m) / (var + var_m + drift)))
        gate = gate_threshold(self.config.trust_gate_probability, rec.channels)
        if d2 <= gate:
            return taken
        reason = f"reference error {d2:.1f} > {gate:.1f} (d2) off its recent level: GPS jump?"
        return Trust(f"{reason} not used", level, est)

    def _register(self, plot: RadarPlot) -> Registered:
        assert plot.target_id is not None
        return self.gps[plot.target_id].at(plot.t_s, self.config.max_gps_age_s, self._rates)

    def _reference(
        self, sensor_id: str, channels: int, plot: RadarPlot, reg: Registered
    ) -> Reference | str:
        """The reference's plot and its registered GPS fix in the radar's own east-north-up
        frame (site subtracted, or the geodetic fix converted), or why that cannot be.

        A 3-D radar, and a 2-D one whose range is slant range (unless in `ground_range`), get
        the fix's 3-D position: the reference's slant range then comes from its height against
        the site's. A local fix without a height takes `default_altitude_m` (its sigma
        `sigma_default_altitude_m`, its climb 0); a 3-D radar needs the fix's own."""
        assert reg.position_m is not None
        assert reg.sigma_m is not None
        cfg = self.config
        dims = 2 if channels == 2 and sensor_id in cfg.ground_range else 3
        position, v_mps, sigma_z = reg.position_m, reg.v_mps, reg.sigma_z_m
        if dims == 3 and not np.isfinite(position[2]):
            if channels == 3:
                return "a 3-D radar needs GPS fixes with a height (z_m or alt_m)"
            position = np.array([position[0], position[1], cfg.default_altitude_m])
            v_mps = None if v_mps is None else np.array([v_mps[0], v_mps[1], 0.0])
            sigma_z = cfg.sigma_default_altitude_m
        site = cfg.site(sensor_id)
        try:
            p = site.local(position, reg.frame)[:dims]
            v = None if v_mps is None else site.local_velocity(v_mps, reg.frame)[:dims]
        except ValueError as exc:
            return str(exc)
        z, sigma = plot_arrays([plot], channels)
        return Reference(
            z=z[0],
            sigma=sigma[0],
            gps_m=p,
            gps_sigma_m=np.asarray(reg.sigma_m),
            rate=None if v is None else polar_rate(p, v)[:channels],
            gps_sigma_z_m=None if sigma_z is None else np.asarray(sigma_z),
        )

    def _gate(
        self, rec: SensorRecord, sensor_id: str, scan: OpenScan, timed_out: bool
    ) -> tuple[RadarPlot | None, Registered, str] | None:
        """The reference among an unlabelled scan's plots; None to wait for GPS.

        Each plot's innovation is its error against the reference's GPS position, less the bias
        estimate δ̄ at its geometry, of variance var v + var δ̄; before the first calibration δ̄ = 0
        with the configured bias prior (`gate_prior_sigma`) as its variance, so that a large bias
        at a radar's first start is found, and the gate narrows as the estimate converges. The
        reference is the plot in the chi-square gate that is clearly the nearest
        (`clearly_nearest`, by `gate_margin`): clutter close beside it makes the scan ambiguous,
        not wrong."""
        plots = scan.pending
        if not plots:
            return None, Registered(Verdict.NONE), f"scan {scan.scan} has no plots to gate"
        cal = self.config.transfer.calibrator
        calibrated = cal.count(rec.state.calibration) > 0
        reasons = []
        for ref_id in self.config.references:
            history, age = self.gps[ref_id], self.config.max_gps_age_s
            regs = [history.at(p.t_s, age, self._rates) for p in plots]
            if any(r.verdict is Verdict.WAIT for r in regs) and not timed_out:
                return None
            ok = [i for i, r in enumerate(regs) if r.verdict is Verdict.OK]
            found = [self._reference(sensor_id, rec.channels, plots[i], regs[i]) for i in ok]
            usable = [(i, f) for i, f in zip(ok, found, strict=True) if isinstance(f, Reference)]
            if not usable:
                detail = next((f for f in found if isinstance(f, str)), regs[0].detail)
                reasons.append(f"reference {ref_id}: {detail}")
                continue
            ok = [i for i, _ in usable]
            candidates = stack_references([f for _, f in usable])
            delta, var_v = reference_error(candidates)
            if calibrated:
                est, est_var = at_reference(
                    self.config.transfer, rec.state.calibration, candidates.z, candidates.rate
                )
            else:
                prior = per_channel(self.config.gate_prior_sigma, rec.channels)
                est, est_var = np.zeros(rec.channels), np.square(prior)
            innovation = wrap_channels(delta - est)
            var = var_v + est_var
            result = clearly_nearest(
                mahalanobis2(innovation, diagonal_covariance(var)),
                gate_threshold(self.config.gate_probability, rec.channels),
                self.config.gate_margin,
            )
            if result.index is not None:
                i = ok[result.index]
                chosen = plots.pop(i)
                scan.reference = chosen.model_copy(update={"target_id": ref_id})
                return scan.reference, regs[i], ""
            what = "ambiguous" if result.in_gate > 1 else "gated out"
            reasons.append(
                f"reference {ref_id} {what}: {result.in_gate} plots in its gate, none clearly"
                " the nearest"
                if result.in_gate > 1
                else f"reference {ref_id} {what}: 0 plots in its gate"
            )
            rec.counters[f"reference_{what.replace(' ', '_')}"] += 1
        return None, Registered(Verdict.NONE), summary(reasons)

    def _emit(
        self, rec: SensorRecord, sensor_id: str, scan: OpenScan, plots: Sequence[RadarPlot]
    ) -> list[CorrectedPlot]:
        if not plots:
            return []
        assert scan.calibration is not None
        z, sigma = plot_arrays(plots, rec.channels)
        corr = apply(scan.calibration, z, sigma, self.config.transfer)
        rec.counters[str(corr.status)] += len(plots)
        return corrected_plots(plots, corr, scan.reference_id or rec.last_reference)


CORRECTED_PLOTS = TypeAdapter(list[CorrectedPlot])


def corrected_plots(
    plots: Sequence[RadarPlot], corr: Correction, reference_id: str | None
) -> list[CorrectedPlot]:
    """The wire messages of a scan's corrections, validated as they are built: the guard against
    a bad number (a list validated in one call is faster than one model at a time, which is
    faster than `model_construct`)."""
    z = corr.z.copy()
    z[:, 0] = np.maximum(z[:, 0], 0.0)
    zl, vl, sl, rl = (
        z.tolist(),
        corr.variance.tolist(),
        corr.systematic.tolist(),
        corr.random.tolist(),
    )
    rhol = corr.rho.tolist()
    tau = float(corr.time_offset_s)
    three = z.shape[-1] == 3
    out: list[dict[str, Any]] = []
    for i, p in enumerate(plots):
        rho = [None if r != r else r for r in rhol[i]]  # NaN: no ρ was used
        v = vl[i]
        extra: dict[str, Any] = {}
        if three:
            covariance: Any = ((v[0], 0.0, 0.0), (0.0, v[1], 0.0), (0.0, 0.0, v[2]))
            extra = {
                "elevation_rad": zl[i][2],
                "systematic_elevation_rad": sl[i][2],
                "random_elevation_rad": rl[i][2],
                "rho_elevation": rho[2],
            }
        else:
            covariance = ((v[0], 0.0), (0.0, v[1]))
        out.append(
            {
                "sensor_id": p.sensor_id,
                "scan": p.scan,
                "plot_id": p.plot_id,
                "t_s": p.t_s - tau,
                "target_id": p.target_id,
                "range_m": zl[i][0],
                "bearing_rad": zl[i][1],
                "covariance": covariance,
                "systematic_range_m": sl[i][0],
                "systematic_bearing_rad": sl[i][1],
                "systematic_time_s": tau,
                "random_range_m": rl[i][0],
                "random_bearing_rad": rl[i][1],
                "rho_range": rho[0],
                "rho_bearing": rho[1],
                "reference_target_id": reference_id,
                "altitude_m": p.altitude_m,
                "status": corr.status.value,
                "reason": corr.reason,
                **extra,
            }
        )
    return CORRECTED_PLOTS.validate_python(out)  # one call for the scan


def plot_arrays(plots: Sequence[RadarPlot], channels: int) -> tuple[np.ndarray, np.ndarray]:
    """z and sigma (N, channels) of plots, built from plain lists (one array each)."""
    z: list[list[Any]]
    sigma: list[list[Any]]
    if channels == 2:
        z = [[p.range_m, p.bearing_rad] for p in plots]
        sigma = [[p.sigma_range_m, p.sigma_bearing_rad] for p in plots]
    else:
        z = [[p.range_m, p.bearing_rad, p.elevation_rad] for p in plots]
        sigma = [[p.sigma_range_m, p.sigma_bearing_rad, p.sigma_elevation_rad] for p in plots]
    return np.array(z, dtype=np.float64), np.array(sigma, dtype=np.float64)


def stack_references(refs: Sequence[Reference]) -> Reference:
    """Candidate references (N of them) as one batch; a missing rate is 0."""
    rate = [np.zeros_like(r.z) if r.rate is None else r.rate for r in refs]
    sigma_z = [r.gps_sigma_m if r.gps_sigma_z_m is None else r.gps_sigma_z_m for r in refs]
    return Reference(
        z=np.array([r.z for r in refs]),
        sigma=np.array([r.sigma for r in refs]),
        gps_m=np.array([r.gps_m for r in refs]),
        gps_sigma_m=np.array([r.gps_sigma_m for r in refs]),
        rate=np.array(rate),
        gps_sigma_z_m=np.array(sigma_z),
    )
