"""A radar's scans and their order: plots filed in open scans, scans closed in order.

A plot enters when it is plausible for its radar (`plausibility`: its time and scan number
against the radar's recent plots, which also give the service's number of its scan). It is
refused as `late` when its scan is closed already, as a `duplicate` when its plot_id is in its
scan already. A scan is complete when a plot of a scan `reorder_scans` + 1 later arrives (plots
of a scan that arrive after later scans began, within that window, are filed as if in order), or
at once for a `RadarScan`; it times out `max_wait_s` (on the service's clock) after it opened.
Scans are settled in order, the oldest first, and close in order: a scan closes once it is
settled and complete (or timed out) and no earlier scan is open, so that a scan number ahead
of the others (forged, or a plot early) never closes before them, which would make their plots
late. Scan numbers skipped between two closed scans are counted (`scans_skipped`) and reported.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

from errxfer.schemas.codec import Refused
from errxfer.schemas.messages import Quality, RadarPlot
from errxfer.services.core.calibration import ForgettingState
from errxfer.services.core.correction import ScanCalibration, SensorState, TransferConfig
from errxfer.services.core.quality import QualityState
from errxfer.services.core.spatial import AlphaFit
from errxfer.services.correction.plausibility import Bounds, Sample, Source


@dataclass
class OpenScan:
    """One scan still open: its references' plots (once found), the plots waiting for its
    calibration, and the calibration once it is set."""

    scan: int
    opened_at: float
    t_s: float  # the data time of its first plot
    pending: list[RadarPlot] = field(default_factory=list)
    seen: set[int] = field(default_factory=set)
    references: dict[str, RadarPlot] = field(default_factory=dict)
    labelled: bool = False
    complete: bool = False
    timed_out: bool = False  # waited `max_wait_s` with no earlier scan open, or failed
    calibration: ScanCalibration | None = None
    reference_ids: tuple[str, ...] = ()  # the references its calibration used
    transfer: TransferConfig | None = None  # the transfer it was calibrated with


@dataclass
class SensorRecord:
    """One radar: its calibration state, its open scans and the number through which its scans
    are closed, its clock epochs, the level of its trust gate, and its counters; the references
    its last calibrated scan used and why the others were not, and its leave-one-out quality."""

    sensor_id: str
    state: SensorState
    channels: int = 2  # 3 for a radar whose plots carry elevation
    open: dict[int, OpenScan] = field(default_factory=dict)
    last_plot_recv_s: float | None = None
    closed_through: int = -1
    last_reference: str | None = None
    counters: Counter[str] = field(default_factory=Counter)
    # per reference: the level of the innovations used, for its trust gate
    trust: dict[str, ForgettingState] = field(default_factory=dict)
    source: Source = field(default_factory=Source)  # its recent clock and scan counter
    references: tuple[str, ...] = ()  # the references of its last calibrated scan
    dropped: dict[str, str] = field(default_factory=dict)  # the others of that scan, and why
    quality_state: QualityState = field(default_factory=QualityState)
    quality: Quality | None = None  # its wire message after its last scan with a leave-one-out
    alpha_fit: AlphaFit | None = None  # α of eq. (1) fitted online (`fit_alpha`), or not fitted

    @property
    def next_scan(self) -> int:
        """The service's number for a scan after every scan the sensor has had."""
        return max([self.closed_through, *self.open]) + 1

    def file(
        self,
        plot: RadarPlot,
        now: float,
        bounds: Bounds,
        reorder_scans: int,
        references: tuple[str, ...],
    ) -> int:
        """File one plot in its open scan (a later scan completes the earlier ones), a
        reference's (first) plot as that reference's in its scan; refused when implausible, late
        or repeated. Returns the service's number of its scan (the plot's own, unless the
        radar's counter was reset or jumped)."""
        admission = self.source.admit(Sample(plot.t_s, now, plot.scan), bounds, self.next_scan)
        k = self.source.scan_of(admission)
        if k <= self.closed_through:
            raise Refused(
                "late",
                f"scan {plot.scan} of {plot.sensor_id} is closed (through {self.closed_through})",
            )
        scan = self.open.get(k)
        if scan is not None and plot.plot_id in scan.seen:
            raise Refused(
                "duplicate", f"plot {plot.plot_id} of scan {plot.scan} of {plot.sensor_id} again"
            )
        self.source.commit(admission)
        for j, open_scan in self.open.items():
            if j < k - reorder_scans:
                open_scan.complete = True
        if scan is None:
            scan = self.open[k] = OpenScan(k, opened_at=now, t_s=plot.t_s)
        scan.seen.add(plot.plot_id)
        self.counters["plots"] += 1
        self.last_plot_recv_s = now
        scan.labelled |= plot.target_id is not None
        ref = plot.target_id if plot.target_id in references else None
        if ref is not None and ref not in scan.references and scan.calibration is None:
            scan.references[ref] = plot
        else:
            scan.pending.append(plot)
        return k

    def waiting(self) -> bool:
        """Some plot waits for its scan's calibration."""
        return any(
            s.pending or (bool(s.references) and s.calibration is None) for s in self.open.values()
        )

    def in_order(
        self, now: float, max_wait_s: float, skipped: list[tuple[str, int, int]]
    ) -> Iterator[OpenScan]:
        """The open scans, the oldest first, each with `timed_out` set, for the caller to
        settle (its calibration set, its pending plots corrected) or to stop at. A settled scan
        then closes, unless an earlier one is still open; numbers skipped before it are counted
        and go in `skipped` (sensor, first, last)."""
        earlier_open = False
        for k in sorted(self.open):
            scan = self.open[k]
            scan.timed_out = not earlier_open and now - scan.opened_at >= max_wait_s
            yield scan
            scan.pending = []
            earlier_open |= not (scan.complete or scan.timed_out)
            if not earlier_open:
                del self.open[k]
                if self.closed_through >= 0 and k > self.closed_through + 1:
                    # Scan numbers never seen: lost in transit (e.g. beyond the publishers'
                    # history across a restart), or scans without a plot. Reported, never silent.
                    self.counters["scans_skipped"] += k - self.closed_through - 1
                    skipped.append((self.sensor_id, self.closed_through + 1, k - 1))
                self.closed_through = k
