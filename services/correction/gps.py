"""The references' GPS: fixes filed in a bounded history per reference, registered to a plot's time.

A fix enters in its own frame (local x, y, z, or a geodetic fix as ECEF), the same frame as its
reference's earlier fixes. It is refused at a radar site (within `min_site_range_m`: a receiver's
fix at (0, 0) or at the antenna gives no reference error), and when its time or the speed it
implies does not fit the reference's recent fixes (`plausibility`). When the reference switches
epochs (a confirmed clock change or relocation), the fixes of the other epoch leave its history.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from errxfer.schemas.codec import Refused
from errxfer.schemas.messages import GpsFix
from errxfer.services.core.frames import Frame, Site, geodetic_to_ecef
from errxfer.services.core.plausibility import Implausible, Sample, Source
from errxfer.services.core.registration import Added, Fix, GpsHistory, Registered

if TYPE_CHECKING:
    from errxfer.services.correction.engine import EngineConfig

log = logging.getLogger(__name__)
GAPS = 10  # a reference's recent gaps between fixes that tell its GPS's pace (`silent`)


def at_site(
    position_m: np.ndarray, frame: Frame, sites: list[tuple[str, Site]], min_range_m: float
) -> str | None:
    """Where a position (x, y, z; z NaN if unknown) in `frame` lies within `min_range_m` of one
    of the sites, or None. Sites not given in that frame are skipped."""
    for name, site in sites:
        try:
            p = site.local(position_m, frame)
        except ValueError:
            continue
        x, y, z = p.tolist()
        near = near_site(x, y, z, name, min_range_m)
        if near is not None:
            return near
    return None


def overhead(x: float, y: float, name: str, min_range_m: float) -> str | None:
    """Where a position (x, y) in a site's own frame, with a height, lies above the site: within
    `min_range_m` of it across the ground d = √(x² + y²) (and at d = 0 whatever the bound, where
    a bearing is no number), the reason a reference is not used there; or None."""
    d = math.hypot(x, y)
    if d < min_range_m or d == 0.0:
        return (
            f"GPS {d:.1f} m from {name} across the ground (within {min_range_m:g} m):"
            " overhead, its bearing undefined"
        )
    return None


def near_site(x: float, y: float, z: float, name: str, min_range_m: float) -> str | None:
    """Where a position (x, y, z) in a site's own frame (z NaN if unknown) lies within
    `min_range_m` of it, the range r = |p| (horizontal without a height), or None."""
    r = math.hypot(x, y) if math.isnan(z) else math.hypot(x, y, z)
    if r < min_range_m:
        return f"{r:.1f} m from {name} (within {min_range_m:g} m)"
    return None


class GpsIntake:
    """Each reference's GPS history and its epochs (its recent clock and position)."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.histories: dict[str, GpsHistory] = {
            r: GpsHistory(config.gps_history) for r in config.references
        }
        self.sources: dict[str, Source] = {r: Source() for r in config.references}
        self.last_recv_s: dict[str, float] = {}  # when each reference's latest fix came
        # each reference's recent gaps between two fixes' arrivals (`silent`)
        self.gaps_s: dict[str, deque[float]] = {}
        self._said_sparse: set[str] = set()  # the references said `sparse`, until they are not
        cal = config.transfer.calibrator
        # the reference's rates (from its GPS velocity) enter only a time offset's Jacobian
        self._rates = cal.needs_rates

    def at(self, reference_id: str, t_s: float) -> Registered:
        """The reference's GPS registered to a plot's time t_s (`registration`), at its radar
        reflecting centre: with a lever arm L (`lever_arm_m`, the antenna L ahead along the
        track) the position p - L·v/|v|, v its GPS velocity there (in the fixes' frame, a local
        fix without a height horizontally), which a single fix does not give: then as it is."""
        history = self.histories[reference_id]
        lever = self.config.lever_arm_m.get(reference_id, 0.0)
        reg = history.at(t_s, self.config.max_gps_age_s, self._rates or bool(lever))
        if not lever or reg.position_m is None or reg.v_mps is None:
            return reg
        v = np.nan_to_num(reg.v_mps)
        speed = float(np.linalg.norm(v))
        position = reg.position_m - lever * v / speed if speed > 0 else reg.position_m
        return reg._replace(position_m=position, v_mps=reg.v_mps if self._rates else None)

    def silent(self, reference_id: str, at_s: float) -> bool:
        """The reference's GPS has stopped (a dropout): a fix of it came once, but none in the
        g + `max_wait_s` before `at_s` (on the service's clock), g the longest of its recent
        gaps between two fixes' arrivals (`GAPS` of them) or `max_gps_age_s` if longer. A feed
        that keeps up with its plots, however late, brings a fix at least every
        `max_gps_age_s` (or its plots could not be registered), and every g at the pace it has
        shown (a feed that sends its fixes in bursts too); one that has never sent is waited
        for (it may start after its radar). A dropout's own gap is learned too, and leaves the
        window after `GAPS` fixes: a second dropout right after it is waited for longer."""
        last = self.last_recv_s.get(reference_id)
        if last is None:
            return False
        gaps = self.gaps_s.get(reference_id, ())
        quiet = max([self.config.max_gps_age_s, *gaps]) + self.config.max_wait_s
        return at_s - last > quiet

    def sparse(self, reference_id: str) -> bool:
        """The reference's fixes have come further apart than `max_gps_age_s`, each of its
        last `GAPS` (a GPS slower than the configuration allows, not a dropout): no plot
        between two of them registers (`STALE`), and no fix out of order will fill the gap."""
        gaps = self.gaps_s.get(reference_id, ())
        return len(gaps) == GAPS and min(gaps) > self.config.max_gps_age_s

    def _say_sparse(self, reference_id: str) -> None:
        """A warning once the reference's GPS has become `sparse`, and again only after it has
        come back within `max_gps_age_s`."""
        if self.sparse(reference_id) == (reference_id in self._said_sparse):
            return
        self._said_sparse ^= {reference_id}
        if reference_id in self._said_sparse:
            log.warning(
                "reference %s: its fixes come %.1f s or more apart, beyond max_gps_age_s %.1f s:"
                " no plot between two of them can be registered (--max-gps-age)",
                reference_id,
                min(self.gaps_s[reference_id]),
                self.config.max_gps_age_s,
            )

    @property
    def references(self) -> tuple[str, ...]:
        """The configured references, then (`auto_references`) every other target whose GPS
        came, in the order its first fix did."""
        return tuple(self.histories)

    def take(self, fix: GpsFix, now: float, sites: list[tuple[str, Site]]) -> None:
        """File a fix of a reference, or refuse it (`Refused`, with the reason); with
        `auto_references`, the first fix of another target makes it a reference, up to
        `max_references`."""
        history = self.histories.get(fix.target_id)
        if history is None and not self.config.auto_references:
            raise Refused("not_a_reference", f"GPS of {fix.target_id}, not a configured reference")
        if history is None and len(self.histories) >= self.config.max_references:
            raise Refused(
                "too_many_references", f"GPS of {fix.target_id}: {len(self.histories)} already"
            )
        if history is None:
            history = GpsHistory(self.config.gps_history)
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
        near = at_site(np.array([x, y, z]), frame, sites, self.config.min_site_range_m)
        if near is not None:
            raise Refused("at_site", f"GPS fix of {fix.target_id} {near}")
        source, bounds = self.sources.get(fix.target_id) or Source(), self.config.plausibility
        try:
            admission = source.admit(Sample(fix.t_s, now, None, (x, y, z), fix.sigma_m), bounds)
        except Implausible as exc:
            raise Refused(exc.reason, exc.detail) from None
        added = history.add(Fix(fix.t_s, x, y, fix.sigma_m, z, fix.sigma_z_m, frame))
        if added is Added.DUPLICATE:
            raise Refused("duplicate", f"GPS fix of {fix.target_id} at {fix.t_s} s again")
        if added is Added.TOO_OLD:
            raise Refused("out_of_order", f"GPS fix at {fix.t_s} s is older than the history kept")
        source.commit(admission)
        last = self.last_recv_s.get(fix.target_id)
        self.last_recv_s[fix.target_id] = now
        if last is not None:
            gap = max(now - last, 0.0)
            self.gaps_s.setdefault(fix.target_id, deque(maxlen=GAPS)).append(gap)
            # (`sparse` changes only with a gap beyond max_gps_age_s, or back within it)
            if (gap > self.config.max_gps_age_s) != (fix.target_id in self._said_sparse):
                self._say_sparse(fix.target_id)
        self.histories.setdefault(fix.target_id, history)
        self.sources.setdefault(fix.target_id, source)
        if admission.index != 0 and len(source.epochs) > 1:
            # The reference switched epochs (a confirmed clock change or relocation, or back
            # from one): the fixes that do not fit this one are the other's, and no plot of
            # this one may be registered to them.
            epoch, kept = source.epochs[0], GpsHistory(self.config.gps_history)
            for f in history:
                s = Sample(f.t_s, epoch.recv_s, None, (f.x_m, f.y_m, f.z_m), f.sigma_m)
                if epoch.misfit(s, bounds) is None:
                    kept.add(f)
            self.histories[fix.target_id] = kept
