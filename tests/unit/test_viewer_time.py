"""The viewer's timeline under hostile times: a corrected plot, a GPS fix or a track stamped
far off the wall clock (1e10, the epoch, a day back, an hour ahead), alone or in a scan beside
good plots, is refused (`clock_skew`, counted, answered with a Rejection) and drawn nowhere,
and the recording read back spans only the good times, each good plot drawn. Before, the
viewer took any time the contract allows, and one such stamp stretched the timeline to
centuries for good. With the check off (`max_clock_skew_s` None: a replay, a simulation),
a feed on its own clock is drawn as it comes."""

from __future__ import annotations

from pathlib import Path

import pytest

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import (
    BiasState,
    CorrectedPlot,
    CorrectedScan,
    GpsFix,
    Message,
    Quality,
    TrackState,
)
from errxfer.services.bus import clock
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.settings import BusSettings
from errxfer.services.viewer.service import ViewerService, ViewerSettings
from tests.integration.test_viewer import read
from tests.unit.test_fuzz import StandInNode

KEYS = Keys()
SKEW_S = 60.0
GOOD_PLOTS = 40  # one a second, from the wall clock's now
COV = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))


def plot(t_s: float, plot_id: int) -> CorrectedPlot:
    return CorrectedPlot(
        sensor_id="R1",
        scan=plot_id,
        plot_id=plot_id,
        t_s=t_s,
        target_id="T1",
        range_m=10_000.0 + plot_id,
        bearing_rad=0.5,
        covariance=((25.0, 0.0), (0.0, 1e-6)),
        systematic_range_m=0.0,
        systematic_bearing_rad=0.0,
        random_range_m=0.0,
        random_bearing_rad=0.0,
        status="bias_only",
        reason="no reference plot in this scan",
    )


def track(t_s: float) -> TrackState:
    return TrackState(
        sensor_id="R1",
        source="corrected",
        target_id="T1",
        t_s=t_s,
        x_m=1_000.0,
        y_m=2_000.0,
        vx_mps=0.0,
        vy_mps=0.0,
        covariance=COV,
        updates=5,
        missed_scans=0,
    )


def fix(t_s: float) -> GpsFix:
    return GpsFix(target_id="T2", t_s=t_s, x_m=500.0, y_m=0.0, sigma_m=5.0)


def run(path: Path, skew_s: float | None) -> tuple[ViewerService, StandInNode, float, int]:
    """Good corrected plots, one a second from now, each with a track and a GPS fix at its
    time; beside them hostile times: alone, and one in a scan with a good plot. Returns the
    viewer, its node, the good times' start and the hostile messages' count."""
    viewer = ViewerService(ViewerSettings(save=path, max_clock_skew_s=skew_s), BusSettings())
    node = StandInNode()
    viewer._node = node  # type: ignore[assignment]
    viewer.setup(node)  # type: ignore[arg-type]
    recv = clock.now()
    t0 = clock.wall(recv)
    hostile = [1.0e10, 9.999e9, 0.0, t0 - 86_400.0, t0 + 3_600.0]
    items: list[tuple[str, Message]] = []
    for i in range(GOOD_PLOTS):
        t = t0 + i
        items += [
            (KEYS.corrected("R1"), plot(t, i)),
            (KEYS.tracks("R1", "corrected", "T1"), track(t)),
        ]
        items.append(
            (KEYS.gps("T2"), GpsFix(target_id="T2", t_s=t, x_m=500.0, y_m=0.0, sigma_m=5.0))
        )
        if i % 8 == 4:  # a hostile time of each kind, then a scan of a good plot and a hostile
            bad = hostile[i // 8]
            items += [
                (KEYS.corrected("R1"), plot(bad, 1000 + i)),
                (KEYS.tracks("R1", "corrected", "T1"), track(bad)),
                (KEYS.gps("T2"), fix(bad)),
            ]
            scan = [plot(t + 0.5, 2000 + i), plot(bad, 3000 + i)]
            items.append(
                (KEYS.corrected_scan("R1"), CorrectedScan(sensor_id="R1", scan=i, plots=scan))
            )
    for key, message in items:
        viewer.take(Received(key, codec.encode(message), codec.DEFAULT_ENCODING, recv), recv)
        viewer.flush()
    viewer.close_sinks()
    return viewer, node, t0, 4 * len(hostile)


@pytest.mark.parametrize(
    ("skew_s", "reasons"),
    [(SKEW_S, {"clock_skew"}), (None, {"off_timeline", "time_jump"})],
    ids=["live", "replay"],
)
def test_hostile_times_are_refused_and_the_timeline_keeps_to_the_good_ones(
    tmp_path: Path, skew_s: float | None, reasons: set[str]
) -> None:
    """Live: each off the wall clock. A replay (no wall clock to compare with): 1e10 and
    9.999e9 past what the timeline holds, the others a step from their source's recent times
    (before, the first of the former made every later flush fail, and nothing more was
    drawn)."""
    viewer, node, t0, n_hostile = run(tmp_path / "view.rrd", skew_s)
    assert len(node.rejections) == node.counters["rejected"] == n_hostile
    assert {r.reason for r in node.rejections} == reasons
    assert {r.key for r in node.rejections} == {
        KEYS.corrected("R1"),
        KEYS.corrected_scan("R1"),
        KEYS.tracks("R1", "corrected", "T1"),
        KEYS.gps("T2"),
    }
    drawn = read(tmp_path / "view.rrd")
    every = [t / 1e9 for cols in drawn.values() for values in cols.values() for t, _ in values]
    assert t0 - 1e-6 <= min(every) and max(every) <= t0 + GOOD_PLOTS  # (ns on the timeline)
    corrected = drawn["world/corrected/R1"]["Points2D:positions"]
    assert sum(len(xy) for _, xy in corrected) == GOOD_PLOTS + n_hostile // 4  # each good one
    assert len(drawn["world/tracks/R1/corrected/T1"]["Points2D:positions"]) == GOOD_PLOTS
    assert len(drawn["world/gps/T2"]["Points2D:positions"]) > 0
    assert viewer.seen["gps"] == GOOD_PLOTS


def test_a_confirmed_clock_change_is_followed(tmp_path: Path) -> None:
    """A replay whose feed restarts on another clock (three plots in a row, over a second, an
    hour back): the new clock is taken from its third plot, as the correction takes it."""
    viewer = ViewerService(
        ViewerSettings(save=tmp_path / "v.rrd", max_clock_skew_s=None), BusSettings()
    )
    node = StandInNode()
    viewer._node = node  # type: ignore[assignment]
    viewer.setup(node)  # type: ignore[arg-type]
    times = [(10_000.0 + i, float(i)) for i in range(5)] + [
        (6_400.0 + i, 5.0 + i) for i in range(5)
    ]
    for i, (t, recv) in enumerate(times):
        payload = codec.encode(plot(t, i))
        viewer.take(Received(KEYS.corrected("R1"), payload, codec.DEFAULT_ENCODING, recv), recv)
    assert [r.reason for r in node.rejections] == ["time_jump", "time_jump"]
    assert viewer.seen["corrected"] == len(times) - 2


def test_a_state_past_the_timeline_is_refused_and_the_bias_still_drawn(tmp_path: Path) -> None:
    """A BiasState is drawn at its `last_update_t_s`: one past the timeline is refused, and the
    next good one is drawn (before, the first made every later flush fail)."""
    path = tmp_path / "v.rrd"
    viewer = ViewerService(ViewerSettings(save=path), BusSettings())
    node = StandInNode()
    viewer._node = node  # type: ignore[assignment]
    viewer.setup(node)  # type: ignore[arg-type]
    recv = clock.now()
    for t in (9.5e9, clock.wall(recv)):
        state = BiasState(
            sensor_id="R1",
            calibrator="cumulative",
            range_m=1.0,
            bearing_rad=0.0,
            variance_range_m2=1.0,
            variance_bearing_rad2=1e-8,
            samples=4,
            last_update_t_s=t,
        )
        viewer.take(
            Received(KEYS.state("R1"), codec.encode(state), codec.DEFAULT_ENCODING, recv), recv
        )
        viewer.flush()
    viewer.close_sinks()
    assert [r.reason for r in node.rejections] == ["off_timeline"]
    assert len(read(path)["bias/range_m/R1/estimate"]["Scalars:scalars"]) == 1


def viewer_of(path: Path, skew_s: float | None) -> tuple[ViewerService, StandInNode]:
    viewer = ViewerService(ViewerSettings(save=path, max_clock_skew_s=skew_s), BusSettings())
    node = StandInNode()
    viewer._node = node  # type: ignore[assignment]
    viewer.setup(node)  # type: ignore[arg-type]
    return viewer, node


def quality(t_s: float) -> Quality:
    return Quality(
        sensor_id="R1",
        t_s=t_s,
        window_scans=10,
        samples=10,
        dof=2,
        rmse_range_m=5.0,
        rmse_bearing_rad=1e-4,
        rmse_position_m=7.0,
        nees=2.0,
        nees_low=1.5,
        nees_high=2.5,
        alarm=False,
    )


def state(t_s: float, quality_t_s: float) -> BiasState:
    return BiasState(
        sensor_id="R1",
        calibrator="cumulative",
        range_m=1.0,
        bearing_rad=0.0,
        variance_range_m2=1.0,
        variance_bearing_rad2=1e-8,
        samples=4,
        last_update_t_s=t_s,
        quality=quality(quality_t_s),
    )


@pytest.mark.parametrize(
    ("skew_s", "forged_s"),
    [(SKEW_S, SKEW_S - 5.0), (None, -86_400.0), (None, 3_600.0)],
    ids=["live", "replay-day-back", "replay-hour-ahead"],
)
def test_a_forged_first_time_does_not_set_a_clock(
    tmp_path: Path, skew_s: float | None, forged_s: float
) -> None:
    """A sensor's corrected plots flow, one a second, received as they are stamped; a target
    whose GPS starts later sends its first fix at a forged time (live: within the wall clock's
    bound, `forged_s` from it; a replay: a day back, an hour ahead), then good fixes. The
    forged one is refused (`time_jump`), each good one drawn, and the recording read back
    spans the good times alone. Before, the first fix set the target's clock: the forged one
    was drawn, stretching the timeline, and the next two good ones were refused."""
    path = tmp_path / "v.rrd"
    viewer, node = viewer_of(path, skew_s)
    recv0 = clock.now()
    t0 = clock.wall(recv0)
    good_fixes = 0
    for i in range(20):
        recv, t = recv0 + i, t0 + i
        items: list[tuple[str, Message]] = [(KEYS.corrected("R1"), plot(t, i))]
        if i == 5:
            items.append(
                (
                    KEYS.gps("T9"),
                    GpsFix(target_id="T9", t_s=t + forged_s, x_m=1.0, y_m=2.0, sigma_m=5.0),
                )
            )
        if i > 5:
            items.append(
                (KEYS.gps("T9"), GpsFix(target_id="T9", t_s=t, x_m=1.0, y_m=2.0, sigma_m=5.0))
            )
            good_fixes += 1
        for key, message in items:
            viewer.take(Received(key, codec.encode(message), codec.DEFAULT_ENCODING, recv), recv)
        viewer.flush()
    viewer.close_sinks()
    assert [(r.key, r.reason) for r in node.rejections] == [(KEYS.gps("T9"), "time_jump")]
    assert viewer.seen["gps"] == good_fixes
    drawn = read(path)
    every = [t / 1e9 for cols in drawn.values() for values in cols.values() for t, _ in values]
    assert t0 - 1e-6 <= min(every) and max(every) <= t0 + 20
    assert sum(len(xy) for _, xy in drawn["world/gps/T9"]["Points2D:positions"]) == good_fixes


def test_a_quality_at_a_forged_time_is_refused_and_a_states_bad_quality_costs_itself(
    tmp_path: Path,
) -> None:
    """A replay (no wall clock): a Quality is judged by its sensor's corrected plots' clock,
    and a BiasState's quality as a Quality, each drawn at its own time: a Quality a day back,
    a state whose quality is a day back, one whose quality is past the timeline, are refused
    (`time_jump`, `off_timeline`), the states drawn without their quality, and the good ones
    drawn; the recording spans the good times. Before, a Quality was checked against the
    timeline alone and a state's quality not at all: the first stretched the timeline by a
    day, and one of 1e10 made every later flush fail (Rerun's OverflowError)."""
    path = tmp_path / "v.rrd"
    viewer, node = viewer_of(path, None)
    recv0 = clock.now()
    t0 = clock.wall(recv0)
    hostile = {4: quality(t0 - 86_400.0), 9: state(t0 + 9, t0 - 86_400.0), 13: state(t0 + 13, 1e10)}
    for i in range(20):
        recv, t = recv0 + i, t0 + i
        items: list[tuple[str, Message]] = [(KEYS.corrected("R1"), plot(t, i))]
        items.append((KEYS.quality("R1"), quality(t)) if i % 2 else (KEYS.state("R1"), state(t, t)))
        if i in hostile:
            bad = hostile[i]
            items.append(
                (KEYS.quality("R1") if isinstance(bad, Quality) else KEYS.state("R1"), bad)
            )
        for key, message in items:
            viewer.take(Received(key, codec.encode(message), codec.DEFAULT_ENCODING, recv), recv)
        viewer.flush()
    viewer.close_sinks()
    assert [r.reason for r in node.rejections] == ["time_jump", "time_jump", "off_timeline"]
    drawn = read(path)
    every = [t / 1e9 for cols in drawn.values() for values in cols.values() for t, _ in values]
    assert t0 - 1e-6 <= min(every) and max(every) <= t0 + 20
    assert len(drawn["quality/R1/rmse_position_m"]["Scalars:scalars"]) == 20  # each good one
    assert len(drawn["bias/range_m/R1/estimate"]["Scalars:scalars"]) == 10 + 2
