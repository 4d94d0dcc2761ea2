"""The correction service's logic, without IO: messages in, corrected plots out.

The engine only hands each message to the role that owns it, and each scan through them in
turn; what enters is plausible first (`plausibility`), and only what is accepted enters the
state and its snapshot (`snapshot`):

- a fix goes to its reference's GPS history (`gps.GpsIntake`);
- a plot is filed in its radar's open scan (`scans.SensorRecord.file`);
- on a tick, each radar's open scans are settled in order (`SensorRecord.in_order`): the scan's
  reference is found, or the reason there is none (`finding.ReferenceFinder`), the core's
  `calibrate` runs once with it, and every plot of the scan, pending or arriving later, goes
  through the core's `apply_scans` and out as a wire message (`wire`): the pending plots of all
  the scans of a radar settled in one tick together (each scan calibrated from the last first),
  each with its own scan's calibration.

Without a usable reference the scan's plots go out `bias_only` (or `uncorrected` before any
calibration) with the reason; none of them waits for its reference longer than its scan's
time-out (`max_wait_s` after its last plot or its next scan's due time, on the service's clock:
`scans`). A sensor without plots for `stale_after_s` is stale; its state is kept. The table's
cost follows the active sensors (`_sensor`): a tick visits only the sensors with an open scan,
and a sensor never calibrated, with nothing open and no plot for `evict_after_s`, leaves it
(logged, counted), so that a flood of made-up ids passes. A scan whose calibration or correction
raises is contained: its plots go out with the reason, the plot that caused it is rejected
(`rejected`, for the service to answer), and later scans flow.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from errxfer.schemas.codec import Refused
from errxfer.schemas.columns import Columns, RadarScanColumns, concat, of_rows
from errxfer.schemas.messages import (
    BiasState,
    CorrectedPlot,
    GpsFix,
    Quality,
    RadarPlot,
    RadarScan,
)
from errxfer.services.core import quality
from errxfer.services.core.altitude import (
    AltitudeModel,
    AltitudeState,
    altitude_prior,
    altitude_update,
)
from errxfer.services.core.association import gate_threshold
from errxfer.services.core.correction import (
    Correction,
    ScanCalibration,
    TransferConfig,
    apply_scans,
    at_reference,
    calibrate,
    initial_state,
    leave_one_out,
)
from errxfer.services.core.frames import ORIGIN, AzimuthConvention, Frame, Site, ecef_to_geodetic
from errxfer.services.core.plausibility import UNBOUNDED, Bounds
from errxfer.services.core.quality import QualityConfig
from errxfer.services.core.registration import Verdict
from errxfer.services.core.spatial import (
    alpha_estimate,
    alpha_fit_init,
    alpha_fit_update,
    pair_samples,
)
from errxfer.services.correction import wire
from errxfer.services.correction.finding import Found, ReferenceFinder, Used
from errxfer.services.correction.gps import GpsIntake
from errxfer.services.correction.scans import OpenScan, Plots, SensorRecord

log = logging.getLogger(__name__)


@dataclass
class Queued:
    """A calibrated scan's pending plots, to be corrected with the others of its radar's pass
    (`CorrectionEngine._emit`): the references its rows name, and its part of the output."""

    scan: OpenScan
    plots: Plots
    reference_ids: tuple[str | None, ...]
    out: list[Columns]
    # the radar's Mode C offset after the scan's update, and its model (`CorrectionEngine.altitude`)
    altitude: tuple[AltitudeState, AltitudeModel] | None = None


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
    evict_after_s: float = 60.0  # a sensor never calibrated, idle this long, leaves the table
    ground_range: frozenset[str] = frozenset()  # 2-D sensors whose range is not slant range
    default_altitude_m: float = 0.0  # the reference's height when its GPS fix has none
    sigma_default_altitude_m: float = 0.0
    azimuth: dict[str, AzimuthConvention] = field(default_factory=dict)  # sensor -> its own
    lever_arm_m: dict[str, float] = field(default_factory=dict)  # reference -> antenna ahead, m
    plausibility: Bounds = UNBOUNDED
    min_site_range_m: float = 0.0
    fit_alpha: bool = False  # α of eq. (1) fitted online per sensor (`spatial`)
    auto_references: bool = False  # every target whose GPS arrives is a reference too
    max_references: int = 64
    acquire_scans: int = 3  # an unlabelled reference's first plots: this many must agree
    quality: QualityConfig = field(default_factory=QualityConfig)
    # Mode C corrected by the references' GPS heights (`core.altitude`); None: carried through
    altitude: AltitudeModel | None = field(default_factory=AltitudeModel)

    def __post_init__(self) -> None:
        if not (self.references or self.auto_references):
            raise ValueError("name at least one reference target, or take them as they come")
        if self.max_gps_age_s <= 0 or self.max_wait_s < 0:
            raise ValueError("max GPS age and max wait must be positive")
        for p in (self.gate_probability, self.trust_gate_probability):
            gate_threshold(p, 2)  # a probability in (0, 1)
        if self.acquire_scans < 1:
            raise ValueError(f"acquire_scans must be >= 1, got {self.acquire_scans}")
        if self.gate_margin <= 0 or min(self.gate_prior_sigma) < 0:
            raise ValueError("the gate's margin must be > 0 and its prior sigmas >= 0")

    def site(self, sensor_id: str) -> Site:
        return self.sites.get(sensor_id, ORIGIN)

    def convention(self, sensor_id: str) -> AzimuthConvention:
        return self.azimuth.get(sensor_id, AzimuthConvention.EAST_CCW_RAD)


class CorrectionEngine:
    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.sensors: dict[str, SensorRecord] = {}
        self.gps = GpsIntake(config)
        self.finder = ReferenceFinder(config, self.gps)
        # (sensor, first, last) of scan numbers skipped, for the service to announce and clear
        self.skipped: list[tuple[str, int, int]] = []
        # plots refused only when their scan was calibrated (the reference that made it fail)
        self.rejected: list[tuple[RadarPlot, Refused]] = []
        # each sensor's latest quality since the service took them, for it to publish
        self.qualities: dict[str, Quality] = {}
        # the sensor table's bookkeeping (`_sensor`): the sensors with open scans (those a tick
        # visits), and by their latest batch offered, the oldest first, each with the time of
        # it (the latest `now` so far: never decreasing along the dict), all of them and those
        # never calibrated (the ones that may be evicted); the engine's own counters
        self._due: dict[str, None] = {}
        # the sensors whose latest closed scan timed out waiting for a reference's GPS, which
        # a fix of it reopens (`take_gps`)
        self._closed: dict[str, None] = {}
        self._recent: dict[str, float] = {}
        self._unproven: dict[str, float] = {}
        self._clock = -math.inf  # the latest `now` a batch came at
        self.counters: Counter[str] = Counter()
        self._ordinal = 0  # the next new sensor's place in the table's order
        self._evicted: list[str] = []  # the first few evicted since the last tick, and how many
        self._evicted_n = 0

    # inputs ----------------------------------------------------------------------------------
    # `take_*` file a message; `on_tick` calibrates what it can and returns the corrected plots.
    # A service takes everything already queued, then ticks once: each scan's pending plots are
    # then corrected together, in one vectorised `apply`.

    def take_gps(self, fix: GpsFix, now: float) -> None:
        """File a fix of a reference, or refuse it (`GpsIntake.take`). A scan that timed out
        waiting for this fix, its reference's plot in it (or, unlabelled, maybe in it) and no
        later scan calibrated, opens again to be calibrated with it (`SensorRecord.reopen`)
        once no other reference it timed out waiting for still waits (its fix not come yet, its
        GPS not `silent`): its plots went out `bias_only`, but the samples enter the state for
        the scans after (GPS later than `max_wait_s`, behind a reference late in its scan, would
        otherwise never calibrate the radar)."""
        self.gps.take(fix, now, self._sites_in_use())
        for sensor_id in list(self._closed):
            rec = self.sensors.get(sensor_id)
            scan = None if rec is None else rec.late_scan()
            if rec is None or scan is None:
                del self._closed[sensor_id]  # evicted, or a later scan calibrated since
            elif self._registers(fix.target_id, scan.late_times(fix.target_id)) and not any(
                self._waited(r, scan.late_times(r)) and not self.gps.silent(r, now)
                for r in scan.gps_late
            ):
                rec.reopen(scan)  # (a later open scan may wait for a later fix still)
                self._due[sensor_id] = None

    def take_plot(self, plot: RadarPlot, now: float) -> int:
        """File one plot, a batch of one row (`take_scan`), or refuse it; returns the
        service's number of its scan."""
        filed, refused = self._file(Columns.of(RadarScanColumns, plot), now)
        if refused:
            raise refused[0][1]
        return filed.pop()

    def take_plots(self, batch: Columns, now: float) -> list[tuple[int, Refused]]:
        """File plots of one scan that came one by one, as one batch (`take_plot` of each in
        turn, the scan not completed by them); returns the rows refused, with the refusal."""
        if not len(batch):
            return []
        return self._file(batch, now)[1]

    def take_scan(self, scan: RadarScan | Columns, now: float) -> list[tuple[int, Refused]]:
        """File a whole scan (complete by definition) as one batch of columns in its radar's
        open scan (`SensorRecord.file`); returns the plot ids refused, with the refusal."""
        if isinstance(scan, RadarScan):
            scan = of_rows(RadarScanColumns, scan.sensor_id, scan.scan, scan.plots)
        if not len(scan):
            return []
        filed, refused = self._file(scan, now)
        rec = self.sensors[scan.sensor_id]
        for k in filed:
            if k in rec.open:
                rec.open[k].complete = True
        if not refused:
            return []
        ids = scan.data["plot_id"].tolist()
        return [(ids[row], exc) for row, exc in refused]

    def _file(self, batch: Columns, now: float) -> tuple[set[int], list[tuple[int, Refused]]]:
        rec = self._sensor(batch.sensor_id, 3 if "elevation_rad" in batch.data else 2, now)
        cfg = self.config
        filed = rec.file(batch, now, cfg.plausibility, cfg.reorder_scans, self.gps.histories.keys())
        self._touch(rec, now)
        return filed

    def on_tick(self, now: float) -> list[CorrectedPlot]:
        """`settle`, plot by plot (built, not validated again: `wire.corrected` checks them)."""
        out = [p for batch in self.settle(now) for p in batch.messages()]
        assert all(isinstance(p, CorrectedPlot) for p in out)
        return out  # type: ignore[return-value]

    def settle(self, now: float) -> list[Columns]:
        """Settle each radar's open scans in order; stop at the first that must still wait.
        Each scan is calibrated in turn (from the last), and then the pending plots of all of
        them go through the core's `apply_scans` together (`_emit`). Returns the corrected plots,
        a batch of columns (`CorrectedScanColumns`) per scan, in the scans' order."""
        out: list[Columns] = []
        self._evict(now)
        self._said()
        for rec in self._visits():
            parts: list[list[Columns]] = []
            queued: list[Queued] = []
            for scan in rec.in_order(now, self.config.max_wait_s, self.skipped):
                fresh = scan.calibration is None
                settled = self._settle(rec, scan, now)
                if settled is None:
                    break  # it waits, and so do the scans after it
                parts.append(settled)
                if not scan.reference_ids and (fresh or scan.pending or scan.timed_out):
                    self._gps_late(rec, scan)
                if scan.calibration is not None and scan.pending:
                    ids = scan.reference_ids or (rec.last_reference,)
                    queued.append(Queued(scan, scan.pending, ids, parts[-1], self.altitude(rec)))
            self._emit(rec, queued)
            out += [batch for part in parts for batch in part]
            if not rec.open:
                del self._due[rec.sensor_id]
        return out

    def _gps_late(self, rec: SensorRecord, scan: OpenScan) -> None:
        """A scan settled without a reference (its GPS in a dropout, `GpsIntake.silent`), or
        timed out so: the references whose GPS it stopped waiting for (no fix after their
        plots, `Verdict.WAIT`, or none within `max_gps_age_s` of them, `STALE`), for a fix of
        one that registers its plot to settle it again (`take_gps`). A labelled scan's are
        those of its references' plots; an unlabelled scan's, those not found in it whose GPS
        had not registered all its plots (its plot may be one of those), which it keeps
        (`late_plots`: they go out now, as targets, and so do those it files later) to gate
        them again then."""
        if scan.labelled:
            times = {r: [p.t_s] for r, p in scan.references.items()}
        else:
            if scan.pending:
                batch, kept = scan.pending.columns(), scan.late_plots
                scan.late_plots = batch if kept is None else concat([kept, batch])
            if scan.late_plots is None:
                return
            plot_times = list(dict.fromkeys(scan.late_plots.data["t_s"].tolist()))
            times = {r: plot_times for r in self.gps.references if r not in scan.references}
        scan.gps_late = tuple(r for r, ts in times.items() if self._waited(r, ts))
        if scan.gps_late:
            self._closed[rec.sensor_id] = None
        else:
            scan.late_plots = None

    def _waited(self, reference_id: str, times: list[float]) -> bool:
        """The reference's GPS has not registered a plot at one of these times yet (no fix
        after it, or none near it)."""
        late = (Verdict.WAIT, Verdict.STALE)
        return any(self.gps.at(reference_id, t).verdict in late for t in times)

    def _registers(self, reference_id: str, times: list[float]) -> bool:
        """The reference's GPS registers its plot now: it waits at none of these times (a
        plot's that may be the reference's), and registers one."""
        ok = Verdict.OK
        return (
            bool(times)
            and not self._waited(reference_id, times)
            and any(self.gps.at(reference_id, t).verdict is ok for t in times)
        )

    def longest_wait_s(self, sensor_id: str) -> float:
        """How long after its scan's latest plot a plot of the sensor may still wait to go out,
        a tick aside: till its next scan is due (a period on, once one is known) and
        `max_wait_s` beyond (`scans`)."""
        rec = self.sensors.get(sensor_id)
        period = math.inf if rec is None else rec.source.longest_period_s
        return self.config.max_wait_s + (period if period < math.inf else 0.0)

    def idle(self) -> bool:
        """No plot is waiting for its reference."""
        return not any(self.sensors[s].waiting() for s in self._due)

    def fresh(self, now: float) -> list[str]:
        """The sensors not stale (`stale`), found from the latest backwards: O(fresh ones). A
        sensor's last plot came at or before its time in `_recent`, and those times never
        decrease along it, so every sensor before the first time beyond `stale_after_s` is
        stale too."""
        after, sensors = self.config.stale_after_s, self.sensors
        out = []
        for sensor_id, t in reversed(self._recent.items()):
            if now - t > after:
                break
            last = sensors[sensor_id].last_plot_recv_s  # not `stale` (inline: a call each)
            if last is not None and now - last <= after:
                out.append(sensor_id)
        return out

    # state for the queryable -----------------------------------------------------------------
    def stale(self, sensor_id: str, now: float) -> bool:
        """No plot of the sensor for `stale_after_s` (its state is kept all the same)."""
        last = self.sensors[sensor_id].last_plot_recv_s
        return last is None or now - last > self.config.stale_after_s

    def bias_state(self, sensor_id: str, now: float | None = None) -> BiasState:
        stale = now is not None and self.stale(sensor_id, now)
        rec = self.sensors[sensor_id]
        altitude = self.altitude(rec)
        return wire.bias_state(rec, self.config, stale, None if altitude is None else altitude[0])

    # a scan's way ----------------------------------------------------------------------------
    def _settle(self, rec: SensorRecord, scan: OpenScan, now: float) -> list[Columns] | None:
        """The scan calibrated, once (None: it waits for more data), its references' own
        corrections returned; its pending plots are corrected after (`_emit`). A scan that
        raises (a bug, an input no check foresaw) is contained, and closes."""
        try:
            if scan.calibration is None:
                found = self.finder.find(rec, scan, now)
                if found is None:
                    return None
                return self._calibrate(rec, scan, found)
            return []
        except Exception as exc:
            scan.timed_out = True
            plots, scan.pending = scan.pending, Plots()  # corrected here, not queued
            return self._contain(rec, scan, exc, plots)

    def _calibrate(self, rec: SensorRecord, scan: OpenScan, found: Found) -> list[Columns]:
        """The core's `calibrate` with the scan's references (stacked), or with the reason it
        has none; the references dropped are counted, and kept with their reasons for the
        state. With two or more, each reference's own plot is corrected from the others (its
        wire message, returned) and measures the quality (`_leave_one_out`); the α fit takes
        their pairs."""
        self.rejected += found.refused
        used = found.used
        scan.transfer = self._transfer(rec)
        before = rec.state.calibration
        rec.state, scan.calibration = calibrate(  # δ₁ⁱ, var vᵢ (M, n) as the trust gate had them
            rec.state, found.references, found.t_s, scan.transfer, found.reason, found.error
        )
        rec.dropped = found.dropped
        if found.dropped:
            rec.counters["references_dropped"] += len(found.dropped)
            self._as_targets(scan, found)
        scan.reference_ids = rec.references = tuple(u.target_id for u in used)
        if not used:
            return []
        self._altitude(rec, used)
        assert scan.calibration.estimate is not None
        assert scan.calibration.random is not None
        rec.last_reference = used[0].target_id
        rec.counters["references"] += 1
        self._unproven.pop(rec.sensor_id, None)  # calibrated: never evicted
        refs, uniform = found.references, scan.transfer.calibrator.uniform
        assert refs is not None
        for i, u in enumerate(used):
            earlier = rec.paths.get(u.target_id)
            moved = None
            if earlier is not None and not uniform:  # the update's move of δ̄₁ at its sample
                # used before (the same at every geometry under a uniform calibrator)
                t0, z0, rate0 = earlier
                new = at_reference(scan.transfer, rec.state.calibration, z0, rate0)[0]
                moved = (t0, new - at_reference(scan.transfer, before, z0, rate0)[0])
            rec.trust[u.target_id] = u.trust.after(scan.calibration.estimate[i], u.row.t_s, moved)
            rate = None if refs.rate is None else refs.rate[i]
            rec.paths[u.target_id] = (u.row.t_s, refs.z[i], rate)
        if rec.alpha_fit is not None:
            rec.alpha_fit = alpha_fit_update(rec.alpha_fit, pair_samples(scan.calibration.random))
        return self._leave_one_out(rec, scan, found)

    def _altitude(self, rec: SensorRecord, used: tuple[Used, ...]) -> None:
        """Each reference used whose plot reports Mode C and whose GPS has a height in the
        common frame (a local fix's z; a geodetic one's above the ellipsoid, less the map
        origin's), at the plot's time, into the radar's Mode C offset (`altitude_update`)."""
        model, site = self.config.altitude, self.config.site(rec.sensor_id)
        if model is None:
            return
        origin_height = 0.0 if site.map_origin is None else site.map_origin[2]
        for u in used:
            column = u.row.batch.data.get("altitude_m")
            reported = math.nan if column is None else float(column[u.row.row])
            if math.isnan(reported):
                continue
            reg = self.gps.at(u.target_id, u.row.t_s)  # (registered: OK, as it was found)
            if reg.position_m is None or reg.sigma_m is None:
                continue
            if reg.frame is Frame.ECEF:
                if site.map_origin is None:
                    continue
                height = float(ecef_to_geodetic(reg.position_m)[2]) - site.map_origin[2]
            else:
                height = float(reg.position_m[2])
            if math.isnan(height):
                continue
            sigma_z = reg.sigma_m if reg.sigma_z_m is None else reg.sigma_z_m
            state = rec.altitude or altitude_prior(model, origin_height)
            rec.altitude = altitude_update(state, reported, height, sigma_z**2, u.row.t_s, model)
            if rec.altitude.refused:  # its Mode C (or its GPS height) off the offset
                rec.counters["mode_c_refused"] += 1

    def altitude(self, rec: SensorRecord) -> tuple[AltitudeState, AltitudeModel] | None:
        """The radar's Mode C offset its targets' reports are corrected by, and its model:
        learned from its references, else the prior where the QNH is given (`altitude_prior`);
        None: Mode C is carried through as reported."""
        model = self.config.altitude
        if model is None:
            return None
        if rec.altitude is not None:
            return rec.altitude, model
        if model.qnh_hpa is None:
            return None
        site = self.config.site(rec.sensor_id)
        h0 = 0.0 if site.map_origin is None else site.map_origin[2]
        return altitude_prior(model, h0), model

    def _as_targets(self, scan: OpenScan, found: Found) -> None:
        """With several references, one dropped from the scan (its GPS silent or jumping, its
        trust gate) while its plot is in it is a target of the scan like any other: its plot
        goes back to the pending ones, corrected from the references used (or `bias_only`
        with the reason), never lost without a word. A plot refused (`at_site`) is rejected
        instead; with one reference its plot is never published, used or not."""
        if len(self.gps.references) < 2:
            return
        refused = {plot.target_id for plot, _ in found.refused}
        for ref_id in found.dropped:
            ref = scan.references.get(ref_id)
            if ref is not None and ref_id not in refused | scan.published:
                scan.pending.add(ref.batch.select(slice(ref.row, ref.row + 1)))
                scan.published.add(ref_id)  # a target now: out once, if a reopen uses it

    def _leave_one_out(self, rec: SensorRecord, scan: OpenScan, found: Found) -> list[Columns]:
        """Each reference's plot corrected from the scan's other references (`leave_one_out`),
        never from itself, as wire messages naming the nearest other reference; its residual
        against its own GPS goes into the sensor's quality (`quality`). None with one."""
        assert scan.calibration is not None
        assert scan.transfer is not None
        loo = leave_one_out(scan.calibration, scan.transfer)
        if loo is None:
            return []
        ids = scan.reference_ids
        residuals = quality.scan_residuals(found.t_s, loo.residual, loo.nees, loo.z[:, 0])
        rec.quality_state, q = quality.update(rec.quality_state, residuals, self.config.quality)
        window = self.config.quality.window_scans
        rec.quality = self.qualities[rec.sensor_id] = wire.quality_message(
            rec.sensor_id, ids, q, window
        )
        corr, nearest = quality.own_correction(scan.calibration, loo, scan.transfer)
        plots = of_rows(
            RadarScanColumns, rec.sensor_id, found.used[0].row.scan, [u.plot for u in found.used]
        )
        out = wire.corrected(plots, corr, ids, nearest, self.altitude(rec))
        if scan.published:  # (a reopened scan: those went out as its targets)
            keep = np.array([r not in scan.published for r in ids])
            out = out.select(keep)
        rec.counters[str(corr.status)] += len(out)
        return [out] if len(out) else []

    def _transfer(self, rec: SensorRecord) -> TransferConfig:
        """The transfer a scan of the sensor uses: the configured one, or with the α fitted
        online (`fit_alpha`) once the fit gives one in every channel (elevation: the bearing's)."""
        if rec.alpha_fit is None:
            return self.config.transfer
        alpha = alpha_estimate(rec.alpha_fit).alpha_per_m
        if not np.all(np.isfinite(alpha)):
            return self.config.transfer
        return dataclasses.replace(
            self.config.transfer, alpha_per_m=(float(alpha[0]), float(alpha[1])), rho=None
        )

    def _emit(self, rec: SensorRecord, queued: list[Queued]) -> None:
        """The pending plots of calibrated scans of one radar (in order) through the core's
        `apply_scans`, all at once where they share their transfer, and out as wire columns
        (each scan's put after its own in `Queued.out`) naming each plot's nearest reference of
        its scan (the sensor's last one when the scan had none). A scan whose correction or
        columns raise is contained there and then (`_contain`), and the others go out; when the
        computation of them all raises, each scan is computed alone."""
        start = 0
        while start < len(queued):
            end = start + 1
            transfer = queued[start].scan.transfer
            while end < len(queued) and queued[end].scan.transfer is transfer:
                end += 1
            group = queued[start:end]
            together: list[tuple[Columns, Correction]] | None
            try:
                batches = [q.plots.columns() for q in group]
                corrs = self._corrections(rec, group, batches)
                together = list(zip(batches, corrs, strict=True))
            except Exception:
                together = None
            for k, one in enumerate(group):
                try:
                    if together is None:
                        batch = one.plots.columns()
                        corr = self._corrections(rec, [one], [batch])[0]
                    else:
                        batch, corr = together[k]
                    one.out.append(self._out(rec, one, batch, corr))
                except Exception as exc:
                    one.scan.timed_out = True
                    one.out += self._contain(rec, one.scan, exc, one.plots)
            start = end

    @staticmethod
    def _corrections(
        rec: SensorRecord, queued: list[Queued], batches: list[Columns]
    ) -> list[Correction]:
        """`apply_scans` to the plots `batches` of queued scans of one transfer."""
        transfer = queued[0].scan.transfer
        assert transfer is not None
        arrays = [wire.plot_arrays(b, rec.channels) for b in batches]
        z = arrays[0][0] if len(arrays) == 1 else np.concatenate([a[0] for a in arrays])
        sigma = arrays[0][1] if len(arrays) == 1 else np.concatenate([a[1] for a in arrays])
        cals: list[ScanCalibration] = [q.scan.calibration for q in queued]  # type: ignore[misc]
        return apply_scans(cals, z, sigma, [len(b) for b in batches], transfer)

    def _out(self, rec: SensorRecord, queued: Queued, batch: Columns, corr: Correction) -> Columns:
        """A scan's corrections as wire columns (`_columns`), counted."""
        columns = self._columns(queued, batch, corr)
        rec.counters[str(corr.status)] += len(batch)
        return columns

    @staticmethod
    def _columns(queued: Queued, batch: Columns, corr: Correction) -> Columns:
        """A scan's corrections as wire columns, each row naming its nearest reference, its
        Mode C by the radar's offset after the scan's update."""
        ids = queued.reference_ids
        nearest = None if len(ids) == 1 else corr.nearest
        return wire.corrected(batch, corr, ids, nearest, queued.altitude)

    def _contain(
        self, rec: SensorRecord, scan: OpenScan, exc: Exception, plots: Plots
    ) -> list[Columns]:
        """A scan whose calibration or correction raised: counted; its plots go out
        `bias_only` (or `uncorrected`) with the reason, its reference plot is rejected, and if
        even that fails, every plot of it is rejected."""
        rec.counters["internal_error"] += 1
        reason = f"internal error in scan {scan.scan}: {exc!r}"[:400]
        refusal = Refused("internal_error", reason)
        if scan.calibration is None:
            self.rejected += [(ref.plot(), refusal) for ref in scan.references.values()]
        try:
            if scan.calibration is None:
                self._calibrate(rec, scan, Found(scan.t_s, reason, (), {}))
            if not plots:
                return []
            one = Queued(
                scan, plots, scan.reference_ids or (rec.last_reference,), [], self.altitude(rec)
            )
            batch = plots.columns()
            return [self._out(rec, one, batch, self._corrections(rec, [one], [batch])[0])]
        except Exception:
            self.rejected += [(p, refusal) for p in plots]
            return []

    # sensors ---------------------------------------------------------------------------------
    def _sensor(self, sensor_id: str, channels: int, now: float) -> SensorRecord:
        """The sensor's record, a new one for a new sensor while the table has room: at
        `max_sensors`, the never calibrated one idle longest, with nothing open, leaves it for
        the new one (a flood of made-up ids cannot lock a new radar out; a calibrated sensor is
        never evicted), else the new sensor is refused (`too_many_sensors`)."""
        rec = self.sensors.get(sensor_id)
        if rec is None:
            if len(self.sensors) >= self.config.max_sensors and not self._evict(now, 1):
                raise Refused(
                    "too_many_sensors",
                    f"already {len(self.sensors)} sensors, none evictable (each calibrated, or"
                    " with an open scan)",
                )
            state = initial_state(self.config.transfer, channels=channels)
            rec = self.sensors[sensor_id] = SensorRecord(sensor_id, state, channels)
            rec.ordinal = self._ordinal
            self._ordinal += 1
            if self.config.fit_alpha:
                rec.alpha_fit = alpha_fit_init(channels, self.config.transfer.correlation)
        elif rec.channels != channels:
            kind = {2: "2-D", 3: "3-D"}
            raise Refused(
                "dimension_mismatch",
                f"a {kind[channels]} plot of {sensor_id}, a {kind[rec.channels]} radar",
            )
        return rec

    def _touch(self, rec: SensorRecord, now: float) -> None:
        """After a batch offered (filed or refused): the sensor is due (if a scan is open), and
        the latest active."""
        sensor_id = rec.sensor_id
        if rec.open:
            self._due[sensor_id] = None
        self._clock = t = max(self._clock, now)
        self._recent.pop(sensor_id, None)
        self._recent[sensor_id] = t
        if sensor_id in self._unproven or self._never_calibrated(rec):
            self._unproven.pop(sensor_id, None)
            self._unproven[sensor_id] = t

    def _never_calibrated(self, rec: SensorRecord) -> bool:
        return rec.last_reference is None and not self.config.transfer.calibrator.count(
            rec.state.calibration
        )

    def adopt(self, rec: SensorRecord) -> None:
        """A sensor restored (`snapshot`) into the table; one never calibrated may be evicted
        as any other (its idle time unknown: at the first tick, unless it has sent by then)."""
        self.sensors[rec.sensor_id] = rec
        rec.ordinal = self._ordinal
        self._ordinal += 1
        if self._never_calibrated(rec):
            self._unproven[rec.sensor_id] = -math.inf

    def _visits(self) -> list[SensorRecord]:
        """The sensors a tick settles: those with an open scan, in the table's order."""
        recs = [self.sensors[s] for s in self._due]
        return sorted(recs, key=lambda r: r.ordinal) if len(recs) > 1 else recs

    def _evict(self, now: float, least: int = 0) -> int:
        """Sensors never calibrated, with no open scan, leave the table, the longest idle first:
        each idle `evict_after_s` or more, and at least `least` of them whatever their idle
        time (to make room). Logged, counted (`sensors_evicted`); returns how many."""
        horizon = now - self.config.evict_after_s
        gone: list[str] = []
        for sensor_id, last in self._unproven.items():
            if len(gone) >= least and last > horizon:
                break
            if not self.sensors[sensor_id].open:
                gone.append(sensor_id)
        for sensor_id in gone:
            del self.sensors[sensor_id], self._unproven[sensor_id]
            self._recent.pop(sensor_id, None)  # (one restored may have sent nothing)
            self.qualities.pop(sensor_id, None)
        if gone:
            self.counters["sensors_evicted"] += len(gone)
            self._evicted += gone[: 3 - len(self._evicted)]
            self._evicted_n += len(gone)
        return len(gone)

    def _said(self) -> None:
        """The sensors evicted since the last tick, in one log line (a flood at a full table
        evicts one a new id: a line each would flood the log)."""
        if self._evicted_n:
            log.warning(
                "%d sensors never calibrated, idle, left the table (%s%s); %d kept",
                self._evicted_n,
                ", ".join(self._evicted),
                ", ..." if self._evicted_n > len(self._evicted) else "",
                len(self.sensors),
            )
            self._evicted, self._evicted_n = [], 0

    def _sites_in_use(self) -> list[tuple[str, Site]]:
        """The configured sites, and the origin while some radar has none (or none is given)."""
        sites = list(self.config.sites.items())
        if not sites or any(s not in self.config.sites for s in self.sensors):
            sites.append(("a radar at the origin", ORIGIN))
        return sites
