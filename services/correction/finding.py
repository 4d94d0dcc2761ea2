"""Finding a scan's references: their plots, their GPS registered to the plots, and whether to
trust each.

For every configured reference:

1. Its plot: by target_id when the feed labels its plots (at once when every configured
   reference has its plot in the scan, otherwise when the scan is complete), otherwise, when the
   scan is complete, by gating the scan's plots against the reference's GPS position at the plot
   time, with the radar covariance plus the bias estimate's, or the configured bias prior before
   the first calibration (chi-square; a second plot in the gate that is not clearly farther
   makes it ambiguous, so clutter never enters the calibration; a plot that is two references'
   choice is neither's: each plot serves at most one reference).
2. Its GPS registered to the plot's time (`registration`), in the radar's own frame; a scan
   waits for a reference's GPS (it may lag the radar) at most until it times out, and a
   reference that stopped sending is dropped then.
3. Its trust gate (a level per sensor and reference): a sample whose error steps outside the
   chi-square gate around that reference's recent samples' level, once `trust_after` samples are
   in, is not used (a GPS jump is not trusted; a slow drift is tracked); a reference with no
   level yet is judged against the sensor's estimate, within the configured bias prior.

A reference that fails any step is dropped from this scan, with the reason; the others are used.
What comes out is a `Found`: the references for the scan's one `calibrate` (in the configured
order), the ones dropped and why, or the reason there is none (and the plots to reject: a
reference's GPS at the radar's site).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from errxfer.schemas.codec import Refused
from errxfer.schemas.columns import concat
from errxfer.schemas.messages import RadarPlot
from errxfer.services.core.association import clearly_nearest, gate_threshold, mahalanobis2
from errxfer.services.core.correction import at_reference
from errxfer.services.core.geometry import diagonal_covariance, per_channel
from errxfer.services.core.quality import ScatterState, scatter_band, scatter_scale, scatter_update
from errxfer.services.core.reference import Reference, polar_rate, reference_error, select
from errxfer.services.core.registration import Registered, Verdict
from errxfer.services.core.transfer import separate
from errxfer.services.core.trend import TrendState, predict, shifted, update
from errxfer.services.correction.gps import GpsIntake, near_site, overhead
from errxfer.services.correction.scans import OpenScan, ReferencePlot, SensorRecord
from errxfer.services.correction.wire import plot_arrays

if TYPE_CHECKING:
    from errxfer.services.correction.engine import EngineConfig

log = logging.getLogger(__name__)
SCATTER_WINDOW = 21  # samples a reference's scatter is judged over (`quality.scatter_scale`)
CHANNELS = ("range", "bearing", "elevation")


def summary(reasons: list[str], most: int = 3) -> str:
    """Reasons joined, the first `most` of them and a count of the rest (a reason stays short)."""
    head = "; ".join(reasons[:most])
    return head + (f"; and {len(reasons) - most} more" if len(reasons) > most else "")


@dataclass(frozen=True)
class Trust:
    """The trust gate's verdict on a reference sample: why it is not used (None: it is), the
    level of the innovations with it taken in (a local linear trend, `trend`), and the estimate
    δ̄ its innovation was taken from."""

    reason: str | None
    level: TrendState
    estimate: np.ndarray

    def after(
        self, estimate: np.ndarray, t_s: float, earlier: tuple[float, np.ndarray] | None = None
    ) -> TrendState:
        """The level once the sample (at `t_s`) is used, moved by what the update moved the
        estimate along the reference's path, so that it stays the level of the innovations
        against the estimate in use: `estimate` is δ̄₁ at this reference after the scan's
        update, so Δ = estimate - `self.estimate` is the move here; `earlier`, the time of the
        reference's sample used before this one and the move Δ₀ at its geometry. The samples
        the level holds are moved by the line through the two, Δ + (Δ - Δ₀)/(t - t₀)·(t' - t):
        a parameter switched on (a time offset, a gain) moves the estimate by what its geometry
        makes of it, which the path changes (a clock offset's τ·θ̇ curves as the reference
        passes), and a level moved by Δ alone kept the slope the innovations had before it,
        and ran off them (a 3 s radar clock on a reference 10 km off, under `bias_model`: held
        out from t = 20 s, 125 of 145 samples refused). Without an earlier sample (a new
        reference, or after a restart: the path is not in the snapshot) by Δ alone."""
        change = estimate - self.estimate
        if earlier is None or earlier[0] >= t_s:
            return shifted(self.level, change)
        t0, change0 = earlier
        return shifted(self.level, change, (change - change0) / (t_s - t0), t_s)


class Used(NamedTuple):
    """A reference the scan calibrates with: its id, its plot, and the trust gate's verdict on
    it."""

    target_id: str
    row: ReferencePlot
    trust: Trust

    @property
    def plot(self) -> RadarPlot:
        """Its plot as its wire message (built on each call)."""
        return self.row.plot()


class Found(NamedTuple):
    """What a scan calibrates with: its references (`used`, configured order) at t_s (the latest
    of their plots' times), the configured references not used and why (`dropped`, a dict of
    its own), and the plots to reject; `reason` says why there is none when `used` is empty.
    `references` are the used ones stacked (M, n) for `calibrate`, and `error` their errors δ₁ⁱ
    and var vᵢ (M, n) (eq. (4), `reference_error`), as the trust gate computed them (None
    without one)."""

    t_s: float
    reason: str
    used: tuple[Used, ...]
    dropped: dict[str, str]
    refused: tuple[tuple[RadarPlot, Refused], ...] = ()
    references: Reference | None = None
    error: tuple[np.ndarray, np.ndarray] | None = None


class ReferenceFinder:
    def __init__(self, config: EngineConfig, gps: GpsIntake) -> None:
        self.config = config
        self.gps = gps
        self._trust_factor = 1.0 - 1.0 / config.trust_memory  # λ of the trust gate's level
        # γ of the trust gate and of the association gate, per number of channels
        self._trust_gate = {n: gate_threshold(config.trust_gate_probability, n) for n in (2, 3)}
        self._gate_threshold = {n: gate_threshold(config.gate_probability, n) for n in (2, 3)}
        # ŝ's band, its declared noise right (`quality.scatter_band`)
        self._scatter_band = scatter_band(SCATTER_WINDOW, config.trust_gate_probability)
        # a new reference's level before its first sample: 0, of the bias prior's variance
        self._new_level_var = {
            n: np.square(per_channel(config.gate_prior_sigma, n)) for n in (2, 3)
        }

    def find(self, rec: SensorRecord, scan: OpenScan, now: float) -> Found | None:
        """The scan's references, or the reason it has none; None while it should wait for more
        data (a reference's plot or GPS, or the rest of an unlabelled scan) at `now` (the
        service's clock)."""
        candidates = self._labelled(rec, scan, now) if scan.labelled else self._gate(rec, scan, now)
        if candidates is None:
            return None
        plots, dropped = candidates
        ids = [r for r in self.gps.references if r in plots]
        items = [plots[r] for r in ids]
        refused: list[tuple[RadarPlot, Refused]] = []
        values = np.array([plot.values(rec.channels) for plot, _ in items]).reshape(
            len(items), 2, rec.channels
        )
        z, sigma = values[:, 0], values[:, 1]
        refs, kept, failed = self._built(rec, [reg for _, reg in items], z, sigma, True)
        for i, (why, at_site) in sorted(failed.items()):
            plot = items[i][0]
            dropped[ids[i]] = reason = f"reference {plot.target_id}: {why}"
            if at_site:
                refused.append((plot.plot(), Refused("at_site", reason)))
        built = [items[i][0] for i in kept]
        used: list[Used] = []
        verdicts, error = self._trusted(rec, built, refs)
        for verdict in verdicts:
            if isinstance(verdict, Used):
                used.append(verdict)
            else:
                dropped[verdict[0]] = verdict[1]
        if len(used) < len(built):  # the used ones' rows of the stacks
            rows = [i for i, v in enumerate(verdicts) if isinstance(v, Used)]
            refs = select(refs, rows) if rows and refs is not None else None
            error = (error[0][rows], error[1][rows]) if rows and error else None
        if len(dropped) > 1:
            order = {r: i for i, r in enumerate(self.gps.references)}
            dropped = dict(sorted(dropped.items(), key=lambda kv: order[kv[0]]))
        t_s = max((u.row.t_s for u in used), default=scan.t_s)
        reason = (
            "" if used else summary(list(dropped.values())) or f"no reference in scan {scan.scan}"
        )
        return Found(t_s, reason, tuple(used), dropped, tuple(refused), refs, error)

    def _labelled(
        self, rec: SensorRecord, scan: OpenScan, now: float
    ) -> tuple[dict[str, tuple[ReferencePlot, Registered]], dict[str, str]] | None:
        """The references' plots of a labelled scan with their GPS registered, and the ones
        without; None to wait (a configured reference's plot may still come, or a reference's
        GPS). A reference taken as it came (`auto_references`) is used when its plot is in the
        scan, and not missed when it is not; with them the scan is settled at its end (any
        target may still bring a reference's plot). A configured reference's plot is waited for
        till the scan's end, or till it is `overdue` (a rotating radar's beam passed it: Pd < 1,
        or a reference landed whose GPS goes on; the base held every target of such a scan of a
        12 s radar till the next scan's first plot)."""
        refs, wait = self.config.references, self.config.max_wait_s
        settled = scan.complete or scan.timed_out
        if not settled and (
            self.config.auto_references
            or any(r not in scan.references and not rec.overdue(r, scan, now, wait) for r in refs)
        ):
            return None
        plots: dict[str, tuple[ReferencePlot, Registered]] = {}
        found = scan.references
        dropped = {
            r: f"no plot of reference {r} in scan {scan.scan}" for r in refs if r not in found
        }
        for ref_id, plot in found.items():
            reg = self.gps.at(ref_id, plot.t_s)
            if self._waits(ref_id, reg, scan, now):
                return None
            if reg.verdict is Verdict.OK:
                plots[ref_id] = (plot, reg)
            else:
                dropped[ref_id] = f"reference {ref_id}: {reg.detail}"
        return plots, dropped

    def _waits(self, ref_id: str, reg: Registered, scan: OpenScan, now: float) -> bool:
        """Whether the scan waits for a later fix of the reference: while its GPS has none after
        the plot yet (or none within `max_gps_age_s` of it, `STALE`: a fix out of order may
        fill the gap), the scan has not timed out, and its GPS has not stopped (`GpsIntake.silent`
        now: quiet for longer than its recent gaps allow, a dropout). A reference in a dropout
        holds up no scan till its time-out: it is dropped from it with the reason, its plots go
        out `bias_only` at once, and a fix that comes after all still calibrates the scan
        (`CorrectionEngine.take_gps`). (The base asked whether it had stopped before the scan
        opened: a dropout's first scan held its targets till its time-out, a 12 s radar's 10-12
        s.) A GPS whose fixes come further apart than `max_gps_age_s` (`GpsIntake.sparse`) is
        not waited for in its gaps: none fills them."""
        late = reg.verdict is Verdict.WAIT or (
            reg.verdict is Verdict.STALE and not self.gps.sparse(ref_id)
        )
        return late and not scan.timed_out and not self.gps.silent(ref_id, now)

    def _built(
        self,
        rec: SensorRecord,
        regs: list[Registered],
        z: np.ndarray,
        sigma: np.ndarray,
        site_check: bool,
    ) -> tuple[Reference | None, list[int], dict[int, tuple[str, bool]]]:
        """The references of k plots, z and sigma (k, n), with their GPS registered (`regs`, each
        OK), in the radar's own east-north-up frame: stacked (k', n) for those that can be built,
        with their indices among the k; and for the others why not (and whether that is their GPS
        at the radar's site, within `min_site_range_m`, checked with `site_check`: a refusal).

        A 3-D radar, and a 2-D one whose range is slant range (unless in `ground_range`), get
        the fix's 3-D position: the reference's slant range then comes from its height against
        the site's. A local fix without a height takes `default_altitude_m` (its sigma
        `sigma_default_altitude_m`, its climb 0); a 3-D radar needs the fix's own.

        Each position is converted into the radar's frame once (`Site.local`, the fixes of a
        frame together), as the reference will use it; the site's distance is checked on it,
        horizontally for a fix without a height of its own (a default altitude does not take a
        fix away from the site; a local fix's x, y do not depend on its height). A fix with a
        height above the site, within `min_site_range_m` of it across the ground (a reference
        flying over the radar), is not used either (`overhead`): its bearing is undefined there
        (the GPS's bearing variance σ_g²/d² grows without bound), and a sample of it would
        leave the estimate's variance infinite for good; not a refusal, the fix is genuine."""
        cfg, channels, k = self.config, rec.channels, len(regs)
        failed: dict[int, tuple[str, bool]] = {}
        if not k:
            return None, [], failed
        dims = 2 if channels == 2 and rec.sensor_id in cfg.ground_range else 3
        site = cfg.site(rec.sensor_id)
        rows: list[tuple[float, ...]] = []  # x, y, z in the fix's frame, σ, σ_z
        own_height: list[bool] = []
        velocities: list[np.ndarray | None] = []
        for i, reg in enumerate(regs):
            assert reg.position_m is not None
            assert reg.sigma_m is not None
            x, y, height = reg.position_m.tolist()
            own = not math.isnan(height)
            v_mps, sz = reg.v_mps, reg.sigma_z_m
            if dims == 3 and not own:
                if channels == 3:
                    failed[i] = ("a 3-D radar needs GPS fixes with a height (z_m or alt_m)", False)
                else:
                    height, sz = cfg.default_altitude_m, cfg.sigma_default_altitude_m
                    v_mps = None if v_mps is None else np.array([v_mps[0], v_mps[1], 0.0])
            rows.append((x, y, height, reg.sigma_m, reg.sigma_m if sz is None else sz))
            own_height.append(own)
            velocities.append(v_mps)
        table, frames = np.array(rows), [reg.frame for reg in regs]
        groups = dict.fromkeys(frames)
        local = np.empty((k, 3)) if len(groups) > 1 else table[:, :3]
        for frame in groups:
            members = [i for i, f in enumerate(frames) if f is frame]
            try:
                if len(groups) == 1:  # all at once
                    local = site.local(local, frame)
                else:
                    local[members] = site.local(table[members, :3], frame)
            except ValueError as exc:
                failed.update({i: (str(exc), False) for i in members if i not in failed})
                continue
            site_name = f"the site of {rec.sensor_id}"
            positions = local.tolist()
            for i in members:
                lx, ly, lz = positions[i]
                lz = lz if own_height[i] else math.nan
                at = near_site(lx, ly, lz, site_name, cfg.min_site_range_m) if site_check else None
                if at is not None:  # defended at intake too (`GpsIntake.take`)
                    failed[i] = (f"GPS {at}", True)
                elif own_height[i] and i not in failed:
                    over = overhead(lx, ly, site_name, cfg.min_site_range_m)
                    if over is not None:
                        failed[i] = (over, False)
        kept = [i for i in range(k) if i not in failed]
        if not kept:
            return None, kept, failed
        if len(kept) < k:
            local, z, sigma, table = local[kept], z[kept], sigma[kept], table[kept]
        p = local[:, :dims]
        rate = None
        if any(velocities[i] is not None for i in kept):
            v = np.zeros((len(kept), 3))
            for j, i in enumerate(kept):
                vi = velocities[i]
                if vi is not None:
                    v[j] = site.local_velocity(vi, frames[i], table[j, :3])
            rate = polar_rate(p, v[:, :dims])[:, :channels]
            rate[[velocities[i] is None for i in kept]] = 0.0
        reference = Reference(z, sigma, p, table[:, 3], rate, table[:, 4])
        return reference, kept, failed

    def _trusted(
        self, rec: SensorRecord, plots: list[ReferencePlot], refs: Reference | None
    ) -> tuple[list[Used | tuple[str, str]], tuple[np.ndarray, np.ndarray] | None]:
        """Each reference (its plot, and its row of the references built from them, `refs`)
        used when trusted (`_trust`) and not earlier than the sensor's last calibration; or its
        id and why not. Their errors δ₁ⁱ, var vᵢ (eq. (4)), the estimate δ̄₁ⁱ at their geometry
        and their innovations are computed once for all of them, stacked (M, n): returned with
        the verdicts, the errors."""
        if refs is None:
            return [], None
        try:
            delta, var_v = reference_error(refs)
        except ValueError:  # (a GPS at the site itself): the first such reference's own error
            for i in range(len(plots)):
                reference_error(select(refs, i))
            raise
        est, est_var = at_reference(self.config.transfer, rec.state.calibration, refs.z, refs.rate)
        innovation, var = separate(delta, est), var_v + est_var  # ν = δ - δ̄, wrapped
        last = rec.state.last_update_s
        out: list[Used | tuple[str, str]] = []
        for i, plot in enumerate(plots):
            ref_id, t_s = plot.target_id, plot.t_s
            self._scatter(rec, ref_id, delta[i], var_v[i])
            trust = self._trust(rec, ref_id, (innovation[i], var[i]), est[i], t_s)
            if trust.reason is not None:
                rec.counters["reference_untrusted"] += 1
                out.append((ref_id, f"reference {ref_id}: {trust.reason}"))
            elif last is not None and t_s < last:
                out.append((ref_id, f"scan at t={t_s} s is before the last update at {last} s"))
            else:
                out.append(Used(ref_id, plot, trust))
        return out, (delta, var_v)

    def _trust(
        self,
        rec: SensorRecord,
        ref_id: str,
        innovation: tuple[np.ndarray, np.ndarray],
        est: np.ndarray,
        t_s: float,
    ) -> Trust:
        """Whether a sample of reference `ref_id` (its innovation ν = δ - δ̄, wrapped, and its
        var v + var δ̄: its error δ and var v, `reference_error`, against the estimate δ̄ before
        the update at its geometry, `est`, and var δ̄, `at_reference`) is trusted, or why not (a
        GPS jump, a wrong label), against that reference's own level.

        The sample's innovation ν = δ - δ̄ (the estimate before the update, at this plot's
        geometry, of variance var v + var δ̄) is compared with the level m of the innovations of
        the samples used lately, predicted at the sample's time: a local linear trend (`trend`:
        a line through them by least squares with exponential forgetting over `trust_memory`
        samples, its value at t and its variance var m). Whatever bias the calibrator leaves
        unmodelled (a gain, a clock offset, an attitude error: a drift d(t) the geometry moves
        smoothly) moves ν smoothly, and the line follows it at its rate, with no lag behind a
        ramp (a constant level lags a ramp of slope s by s·(N - 1) samples: a 2 s clock offset
        on a reference passing 20 km off at 200 m/s outran it, and every later sample was
        refused); a GPS jump or a spoof is a step of many σ between consecutive samples, as far
        off the line as off a constant. So the gate is

            d² = Σ (ν - m(t))² / (var v + var δ̄ + var m(t) + q·Δt) <= γ

        with q·Δt the calibrator's own process noise since its last sample, γ the chi-square
        quantile of `trust_gate_probability`. A sample used shifts the line by what its update
        moved δ̄ (`Trust.after`); a sample not used leaves it as it was, so a jump that persists
        stays out: while samples are refused in a row, var m is the line's at the first of them
        (the line's own uncertainty grows as (t - t₀)² var ṁ, and a step of 200 m, 10 σ, got in
        after 23 s of it; time spent refused is no evidence for the refused). The gate applies
        once the sensor has `trust_after` samples in.

        A known reference refused `trust_after` times in a row is not taken back on its own (a
        spoof that persists would be): it is said, once a run of refusals (a warning, the
        sensor's `reference_held_out` counter), and each refusal's reason says for how long
        (`SensorRecord.refused`), so that an operator sees a reference out for good.

        A reference with no level yet (new, or never used) is gated against the sensor's
        estimate alone: m = 0 with the configured bias prior's variance (`gate_prior_sigma`²:
        how far a bias the calibrator does not model may put a genuine reference off it) as
        var m, so that a spoofed first sample does not become the level the later ones are
        judged by. So that a genuine reference beyond that prior is not refused forever, its
        `trust_after`-th consecutive sample refused so is taken (`SensorRecord.untrusted`)."""
        known = rec.trust.get(ref_id)
        level = known or TrendState.empty(rec.channels)
        cal = self.config.transfer.calibrator
        count = cal.count(rec.state.calibration)
        if count == 0:  # no estimate yet: no innovation
            return Trust(None, level, est)
        nu, var = innovation
        taken = Trust(None, update(level, nu, var, t_s, self._trust_factor), est)
        if count < self.config.trust_after:
            return taken
        # the level before this sample at its time, m(t), and var m at the start of the run of
        # refusals it may continue (at t without one); a new reference's m is 0, its var m the
        # bias prior's
        m, var_m = predict(level, t_s)
        if known is None:
            var_m = self._new_level_var[rec.channels]
        elif ref_id in rec.refused:
            var_m = predict(level, min(rec.refused[ref_id][1], t_s))[1]
        last = rec.state.last_update_s
        drift = cal.process_variance(0.0 if last is None else max(t_s - last, 0.0), rec.channels)
        d2 = sum(
            (a - b) ** 2 / (v + w + q)
            for a, b, v, w, q in zip(
                nu.tolist(), m.tolist(), var.tolist(), var_m.tolist(), drift.tolist(), strict=True
            )
        )
        gate = self._trust_gate[rec.channels]
        if known is None:
            refused = rec.untrusted.pop(ref_id, 0) + (d2 > gate)
            if d2 <= gate or refused >= self.config.trust_after:
                return taken
            rec.untrusted[ref_id] = refused
            reason = (
                f"reference error {d2:.1f} > {gate:.1f} (d2) off the sensor's estimate, a new"
                f" reference ({refused}/{self.config.trust_after}): spoofed?"
            )
            return Trust(f"{reason} not used", level, est)
        if d2 <= gate:
            rec.refused.pop(ref_id, None)
            return taken
        return Trust(self._held_out(rec, ref_id, t_s, d2, gate), level, est)

    def _scatter(self, rec: SensorRecord, ref_id: str, delta: np.ndarray, var: np.ndarray) -> None:
        """A reference's error δ (eq. (4)) of declared var v, taken or not, into the scatter of
        its successive differences (`quality.scatter_update`); while the scale ŝ of its last
        `SCATTER_WINDOW` is out of its band in a channel, the declared noise is wrong there,
        and it is said: a warning and a counter when it goes out (the declared sigma too small:
        `reference_noise_above_declared`; too large: `..._below_declared`), and the reason, with
        the factor √ŝ, in the sensor's state (`SensorRecord.noise`) while it stays out. A bias
        moving by a sigma from one scan to the next (a 3 s clock at 10 km) scatters them too.

        What is done about it is to say it, not to use ŝ: the gate's and the published
        covariance stay the declared ones. ŝ is learned from the very samples the trust gate
        judges, so a gate widened by it is a gate a spoofer widens (add noise to a GPS, then
        step it); and one reference's errors mix its radar's noise with its GPS's, so a scale
        put on the radar's covariance because a GPS under-declares would make every target's
        covariance wrong (the radar's is wrong when every reference of the sensor says so).
        The operator corrects the feed's declaration; `quality`'s NEES, with two references,
        says the same of the published covariance."""
        state = scatter_update(rec.scatter.get(ref_id, ScatterState()), delta, var, SCATTER_WINDOW)
        rec.scatter[ref_id] = state
        scale = scatter_scale(state, SCATTER_WINDOW)
        if scale is None:
            return
        lo, hi = self._scatter_band
        out = [(CHANNELS[c], float(s)) for c, s in enumerate(scale.tolist()) if not lo <= s <= hi]
        if not out:
            rec.noise.pop(ref_id, None)
            return
        high = any(s > hi for _, s in out)
        factors = ", ".join(f"{name} {math.sqrt(s):.3g}" for name, s in out)
        reason = (
            f"its errors scatter {factors} times their declared sigmas (band"
            f" {math.sqrt(lo):.2f}-{math.sqrt(hi):.2f}, {SCATTER_WINDOW} samples): a declared sigma"
            f" too {'small' if high else 'large'} (the radar's if all references say so, else its"
            " GPS)" + (", or a bias moving a sigma a scan" if high else "")
        )
        if ref_id not in rec.noise:
            rec.counters[f"reference_noise_{'above' if high else 'below'}_declared"] += 1
            log.warning("sensor %s: reference %s: %s", rec.sensor_id, ref_id, reason)
        rec.noise[ref_id] = reason

    def _held_out(self, rec: SensorRecord, ref_id: str, t_s: float, d2: float, gate: float) -> str:
        """Why a known reference's sample is refused; its run of refusals counted, and said once
        it reaches `trust_after` (a warning, `reference_held_out`). While its errors scatter
        beyond their declared sigmas (`_scatter`) the reason says that, not a jump; otherwise it
        names the calibrator that models a drift the level cannot follow.

        A drift is not followed past the level's memory: the line tells a step from a drift by
        how far the samples leave it within `trust_memory`, and a drift that curves off it as
        far in that time (a 3 s radar clock on a reference at 10 km) is, to the innovations
        alone, a step. A shorter memory follows it (4: the whole pass taken) and lets a 200 m
        GPS step back in after 13 s (6: 23 s; 10: never): the protection is what is given up.
        What follows such a drift is a model of it, not a wider gate."""
        n, since = rec.refused.get(ref_id, (0, t_s))
        rec.refused[ref_id] = (n := n + 1, since)
        noise = rec.noise.get(ref_id)
        cause = "GPS jump?" if noise is None else "its declared noise?"
        reason = f"reference error {d2:.1f} > {gate:.1f} (d2) off its recent level: {cause}"
        if n < self.config.trust_after:
            return f"{reason} not used" + ("" if noise is None else f": {noise}")
        modelled = self.config.transfer.calibrator.needs_rates  # (a time offset in its model)
        held = (
            f"{reason} not used, {n} samples in a row since t={since:.3f} s: "
            + (
                noise
                or "a GPS jump that persists, or a bias the calibrator does not model (a radar"
                " clock, a range gain) moving faster than the level follows"
            )
            + (
                " (its model's time offset not converged yet?)"
                if modelled
                else " (`bias_model` with time_offset_s, range_gain models them)"
            )
            + "; not taken back on its own"
        )
        if n == self.config.trust_after:
            rec.counters["reference_held_out"] += 1
            log.warning("sensor %s: %s", rec.sensor_id, held)
        return held

    def _gate(
        self, rec: SensorRecord, scan: OpenScan, now: float
    ) -> tuple[dict[str, tuple[ReferencePlot, Registered]], dict[str, str]] | None:
        """The references among an unlabelled scan's plots (taken out of its pending plots and
        labelled), and why the others have none; None to wait for GPS.

        Each plot's innovation is its error against the reference's GPS position, less the bias
        estimate δ̄ at its geometry, of variance var v + var δ̄; before the first calibration δ̄ = 0
        with the configured bias prior (`gate_prior_sigma`) as its variance, so that a large bias
        at a radar's first start is found, and the gate narrows as the estimate converges. The
        reference is the plot in the chi-square gate that is clearly the nearest
        (`clearly_nearest`, by `gate_margin`): clutter close beside it makes the scan ambiguous,
        not wrong. A plot that two references choose is neither's (they are too close to tell
        apart in this scan). Before the first calibration a plot so found is used only once
        `acquire_scans` scans have given one whose errors agree (`_acquired`): the first gate is
        wide, and a bias beyond its prior leaves the reference out of it while a clutter plot
        may be alone in it. The reference's GPS is registered once to each distinct plot time
        (a feed that stamps its plots with the scan's time needs one registration a scan).

        A scan that timed out while the reference's GPS had not registered some of its plots
        (no fix after them yet) and none registered is in its gate drops it for that reason,
        not as gated out: its plot may be one of those, and the scan's plots, gone out as
        targets, are gated again with them (`late_plots`, first) when the fix comes."""
        refs, wait = self.config.references, self.config.max_wait_s
        passed = not self.config.auto_references and all(rec.passed(r, scan, wait) for r in refs)
        if not (scan.complete or scan.timed_out or passed):
            return None
        late, scan.late_plots = scan.late_plots, None
        if not (scan.pending or late):
            reason = f"scan {scan.scan} has no plots to gate"
            return {}, {r: reason for r in self.config.references}
        cal = self.config.transfer.calibrator
        calibrated = cal.count(rec.state.calibration) > 0
        parts = [b for b in (late, scan.pending.columns() if scan.pending else None) if b]
        batch = parts[0] if len(parts) == 1 else concat(parts)
        out = 0 if late is None else len(late)  # its first rows went out already (`late_plots`)
        times = batch.data["t_s"].tolist()
        z, sigma = plot_arrays(batch, rec.channels)
        chosen: dict[str, tuple[int, Registered]] = {}
        # a reference found in the scan already (settled again for another's late fix) keeps
        # its verdict: its plot is gated once (`_acquired` counts it once)
        taken = scan.gated.union(scan.references)
        dropped = {r: rec.dropped.get(r, f"reference {r}: not used") for r in taken}
        refs = tuple(r for r in refs if r not in taken)
        registered = {}  # (each reference's waits first: `_acquired` takes a scan once)
        for ref_id in refs:
            at = {t_s: self.gps.at(ref_id, t_s) for t_s in dict.fromkeys(times)}  # once a time
            if any(self._waits(ref_id, r, scan, now) for r in at.values()):
                return None
            registered[ref_id] = at
        for ref_id in refs:
            at = registered[ref_id]
            regs = [at[t_s] for t_s in times]
            ok = [i for i, r in enumerate(regs) if r.verdict is Verdict.OK]
            candidates, kept, failed = self._built(
                rec, [regs[i] for i in ok], z[ok], sigma[ok], False
            )
            if candidates is None:
                detail = failed[min(failed)][0] if failed else regs[0].detail
                dropped[ref_id] = f"reference {ref_id}: {detail}"
                continue
            ok = [ok[j] for j in kept]
            delta, var_v = reference_error(candidates)
            if calibrated:
                est, est_var = at_reference(
                    self.config.transfer, rec.state.calibration, candidates.z, candidates.rate
                )
            else:
                prior = per_channel(self.config.gate_prior_sigma, rec.channels)
                est, est_var = np.zeros(rec.channels), np.square(prior)
            innovation = separate(delta, est)
            var = var_v + est_var
            result = clearly_nearest(
                mahalanobis2(innovation, diagonal_covariance(var)),
                self._gate_threshold[rec.channels],
                self.config.gate_margin,
            )
            if result.index is not None:
                j = result.index
                scan.gated.add(ref_id)
                if calibrated or self._acquired(rec, ref_id, delta[j], var_v[j]):
                    chosen[ref_id] = (ok[j], regs[ok[j]])
                    continue
                agree = len(rec.acquiring[ref_id])
                dropped[ref_id] = (
                    f"reference {ref_id} acquiring: its gated plots of {agree} of the"
                    f" {self.config.acquire_scans} scans it needs agree"
                )
                rec.counters["reference_acquiring"] += 1
                continue
            waiting = [r for r in regs if r.verdict in (Verdict.WAIT, Verdict.STALE)]
            if waiting and not result.in_gate:  # its plot may be one not registered yet
                dropped[ref_id] = f"reference {ref_id}: {waiting[0].detail}"
                continue
            what = "ambiguous" if result.in_gate > 1 else "gated out"
            dropped[ref_id] = (
                f"reference {ref_id} {what}: {result.in_gate} plots in its gate, none clearly"
                " the nearest"
                if result.in_gate > 1
                else f"reference {ref_id} {what}: 0 plots in its gate"
            )
            rec.counters[f"reference_{what.replace(' ', '_')}"] += 1
        shared = {
            i for r, (i, _) in chosen.items() for q, (j, _) in chosen.items() if q != r and i == j
        }
        for ref_id in [r for r, (i, _) in chosen.items() if i in shared]:
            dropped[ref_id] = f"reference {ref_id}: its plot is another reference's choice too"
            rec.counters["reference_shared"] += 1
            del chosen[ref_id]
        found_plots = {}
        for ref_id, (i, reg) in chosen.items():
            if i < out:
                scan.published.add(ref_id)
            plot = ReferencePlot(batch, i, ref_id)
            scan.references[ref_id] = plot
            found_plots[ref_id] = (plot, reg)
            rec.phases_s[ref_id] = plot.t_s - scan.t_s  # (`passed`)
        scan.pending.drop({i - out for i, _ in chosen.values() if i >= out})
        return found_plots, dropped

    def _acquired(self, rec: SensorRecord, ref_id: str, delta: np.ndarray, var: np.ndarray) -> bool:
        """Whether the gated plot of an uncalibrated sensor's reference, of error δ (eq. (4)) and
        var v, confirms the plots gated before it: it is used once `acquire_scans` of them agree.

        The reference's errors are its radar's bias plus noise, the same bias from scan to scan;
        a clutter plot's error is wherever the clutter fell in the gate. So the errors kept so
        far, of inverse-variance mean δ̄ₐ and var δ̄ₐ = 1 / Σ (1 / vⱼ), take δ when

            d² = Σ (δ - δ̄ₐ)² / (v + var δ̄ₐ) <= γ     (the association gate's chi-square)

        and are replaced by δ alone otherwise (a run of clutter, or clutter before the
        reference came into the gate). A scan whose gate held no plot, or an ambiguous one,
        leaves them as they are (Pd < 1). Two clutter plots of independent scans agreeing in
        a gate of the radar's covariance, out of the prior's, is rare; three, rarer still."""
        kept = rec.acquiring.get(ref_id, [])
        if kept:
            first = kept[0][0]
            weights = np.array([1.0 / v for _, v in kept])
            offsets = np.array([separate(d, first) for d, _ in kept])
            var_mean = 1.0 / weights.sum(axis=0)
            mean = first + var_mean * (weights * offsets).sum(axis=0)
            d2 = float(np.sum(np.square(separate(delta, mean)) / (var + var_mean)))
            if d2 > self._gate_threshold[rec.channels]:
                kept = []
        kept = [*kept, (np.asarray(delta, dtype=np.float64), np.asarray(var, dtype=np.float64))]
        if len(kept) >= self.config.acquire_scans:
            rec.acquiring.pop(ref_id, None)
            return True
        rec.acquiring[ref_id] = kept
        return False
