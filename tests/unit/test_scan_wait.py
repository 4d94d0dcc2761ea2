"""How long a scan of plots that come one per message stays open: until `max_wait_s` after the
later of its last plot's arrival and its next scan's due time (its opening plus the radar's
period), or until a later scan's plot comes.

A long-range rotating radar (12 s a scan) sends each plot at its own detection time, when its
beam, turning clockwise from north, passes the target: t_k + (azimuth / 2π)·12 s. The targets
stand still, so that a plot measured at the scan's time (the simulator's) is the same plot
measured at its detection time, and its reference's GPS registers to it exactly. The engine is
driven with explicit times (`now`), a tick every 0.25 s and after every message, as the
service's ticks."""

import math

import numpy as np
import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.schemas.codec import Refused
from errxfer.schemas.columns import RadarScanColumns, of_rows
from errxfer.services.bus.settings import BusSettings
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed

PERIOD_S = 12.0
TICK_S = 0.25


def scenario(period_s: float, steps: int) -> Scenario:
    """A radar at the origin, four targets standing 30-60 km out at four azimuths (clockwise
    from north: 20°, 110°, 200°, 290°, so 3 s of a 12 s scan apart), the reference T1 the third
    the beam passes, GPS at 1 Hz."""
    return Scenario.model_validate(
        {
            "steps": steps,
            "dt_s": period_s,
            "bias": {"range_m": 80.0, "bearing_rad": 0.002},
            "correlation": {"rho": 0.9},
            "feed": {"gps_rate_hz": 1.0, "start_s": 100.0},
            "targets": [
                {"id": "T1", "reference": True, "start_m": at(200.0, 40_000.0)},
                {"id": "T2", "start_m": at(20.0, 30_000.0)},
                {"id": "T3", "start_m": at(110.0, 50_000.0)},
                {"id": "T4", "start_m": at(290.0, 60_000.0)},
            ],
        }
    )


def at(azimuth_deg: float, range_m: float) -> tuple[float, float]:
    a = math.radians(azimuth_deg)
    return (range_m * math.sin(a), range_m * math.cos(a))


def rotating(messages: list, period_s: float) -> list[RadarPlot | GpsFix]:
    """Each plot stamped at its detection time in its scan, and every message in time order."""
    out: list[RadarPlot | GpsFix] = []
    for m in messages:
        if isinstance(m, RadarPlot):
            azimuth = (math.pi / 2 - m.bearing_rad) % (2 * math.pi)
            out.append(m.model_copy(update={"t_s": m.t_s + azimuth / (2 * math.pi) * period_s}))
        elif isinstance(m, GpsFix):
            out.append(m)
    return sorted(out, key=lambda m: m.t_s)


def settings(max_wait_s: float | None = None) -> CorrectionSettings:
    extra = {} if max_wait_s is None else {"max_wait_s": max_wait_s}
    return CorrectionSettings.from_scenario(scenario(PERIOD_S, 8), **extra)


class Run:
    """The engine fed each message at its own time, ticked between and after them."""

    def __init__(self, max_wait_s: float | None = None, engine: CorrectionEngine | None = None):
        self.engine = engine or CorrectionEngine(settings(max_wait_s).engine_config())
        self.out: dict[tuple[int, int], tuple[float, CorrectedPlot]] = {}
        self.refused: dict[tuple[int, int], str] = {}
        self.now = 0.0

    def tick(self, now: float) -> None:
        self.now = now
        for p in self.engine.on_tick(now):
            assert (p.scan, p.plot_id) not in self.out
            self.out[(p.scan, p.plot_id)] = (now, p)

    def until(self, t: float) -> None:
        """Ticks up to (not at) t."""
        k = math.floor(self.now / TICK_S) + 1
        while k * TICK_S < t:
            self.tick(k * TICK_S)
            k += 1

    def send(self, m: RadarPlot | GpsFix, now: float | None = None) -> None:
        """The message at `now` (its own time unless given)."""
        now = m.t_s if now is None else now
        self.until(now)
        if isinstance(m, GpsFix):
            self.engine.take_gps(m, now)
        else:
            try:
                self.engine.take_plot(m, now)
            except Refused as exc:
                self.refused[(m.scan, m.plot_id)] = exc.reason
        self.tick(now)


def twelve_s_feed() -> tuple[list[RadarPlot | GpsFix], list[RadarPlot]]:
    """Scans 0-6 of the 12 s radar (the GPS goes on a scan further) and their GPS."""
    messages = [
        m
        for m in rotating(feed(scenario(PERIOD_S, 8), seed=11), PERIOD_S)
        if not (isinstance(m, RadarPlot) and m.scan == 7)
    ]
    return messages, [m for m in messages if isinstance(m, RadarPlot)]


def test_a_12_s_radar_sending_plot_by_plot_loses_no_plot_with_the_defaults():
    messages, plots = twelve_s_feed()
    # a rotating radar's feed: a scan's plots 3 s apart, across 9 of its 12 s (the bias and
    # noise in the bearings move them by milliseconds)
    scan1 = sorted(p.t_s - 112.0 for p in plots if p.scan == 1)
    np.testing.assert_allclose(scan1, [20 / 30, 110 / 30, 200 / 30, 290 / 30], atol=0.01)
    run = Run()
    for m in messages:
        run.send(m)
    run.until(1e4)
    late = {k: why for k, why in run.refused.items() if k[0] >= 1}
    assert late == {}  # the base closed each scan 1 s in: 3 plots of every 4 were `late`
    assert {k[0] for k in run.refused} <= {0}  # the first scan's, before a period was learned
    got = {k: p for k, (_, p) in run.out.items() if k[0] >= 1}
    assert len(got) == 3 * 6  # every target's plot but the reference's own
    assert {p.status for p in got.values()} == {"corrected"}
    # each goes out with its scan's calibration: once its reference's plot (the third of the
    # scan) has the GPS fix after it, at once after that
    fixes = [m.t_s for m in messages if isinstance(m, GpsFix)]
    for (scan, _), (when, p) in run.out.items():
        if scan >= 1:
            ref_t = next(m.t_s for m in plots if m.scan == scan and m.target_id == "T1")
            assert when == max(min(t for t in fixes if t > ref_t), p.t_s)


def test_a_scan_without_its_reference_goes_out_bias_only_once_the_beam_has_passed_it():
    """The reference's plot missing from scan 4 (Pd < 1, or a reference landed whose GPS goes
    on): the scan waits for it `max_wait_s` past the point of the scan it came at in scan 3
    (6 s after the scan's first plot), not till the next scan's first plot completes it (the
    base: 12 s after its first plot)."""
    messages, plots = twelve_s_feed()
    gone = next(p for p in plots if p.scan == 4 and p.target_id == "T1")
    run = Run()
    for m in messages:
        if m is not gone:
            run.send(m)
    run.until(1e4)
    assert {k for k in run.refused if k[0] >= 1} == set()
    first = {k: min(p.t_s for p in plots if p.scan == k) for k in (3, 4)}
    phase = next(p.t_s for p in plots if p.scan == 3 and p.target_id == "T1") - first[3]
    due = first[4] + phase + 1.0  # (`max_wait_s`)
    four = [(when, p) for (scan, _), (when, p) in run.out.items() if scan == 4]
    assert len(four) == 3
    for when, p in four:
        assert when == max(math.floor(due / TICK_S) * TICK_S + TICK_S, p.t_s)
        assert p.status == "bias_only"
        assert p.reason is not None and "no plot of reference T1 in scan 4" in p.reason
    later = [p for (scan, _), (_, p) in run.out.items() if scan >= 5]
    assert len(later) == 6 and {p.status for p in later} == {"corrected"}


def test_a_feed_that_stops_has_its_last_scan_time_out_after_its_due_time():
    """The last scan, without its reference, waits for the next scan's due time (its opening
    plus the period) and `max_wait_s` more, then closes; its targets went out `bias_only` once
    its reference was overdue (`max_wait_s` past the point of the scan it came at in the scan
    before)."""
    messages, plots = twelve_s_feed()
    last = max(p.scan for p in plots)
    gone = next(p for p in plots if p.scan == last and p.target_id == "T1")
    run = Run()
    for m in messages:
        if m is not gone:
            run.send(m)
    opened = min(p.t_s for p in plots if p.scan == last)
    due = opened + run.engine.sensors["R1"].source.longest_period_s  # 12 s (and the noise's ms)
    assert due == pytest.approx(opened + PERIOD_S, abs=0.01)
    assert max(p.t_s for p in plots if p.scan == last) < due
    run.until(due + 1.0 - 1e-9)
    out = [p for (scan, _), (_, p) in run.out.items() if scan == last]
    assert len(out) == 3 and {p.status for p in out} == {"bias_only"}
    assert last in run.engine.sensors["R1"].open  # it waits: its radar may still turn
    run.tick(due + 1.0)
    assert last not in run.engine.sensors["R1"].open


def test_a_scan_still_receiving_plots_is_not_over():
    """A scan's plots that come after its due time (a radar slower than its recent scans, or
    plots delayed) keep it open until `max_wait_s` after the last."""
    messages, plots = twelve_s_feed()
    run = Run()
    for m in messages:
        if not (isinstance(m, RadarPlot) and m.scan >= 3):
            run.send(m)
    three = sorted((p for p in plots if p.scan == 3), key=lambda p: p.t_s)
    opened = three[0].t_s
    run.until(opened)
    run.engine.take_plot(three[0], opened)
    run.tick(opened)
    for i, p in enumerate(three[1:]):  # each 0.9 s after the one before, the last after its due
        t = opened + PERIOD_S + 0.9 * i
        run.until(t)
        run.engine.take_plot(p, t)  # never late
        run.tick(t)
    run.until(t + 1.0)
    assert 3 in run.engine.sensors["R1"].open
    run.tick(t + 1.0)
    assert 3 not in run.engine.sensors["R1"].open


def test_the_first_scan_before_a_period_is_known_loses_no_plot():
    """A radar's first scan has no period to wait for: it times out `max_wait_s` after its
    latest plot, 3 s before the next (the base refused the rest of it as `late`, for good). A
    plot of it that comes then opens it again, no later scan having begun: T2 and T3 (before
    the reference) go out `uncorrected` as each times out, the reference T1 calibrates the scan
    when its GPS comes, T4 after it is corrected at once. T4 and every later plot have the
    numbers of a run whose `max_wait_s` spans the gaps (3.5 s: the scan never timed out)."""
    messages, plots = twelve_s_feed()
    run = Run()
    for m in messages:
        run.send(m)
    run.until(1e4)
    assert run.refused == {}
    first = sorted((p for p in plots if p.scan == 0), key=lambda p: p.t_s)
    assert [p.target_id for p in first] == ["T2", "T3", "T1", "T4"]
    for p in first[:2]:
        when, out = run.out[(0, p.plot_id)]
        assert 1.0 <= when - p.t_s < 1.0 + TICK_S  # timed out, at the first tick 1 s after it
        assert out.status == "uncorrected"
        assert out.reason == "not calibrated yet; no plot of reference T1 in scan 0"
    assert run.engine.sensors["R1"].counters["scans_reopened"] == 3  # by T3, T1, T4
    rec = run.engine.sensors["R1"]
    assert rec.source.period_s == pytest.approx(PERIOD_S, abs=0.01)  # (the bearings' noise)
    wide = Run(max_wait_s=3.5)
    for m in messages:
        wide.send(m)
    wide.until(1e4)
    assert wide.refused == {}
    assert wide.engine.sensors["R1"].counters["scans_reopened"] == 0
    assert set(wide.out) == set(run.out)
    for key, (_, want) in wide.out.items():
        got = run.out[key][1]
        if key in {(0, p.plot_id) for p in first[:2]}:
            assert want.status == "corrected"  # it waited for T1
            continue
        assert got.status == want.status == "corrected"
        assert got.range_m == pytest.approx(want.range_m, abs=1e-9)
        assert got.bearing_rad == pytest.approx(want.bearing_rad, abs=1e-12)


def test_a_radar_that_slows_from_4_to_12_s_a_scan_loses_no_plot():
    """Five 4 s scans, then 12 s ones (a mode switch): the first 12 s scan is opened with the
    4 s period learned, and times out 1 s after its due time, 4 s in; its plots 6.7 s and
    9.7 s in (T1, T4) open it again (the base refused them as `late`). Every plot goes out,
    `corrected` once the radar has a calibration but the two that timed out in scan 5 before
    its reference came (`bias_only`)."""
    messages, plots = twelve_s_feed()
    fast = 4.0

    def start(k: int) -> float:  # scan k's start: 4 s apart up to scan 5, 12 s after
        return 100.0 + fast * min(k, 5) + PERIOD_S * max(k - 5, 0)

    def retimed(p: RadarPlot) -> RadarPlot:
        period = fast if p.scan < 5 else PERIOD_S
        into = (p.t_s - 100.0 - PERIOD_S * p.scan) / PERIOD_S  # the fraction of its scan
        return p.model_copy(update={"t_s": start(p.scan) + into * period})

    fixes = [m for m in messages if isinstance(m, GpsFix)]
    feed_: list[RadarPlot | GpsFix] = [retimed(p) for p in plots]
    feed_ = sorted([*feed_, *fixes], key=lambda m: m.t_s)
    assert max(p.t_s for p in feed_ if isinstance(p, RadarPlot)) < fixes[-1].t_s
    run = Run()
    for m in feed_:
        run.send(m)
    run.until(1e4)
    assert run.refused == {}
    assert len(run.out) == 3 * len({p.scan for p in plots})
    out = {(scan, p.target_id): p for (scan, _), (_, p) in run.out.items()}
    for key, p in out.items():
        if key in {(5, "T2"), (5, "T3")}:  # out at its time-out, before T1 came
            assert p.status == "bias_only"
            assert p.reason == "no plot of reference T1 in scan 5"
        elif key[0] >= 1:
            assert p.status == "corrected", (key, p.reason)
    assert run.engine.sensors["R1"].counters["scans_reopened"] > 0


def test_gps_later_than_the_wait_behind_a_reference_late_in_its_scan_still_calibrates():
    """The reference the last target the beam passes (290°, 9.7 s into the 12 s scan), its
    GPS 3 s late: the fix after its plot comes 3.3 s after it, once the next scan began and
    the scan timed out (`max_wait_s` after its latest plot, the reference's). Its targets went
    out then without it; the fix, when it comes, opens the scan again and calibrates it (the
    base dropped it: the radar was never calibrated, every plot `uncorrected`). So each scan's
    targets go out `bias_only`, with the estimate of the scans before, and the state has every
    sample: the numbers of a run that waits 12 s for each fix, a scan later."""
    swapped = scenario(PERIOD_S, 8)
    t1, t2, t3, t4 = swapped.targets
    swapped = swapped.model_copy(
        update={
            "targets": [
                t1.model_copy(update={"start_m": t4.start_m}),
                t2,
                t3,
                t4.model_copy(update={"start_m": t1.start_m}),
            ]
        }
    )
    messages = [
        m
        for m in rotating(feed(swapped, seed=11), PERIOD_S)
        if not (isinstance(m, RadarPlot) and m.scan == 7)
    ]
    latency = 3.0
    arrivals = sorted(
        ((m.t_s + (latency if isinstance(m, GpsFix) else 0.0), m) for m in messages),
        key=lambda e: e[0],
    )
    config = CorrectionSettings.from_scenario(swapped)
    late = Run(engine=CorrectionEngine(config.engine_config()))
    waits = Run(
        engine=CorrectionEngine(config.model_copy(update={"max_wait_s": 12.0}).engine_config())
    )
    for run in (late, waits):
        for now, m in arrivals:
            run.send(m, now)
        run.until(1e4)
        assert run.refused == {}
    state, want = late.engine.bias_state("R1"), waits.engine.bias_state("R1")
    assert state.samples == want.samples == 7  # scans 0-6, each with its reference
    assert state.range_m == pytest.approx(want.range_m, abs=1e-9)
    assert state.bearing_rad == pytest.approx(want.bearing_rad, abs=1e-12)
    by_target = {(scan, p.target_id): p for (scan, _), (_, p) in waits.out.items()}
    for (scan, _), (_, p) in late.out.items():
        assert p.target_id != "T1"
        if scan == 0:
            assert p.status == "uncorrected"
            continue
        if scan == 6:  # the last: no next scan completes it, it waits till its due time
            assert p.status == "corrected"
            continue
        assert p.status == "bias_only"
        assert p.reason is not None and p.reason.startswith("reference T1: no GPS fix after")
        before = by_target[(scan - 1, p.target_id)]  # corrected with the estimate after scan-1
        assert before.status == "corrected"
        assert p.systematic_range_m == pytest.approx(before.systematic_range_m, abs=1e-9)
        assert p.systematic_bearing_rad == pytest.approx(before.systematic_bearing_rad, abs=1e-12)


def test_gps_fixes_out_of_order_are_waited_for_in_the_gap_they_leave():
    """Each pair of fixes swapped (t + 1 s comes first, t a second later): a plot between them
    has, for a second, fixes 2 s apart around it, beyond `max_gps_age_s` (1 s). The scan waits
    for the gap to fill, as it waits for a fix after the plot, till its time-out (the base took
    the gap as final: every scan `bias_only`, the radar never calibrated); every plot has the
    numbers of the feed in order."""
    messages, _ = twelve_s_feed()
    fixes = [m for m in messages if isinstance(m, GpsFix)]
    arrivals: list[tuple[float, RadarPlot | GpsFix]] = [
        (m.t_s, m) for m in messages if isinstance(m, RadarPlot)
    ]
    for a, b in zip(fixes[::2], fixes[1::2], strict=False):
        arrivals += [(a.t_s, b), (b.t_s, a)]
    arrivals.sort(key=lambda e: e[0])
    swapped, in_order = Run(), Run()
    for now, m in arrivals:
        swapped.send(m, now)
    for m in messages:
        in_order.send(m)
    for run in (swapped, in_order):
        run.until(1e4)
        assert run.refused == {}
    assert set(swapped.out) == set(in_order.out)
    for key, (_, want) in in_order.out.items():
        got = swapped.out[key][1]
        assert got.status == want.status
        assert got.range_m == pytest.approx(want.range_m, abs=1e-9)
        assert got.bearing_rad == pytest.approx(want.bearing_rad, abs=1e-12)
    assert {p.status for (scan, _), (_, p) in swapped.out.items() if scan >= 1} == {"corrected"}


def test_a_1_s_radar_plot_by_plot_is_corrected_as_if_its_scans_came_whole():
    """A 1 s radar (plots at the scan's time, one per message) as before: each scan completed
    by the next, every plot out with the same numbers as when its scans come as one message."""
    still = scenario(1.0, 40)
    moving = [t.model_copy(update={"velocity_mps": (-150.0, 0.0)}) for t in still.targets]
    s = still.model_copy(update={"targets": moving})
    messages = [m for m in feed(s, seed=3) if isinstance(m, RadarPlot | GpsFix)]
    config = CorrectionSettings.from_scenario(s).engine_config()
    one, whole = CorrectionEngine(config), CorrectionEngine(config)
    got: dict[tuple[int, int], CorrectedPlot] = {}
    want: dict[tuple[int, int], CorrectedPlot] = {}
    by_scan: dict[int, list[RadarPlot]] = {}
    for m in messages:
        if isinstance(m, RadarPlot):
            by_scan.setdefault(m.scan, []).append(m)
    sent: set[int] = set()
    for m in messages:
        now = m.t_s + 0.05
        if isinstance(m, GpsFix):
            one.take_gps(m, now)
            whole.take_gps(m, now)
        else:
            one.take_plot(m, now)  # never late
            if m.scan not in sent:
                sent.add(m.scan)
                plots = by_scan[m.scan]
                assert whole.take_scan(of_rows(RadarScanColumns, "R1", m.scan, plots), now) == []
        got.update({(p.scan, p.plot_id): p for p in one.on_tick(now)})
        want.update({(p.scan, p.plot_id): p for p in whole.on_tick(now)})
    assert len(got) == len(want) == 3 * 40
    for key, w in want.items():
        g = got[key]
        assert g.status == w.status
        assert g.range_m == pytest.approx(w.range_m, abs=1e-9)
        assert g.bearing_rad == pytest.approx(w.bearing_rad, abs=1e-12)
    assert {p.status for k, p in got.items() if k[0] >= 2} == {"corrected"}


def test_a_plot_that_waits_for_the_next_scan_is_remembered_for_its_latency():
    """The service keeps a plot's arrival time till the plot goes out (its latency, in the
    metrics): on the 12 s radar, twice its longest wait (its period and `max_wait_s`) and a
    second beyond its scan's latest plot. Before, it kept it 2·max_wait_s + 1 s (3 s), and a
    plot that waited for the next scan, a period on, went out unmeasured."""
    service = CorrectionService(settings(), BusSettings(mode="peer", listen=[], connect=[]))
    run = Run(engine=service.engine)
    for m in twelve_s_feed()[0]:
        run.send(m)
    wait = service.engine.longest_wait_s("R1")
    assert wait == pytest.approx(1.0 + PERIOD_S, abs=0.01)  # the period learned
    t0 = run.now
    service._filed("R1", 99, [1], [t0])
    service._forget_received(t0 + 2 * wait + 0.99)
    assert ("R1", 99) in service._received
    service._forget_received(t0 + 2 * wait + 1.01)
    assert ("R1", 99) not in service._received


def test_an_unlabelled_feed_s_gps_later_than_the_wait_still_calibrates_its_scans():
    """The case above with the plots unlabelled (`acquire_scans` 3, the reference found by its
    GPS among them): the scan times out before the fix after the reference's plot, while its
    GPS has not registered every plot (the reference's may be one of those), and its plots go
    out as targets, `bias_only`; the fix opens it again, its plots are gated then, and the
    reference found calibrates it (the base gated the registered plots alone at the time-out,
    the reference's not among them: every scan `gated out`, the radar never calibrated, every
    plot `uncorrected`). The state is that of a run that waits 12 s for each fix: scans 2-6
    calibrated (0 and 1 acquire), each later scan's targets with the estimate after the one
    before."""
    swapped = scenario(PERIOD_S, 8)
    t1, t2, t3, t4 = swapped.targets
    swapped = swapped.model_copy(
        update={
            "targets": [
                t1.model_copy(update={"start_m": t4.start_m}),
                t2,
                t3,
                t4.model_copy(update={"start_m": t1.start_m}),
            ]
        }
    )
    truth: dict[tuple[int, int], str | None] = {}
    arrivals: list[tuple[float, RadarPlot | GpsFix]] = []
    for m in rotating(feed(swapped, seed=11), PERIOD_S):
        if isinstance(m, RadarPlot) and m.scan < 7:
            truth[(m.scan, m.plot_id)] = m.target_id
            arrivals.append((m.t_s, m.model_copy(update={"target_id": None})))
        elif isinstance(m, GpsFix):
            arrivals.append((m.t_s + 3.0, m))
    arrivals.sort(key=lambda e: e[0])
    config = CorrectionSettings.from_scenario(swapped, acquire_scans=3)
    late = Run(engine=CorrectionEngine(config.engine_config()))
    waits = Run(
        engine=CorrectionEngine(config.model_copy(update={"max_wait_s": 12.0}).engine_config())
    )
    for run, on_time in ((late, 6), (waits, 2)):
        for now, m in arrivals:
            run.send(m, now)
        run.until(1e4)
        assert run.refused == {}
        # every plot once, the reference's as a target unless found in time (from scan 2 when
        # waited for; in the last scan, not completed, when the beam has passed it)
        assert set(run.out) == {k for k, t in truth.items() if t != "T1" or k[0] < on_time}
    state, want = late.engine.bias_state("R1"), waits.engine.bias_state("R1")
    assert state.samples == want.samples == 5
    assert state.range_m == pytest.approx(want.range_m, abs=1e-9)
    assert state.bearing_rad == pytest.approx(want.bearing_rad, abs=1e-12)
    assert late.engine.sensors["R1"].counters["reference_gated_out"] == 0
    for (scan, plot_id), (_, p) in late.out.items():
        if scan <= 2:
            assert p.status == "uncorrected"  # acquiring, then the first calibrated scan
            continue
        if scan == 6:
            assert p.status == "corrected"
            continue
        assert p.status == "bias_only"
        assert p.reason is not None and p.reason.startswith("reference T1: no GPS fix after")
        if truth[(scan, plot_id)] == "T1":
            continue
        target = truth[(scan, plot_id)]
        before = next(
            q for (k, i), (_, q) in waits.out.items() if k == scan - 1 and truth[(k, i)] == target
        )
        assert before.status == "corrected"
        assert p.systematic_range_m == pytest.approx(before.systematic_range_m, abs=1e-9)
        assert p.systematic_bearing_rad == pytest.approx(before.systematic_bearing_rad, abs=1e-12)


def with_targets(extra: list[dict], **swap: str) -> Scenario:
    """`scenario` (a 12 s radar, 8 scans) with the reference T1 at 290° (the last the beam
    passes of the four) and more targets."""
    base = scenario(PERIOD_S, 8)
    t1, t2, t3, t4 = base.targets
    targets = [
        t1.model_copy(update={"start_m": t4.start_m}),
        t2,
        t3,
        t4.model_copy(update={"start_m": t1.start_m}),
    ]
    targets += [t1.model_copy(update=e) for e in extra]
    return base.model_copy(update={"targets": targets})


def test_a_plot_of_a_scan_open_again_is_filed_in_it():
    """The radar's first scan (no period known) times out 1 s after T4's plot (200°), before
    T1's (290°, 3 s later), which opens it again; T5's plot, 0.5 s after T1's (305°), comes
    while it is open: it is filed in it (the base refused it as `late`, the scan being
    numbered closed, and lost it)."""
    s = with_targets([{"id": "T5", "reference": False, "start_m": at(305.0, 45_000.0)}])
    run = Run(engine=CorrectionEngine(CorrectionSettings.from_scenario(s).engine_config()))
    plots = []
    for m in rotating(feed(s, seed=11), PERIOD_S):
        if isinstance(m, RadarPlot | GpsFix):
            run.send(m)
            plots += [(m.scan, m.plot_id)] if isinstance(m, RadarPlot) else []
    run.until(1e4)
    assert run.refused == {}
    t1 = {
        (p.scan, p.plot_id)
        for p in feed(s, seed=11)
        if isinstance(p, RadarPlot) and p.target_id == "T1"
    }
    assert set(run.out) == set(plots) - t1
    assert run.engine.sensors["R1"].counters["scans_reopened"] >= 1


@pytest.mark.parametrize("labelled", [True, False])
def test_two_references_with_gps_later_than_the_wait_both_calibrate_each_scan(labelled: bool):
    """Two references late in the scan (T1 at 290°, T5 at 320°), their GPS 3 s late: each scan
    times out before either's fix after its plot. Labelled, the scan dropped both, put their
    plots out as targets and forgot them (the base: one scan calibrated, 8 of 9 `uncorrected`);
    unlabelled, it kept none. Now the scan opens again once both fixes are in (one's alone does
    not: the other still waits), and calibrates with both: the state of a run that waits 12 s
    for each fix, every plot out once (the references' went out as targets, and their
    leave-one-out corrections are not published again). T5 has no plot in the last scan (whose
    time-out, at its due time, would take T1's alone)."""
    s = with_targets([{"id": "T5", "reference": True, "start_m": at(320.0, 45_000.0)}])
    truth: dict[tuple[int, int], str | None] = {}
    arrivals: list[tuple[float, RadarPlot | GpsFix]] = []
    for m in rotating(feed(s, seed=11), PERIOD_S):
        if isinstance(m, RadarPlot) and m.scan < 7 and (m.scan, m.target_id) != (6, "T5"):
            truth[(m.scan, m.plot_id)] = m.target_id
            arrivals.append((m.t_s, m if labelled else m.model_copy(update={"target_id": None})))
        elif isinstance(m, GpsFix):
            arrivals.append((m.t_s + 3.0, m))
    arrivals.sort(key=lambda e: e[0])
    config = CorrectionSettings.from_scenario(s, acquire_scans=1)
    late = Run(engine=CorrectionEngine(config.engine_config()))
    waits = Run(
        engine=CorrectionEngine(config.model_copy(update={"max_wait_s": 12.0}).engine_config())
    )
    for run in (late, waits):
        for now, m in arrivals:
            run.send(m, now)
        run.until(1e4)
        assert run.refused == {}
    refs = {k for k, t in truth.items() if t in ("T1", "T5")}
    last = {k for k in refs if k[0] == 6}  # T1's, the one reference of the scan: not out
    assert set(late.out) == set(waits.out) == set(truth) - last  # (Run: none twice)
    state, want = late.engine.bias_state("R1"), waits.engine.bias_state("R1")
    assert state.samples == want.samples == 7
    assert late.engine.sensors["R1"].counters["references"] == 7
    assert state.range_m == pytest.approx(want.range_m, abs=1e-9)
    assert state.bearing_rad == pytest.approx(want.bearing_rad, abs=1e-12)
    statuses = {late.out[k][1].status for k in set(truth) - refs if 1 <= k[0] <= 5}
    assert statuses == {"bias_only"}


def gps_held(lo: float, hi: float, until: float | None) -> list[tuple[float, RadarPlot | GpsFix]]:
    """`twelve_s_feed` (scans 0-6, the reference T1 at 200°, its GPS at 1 Hz on time) with its
    fixes of data times in [lo, hi) lost (`until` None: a dropout) or held till `until` and
    then sent at once (a stall), each message with its arrival."""
    messages, _ = twelve_s_feed()
    out: list[tuple[float, RadarPlot | GpsFix]] = []
    for m in messages:
        if isinstance(m, GpsFix) and lo <= m.t_s < hi:
            if until is not None:
                out.append((until, m))
        else:
            out.append((m.t_s, m))
    return sorted(out, key=lambda e: e[0])


def test_a_gps_dropout_holds_no_scan_s_targets_till_its_time_out():
    """The reference's GPS lost for 30 s (data times 140-170 s, scans 3-5 of the 12 s radar):
    no scan waits for it once it has been silent longer than its recent gaps allow (1 s, plus
    `max_wait_s`): each plot goes out once its scan has its reference's plot and 2 s after the
    last fix came, `bias_only` with the estimate held (the base asked whether the GPS had
    stopped before the scan opened: scan 3's targets waited for its time-out, up to 12 s).
    Calibration is back with the first fix: scan 6 `corrected`. The state, every plot's status
    and number are those of a run that waits 12 s for each fix (`max_wait_s`): none lost, none
    twice."""
    arrivals = gps_held(140.0, 170.0, None)
    last_fix = max(t for t, m in arrivals if isinstance(m, GpsFix) and t < 140.0)
    config = settings()
    quick = Run(engine=CorrectionEngine(config.engine_config()))
    waits = Run(
        engine=CorrectionEngine(config.model_copy(update={"max_wait_s": 12.0}).engine_config())
    )
    for run in (quick, waits):
        for now, m in arrivals:
            run.send(m, now)
        run.until(1e4)
        assert run.refused == {}
    assert set(quick.out) == set(waits.out)
    state, want = quick.engine.bias_state("R1"), waits.engine.bias_state("R1")
    assert state.samples == want.samples == 4  # scans 0-2 and 6
    assert state.range_m == pytest.approx(want.range_m, abs=1e-9)
    plots = {(m.scan, m.plot_id): (t, m) for t, m in arrivals if isinstance(m, RadarPlot)}
    reference_at = {m.scan: t for t, m in plots.values() if m.target_id == "T1"}
    longest = 0.0
    for key, (out_at, p) in quick.out.items():
        want_p = waits.out[key][1]
        if p.scan == 0:
            continue  # (the first scan, before a period is known, waits `max_wait_s`)
        assert p.status == want_p.status, (key, p.reason, want_p.reason)
        assert p.range_m == pytest.approx(want_p.range_m, abs=1e-9)
        arrived, _ = plots[key]
        if 3 <= p.scan <= 5:  # out once its scan has its reference's plot, and the GPS is silent
            assert p.status == "bias_only"
            assert out_at <= max(arrived, reference_at[p.scan], last_fix + 2.0) + TICK_S
            longest = max(longest, out_at - arrived)
    assert longest < 6.5  # (the reference's plot 6.0 s after the scan's first)
    assert {p.status for (scan, _), (_, p) in quick.out.items() if scan == 6} == {"corrected"}


def test_a_gps_stall_s_fixes_sent_at_once_still_calibrate_their_scans():
    """The reference's fixes of data times 136-146 s held till 146.5 s and sent at once (a
    link that stalls and catches up): scan 3 (its reference's plot at 142.7 s) stops waiting
    2 s after the last fix came and sends its targets `bias_only`; the held fixes, when they
    come, settle it again while it is still open, and the state has every sample: the state
    of the feed without the stall (the base waited, and here no fix lost; a stall past the
    scan's time-out reopens it, as a late fix does)."""
    stalled = Run()
    for now, m in gps_held(136.0, 146.0, 146.5):
        stalled.send(m, now)
    stalled.until(1e4)
    steady = Run()
    for now, m in gps_held(0.0, 0.0, None):
        steady.send(m, now)
    steady.until(1e4)
    assert stalled.refused == steady.refused == {}
    assert set(stalled.out) == set(steady.out)
    state, want = stalled.engine.bias_state("R1"), steady.engine.bias_state("R1")
    assert state.samples == want.samples == 7
    assert state.range_m == pytest.approx(want.range_m, abs=1e-9)
    assert state.bearing_rad == pytest.approx(want.bearing_rad, abs=1e-12)


def test_a_reference_s_plot_after_it_was_overdue_still_calibrates_its_scan():
    """Scan 4's reference plot comes 2 s after its time, past the point it was due (1 s after
    where it came in scan 3): the scan's targets before it went out `bias_only`; the plot, when
    it comes, settles the scan again with it, and the state has every sample, the state of the
    feed on time. (A guard for the rule that stops waiting for an overdue reference: the base
    waited for the plot till the scan's end.)"""
    messages, plots = twelve_s_feed()
    ref = next(p for p in plots if p.scan == 4 and p.target_id == "T1")
    arrivals = sorted(
        ((m.t_s + (2.0 if m is ref else 0.0), m) for m in messages), key=lambda e: e[0]
    )
    late, on_time = Run(), Run()
    for now, m in arrivals:
        late.send(m, now)
    for m in messages:
        on_time.send(m)
    for run in (late, on_time):
        run.until(1e4)
        assert run.refused == {}
    assert set(late.out) == set(on_time.out)
    state, want = late.engine.bias_state("R1"), on_time.engine.bias_state("R1")
    assert state.samples == want.samples == 7
    assert state.range_m == pytest.approx(want.range_m, abs=1e-9)
    assert state.bearing_rad == pytest.approx(want.bearing_rad, abs=1e-12)
    four = {p.status for (scan, _), (_, p) in late.out.items() if scan == 4}
    assert four == {"bias_only", "corrected"}  # before the plot came, and after


def test_an_unlabelled_scan_is_gated_once_its_plots_have_passed_its_reference_s():
    """An unlabelled 12 s radar (`acquire_scans` 1, GPS on time): once the reference has been
    found, a scan is gated as soon as one of its plots is `max_wait_s` later in it than the
    reference's was in the scan before (T4, at 290°, 3 s after T1 at 200°), its GPS in: each
    plot out by T4's arrival and a fix later, not at the scan's end (the base: at the next
    scan's first plot, 12 s after the scan's first). From scan 1 the numbers are those of the
    scans sent whole once their GPS is in."""
    messages, plots = twelve_s_feed()
    truth = {(p.scan, p.plot_id): p.target_id for p in plots}
    bare = [
        m.model_copy(update={"target_id": None}) if isinstance(m, RadarPlot) else m
        for m in messages
    ]
    config = CorrectionSettings.from_scenario(scenario(PERIOD_S, 8), acquire_scans=1)
    run = Run(engine=CorrectionEngine(config.engine_config()))
    for m in bare:
        run.send(m)
    run.until(1e4)
    assert run.refused == {}
    whole = CorrectionEngine(config.engine_config())
    fixes = [m for m in messages if isinstance(m, GpsFix)]
    want = {}
    for k in range(7):
        scan = [m for m in bare if isinstance(m, RadarPlot) and m.scan == k]
        end = max(p.t_s for p in scan) + 2.0
        for f in [f for f in fixes if f.t_s <= end]:
            whole.take_gps(f, f.t_s)
        fixes = [f for f in fixes if f.t_s > end]
        whole.take_scan(of_rows(RadarScanColumns, "R1", k, scan), end)
        want.update({(p.scan, p.plot_id): p for p in whole.on_tick(end)})
    later = {k: v for k, v in run.out.items() if k[0] >= 1}  # (the first scan: no period yet)
    assert set(later) == {k for k in want if k[0] >= 1}
    arrived = {(p.scan, p.plot_id): p.t_s for p in plots}
    for key, (out_at, p) in later.items():
        assert p.status == want[key].status
        assert p.range_m == pytest.approx(want[key].range_m, abs=1e-9)
        assert p.bearing_rad == pytest.approx(want[key].bearing_rad, abs=1e-12)
        if 2 <= p.scan <= 5:
            t4 = next(arrived[k] for k, t in truth.items() if k[0] == p.scan and t == "T4")
            assert p.status == "corrected"
            assert out_at <= max(arrived[key], t4 + 1.0 + TICK_S)


def test_an_unlabelled_scan_waiting_for_one_reference_s_gps_acquires_the_other_once():
    """Two references, unlabelled (`acquire_scans` 3), T5's GPS 10 s late: the first scan,
    settled without a reference, is settled again for T5's late fix, its plots gated again.
    T1's plot of it, gated already, counts once towards T1's acquisition: the first
    calibration is scan 2's (before, the second gate counted it again: scan 1 calibrated from
    two scans' plots)."""
    s = with_targets([{"id": "T5", "reference": True, "start_m": at(110.0, 45_000.0)}])
    s = s.model_copy(update={"targets": [t for t in s.targets if t.id != "T3"]})
    arrivals: list[tuple[float, RadarPlot | GpsFix]] = []
    for m in rotating(feed(s, seed=11), PERIOD_S):
        if isinstance(m, RadarPlot) and m.scan < 7:
            arrivals.append((m.t_s, m.model_copy(update={"target_id": None})))
        elif isinstance(m, GpsFix):
            arrivals.append((m.t_s + (10.0 if m.target_id == "T5" else 0.0), m))
    arrivals.sort(key=lambda e: e[0])
    config = CorrectionSettings.from_scenario(s, acquire_scans=3)
    run = Run(engine=CorrectionEngine(config.engine_config()))
    for now, m in arrivals:
        run.send(m, now)
    run.until(1e4)
    assert run.refused == {}
    calibrated = sorted({k for (k, _), (_, p) in run.out.items() if p.status != "uncorrected"})
    assert calibrated[0] == 2
    assert run.engine.bias_state("R1").samples == 5  # scans 2-6


def test_a_gps_slower_than_its_max_age_is_said_and_not_waited_for_in_its_gaps(
    caplog: pytest.LogCaptureFixture,
):
    """GPS at 0.2 Hz with `max_gps_age_s` 1 s (the default): no plot between two fixes can be
    registered (`STALE`), and no fix will fill the gap. It is said once (a warning naming
    `--max-gps-age`), and a scan waits for its reference's next fix only (the base waited for
    the gap to fill till the time-out: 9-12 s a plot); every plot `uncorrected`, saying why
    (the radar's 7 scans)."""
    s = scenario(PERIOD_S, 8)
    s = s.model_copy(update={"feed": s.feed.model_copy(update={"gps_rate_hz": 0.2})})
    run = Run(engine=CorrectionEngine(CorrectionSettings.from_scenario(s).engine_config()))
    messages = [
        m
        for m in rotating(feed(s, seed=11), PERIOD_S)
        if not (isinstance(m, RadarPlot) and m.scan == 7)
    ]
    with caplog.at_level("WARNING"):
        for m in messages:
            run.send(m)
        run.until(1e4)
    said = [r for r in caplog.records if "--max-gps-age" in r.getMessage()]
    assert len(said) == 1
    fixes = sorted(m.t_s for m in messages if isinstance(m, GpsFix))
    ref_at = {m.scan: m.t_s for m in messages if isinstance(m, RadarPlot) and m.target_id == "T1"}
    for (scan, _), (out_at, p) in run.out.items():
        assert p.status == "uncorrected"
        if scan >= 4:  # (10 gaps in, 50 s: its pace known)
            assert "from the plot (max 1.0 s)" in str(p.reason)
            next_fix = min(t for t in fixes if t > ref_at[scan])  # the reference's plot's
            assert out_at <= max(p.t_s, next_fix) + TICK_S
