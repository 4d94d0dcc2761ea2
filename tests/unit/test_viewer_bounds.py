"""The viewer under made-up keys: what it keeps per target, track and sensor (trails, labels,
scores, statuses, each map entity's batch) is the most recently seen `max_entities`, so that
a flood of labels pushes itself out and a real target, seen all along, is still scored and
drawn (read back from the recording); and with no sink it keeps no recording. Before, every
label ever seen stayed in a table of its own (a trail, a label, a score, a map entity each),
and a viewer without a sink buffered its whole recording in memory."""

from __future__ import annotations

from pathlib import Path

import rerun as rr

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, TrackState, TruthState
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.settings import BusSettings
from errxfer.services.viewer.service import ViewerService, ViewerSettings
from tests.integration.test_viewer import read
from tests.unit.test_fuzz import StandInNode

KEYS = Keys()
ROOM = 50
COV = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))


def messages(target: str, t_s: float) -> list[tuple[str, object]]:
    """A target's truth, GPS fix and corrected track at t_s, on their keys."""
    x, y = 1_000.0 + 10.0 * t_s, 2_000.0
    track = TrackState(
        sensor_id="R1",
        source="corrected",
        target_id=target,
        t_s=t_s,
        x_m=x,
        y_m=y,
        vx_mps=10.0,
        vy_mps=0.0,
        covariance=COV,
        updates=5,
        missed_scans=0,
    )
    return [
        (
            KEYS.truth(target),
            TruthState(target_id=target, t_s=t_s, x_m=x, y_m=y, vx_mps=10.0, vy_mps=0.0),
        ),
        (KEYS.gps(target), GpsFix(target_id=target, t_s=t_s, x_m=x, y_m=y, sigma_m=5.0)),
        (KEYS.tracks("R1", "corrected", target), track),
    ]


def flood(viewer: ViewerService, n: int) -> None:
    """n made-up targets, a real one (REAL) beside each 20 of them, a flush each 100."""
    for i in range(n):
        items = messages(f"X{i}", float(i) / 10)
        if i % 20 == 0:
            items += messages("REAL", float(i) / 10)
        for key, m in items:
            payload = codec.encode(m)  # type: ignore[arg-type]
            viewer.take(Received(key, payload, codec.DEFAULT_ENCODING, 0.0), 0.0)
        if i % 100 == 99:
            viewer.flush()


def test_made_up_targets_push_each_other_out_and_a_real_one_stays(tmp_path: Path) -> None:
    path = tmp_path / "view.rrd"
    viewer = ViewerService(ViewerSettings(save=path, max_entities=ROOM), BusSettings())
    viewer._node = StandInNode()  # type: ignore[assignment]
    viewer.setup(viewer.node)
    flood(viewer, 1_000)
    viewer.flush()
    viewer.close_sinks()
    kept = {
        "trails": len(viewer._trails),
        "labels": len(viewer._label_rank),
        "truth": len(viewer.scores.truth),
        "gps": len(viewer.scores.gps),
        "references": len(viewer._references),
        "statuses": len(viewer._status),
    }
    assert all(n <= ROOM for n in kept.values()), kept
    assert len(viewer.scores.sums) <= ROOM * 4
    assert len(viewer._points) == len(viewer._ellipses) == 0
    assert "world/tracks/R1/corrected/REAL" in viewer._trails
    assert viewer.scores.count("REAL", "kf_corrected") == 1_000 // 20
    drawn = read(path)
    assert len(drawn["world/tracks/R1/corrected/REAL"]["Points2D:positions"]) > 0
    assert len(drawn["world/tracks/R1/corrected/X999"]["Points2D:positions"]) > 0


def test_a_viewer_without_a_sink_keeps_no_recording(tmp_path: Path) -> None:
    """What a stream without a sink was given goes to the first sink set later: none."""
    viewer = ViewerService(ViewerSettings(max_entities=ROOM), BusSettings())
    viewer._node = StandInNode()  # type: ignore[assignment]
    viewer.setup(viewer.node)
    flood(viewer, 200)
    viewer.flush()
    path = tmp_path / "later.rrd"
    viewer.rec.set_sinks(rr.FileSink(str(path)))
    viewer.rec.flush(timeout_sec=5.0)
    viewer.rec.disconnect()
    assert not any(e.startswith("world/tracks") for e in read(path))
    assert viewer.scores.count("REAL", "kf_corrected") == 200 // 20  # scored still
