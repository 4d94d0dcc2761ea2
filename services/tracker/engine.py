"""The tracker's logic, without IO: Cartesian measurements in, track states out.

One filterpy constant-velocity filter (`services.core.tracking.CvTrack`) per (sensor, source,
target). Association: by target_id where the plot has one; otherwise the nearest track of the
same sensor and source within a chi-square gate on the predicted innovation, each track taking at
most one plot per scan, and a plot no track takes starting a new track. Unlabelled tracks are
published once confirmed (`confirm_updates`); a track is dropped after `max_missed_scans` scans
without an update. A state's `missed_scans` counts the scans its track coasted through, without
an update, before this one: n - n_prev - 1 for an update at scan n after one at n_prev.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from errxfer.schemas.codec import Refused
from errxfer.schemas.messages import TrackState
from errxfer.services.core.association import mahalanobis2, nearest_in_gate
from errxfer.services.core.plausibility import Bounds, Implausible, Sample, Source
from errxfer.services.core.tracking import CvModel, CvTrack, H, batch_predict, position_spread

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker's tuning; its defaults live in `TrackerSettings`."""

    model: CvModel
    gate_chi2: float
    max_missed_scans: int
    confirm_updates: int
    # bounds on what made-up ids can fill (a feed that labels each plot anew, in one scan that
    # never ends; a track holds ~4 kB): tracks per picture (a feed's flood fills its own), all
    # tracks, and pictures ((sensor, source)); beyond, a new one is refused
    max_tracks: int = 10_000
    max_all_tracks: int = 100_000
    max_pictures: int = 20_000
    # a plot's time and scan against its picture's recent ones (`services.core.plausibility`,
    # the correction's rules and defaults: `time_jump`, `scan_jump`; 3 over 1 s confirm a change)
    max_time_jump_s: float = 30.0
    max_scan_jump: int = 10

    @property
    def bounds(self) -> Bounds:
        return Bounds(self.max_time_jump_s, self.max_scan_jump, float("inf"), 3, 1.0)

    def __post_init__(self) -> None:
        if self.gate_chi2 <= 0 or self.max_missed_scans < 0 or self.confirm_updates < 1:
            raise ValueError("need gate > 0, max missed scans >= 0 and confirm updates >= 1")


@dataclass
class Track:
    target_id: str
    labelled: bool
    filter: CvTrack
    last_scan: int
    missed_scans: int = 0  # scans without an update before the latest update
    row: int = -1  # its row of its picture's `Stack`


class Stack:
    """A picture's tracks as arrays, a row each (on the arrays' last axis, so that a row's
    numbers are contiguous across tracks), in the order of its `tracks` (rows of tracks dropped
    are holes until they are half the rows): each one's state, covariance, time and last scan,
    as its filter and `Track` hold them (written on each update). Gating a plot, or dropping
    the tracks a scan has left, is then a few array operations over all tracks, not a Python
    loop: a picture at its 10,000-track bound cost 27 ms a plot so (each track's state gathered
    and predicted), however few tracks were near."""

    FIELDS = ("x", "p", "t_s", "last_scan", "unlabelled", "there")

    def __init__(self) -> None:
        self.rows: list[Track | None] = []
        self.x = np.zeros((4, 1))  # state, (4, rows)
        self.p = np.zeros((4, 4, 1))  # covariance, (4, 4, rows)
        self.t_s = np.zeros(1)
        self.last_scan = np.zeros(1, dtype=np.int64)
        self.unlabelled = np.zeros(1, dtype=bool)  # and there: False for a hole
        self.there = np.zeros(1, dtype=bool)
        self.holes = 0

    def add(self, track: Track) -> None:
        n = len(self.rows)
        if n == len(self.t_s):
            self._resize(np.arange(n), 2 * n)
        track.row = n
        self.rows.append(track)
        self.unlabelled[n] = not track.labelled
        self.there[n] = True
        self.write(track)

    def write(self, track: Track) -> None:
        i = track.row
        self.x[:, i], self.p[:, :, i] = track.filter.kf.x[:, 0], track.filter.kf.P
        self.t_s[i], self.last_scan[i] = track.filter.t_s, track.last_scan

    def left_by(self, scan: int, limit: int) -> list[Track]:
        """The tracks more than `limit` scans from `scan` either way, taken out."""
        n = len(self.rows)
        off = np.abs(np.int64(scan) - self.last_scan[:n]) - 1 > limit
        gone = [self.rows[i] for i in np.flatnonzero(off & self.there[:n]).tolist()]
        out = []
        for trk in gone:
            assert trk is not None
            self.rows[trk.row] = None
            self.there[trk.row] = self.unlabelled[trk.row] = False
            out.append(trk)
        self.holes += len(out)
        if self.holes > n // 2:
            kept = np.flatnonzero(self.there[:n])
            self._resize(kept, max(1, 2 * len(kept)))  # room a flood made, given back
            self.rows = [self.rows[i] for i in kept.tolist()]
            for i, trk in enumerate(self.rows):
                assert trk is not None
                trk.row = i
            self.holes = 0
        return out

    def _resize(self, kept: NDArray[np.intp], size: int) -> None:
        for name in self.FIELDS:
            old = getattr(self, name)
            new = np.zeros((*old.shape[:-1], size), dtype=old.dtype)
            new[..., : len(kept)] = old[..., kept]
            setattr(self, name, new)

    def free(self, scan: int, t_s: float) -> NDArray[np.bool_]:
        """Each row's: an unlabelled track not updated in `scan`, and not after `t_s`?"""
        n = len(self.rows)
        out: NDArray[np.bool_] = (
            self.unlabelled[:n] & (self.last_scan[:n] < scan) & (self.t_s[:n] <= t_s)
        )
        return out


@dataclass
class Picture:
    """The tracks of one (sensor, source)."""

    tracks: dict[str, Track] = field(default_factory=dict)
    scan: int = -1
    next_id: int = 0
    stack: Stack = field(default_factory=Stack)
    clock: Source = field(default_factory=Source)  # its plots' clock epochs and scans


class TrackerEngine:
    def __init__(self, config: TrackerConfig) -> None:
        self.config = config
        self.pictures: dict[tuple[str, str], Picture] = {}
        self.tracks = 0  # over all pictures

    def on_measurement(
        self,
        sensor_id: str,
        source: str,
        scan: int,
        t_s: float,
        target_id: str | None,
        z_xy: Array,
        r_xy: Array,
        recv_s: float | None = None,
    ) -> TrackState | None:
        """Take one plot (position and covariance in the common frame); the updated track's state,
        or None while the track is unconfirmed or the plot is out of time order. Received at
        `recv_s` (the service's clock), its time and scan must fit its picture's recent ones
        (else `time_jump`, `scan_jump`): one forged stamp an hour ahead was tracked, published
        at it, and its target's next plots dropped (older than the track) until the track was
        dropped and started anew; a forged scan number dropped every track of the picture."""
        picture = self.pictures.get((sensor_id, source))
        if picture is None:
            if len(self.pictures) >= self.config.max_pictures:
                raise Refused("too_many_sensors", f"already {len(self.pictures)} (sensor, source)")
            picture = self.pictures[(sensor_id, source)] = Picture()
        if recv_s is not None:
            try:
                admitted = picture.clock.admit(Sample(t_s, recv_s, scan), self.config.bounds)
            except Implausible as exc:
                raise Refused(exc.reason, exc.detail) from None
            picture.clock.commit(admitted)
        if scan != picture.scan:
            # a track is dropped once the scan is more than `max_missed_scans` from its last
            # update either way: ahead (it coasted), or behind (the radar's counter was reset,
            # or one plot's scan number was junk: tracking only newer scans, every track would
            # stay for good, and every unlabelled plot start one more)
            picture.scan = scan
            gone = picture.stack.left_by(scan, self.config.max_missed_scans)
            for trk in gone:
                del picture.tracks[trk.target_id]
            self.tracks -= len(gone)
        track = self._associate(picture, scan, t_s, target_id, z_xy, r_xy)
        if track is None:
            if len(picture.tracks) >= self.config.max_tracks or (
                self.tracks >= self.config.max_all_tracks
            ):
                raise Refused(
                    "too_many_tracks",
                    f"{sensor_id} ({source}) has {len(picture.tracks)} tracks, all {self.tracks}",
                )
            tid = target_id if target_id is not None else self._new_id(sensor_id, source, picture)
            track = Track(
                tid, target_id is not None, CvTrack(self.config.model, z_xy, r_xy, t_s), scan
            )
            picture.tracks[tid] = track
            picture.stack.add(track)
            self.tracks += 1
        else:
            if t_s < track.filter.t_s:
                return None
            track.filter.predict_to(t_s)
            track.filter.update(z_xy, r_xy)
            track.missed_scans = max(0, scan - track.last_scan - 1)
            track.last_scan = scan
            picture.stack.write(track)
        if not track.labelled and track.filter.updates < self.config.confirm_updates:
            return None
        return self._state(sensor_id, source, track)

    def _associate(
        self, picture: Picture, scan: int, t_s: float, target_id: str | None, z: Array, r: Array
    ) -> Track | None:
        if target_id is not None:
            return picture.tracks.get(target_id)
        # the free tracks that can be in the gate (|y|² <= γ·tr(S), `position_spread`; a
        # hair wider against rounding), then each of them predicted to t_s at once: the one of
        # least d² of these is the one of all of them
        stack, gate = picture.stack, self.config.gate_chi2
        n = len(stack.rows)
        dt = t_s - stack.t_s[:n]
        x, p = stack.x[:, :n], np.moveaxis(stack.p[..., :n], -1, 0)  # (4, n), (n, 4, 4)
        y = z[:, None] - (x[0::2] + x[1::2] * dt)
        spread = position_spread(self.config.model, p, dt) + np.trace(r)
        inside = y[0] ** 2 + y[1] ** 2 <= gate * spread * (1 + 1e-9)
        near = np.flatnonzero(stack.free(scan, t_s) & inside)
        if not len(near):
            return None
        xs, ps = batch_predict(self.config.model, x[:, near].T, p[near], t_s - stack.t_s[near])
        d2 = mahalanobis2(z - xs @ H.T, H @ ps @ H.T + r)
        i = nearest_in_gate(d2, gate)
        return None if i is None else stack.rows[int(near[i])]

    @staticmethod
    def _new_id(sensor_id: str, source: str, picture: Picture) -> str:
        """The next unlabelled track's id, `{sensor}.{source}.{n}`, past any a label took: a feed
        may label a plot with it. Before, the new track replaced the labelled one under its
        id, and stayed counted twice in `tracks` (one feed's labels drove the count to the
        bound, and then every sensor's new track was refused)."""
        while True:
            tid = f"{sensor_id}.{source}.{picture.next_id}"
            picture.next_id += 1
            if tid not in picture.tracks:
                return tid

    @staticmethod
    def _state(sensor_id: str, source: str, track: Track) -> TrackState:
        x, p = track.filter.x, track.filter.P
        return TrackState(
            sensor_id=sensor_id,
            source=source,
            target_id=track.target_id,
            t_s=track.filter.t_s,
            x_m=float(x[0]),
            y_m=float(x[2]),
            vx_mps=float(x[1]),
            vy_mps=float(x[3]),
            covariance=tuple(tuple(float(v) for v in row) for row in p),
            updates=track.filter.updates,
            missed_scans=track.missed_scans,
        )
