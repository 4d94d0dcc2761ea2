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
from errxfer.services.core.tracking import CvModel, CvTrack, H, batch_predict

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


@dataclass
class Picture:
    """The tracks of one (sensor, source)."""

    tracks: dict[str, Track] = field(default_factory=dict)
    scan: int = -1
    next_id: int = 0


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
    ) -> TrackState | None:
        """Take one plot (position and covariance in the common frame); the updated track's state,
        or None while the track is unconfirmed or the plot is out of time order."""
        picture = self.pictures.get((sensor_id, source))
        if picture is None:
            if len(self.pictures) >= self.config.max_pictures:
                raise Refused("too_many_sensors", f"already {len(self.pictures)} (sensor, source)")
            picture = self.pictures[(sensor_id, source)] = Picture()
        if scan != picture.scan:
            # a track is dropped once the scan is more than `max_missed_scans` from its last
            # update either way: ahead (it coasted), or behind (the radar's counter was reset,
            # or one plot's scan number was junk: tracking only newer scans, every track would
            # stay for good, and every unlabelled plot start one more)
            picture.scan = scan
            limit = self.config.max_missed_scans
            gone = [t for t, trk in picture.tracks.items() if abs(scan - trk.last_scan) - 1 > limit]
            for tid in gone:
                del picture.tracks[tid]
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
            self.tracks += 1
        else:
            if t_s < track.filter.t_s:
                return None
            track.filter.predict_to(t_s)
            track.filter.update(z_xy, r_xy)
            track.missed_scans = max(0, scan - track.last_scan - 1)
            track.last_scan = scan
        if not track.labelled and track.filter.updates < self.config.confirm_updates:
            return None
        return self._state(sensor_id, source, track)

    def _associate(
        self, picture: Picture, scan: int, t_s: float, target_id: str | None, z: Array, r: Array
    ) -> Track | None:
        if target_id is not None:
            return picture.tracks.get(target_id)
        free = [trk for trk in picture.tracks.values() if not trk.labelled and trk.last_scan < scan]
        free = [trk for trk in free if trk.filter.t_s <= t_s]
        if not free:
            return None
        # every free track predicted to t_s at once (one by one, a scan of n unlabelled plots
        # cost n² predictions at ~30 µs each: 300 plots, 9 s of CPU a scan)
        x, p = batch_predict(
            self.config.model,
            np.array([trk.filter.kf.x[:, 0] for trk in free]),
            np.array([trk.filter.kf.P for trk in free]),
            np.array([t_s - trk.filter.t_s for trk in free]),
        )
        d2 = mahalanobis2(z - x @ H.T, H @ p @ H.T + r)
        i = nearest_in_gate(d2, self.config.gate_chi2)
        return None if i is None else free[i]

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
