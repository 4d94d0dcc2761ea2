"""A radar's scans and their order: plots filed in open scans, scans closed in order.

A plot enters when it is plausible for its radar (`plausibility`: its time and scan number
against the radar's recent plots, which also give the service's number of its scan). It is
refused as `late` when its scan is closed already (unless it reopens it, below), as a
`duplicate` when its plot_id is in its scan already. A scan is complete when a plot of a scan
`reorder_scans` + 1 later arrives (plots of a scan that arrive after later scans began, within
that window, are filed as if in order), or at once for a scan that came as one message. It
times out (what it waits for, a reference's GPS, waited for no more) `max_wait_s` after the
later of its last plot's arrival and, while it is not complete, its next scan's due time, on
the service's clock:

    timed out  <=>  now - max(r_last, r_open + P) >= max_wait_s     (not complete)
                    now - r_last >= max_wait_s                      (complete)

with r_open, r_last the arrival of its first and its latest plot and P the radar's scan period
when its first plot came (`Source.longest_period_s`: the longest of its recent periods on the
data clock, so that a radar that slows is waited for at once; unknown on a radar's first scan:
its last plot alone). A scan still receiving plots is not over, nor is one whose radar is
still turning through it: a rotating radar that sends each plot at its own detection time
spreads a scan over its period P, a plot after every target it passes, with gaps between two
that can be most of P; a time-out from the scan's first plot alone closed a 12 s radar's scans
a second in, and refused the rest of each as `late`. Once a later scan
began, no plot of it is due any more: it waits `max_wait_s` after its last (a 1 s radar's scan
of plots stamped and sent at the scan's time, after its first, as before). A feed that stops
has its last scan time out `max_wait_s` after its due time (or its last plot, if later).
A labelled scan is settled once every reference's plot is in it, or at its end; a reference
whose plot is `overdue` (`max_wait_s` past the point of the scan where it came in its latest
scan with it) holds it no longer, and a plot of it that comes after all settles it again.
Scans are settled in order, the oldest first, and close in order: a scan closes once it is
settled and complete (or timed out) and no earlier scan is open, so that a scan number ahead
of the others (forged, or a plot early) never closes before them, which would make their plots
late. Scan numbers skipped between two closed scans are counted (`scans_skipped`) and reported.

A time-out is a guess that the scan is over, and can be wrong: a radar's first scan (its plots
more than `max_wait_s` apart, no period known yet), a radar that slowed, a sector scan that came
back late; or the reference's GPS came later than `max_wait_s` behind its plot. So the latest
closed scan opens again (`SensorRecord.reopen`, counted `scans_reopened`) for a plot of it while
no later scan has begun, and for its reference's fix that registers the plot while no later
scan is calibrated (the state's samples go in scan order), once no other reference it timed out
for still waits; what it held went out, and what comes now is filed in it and settled (a plot
is never lost to a wrong guess; a late fix still calibrates the radar for the scans after). An
unlabelled scan keeps its plots for that (`late_plots`: the reference's may be one its GPS had
not registered), gated when the fix comes; a reference plot that went out as a target is used
then, not published again (`published`).

Plots are filed as columns (`Columns` of `RadarScanColumns`): a scan that came as one message is
one batch, a plot that came alone a batch of one row, and both take the same way. A batch is
judged as its plots would be one by one (`Source.admit_batch`); when that is not a plain yes
(its radar's first plots, a jump, a repeated plot id), its rows are filed one by one.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from errxfer.schemas.codec import Refused
from errxfer.schemas.columns import Columns, concat
from errxfer.schemas.messages import Quality, RadarPlot
from errxfer.services.core.altitude import AltitudeState
from errxfer.services.core.correction import ScanCalibration, SensorState, TransferConfig
from errxfer.services.core.plausibility import Bounds, Implausible, Sample, Source
from errxfer.services.core.quality import QualityState, ScatterState
from errxfer.services.core.spatial import AlphaFit
from errxfer.services.core.trend import TrendState
from errxfer.services.correction.wire import SIGMA, Z


class Plots:
    """A scan's pending plots as column batches, joined when they are read; to the reference
    finder a sequence of `RadarPlot` (`len`, index, iteration, `drop`)."""

    def __init__(self) -> None:
        self._parts: list[Columns] = []

    def add(self, batch: Columns) -> None:
        if len(batch):
            self._parts.append(batch)

    def columns(self) -> Columns:
        """All of them, as one batch (kept so)."""
        if len(self._parts) > 1:
            self._parts = [concat(self._parts)]
        return self._parts[0]

    def __len__(self) -> int:
        return sum(len(p) for p in self._parts)

    def __iter__(self) -> Iterator[RadarPlot]:
        if self._parts:
            yield from self.columns().messages()  # type: ignore[misc]

    def __getitem__(self, i: int) -> RadarPlot:
        plot = self.columns().row(i)
        assert isinstance(plot, RadarPlot)
        return plot

    def drop(self, rows: set[int]) -> None:
        """The plots at these rows taken out (a reference's, found by gating)."""
        if rows:
            self._parts = [Plots.without(self.columns(), sorted(rows))]

    @staticmethod
    def without(batch: Columns, rows: list[int]) -> Columns:
        """A batch without these rows (in order): where they are its first or its last rows (a
        reference's plot first in its scan), the others are one run, taken as a slice (views
        of the columns, no copy); else by a mask."""
        n, k = len(batch), len(rows)
        if rows == list(range(k)):
            return batch.select(slice(k, n))
        if rows == list(range(n - k, n)):
            return batch.select(slice(0, n - k))
        keep = np.empty(n, dtype=bool)
        keep.fill(True)  # (np.ones costs more, on a scan's few rows)
        keep[rows] = False
        return batch.select(keep)


class ReferencePlot(NamedTuple):
    """A reference's plot in its scan: row `row` of a batch of the scan's columns, as reference
    `target_id`'s (its own label, or the reference the gate found it to be). Its numbers are
    read from the columns; its `RadarPlot` is built only where a message needs one."""

    batch: Columns
    row: int
    target_id: str

    @property
    def t_s(self) -> float:
        return float(self.batch.data["t_s"][self.row])

    @property
    def scan(self) -> int:
        """The radar's own number of its scan."""
        return self.batch.scan

    def values(self, channels: int) -> list[float]:
        """z then sigma (2·channels numbers): range m, bearing rad[, elevation rad] and their
        sigmas, as floats (for the caller to make one array of several plots' at once)."""
        d, i = self.batch.data, self.row
        return [float(d[name][i]) for name in Z[channels] + SIGMA[channels]]

    def plot(self) -> RadarPlot:
        """The plot as its wire message, labelled as the reference's."""
        plot = self.batch.row(self.row)
        assert isinstance(plot, RadarPlot)
        if plot.target_id != self.target_id:
            plot = plot.model_copy(update={"target_id": self.target_id})
        return plot


@dataclass
class OpenScan:
    """One scan still open: its references' plots (once found), the plots waiting for its
    calibration, and the calibration once it is set."""

    scan: int
    opened_at: float
    t_s: float  # the data time of its first plot
    due_at: float  # when its next scan is due: opened_at + the radar's period (if known)
    last_at: float  # when its latest plot was filed
    t_last_s: float = -math.inf  # the latest data time of its plots
    pending: Plots = field(default_factory=Plots)
    seen: set[int] = field(default_factory=set)  # its plot ids (those `filed`, once asked)
    filed: list[np.ndarray] = field(default_factory=list)  # plot id columns not in `seen` yet
    references: dict[str, ReferencePlot] = field(default_factory=dict)
    labelled: bool = False
    complete: bool = False
    timed_out: bool = False  # waited out (`SensorRecord.in_order`) or failed
    calibration: ScanCalibration | None = None
    reference_ids: tuple[str, ...] = ()  # the references its calibration used
    transfer: TransferConfig | None = None  # the transfer it was calibrated with
    # the references whose GPS it timed out waiting for (no fix after their plots, or none
    # near them: a fix out of order may fill the gap), unused
    gps_late: tuple[str, ...] = ()
    # an unlabelled scan's plots that went out while the GPS of a `gps_late` reference had not
    # registered them all: one of them may be its plot, gated when the fix comes (`reopen`)
    late_plots: Columns | None = None
    # the references whose plots went out as targets (dropped from it, or found among
    # `late_plots`): a reopen that uses them does not publish them again
    published: set[str] = field(default_factory=set)
    # the references an unlabelled scan's gate found a plot of (`ReferenceFinder._gate`): a
    # gate again (for another's late fix, its later plots) leaves them as they were
    gated: set[str] = field(default_factory=set)

    def late_times(self, reference_id: str) -> list[float]:
        """The times of its plots that may be the reference's (its own plot, or in an
        unlabelled scan every plot: `late_plots`) if it stopped waiting for the reference's
        GPS (`gps_late`), for a fix that registers them to settle it again; none otherwise."""
        if reference_id not in self.gps_late:
            return []
        if self.late_plots is not None:
            return self.late_plots.data["t_s"].tolist()
        return [self.references[reference_id].t_s]

    def repeats(self, ids: list[int]) -> bool:
        """Whether one of these plot ids is in the scan already. The ids filed are put in
        `seen` only when a later batch of the scan asks (a scan that came whole never does)."""
        for column in self.filed:
            self.seen.update(column.tolist())
        self.filed.clear()
        return not self.seen.isdisjoint(ids)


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
    trust: dict[str, TrendState] = field(default_factory=dict)
    # per reference with a level: its latest sample used, its time and geometry (z, rate), for
    # the next update to move the level along its path (`Trust.after`; not in the snapshot)
    paths: dict[str, tuple[float, np.ndarray, np.ndarray | None]] = field(default_factory=dict)
    # per reference without a level yet: its consecutive samples the trust gate refused
    untrusted: dict[str, int] = field(default_factory=dict)
    # per reference, before the sensor's first calibration: the errors δ and var v of its
    # gated plots that agree so far (`ReferenceFinder._acquired`; not in the snapshot: a
    # restart before the first calibration acquires anew), gone with the sensor
    acquiring: dict[str, list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    # per reference with one: its consecutive samples refused, and the time of the first
    refused: dict[str, tuple[int, float]] = field(default_factory=dict)
    # per reference: its errors' successive differences against their declared variance, and
    # while their scatter is out of its band, why (`ReferenceFinder._scatter`; not in the
    # snapshot: W samples after a restart judge it anew)
    scatter: dict[str, ScatterState] = field(default_factory=dict)
    noise: dict[str, str] = field(default_factory=dict)
    source: Source = field(default_factory=Source)  # its recent clock and scan counter
    references: tuple[str, ...] = ()  # the references of its last calibrated scan
    dropped: dict[str, str] = field(default_factory=dict)  # the others of that scan, and why
    quality_state: QualityState = field(default_factory=QualityState)
    quality: Quality | None = None  # its wire message after its last scan with a leave-one-out
    alpha_fit: AlphaFit | None = None  # α of eq. (1) fitted online (`fit_alpha`), or not fitted
    ordinal: int = 0  # its place in the engine's table, the order a tick settles sensors in
    last_closed: OpenScan | None = None  # its latest closed scan, which may reopen (`reopen`)
    altitude: AltitudeState | None = None  # its Mode C offset (`core.altitude`; not in snapshot)
    # per reference: its plot's arrival after its scan's first plot, in its latest scan with
    # it (`overdue`), or in an unlabelled feed its time after that plot's (`passed`); not in
    # the snapshot
    phases_s: dict[str, float] = field(default_factory=dict)

    @property
    def next_scan(self) -> int:
        """The service's number for a scan after every scan the sensor has had."""
        return max([self.closed_through, *self.open]) + 1

    def file(
        self,
        batch: Columns,
        now: float,
        bounds: Bounds,
        reorder_scans: int,
        references: Collection[str],
    ) -> tuple[set[int], list[tuple[int, Refused]]]:
        """File a batch of plots of one scan in its open scan (a later scan completes the
        earlier ones), each reference's (first) plot as that reference's in its scan; a plot is
        refused when implausible, late or repeated. Returns the service's numbers of the scans
        filed in (the plots' own, unless the radar's counter was reset or jumped) and the plots
        refused, by row."""
        t_s = batch.data["t_s"]
        n = len(t_s)
        source = self.source
        admission = source.admit_batch(t_s, now, batch.scan, bounds) if n > 1 else None
        if admission is None and n > 1:
            return self._rows(batch, now, bounds, reorder_scans, references)
        try:
            if admission is None:
                sample = Sample(float(t_s[0]), now, batch.scan)
                admission = source.admit(sample, bounds, self.next_scan)
            k = source.scan_of(admission)
            scan = self.open.get(k)  # (a closed scan open again, `reopen`, too)
            if scan is None and k <= self.closed_through:
                scan = self._reopenable(k)
            if scan is None and k <= self.closed_through:
                raise Refused(
                    "late",
                    f"scan {batch.scan} of {batch.sensor_id} is closed"
                    f" (through {self.closed_through})",
                )
            ids = batch.data["plot_id"]
            if scan is not None and scan.repeats(ids.tolist()):
                if n > 1:
                    return self._rows(batch, now, bounds, reorder_scans, references)
                raise Refused(
                    "duplicate",
                    f"plot {ids[0]} of scan {batch.scan} of {batch.sensor_id} again",
                )
        except Implausible as exc:
            return set(), [(row, Refused(exc.reason, exc.detail)) for row in range(n)]
        except Refused as exc:
            return set(), [(row, exc) for row in range(n)]
        source.commit(admission)
        if scan is not None and k not in self.open:
            self.reopen(scan)
        for j, open_scan in self.open.items():
            if j < k - reorder_scans:
                open_scan.complete = True
        if scan is None:
            period = source.longest_period_s
            due = now + period if period < math.inf else now
            scan = self.open[k] = OpenScan(k, now, float(t_s[0]), due, now)
        scan.last_at = now
        scan.t_last_s = max(scan.t_last_s, float(t_s[0] if n == 1 else t_s.max()))
        scan.filed.append(ids)
        self.counters["plots"] += n
        self.last_plot_recv_s = now
        targets = batch.data.get("target_id")
        if targets is not None:
            labels = targets.tolist()
            names = set(labels)
            names.discard(None)
            scan.labelled |= bool(names)
            if scan.calibration is not None and names and self._comes_late(scan, names, references):
                scan.calibration, scan.transfer = None, None  # settled again, with it
            if scan.calibration is None and names:
                known = len(scan.references)
                batch = self._take_references(scan, batch, labels, names, references)
                for ref_id in list(scan.references)[known:]:
                    self.phases_s[ref_id] = now - scan.opened_at
        scan.pending.add(batch)
        return {k}, []

    @staticmethod
    def _take_references(
        scan: OpenScan,
        batch: Columns,
        labels: list[str | None],
        names: set[str],
        references: Collection[str],
    ) -> Columns:
        """Each configured reference's first plot filed as that reference's in its scan (out
        of the batch: its rows' `labels`, the labels in it `names`); the rest of the batch, to
        wait for the scan's calibration."""
        found = names.intersection(references).difference(scan.references)
        if not found:
            return batch
        rows = sorted(labels.index(t) for t in found)  # each one's first row, in row order
        for i in rows:
            t = labels[i]
            assert t is not None
            scan.references[t] = ReferencePlot(batch, i, t)
        return Plots.without(batch, rows)

    def _comes_late(self, scan: OpenScan, names: set[str], references: Collection[str]) -> bool:
        """A configured reference's plot comes into a scan settled without a reference (it was
        `overdue`, or missing at the scan's end), no later scan calibrated with one yet (the
        state's samples go in scan order): the scan is settled again, with it; what went out
        went out `bias_only`."""
        if scan.reference_ids or not names.intersection(references).difference(scan.references):
            return False
        return not any(s.reference_ids for k, s in self.open.items() if k > scan.scan)

    def overdue(self, reference_id: str, scan: OpenScan, now: float, max_wait_s: float) -> bool:
        """The reference's plot is not coming in this open scan, by `now`: `max_wait_s` past
        its arrival after its scan's first plot in its latest scan with it (`phases_s`: a
        rotating radar passes a reference at the same point of each scan, its azimuth moving
        little from one scan to the next). Unknown before its first plot: waited for. A plot
        that comes after all settles the scan again (`_comes_late`)."""
        phase = self.phases_s.get(reference_id)
        return phase is not None and now - scan.opened_at > phase + max_wait_s

    def passed(self, reference_id: str, scan: OpenScan, max_wait_s: float) -> bool:
        """An unlabelled scan's plots have passed the reference's: one of the scan's plots is
        `max_wait_s` later in it, on the data clock, than the reference's was in its latest
        scan found (`phases_s`, its time after its scan's first plot's; a rotating radar that
        stamps each plot at its detection time: the beam passed it, and a plot of it or of
        clutter beside it is in). A radar that stamps its plots with the scan's time never
        passes: its scans are gated at their end."""
        phase = self.phases_s.get(reference_id)
        return phase is not None and scan.t_last_s - scan.t_s > phase + max_wait_s

    def _rows(
        self,
        batch: Columns,
        now: float,
        bounds: Bounds,
        reorder_scans: int,
        references: Collection[str],
    ) -> tuple[set[int], list[tuple[int, Refused]]]:
        """A batch filed one row at a time (exactly as plots that came alone)."""
        filed: set[int] = set()
        refused: list[tuple[int, Refused]] = []
        for row in range(len(batch)):
            ks, why = self.file(
                batch.select(slice(row, row + 1)), now, bounds, reorder_scans, references
            )
            filed |= ks
            refused += [(row, exc) for _, exc in why]
        return filed, refused

    def _reopenable(self, k: int) -> OpenScan | None:
        """Closed scan k, if a plot of it may open it again (`reopen`: the latest closed, by
        its time-out before a later scan began, and none has), or None (the plot is `late`)."""
        scan = self.last_closed
        if scan is None or scan.scan != k or scan.complete or self.open:
            return None
        return scan

    def reopen(self, scan: OpenScan) -> None:
        """The latest closed scan open again, for a plot of it (`_reopenable`) or its
        reference's GPS (`late_times`) that came after it timed out. A plot's radar was not done
        with it: a rotating radar's first scan (no period known, it timed out `max_wait_s`
        after its latest plot, in the gap between two targets), a scan when the radar slows
        (its period, 4 s, waited for, then 12 s taken), a sector scan that comes back
        irregularly. A fix: GPS later than `max_wait_s` behind a reference late in its scan
        (`CorrectionEngine.take_gps`). What the scan held went out; what comes now is filed in
        it: with its calibration, if that used a reference, else (a labelled scan: its
        reference's plot may come, or its GPS did) settled again, the state unchanged by the
        first settling (`calibrate` with no reference changes none). It times out as before,
        `max_wait_s` after its latest plot (its due time passed): no scan is held for ever, and
        it closes before the later scans open (their numbers are higher)."""
        if not scan.reference_ids and (scan.labelled or scan.late_plots is not None):
            scan.calibration, scan.transfer = None, None
        scan.timed_out, scan.gps_late = False, ()
        if scan.scan not in self.open:
            assert scan is self.last_closed
            self.open[scan.scan] = scan
            self.counters["scans_reopened"] += 1

    def late_scan(self) -> OpenScan | None:
        """The scan a reference's late fix may still calibrate (`reopen`): the earliest of the
        latest closed scan and the open ones that stopped waiting for a reference's GPS
        (`gps_late`), unless a later one is calibrated with a reference (the state's samples
        go in scan order); or None."""
        closed = self.last_closed
        scans = [] if closed is None or closed.scan in self.open else [closed]
        scans += [self.open[k] for k in sorted(self.open)]
        for i, scan in enumerate(scans):
            if scan.gps_late:
                later = scans[i + 1 :]
                return None if any(s.reference_ids for s in later) else scan
        return None

    def waiting(self) -> bool:
        """Some plot waits for its scan's calibration."""
        return any(
            s.pending or (bool(s.references) and s.calibration is None) for s in self.open.values()
        )

    def in_order(
        self, now: float, max_wait_s: float, skipped: list[tuple[str, int, int]]
    ) -> Iterator[OpenScan]:
        """The open scans, the oldest first, each with `timed_out` set (`max_wait_s` after
        the later of its last plot and, unless complete, its next scan's due time, and no
        earlier scan open), for the caller to settle (its calibration set, its pending plots
        corrected) or to stop at.
        A settled scan then closes, unless an earlier one is still open; numbers skipped before
        it are counted and go in `skipped` (sensor, first, last)."""
        earlier_open = False
        for k in sorted(self.open):
            scan = self.open[k]
            waited = now - (scan.last_at if scan.complete else max(scan.last_at, scan.due_at))
            scan.timed_out = not earlier_open and waited >= max_wait_s
            yield scan
            scan.pending = Plots()
            earlier_open |= not (scan.complete or scan.timed_out)
            if not earlier_open:
                del self.open[k]
                self.last_closed = scan
                if self.closed_through >= 0 and k > self.closed_through + 1:
                    # Scan numbers never seen: lost in transit (e.g. beyond the publishers'
                    # history across a restart), or scans without a plot. Reported, never silent.
                    self.counters["scans_skipped"] += k - self.closed_through - 1
                    skipped.append((self.sensor_id, self.closed_through + 1, k - 1))
                self.closed_through = k
