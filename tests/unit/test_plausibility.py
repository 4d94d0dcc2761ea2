"""Schema-valid but implausible input at the correction engine: refused with its reason, never
adopted into the state, and the good stream around it corrected exactly as without it.

Every message is received (`now`) 50 ms after its own time, as from a live feed; the engine's
settings are the scenario's (on its own clock: the service's clock check is tested through
the service, tests/integration/test_plausible.py).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot
from errxfer.schemas.codec import Refused
from errxfer.services.core.plausibility import Bounds, Implausible, Sample, Source
from errxfer.services.correction import snapshot
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.finding import ReferenceFinder
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from tests.offline import take
from tests.unit.test_correction_engine import SCENARIO

GOOD = [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]
LAG_S = 0.05
Timed = list[tuple[RadarPlot | GpsFix, float]]  # a message and its receive time


def live(messages: Sequence[RadarPlot | GpsFix]) -> Timed:
    return [(m, m.t_s + LAG_S) for m in messages]


def engine(**overrides: object) -> CorrectionEngine:
    return CorrectionEngine(CorrectionSettings.from_scenario(SCENARIO, **overrides).engine_config())


def run(
    messages: Timed, eng: CorrectionEngine | None = None
) -> tuple[CorrectionEngine, list[CorrectedPlot], list[tuple[RadarPlot | GpsFix, str]]]:
    """Every message through the engine at its receive time; the refused with their reasons."""
    eng = eng or engine()
    out: list[CorrectedPlot] = []
    refused: list[tuple[RadarPlot | GpsFix, str]] = []
    for m, now in messages:
        try:
            out += take(eng, m, now)
        except Refused as exc:
            refused.append((m, exc.reason))
    out += eng.on_tick(1e12)
    return eng, out, refused


def dumps(plots: list[CorrectedPlot]) -> list[dict]:
    return sorted((p.model_dump() for p in plots), key=lambda d: (d["scan"], d["plot_id"]))


CLEAN = run(live(GOOD))[1]


def insert_after(
    t_s: float, bad: Sequence[RadarPlot | GpsFix], good: Sequence[RadarPlot | GpsFix] = GOOD
) -> Timed:
    """The good stream, received live, with the bad messages received right after time t_s."""
    timed = live(good)
    i = next(i for i, (m, _) in enumerate(timed) if m.t_s > t_s)
    return [*timed[:i], *[(b, timed[i - 1][1]) for b in bad], *timed[i:]]


def fix_at(t_s: float, x_m: float, y_m: float) -> GpsFix:
    return GpsFix(target_id="T1", t_s=t_s, x_m=x_m, y_m=y_m, sigma_m=1.0)


def status(plots: list[CorrectedPlot]) -> dict[int, set[str]]:
    out: dict[int, set[str]] = {}
    for p in plots:
        out.setdefault(p.scan, set()).add(p.status)
    return out


# -- a GPS fix at a radar site -----------------------------------------------------------------
def test_fixes_at_the_radar_site_are_refused_and_every_scan_still_flows():
    """A receiver's (0, 0) and a fix at the antenna: refused `at_site`, and nothing else
    changes (before, the scan's calibration raised and the sensor stopped for good)."""
    bad = [fix_at(20.02, 0.0, 0.0), fix_at(20.03, 0.5, -0.3)]
    _, out, refused = run(insert_after(20.0, bad))
    assert [r for _, r in refused] == ["at_site", "at_site"]
    assert dumps(out) == dumps(CLEAN)


def test_a_reference_at_the_site_found_when_calibrating_is_rejected_and_its_scan_closed():
    """Fixes 120 m either side of the site pass the intake, but the reference registered
    between them, at the plot's time, is at the site: the reference plot is rejected
    (`at_site`), the scan's other plots go out `bias_only` with the reason, later scans flow."""
    gap = [m for m in GOOD if not (isinstance(m, GpsFix) and 15.0 < m.t_s < 25.0)]
    messages = insert_after(19.9, [fix_at(19.95, -120.0, 0.0), fix_at(20.05, 120.0, 0.0)], gap)
    eng, out, refused = run(messages, engine(max_speed_mps=1e4))
    assert refused == []
    (rejected,) = eng.rejected
    assert (rejected[0].scan, rejected[0].target_id, rejected[1].reason) == (20, "T1", "at_site")
    scan20 = [p for p in out if p.scan == 20]
    assert len(scan20) == 2
    assert {p.status for p in scan20} == {"bias_only"}
    assert "site of R1" in (scan20[0].reason or "")
    assert all(status(out)[k] == {"corrected"} for k in range(27, 60))


class FailingFinder(ReferenceFinder):
    """A stand-in for a bug no check foresaw: judging scan 20's reference raises."""

    def _trusted(self, rec, plots, refs):
        if any(plot.scan == 20 for plot in plots):
            raise RuntimeError("a bug")
        return super()._trusted(rec, plots, refs)


def test_an_exception_in_a_scan_is_contained_to_that_scan():
    failing = CorrectionEngine(CorrectionSettings.from_scenario(SCENARIO).engine_config())
    failing.finder = FailingFinder(failing.config, failing.gps)
    eng, out, refused = run(live(GOOD), failing)
    assert refused == []
    (rejected,) = eng.rejected
    assert (rejected[0].scan, rejected[0].target_id, rejected[1].reason) == (
        20,
        "T1",
        "internal_error",
    )
    scan20 = [p for p in out if p.scan == 20]
    assert {p.status for p in scan20} == {"bias_only"}
    assert "a bug" in (scan20[0].reason or "")
    assert eng.bias_state("R1").counters["internal_error"] == 1
    assert all(status(out)[k] == {"corrected"} for k in range(21, 60))


# -- times far from the source's own ------------------------------------------------------------
def test_a_fix_far_in_the_future_is_refused_and_nothing_else_changes():
    _, out, refused = run(insert_after(20.0, [fix_at(9.9e9, 17000.0, 30000.0)]))
    assert [r for _, r in refused] == ["time_jump"]
    assert dumps(out) == dumps(CLEAN)


def test_a_burst_of_600_future_fixes_is_refused_whole_and_nothing_else_changes():
    """600 agreeing fixes, but all at once: never taken for a clock change (`confirm_s`)."""
    burst = [fix_at(1e6 + 0.1 * i, 17000.0, 30000.0) for i in range(600)]
    eng, out, refused = run(insert_after(20.0, burst))
    assert [r for _, r in refused] == ["time_jump"] * 600
    assert dumps(out) == dumps(CLEAN)
    assert all(f.t_s < 1e6 for f in eng.gps.histories["T1"])


def test_a_burst_taken_for_a_clock_change_is_undone_by_the_next_good_fix():
    """Without `confirm_s`, three agreeing fixes make a new epoch and the burst is taken; the
    first good fix after it switches back and drops the burst's fixes from the history."""
    burst = [fix_at(1e6 + 0.1 * i, 17000.0, 30000.0) for i in range(600)]
    eng, out, refused = run(insert_after(20.0, burst), engine(confirm_s=0.0))
    assert [r for _, r in refused] == ["time_jump", "time_jump"]
    assert all(status(out)[k] == {"corrected"} for k in range(22, 60))
    assert all(f.t_s < 1e6 for f in eng.gps.histories["T1"])


def test_a_plot_stamped_an_hour_ago_is_refused():
    later = [m.model_copy(update={"t_s": m.t_s + 3600.0}) for m in GOOD]
    plot = next(m for m in GOOD if isinstance(m, RadarPlot) and m.scan == 20)
    forged = plot.model_copy(update={"scan": 3620, "plot_id": 99})  # an hour before the feed
    _, clean, _ = run(live(later))
    _, out, refused = run(insert_after(3620.0, [forged], later))
    assert [r for _, r in refused] == ["time_jump"]
    assert dumps(out) == dumps(clean)


def test_a_real_clock_change_is_adopted_after_three_samples():
    """From 30 s on every clock of the range reads 100,000 s more: the radar's first two scans
    and the reference's fixes of the first second after it are refused (three samples, over
    `confirm_s`), then corrections resume."""
    shift = 1e5
    changed = [
        (m.model_copy(update={"t_s": m.t_s + shift}) if m.t_s >= 30.0 else m, now)
        for m, now in live(GOOD)
    ]  # received on the service's clock, which did not change
    _, out, refused = run(changed)
    plots = [m for m, _ in refused if isinstance(m, RadarPlot)]
    fixes = [m for m, _ in refused if isinstance(m, GpsFix)]
    assert {p.scan for p in plots} == {30, 31}
    assert [round(f.t_s - shift, 2) for f in fixes] == [
        round(30.05 + 0.1 * i, 2) for i in range(10)
    ]
    assert {r for _, r in refused} == {"time_jump"}
    assert all(status(out)[k] == {"corrected"} for k in range(33, 60))


# -- scan numbers ----------------------------------------------------------------------------
def test_a_forged_scan_number_is_refused_and_nothing_else_changes():
    plot = next(m for m in GOOD if isinstance(m, RadarPlot) and m.scan == 20)
    forged = plot.model_copy(update={"scan": 10**15})
    eng, out, refused = run(insert_after(20.0, [forged]))
    assert [r for _, r in refused] == ["scan_jump"]
    assert dumps(out) == dumps(CLEAN)
    assert "scans_skipped" not in eng.bias_state("R1").counters


def test_a_scan_counter_reset_is_adopted_after_three_scans_and_counts_no_gap():
    reset = [
        m.model_copy(update={"scan": m.scan - 30})
        if isinstance(m, RadarPlot) and m.scan >= 30
        else m
        for m in GOOD
    ]
    eng, out, refused = run(live(reset))
    assert {m.scan for m, _ in refused if isinstance(m, RadarPlot)} == {0, 1}
    assert {r for _, r in refused} == {"scan_jump"}
    after = [p for p in out if p.t_s >= 32.0]
    assert len(after) == 2 * 28
    assert {p.status for p in after} == {"corrected"}
    assert sorted({p.scan for p in after}) == list(range(2, 30))  # the radar's own numbers
    assert "scans_skipped" not in eng.bias_state("R1").counters


# -- GPS speed ---------------------------------------------------------------------------------
def test_a_fix_implying_an_implausible_speed_is_refused_without_poisoning_the_next():
    near = next(m for m in GOOD if isinstance(m, GpsFix) and m.t_s > 20.0)
    jump = near.model_copy(update={"t_s": near.t_s + 0.01, "x_m": (near.x_m or 0.0) + 50_000})
    _, out, refused = run(insert_after(near.t_s, [jump]))
    assert [r for _, r in refused] == ["implausible_speed"]
    assert dumps(out) == dumps(CLEAN)


def test_a_relocation_confirmed_by_three_fixes_is_adopted():
    bounds = Bounds(
        max_time_jump_s=30.0, max_scan_jump=10, max_speed_mps=1500.0, confirm=3, confirm_s=1.0
    )
    source = Source()
    source.commit(source.admit(Sample(0.0, 0.0, None, (0.0, 0.0, float("nan")), 1.0), bounds))
    far = [Sample(0.6 * i, 0.6 * i, None, (50_000.0 + i, 0.0, float("nan")), 1.0) for i in (1, 2)]
    for s in far:  # the second is the second of three, but 0.6 s after the first, not 1 s
        with pytest.raises(Implausible, match="m/s"):
            source.admit(s, bounds)
    third = Sample(1.8, 1.8, None, (50_003.0, 0.0, float("nan")), 1.0)
    source.commit(source.admit(third, bounds))
    assert source.epochs[0].position_m == third.position_m
    back = Sample(1.9, 1.9, None, (1.0, 0.0, float("nan")), 1.0)  # the old one still fits
    assert source.admit(back, bounds).index == 1


# -- the snapshot -------------------------------------------------------------------------------
def test_the_snapshot_after_attacks_holds_nothing_refused_and_restores_to_correct():
    plot = next(m for m in GOOD if isinstance(m, RadarPlot) and m.scan == 20)
    attacks: list[RadarPlot | GpsFix] = [
        fix_at(9.9e9, 17000.0, 30000.0),
        fix_at(20.01, 0.0, 0.0),
        plot.model_copy(update={"scan": 10**15}),
        plot.model_copy(update={"t_s": plot.t_s + 3600.0, "plot_id": 77}),
        fix_at(20.02, 90_000.0, 30_000.0),
    ]
    first = [(m, t) for m, t in insert_after(20.0, attacks) if m in attacks or m.t_s < 40.0]
    eng, _, refused = run(first)
    assert len(refused) == len(attacks)
    doc = json.loads(json.dumps(snapshot.export_state(eng)))
    assert doc["sensors"]["R1"]["closed_through"] < 40
    assert all(f["t_s"] < 40.0 and abs(f["x_m"]) < 30_000 for f in doc["gps"]["T1"])
    restored = engine()
    snapshot.import_state(restored, doc)
    _, out, refused = run(live([m for m in GOOD if m.t_s >= 40.0]), restored)
    assert refused == []
    assert [p for p in dumps(out)] == [p for p in dumps(CLEAN) if p["scan"] >= 40]


@pytest.mark.parametrize("ahead", [5, 12, 25])
def test_a_plot_ahead_in_scan_and_time_alike_costs_at_most_its_own_scan(ahead):
    """Plausible in time and scan number alike (t + n s, scan + n), so it is taken; scans still
    time out and close in order, so it makes no scan before it late and counts no gap."""
    plot = next(m for m in GOOD if isinstance(m, RadarPlot) and m.scan == 20 and m.target_id)
    forged = plot.model_copy(update={"scan": 20 + ahead, "t_s": plot.t_s + ahead, "plot_id": 50})
    eng, out, refused = run(insert_after(20.0, [forged]))
    got = {(p.scan, p.plot_id) for p in out}
    lost = {(p.scan, p.plot_id) for p in CLEAN} - got
    assert {scan for scan, _ in lost} <= {20 + ahead}
    assert {m.scan for m, _ in refused if isinstance(m, RadarPlot)} <= {20 + ahead}
    assert "scans_skipped" not in eng.bias_state("R1").counters
