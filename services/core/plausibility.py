"""Is a sample plausible for its source? Judged against the source's own recent accepted samples.

A source is a radar (its plots) or a reference (its GPS fixes). It keeps up to two *epochs*, each
what its accepted samples say of the source's clock, its scan counter and (GPS) its position.
A sample at data time t, received at r, fits an epoch (t_e, r_e of its latest accepted sample,
t_e its latest data time) when

    t_e - J <= t <= t_e + J + max(0, r - r_e)              J = max_time_jump_s

(the data clock may not step by more than J, but runs on while the source is silent), and for a
radar plot of scan k, with k_e the epoch's highest scan and P the median of its recent scan
periods (each the data time from the first plot of one scan to the first of the next, per scan:
a radar that stamps each plot at its own detection time spreads a scan over its period, and the
time from a scan's last plot to the next's first is only the gap between two targets),

    k <= k_e + S + max(0, t - t_e) / P                     S = max_scan_jump (P unknown: S alone)
    not (k < k_e and t > t_e)                              (the counter went back, the clock on)

and for a GPS fix at p (σ its sigma), against the epoch's latest fix p_e, σ_e,

    |p - p_e| <= v_max·|t - t_e| + 5·sqrt(σ² + σ_e²)       v_max = max_speed_mps

A sample that fits no epoch is refused (`time_jump`, `scan_jump`, `implausible_speed`), and
nothing of it is kept but a candidate epoch: `confirm` consecutive refused samples, at as many
increasing times and received over at least `confirm_s`, that fit each other (a restart, a
clock change, a counter reset) make it an epoch, the least recently used of two being
forgotten (a whole scan at one time counts once; a burst, however long, never does, and one
good sample of the source among them starts the count again).
A single forged stamp is refused, and a source that returns to its old epoch after a burst that
was adopted is taken back at once: nothing good is lost to the burst.

Scan numbers are kept monotonic across epochs: each epoch maps its scans k to the service's
k + offset, its offset chosen whenever the source switches to it, so that its first scan follows
every scan the sensor has had. A counter reset, or a jump, neither makes later plots late nor
counts skipped scans that never were.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import lru_cache
from statistics import median
from typing import NamedTuple

import numpy as np

PERIODS_KEPT = 8  # recent scan periods of an epoch, for the median
GPS_SIGMAS = 5.0  # GPS noise allowed on top of the speed bound, in sigmas


class Implausible(ValueError):
    """A sample that fits none of its source's epochs, with the reason (`time_jump`,
    `scan_jump`, `implausible_speed`) and the detail a service's Rejection gives."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True, slots=True)
class Bounds:
    max_time_jump_s: float
    max_scan_jump: int
    max_speed_mps: float
    confirm: int
    confirm_s: float = 0.0


UNBOUNDED = Bounds(math.inf, 2**62, math.inf, 1, 0.0)


class Sample(NamedTuple):
    """What the guard needs of a plot or a fix."""

    t_s: float
    recv_s: float
    scan: int | None = None  # plots
    position_m: tuple[float, float, float] | None = None  # fixes (z NaN if unknown)
    sigma_m: float = 0.0


@dataclass(frozen=True, slots=True)
class Epoch:
    t_s: float
    recv_s: float
    scan: int = -1
    offset: int = 0
    periods_s: tuple[float, ...] = ()
    position_m: tuple[float, float, float] | None = None
    sigma_m: float = 0.0
    count: int = 1
    first_recv_s: float = 0.0  # a candidate's first sample's receive time
    scan_t_s: float = 0.0  # the data time of the first plot of its highest scan (`of` sets it)

    @classmethod
    def of(cls, s: Sample) -> Epoch:
        scan = -1 if s.scan is None else s.scan
        return cls(s.t_s, s.recv_s, scan, 0, (), s.position_m, s.sigma_m, 1, s.recv_s, s.t_s)

    def misfit(self, s: Sample, b: Bounds) -> tuple[str, str] | None:
        """Why s does not fit this epoch (reason, detail), or None."""
        ahead = s.t_s - self.t_s
        if not -b.max_time_jump_s <= ahead <= b.max_time_jump_s + max(0.0, s.recv_s - self.recv_s):
            return "time_jump", f"t_s {s.t_s} is {ahead:+.3f} s from the source's {self.t_s}"
        if s.scan is not None and self.scan >= 0:
            period = _period(self)
            most = self.scan + b.max_scan_jump + max(0.0, ahead) / period
            if s.scan > most or (s.scan < self.scan and ahead > 0):
                return "scan_jump", (
                    f"scan {s.scan} at t_s {s.t_s} after scan {self.scan} at {self.t_s}"
                    f" (at most {math.floor(most)})"
                )
        if s.position_m is not None and self.position_m is not None:
            d = _distance(s.position_m, self.position_m)
            slack = GPS_SIGMAS * math.hypot(s.sigma_m, self.sigma_m)
            if d > b.max_speed_mps * abs(ahead) + slack:
                speed = d / abs(ahead) if ahead else math.inf
                return "implausible_speed", (
                    f"{d:.1f} m in {abs(ahead):.3f} s from the fix at {self.t_s}: {speed:.0f} m/s"
                    f" > {b.max_speed_mps:g} m/s"
                )
        return None

    def after(self, s: Sample) -> Epoch:
        """The epoch once s is accepted in it."""
        newer = s.t_s >= self.t_s
        periods = self.periods_s
        scan_t_s = self.scan_t_s
        if s.scan is not None and s.scan > self.scan:
            scan_t_s = s.t_s
            if self.scan >= 0 and s.t_s > self.scan_t_s:
                periods = (*periods, (s.t_s - self.scan_t_s) / (s.scan - self.scan))[-PERIODS_KEPT:]
        return Epoch(  # (built directly, by position: this runs for every sample)
            s.t_s if s.t_s > self.t_s else self.t_s,  # max(), as it takes the first of ties
            s.recv_s,
            self.scan if s.scan is None or s.scan < self.scan else s.scan,
            self.offset,
            periods,
            s.position_m if newer else self.position_m,
            s.sigma_m if newer else self.sigma_m,
            self.count + (s.t_s > self.t_s),  # samples at a new time confirm
            self.first_recv_s,
            scan_t_s,
        )


def _distance(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """Euclidean distance, horizontal only when either has no height."""
    dz = a[2] - b[2]
    return math.hypot(a[0] - b[0], a[1] - b[1], 0.0 if math.isnan(dz) else dz)


@dataclass(frozen=True, slots=True)
class Admission:
    """A sample found plausible: in epoch `index` (-1: a new one, made by confirmation), the
    epoch as it is before the sample (a batch's: once its first plot is in, `sample` its
    latest)."""

    index: int
    epoch: Epoch
    sample: Sample


@dataclass
class Source:
    """One source's epochs (most recently used first) and its candidate epoch."""

    epochs: list[Epoch] = field(default_factory=list)
    candidate: Epoch | None = None

    def admit(self, s: Sample, b: Bounds, next_scan: int = 0) -> Admission:
        """The sample's admission, or `Implausible`. Nothing changes until `commit`, except the
        candidate a refused sample confirms (or starts). `next_scan` is the service's scan
        number a new epoch's first scan takes."""
        if not self.epochs:
            return Admission(-1, Epoch.of(s), s)
        misfits = []
        for i, epoch in enumerate(self.epochs):
            why = epoch.misfit(s, b)
            if why is None:
                return Admission(i, epoch if i == 0 else _renumbered(epoch, s, next_scan), s)
            misfits.append(why)
        c = self.candidate
        self.candidate = Epoch.of(s) if c is None or c.misfit(s, b) is not None else c.after(s)
        c = self.candidate
        if c.count >= b.confirm and c.recv_s - c.first_recv_s >= b.confirm_s:
            made = _renumbered(dataclasses.replace(c, count=1), s, next_scan)
            return Admission(-1, made, s)
        reason, detail = misfits[0]
        raise Implausible(reason, f"{detail}; not confirmed ({self.candidate.count}/{b.confirm})")

    def commit(self, a: Admission) -> None:
        """Keep an admitted sample (once the rest of the intake took it too)."""
        if a.index < 0:
            self.epochs = [a.epoch, *self.epochs][:2]
            self.candidate = None
        elif a.index == 0:
            self.epochs[0] = a.epoch.after(a.sample)
            self.candidate = None
        else:
            self.epochs.pop(a.index)
            self.epochs.insert(0, a.epoch.after(a.sample))
            self.candidate = None

    def admit_batch(self, t_s: np.ndarray, recv_s: float, scan: int, b: Bounds) -> Admission | None:
        """The admission of a batch of plots of one scan received at once, the plots at data
        times t_s in order, judged as `admit` judges them one by one: the first against the
        current epoch (`Epoch.misfit`), the i-th against the epoch its predecessors leave,
        received at recv_s (no slack), t_e(i) = max(t_e, t_0..t_(i-1)), its scan
        k₁ = max(k_e, scan) and period P₁ those the first plot leaves. As array operations on
        a_i = t_i - t_e(i): every |a_i| within J when its extremes are, and since the scan bound
        grows with a_i, scan <= k₁ + S + max(0, min a)/P₁ bounds every row, and the counter
        goes back (scan < k₁) with the clock on for some row when max a > 0. None unless
        every plot fits the current epoch (then judge them one by one, exactly)."""
        if not self.epochs or len(t_s) < 2:
            return None
        e = self.epochs[0]
        first = Sample(float(t_s[0]), recv_s, scan)
        if e.misfit(first, b) is not None:
            return None
        after_first = e.after(first)
        latest_t = np.maximum.accumulate(t_s)  # t_0..t_i's latest, at each i
        ahead = t_s[1:] - np.maximum(latest_t[:-1], e.t_s)
        lo, hi = float(np.minimum.reduce(ahead)), float(np.maximum.reduce(ahead))
        j = b.max_time_jump_s
        if not (-j <= lo and hi <= j):
            return None
        k1 = after_first.scan
        if k1 >= 0:
            most = k1 + b.max_scan_jump + max(0.0, lo) / _period(after_first)
            if scan > most or (scan < k1 and hi > 0):
                return None
        latest = Sample(float(latest_t[-1]), recv_s, scan)
        return Admission(0, after_first, latest)

    @property
    def period_s(self) -> float:
        """The source's scan period (the median of its current epoch's recent periods, on the
        data clock; inf while unknown)."""
        return _period(self.epochs[0]) if self.epochs else math.inf

    @property
    def longest_period_s(self) -> float:
        """The longest of its current epoch's recent scan periods (inf while unknown): the
        period a scan is waited for (`scans`). A radar that slows (4 s to 12 s a scan) is
        waited for at once, where the median would follow after half the periods kept; one
        that speeds up completes each scan with the next's first plot, and waiting longer
        costs nothing while it turns."""
        return max(self.epochs[0].periods_s, default=math.inf) if self.epochs else math.inf

    def scan_of(self, a: Admission) -> int:
        """The service's scan number of an admitted plot."""
        assert a.sample.scan is not None
        return a.sample.scan + a.epoch.offset


def _period(e: Epoch) -> float:
    return _median(e.periods_s) if e.periods_s else math.inf


@lru_cache(maxsize=256)
def _median(periods_s: tuple[float, ...]) -> float:
    """The median of an epoch's recent periods (the same few for all its plots: kept)."""
    return median(periods_s)


def _renumbered(epoch: Epoch, s: Sample, next_scan: int) -> Epoch:
    """An epoch the source switches to: its scan s.scan becomes the service's `next_scan`, so
    that scans of two epochs never share a number (a switch back and forth splits a scan
    rather than mixing two)."""
    return epoch if s.scan is None else dataclasses.replace(epoch, offset=next_scan - s.scan)
