"""Time registration of GPS fixes to a radar plot's time (the paper's Section 3 precondition).

A bounded history of one reference's fixes, interpolated linearly to the plot time t:

    p(t) = (1 - w)·p_i + w·p_j,   w = (t - t_i) / (t_j - t_i),   t_i <= t <= t_j
    σ(t)² = (1 - w)²·σ_i² + w²·σ_j²                (independent fix errors)

The velocity is the least-squares slope of the fixes within 1 s of t (for a time offset's
Jacobian). A fix is
usable only within `max_age_s` of the plot on each side. Without a fix at or after t the
verdict is WAIT, whatever the age of the last one: the GPS feed may lag the radar's, and only the
caller's own time-out decides that it will not come. Every verdict says why, so that the
correction can say it in the `bias_only` reason.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Iterator
from enum import StrEnum
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from errxfer.services.core.frames import Frame

Array = NDArray[np.float64]


VELOCITY_SPAN_S = 1.0  # the reference's velocity: from its fixes within this of the plot time


class Added(StrEnum):
    KEPT = "kept"
    DUPLICATE = "duplicate"  # a fix of this time is there already
    TOO_OLD = "too_old"  # older than every fix of a full history


class Verdict(StrEnum):
    OK = "ok"
    WAIT = "wait"  # no fix at or after t yet: GPS may lag the radar (or have stopped)
    STALE = "stale"  # the fixes around t are more than max_age_s from it
    NONE = "none"  # the history starts after t


class Registered(NamedTuple):
    """A position (3,) in the fixes' frame (z NaN when they had none), its horizontal and
    vertical sigmas, and the velocity (3,) around t (none from a single fix)."""

    verdict: Verdict
    position_m: Array | None = None
    sigma_m: float | None = None
    detail: str = ""
    v_mps: Array | None = None
    sigma_z_m: float | None = None
    frame: Frame = Frame.LOCAL

    @property
    def xy_m(self) -> Array | None:
        return None if self.position_m is None else self.position_m[:2]


class Fix(NamedTuple):
    """One fix: x, y, z in its frame (local, or ECEF for a geodetic fix; z NaN if unknown)."""

    t_s: float
    x_m: float
    y_m: float
    sigma_m: float
    z_m: float = float("nan")
    sigma_z_m: float | None = None
    frame: Frame = Frame.LOCAL

    @property
    def position(self) -> Array:
        return np.array([self.x_m, self.y_m, self.z_m])

    @property
    def vertical_sigma_m(self) -> float:
        return self.sigma_m if self.sigma_z_m is None else self.sigma_z_m


class GpsHistory:
    """The last `capacity` fixes of one target, in time order (memory O(capacity))."""

    def __init__(self, capacity: int = 600) -> None:
        if capacity < 2:
            raise ValueError(f"GPS history capacity must be >= 2, got {capacity}")
        self._fixes: deque[Fix] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._fixes)

    def __iter__(self) -> Iterator[Fix]:
        return iter(self._fixes)

    def add(self, fix: Fix) -> Added:
        """Keep a fix in time order: appended, or inserted if it arrives late (a feed's history
        replayed after a restart, a lagging receiver); a repeated time, or one older than the
        whole history when it is full, is not kept. Every fix of a history is in one frame
        (ValueError otherwise)."""
        fixes = self._fixes
        if fixes and fix.frame is not fixes[-1].frame:
            raise ValueError(f"a fix in frame {fix.frame}, after fixes in {fixes[-1].frame}")
        if not fixes or fix.t_s > fixes[-1].t_s:
            fixes.append(fix)
            return Added.KEPT
        i = bisect.bisect_left(fixes, fix.t_s, key=lambda f: f.t_s)
        if fixes[i].t_s == fix.t_s:
            return Added.DUPLICATE
        if len(fixes) == fixes.maxlen:
            if i == 0:
                return Added.TOO_OLD
            fixes.popleft()
            i -= 1
        fixes.insert(i, fix)
        return Added.KEPT

    def _velocity(self, after: int, t_s: float) -> Array:
        """Least-squares slope of the fixes within `VELOCITY_SPAN_S` of t (at least the two
        around it): differencing two fixes 0.1 s apart would give σ_v = √2·σ/0.1, 14 m/s at 1 m,
        enough to bias a time offset estimated from it (errors in variables)."""
        lo, hi = after - 1, after
        while lo > 0 and t_s - self._fixes[lo - 1].t_s <= VELOCITY_SPAN_S:
            lo -= 1
        while hi < len(self._fixes) - 1 and self._fixes[hi + 1].t_s - t_s <= VELOCITY_SPAN_S:
            hi += 1
        fixes = [self._fixes[i] for i in range(lo, hi + 1)]
        t = np.array([f.t_s for f in fixes])
        xy = np.array([(f.x_m, f.y_m, f.z_m) for f in fixes])
        dt = t - t.mean()
        return np.asarray((dt @ (xy - xy.mean(axis=0))) / (dt @ dt))

    def at(self, t_s: float, max_age_s: float, velocity: bool = False) -> Registered:
        """The reference's position at t_s (and its velocity, if asked), or why it cannot be
        had (yet)."""
        if not self._fixes:
            return Registered(Verdict.WAIT, detail="no GPS fix received")
        last = self._fixes[-1]
        if t_s > last.t_s:
            age = t_s - last.t_s
            return Registered(
                Verdict.WAIT, detail=f"no GPS fix after the plot; the last is {age:.3f} s before it"
            )
        after = len(self._fixes) - 1
        while after > 0 and self._fixes[after - 1].t_s >= t_s:
            after -= 1
        fj = self._fixes[after]
        if fj.t_s == t_s and after == 0:
            return self._registered(fj.position, fj.sigma_m, fj.vertical_sigma_m, None)
        if after == 0:
            return Registered(Verdict.NONE, detail="GPS history starts after the plot")
        fi = self._fixes[after - 1]
        v = self._velocity(after, t_s) if velocity else None
        if fj.t_s == t_s:
            return self._registered(fj.position, fj.sigma_m, fj.vertical_sigma_m, v)
        worst = max(t_s - fi.t_s, fj.t_s - t_s)
        if worst > max_age_s:
            return Registered(
                Verdict.STALE, detail=f"GPS fixes {worst:.3f} s from the plot (max {max_age_s} s)"
            )
        w = (t_s - fi.t_s) / (fj.t_s - fi.t_s)
        u = 1.0 - w
        position = np.array(
            [u * fi.x_m + w * fj.x_m, u * fi.y_m + w * fj.y_m, u * fi.z_m + w * fj.z_m]
        )
        sigma = math.hypot(u * fi.sigma_m, w * fj.sigma_m)
        sigma_z = math.hypot(u * fi.vertical_sigma_m, w * fj.vertical_sigma_m)
        return self._registered(position, sigma, sigma_z, v)

    def _registered(
        self, position: Array, sigma: float, sigma_z: float, v: Array | None
    ) -> Registered:
        frame = self._fixes[-1].frame
        return Registered(Verdict.OK, position, sigma, v_mps=v, sigma_z_m=sigma_z, frame=frame)
