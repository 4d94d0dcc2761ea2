"""The correction engine against an independent offline loop over the same feed."""

import numpy as np
import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.schemas.codec import Refused
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from tests.offline import offline_corrections, take


def run_engine(scenario, messages, settings=None):
    engine = CorrectionEngine(
        (settings or CorrectionSettings.from_scenario(scenario)).engine_config()
    )
    out: list[CorrectedPlot] = []
    for m in messages:
        if isinstance(m, RadarPlot | GpsFix):
            out += take(engine, m, now=0.0)
    out += engine.on_tick(now=1e9)
    return engine, out


SCENARIO = Scenario.model_validate(
    {
        "steps": 60,
        "bias": {"range_m": 80.0, "bearing_rad": 0.002},
        "correlation": {"rho": 0.9},
        "targets": [
            {"id": "T1", "reference": True, "start_m": [20000, 30000], "velocity_mps": [-150, 0]},
            {"id": "T2", "start_m": [20000, 30500], "velocity_mps": [-150, 0]},
            {"id": "T3", "start_m": [21000, 29000], "velocity_mps": [-100, 50]},
        ],
    }
)


def known_small_bias(scenario: Scenario) -> CorrectionSettings:
    """The paper's formation flies T2 500 m from the reference: a first-start bias prior of
    a few hundred metres cannot tell them apart (ambiguous, rightly), so these unlabelled runs
    say the bias is known to be small (the gate holds the radar covariance alone)."""
    return CorrectionSettings.from_scenario(scenario, gate_prior_sigma=(0.0, 0.0))


def test_engine_equals_the_offline_core_for_a_labelled_feed():
    messages = feed(SCENARIO, seed=5)
    want = offline_corrections(SCENARIO, messages)
    _, got = run_engine(SCENARIO, messages)
    assert len(got) == len(want) == 2 * 60
    for plot in got:
        z, var, status = want[(plot.sensor_id, plot.scan, plot.plot_id)]
        assert plot.status == status
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
        np.testing.assert_allclose([plot.covariance[0][0], plot.covariance[1][1]], var, rtol=1e-12)
    statuses = [p.status for p in sorted(got, key=lambda p: p.scan)]
    assert statuses[:2] == ["uncorrected", "uncorrected"]  # GPS starts 0.05 s after scan 0
    assert set(statuses[2:]) == {"corrected"}


def test_unlabelled_feed_finds_the_reference_by_gating_and_gives_the_same_numbers():
    labelled = feed(SCENARIO, seed=5)
    unlabelled = [
        m.model_copy(update={"target_id": None}) if isinstance(m, RadarPlot) else m
        for m in labelled
    ]
    _, got_l = run_engine(SCENARIO, labelled)
    _, got_u = run_engine(SCENARIO, unlabelled, known_small_bias(SCENARIO))
    by_l = {(p.scan, p.plot_id): p for p in got_l}
    by_u = {(p.scan, p.plot_id): p for p in got_u}
    for key, a in by_l.items():
        assert (a.status, a.reference_target_id) == (
            by_u[key].status,
            by_u[key].reference_target_id,
        )
        assert a.range_m == pytest.approx(by_u[key].range_m, abs=1e-9)
        assert a.bearing_rad == pytest.approx(by_u[key].bearing_rad, abs=1e-12)
    # Before any GPS fix the unlabelled reference cannot be told apart: its plot goes out too.
    extra = [by_u[k] for k in set(by_u) - set(by_l)]
    assert extra
    assert {p.status for p in extra} == {"uncorrected"}


def test_clutter_never_enters_the_calibration():
    cluttered = SCENARIO.model_copy(
        update={
            "feed": SCENARIO.feed.model_copy(
                update={"clutter_per_scan": 6.0, "clutter_radius_m": 3000.0, "labelled": False}
            )
        }
    )
    clean = SCENARIO.model_copy(
        update={"feed": SCENARIO.feed.model_copy(update={"labelled": False})}
    )
    e_clean, _ = run_engine(clean, feed(clean, seed=5), known_small_bias(clean))
    e_clutter, _ = run_engine(cluttered, feed(cluttered, seed=5), known_small_bias(cluttered))
    b0, b1 = e_clean.bias_state("R1"), e_clutter.bias_state("R1")
    assert b1.samples >= 0.9 * b0.samples  # few scans lost to an ambiguous gate
    assert b1.range_m == pytest.approx(b0.range_m, abs=3 * np.sqrt(b0.variance_range_m2))
    assert b1.bearing_rad == pytest.approx(
        b0.bearing_rad, abs=3 * np.sqrt(b0.variance_bearing_rad2)
    )
    assert abs(b1.range_m - 80.0) < 4 * np.sqrt(b1.variance_range_m2)


def test_without_gps_plots_go_out_bias_only_with_the_reason():
    messages = feed(SCENARIO, seed=5)
    cut = 30.0
    no_gps_late = [m for m in messages if not (isinstance(m, GpsFix) and m.t_s > cut)]
    _, got = run_engine(SCENARIO, no_gps_late)
    late = [p for p in got if p.t_s > cut + 1.5]
    assert late
    assert {p.status for p in late} == {"bias_only"}
    assert all("GPS" in (p.reason or "") for p in late)
    np.testing.assert_allclose(late[0].systematic_range_m, late[-1].systematic_range_m)


def test_no_plot_waits_longer_than_the_bound():
    engine = CorrectionEngine(
        CorrectionSettings.from_scenario(SCENARIO, max_wait_s=0.5).engine_config()
    )
    plots = [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot) and m.scan == 3]
    other = next(p for p in plots if p.target_id != "T1")
    assert take(engine, other, now=10.0) == []  # waits for the reference of scan 3
    assert engine.on_tick(now=10.4) == []
    (out,) = engine.on_tick(now=10.5)
    assert out.plot_id == other.plot_id
    assert out.status == "uncorrected"
    assert out.reason == "not calibrated yet; no plot of reference T1 in scan 3"
    with pytest.raises(Refused, match="closed"):
        take(engine, other, now=10.6)


def test_gps_of_a_non_reference_and_repeated_fixes_are_refused_and_late_ones_kept_in_order():
    settings = CorrectionSettings.from_scenario(SCENARIO, gps_history=3)
    engine = CorrectionEngine(settings.engine_config())
    fix = GpsFix(target_id="T1", t_s=5.0, x_m=1.0, y_m=2000.0, sigma_m=1.0)
    take(engine, fix, 0.0)
    with pytest.raises(Refused, match="again") as exc:
        take(engine, fix, 0.0)
    assert exc.value.reason == "duplicate"
    with pytest.raises(Refused, match="not a configured reference"):
        take(engine, fix.model_copy(update={"target_id": "T9"}), 0.0)
    for t in (7.0, 6.0):  # 6 arrives late: kept, in its place
        take(engine, fix.model_copy(update={"t_s": t, "x_m": t}), 0.0)
    history = engine.gps.histories["T1"]
    assert [f.t_s for f in history] == [5.0, 6.0, 7.0]
    assert history.at(6.5, 1.0).xy_m.tolist() == [6.5, 2000.0]  # type: ignore[union-attr]
    take(engine, fix.model_copy(update={"t_s": 5.5}), 0.0)  # full: the oldest goes
    assert [f.t_s for f in history] == [5.5, 6.0, 7.0]
    with pytest.raises(Refused, match="older than the history") as exc:
        take(engine, fix.model_copy(update={"t_s": 1.0}), 0.0)
    assert exc.value.reason == "out_of_order"


def test_whole_scans_give_the_same_corrections_as_plot_by_plot():
    from errxfer.schemas import RadarScan

    messages = feed(SCENARIO, seed=5)
    _, by_plot = run_engine(SCENARIO, messages)
    engine = CorrectionEngine(CorrectionSettings.from_scenario(SCENARIO).engine_config())
    got: list[CorrectedPlot] = []
    scan: list[RadarPlot] = []

    def flush() -> None:
        if scan:
            refused = engine.take_scan(
                RadarScan(sensor_id="R1", scan=scan[0].scan, plots=scan), 0.0
            )
            out = engine.on_tick(0.0)
            assert refused == []
            got.extend(out)
            scan.clear()

    for m in messages:
        if isinstance(m, RadarPlot):
            if scan and m.scan != scan[0].scan:
                flush()
            scan.append(m)
        elif isinstance(m, GpsFix):
            got.extend(take(engine, m, 0.0))
    flush()
    got.extend(engine.on_tick(1e9))
    key = lambda p: (p.scan, p.plot_id)  # noqa: E731
    assert [p.model_dump() for p in sorted(got, key=key)] == [
        p.model_dump() for p in sorted(by_plot, key=key)
    ]
    again = RadarScan(  # 15 s old: late (a minute old would be a time jump)
        sensor_id="R1",
        scan=45,
        plots=[m for m in messages if isinstance(m, RadarPlot) and m.scan == 45],
    )
    refused = engine.take_scan(again, 0.0)
    out = engine.on_tick(0.0)
    assert out == []
    assert {exc.reason for _, exc in refused} == {"late"}


def test_a_reason_stays_short_with_many_references():
    refs = [f"REF{i}" for i in range(50)]
    engine = CorrectionEngine(CorrectionSettings(references=refs).engine_config())
    plot = RadarPlot(
        sensor_id="R1",
        scan=0,
        plot_id=0,
        t_s=0.0,
        range_m=1e4,
        bearing_rad=0.1,
        sigma_range_m=100.0,
        sigma_bearing_rad=0.001,
    )
    engine.take_plot(plot, 0.0)
    (out,) = engine.on_tick(1e9)
    assert out.reason is not None
    assert len(out.reason) < 500
    assert out.reason.endswith("and 47 more")


GEODETIC_3D = Scenario.model_validate(
    {
        **SCENARIO.model_dump(exclude={"radar", "noise", "bias", "targets"}),
        "targets": [
            {**t.model_dump(), "altitude_m": 5000.0 + 500.0 * i}
            for i, t in enumerate(SCENARIO.targets)
        ],
        "sensors": [{"id": "R1", "elevation": True, "bias": {"range_m": 80, "range_gain": 0.01}}],
        "calibrator": {
            "kind": "bias_model",
            "parameters": [
                "range_offset_m",
                "bearing_offset_rad",
                "elevation_offset_rad",
                "range_gain",
                "time_offset_s",
            ],
        },
        "feed": {"gps_origin": (48.0, 11.0, 500.0)},
    }
)


@pytest.mark.parametrize("scenario", [SCENARIO, GEODETIC_3D], ids=["paper", "3d-geodetic-bias"])
def test_a_restored_snapshot_continues_exactly_as_the_uninterrupted_engine(tmp_path, scenario):
    import json

    from errxfer.services.correction import snapshot

    messages = [m for m in feed(scenario, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    cut = next(i for i, m in enumerate(messages) if isinstance(m, RadarPlot) and m.scan == 30)
    settings = CorrectionSettings.from_scenario(scenario)
    _, whole = run_engine(scenario, messages, settings)

    first = CorrectionEngine(settings.engine_config())
    for m in messages[:cut]:
        take(first, m)
    first.on_tick(1e9)  # scans before the cut all closed
    path = tmp_path / "correction-x.json"
    snapshot.save(first, path)
    assert not (tmp_path / "correction-x.json.tmp").exists()
    json.loads(path.read_text())

    second = CorrectionEngine(settings.engine_config())
    assert snapshot.load(second, path)
    after: list[CorrectedPlot] = []
    for m in messages[cut:]:
        after += take(second, m)
    after += second.on_tick(1e9)
    want = [p.model_dump() for p in whole if p.scan >= 30]
    assert [p.model_dump() for p in after] == want
    assert second.bias_state("R1").samples == 59  # scans 1..59 each calibrated once


def test_a_snapshot_of_another_configuration_is_refused(tmp_path):
    from errxfer.schemas.scenario import WindowCalibrator
    from errxfer.services.correction import snapshot

    engine, _ = run_engine(
        SCENARIO, [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    )
    snapshot.save(engine, tmp_path / "s.json")
    other = CorrectionSettings.from_scenario(SCENARIO, calibrator=WindowCalibrator(length=5))
    with pytest.raises(ValueError, match="calibrator"):
        snapshot.load(CorrectionEngine(other.engine_config()), tmp_path / "s.json")


def test_a_gps_jump_is_not_trusted_and_corrections_resume_after_a_dropout():
    messages = [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    jumped = [
        m.model_copy(update={"x_m": (m.x_m or 0.0) + 400.0})
        if isinstance(m, GpsFix) and 24.9 < m.t_s < 25.1
        else m
        for m in messages
    ]
    gap = [m for m in messages if not (isinstance(m, GpsFix) and 35.0 < m.t_s < 45.0)]
    # the speed bound would refuse the jump at intake (test_plausibility): the gate's own test
    engine, out = run_engine(
        SCENARIO, jumped, CorrectionSettings.from_scenario(SCENARIO, max_speed_mps=1e5)
    )
    scan25 = [p for p in out if p.scan == 25]
    assert {p.status for p in scan25} == {"bias_only"}
    assert "GPS jump" in (scan25[0].reason or "")
    assert engine.bias_state("R1").counters["reference_untrusted"] == 1
    clean, _ = run_engine(SCENARIO, messages)
    assert engine.bias_state("R1").range_m == pytest.approx(clean.bias_state("R1").range_m, abs=5.0)
    _, out_gap = run_engine(SCENARIO, gap)
    status = {p.scan: p.status for p in out_gap}
    assert all(status[k] == "bias_only" for k in range(36, 45))
    assert all(status[k] == "corrected" for k in range(46, 60))


def test_a_silent_sensor_is_stale_and_keeps_its_state():
    engine, _ = run_engine(
        SCENARIO, [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    )
    # run_engine gave every plot the receive time 0
    assert not engine.stale("R1", 1.0)
    state = engine.bias_state("R1", 100.0)
    assert state.stale
    assert state.samples == 59
    assert state.last_plot_recv_s == 0.0


def test_corrected_messages_are_valid_and_bad_numbers_raise():
    from errxfer.schemas.columns import RadarScanColumns, of_rows
    from errxfer.services.core.correction import Correction, Status
    from errxfer.services.correction.wire import corrected

    _, out = run_engine(
        SCENARIO, [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    )
    for plot in out:
        assert CorrectedPlot.model_validate_json(plot.model_dump_json()) == plot
    rows = [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot)][:2]
    plots = of_rows(RadarScanColumns, "R1", 0, rows)
    good = np.array([[30_000.0, 0.5], [31_000.0, 0.6]])
    for bad in (np.nan, np.inf):
        z = good.copy()
        z[1, 0] = bad
        corr = Correction(
            z,
            np.ones((2, 2)),
            np.zeros((2, 2)),
            np.zeros((2, 2)),
            np.full((2, 2), 0.9),
            Status.CORRECTED,
            None,
        )
        with pytest.raises(ValueError, match="corrected plot 1: not_finite: range_m"):
            corrected(plots, corr, "T1")


def test_plots_reordered_within_the_window_are_corrected_as_if_in_order():
    messages = [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    _, in_order = run_engine(SCENARIO, messages)
    # the T3 plot of every scan arrives after the next scan's first plot
    late = [m for m in messages if isinstance(m, RadarPlot) and m.target_id == "T3"]
    rest = [m for m in messages if not (isinstance(m, RadarPlot) and m.target_id == "T3")]
    shuffled: list[RadarPlot | GpsFix] = []
    pending: dict[int, RadarPlot] = {p.scan: p for p in late}
    for m in rest:
        shuffled.append(m)
        if isinstance(m, RadarPlot) and m.scan - 1 in pending:
            shuffled.append(pending.pop(m.scan - 1))
    shuffled += pending.values()
    windowed = CorrectionSettings.from_scenario(SCENARIO, reorder_scans=1)
    _, got = run_engine(SCENARIO, shuffled, windowed)
    key = lambda p: (p.scan, p.plot_id)  # noqa: E731
    assert [p.model_dump() for p in sorted(got, key=key)] == [
        p.model_dump() for p in sorted(in_order, key=key)
    ]
    engine = CorrectionEngine(
        CorrectionSettings.from_scenario(SCENARIO).engine_config()
    )  # no window
    refused = []
    for m in shuffled:
        try:
            take(engine, m)
        except Refused as exc:
            refused.append(exc.reason)
    assert refused
    assert set(refused) == {"late"}


def test_scans_lost_in_transit_are_counted_not_silent():
    messages = [m for m in feed(SCENARIO, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    lost = {20, 21, 22, 40}
    kept = [m for m in messages if not (isinstance(m, RadarPlot) and m.scan in lost)]
    engine, out = run_engine(SCENARIO, kept)
    assert engine.bias_state("R1").counters["scans_skipped"] == len(lost)
    assert {p.scan for p in out}.isdisjoint(lost)
    whole, _ = run_engine(SCENARIO, messages)
    assert "scans_skipped" not in whole.bias_state("R1").counters


def test_a_format_1_snapshot_file_of_the_unsplit_engine_loads_and_continues_exactly():
    """A snapshot file as the engine wrote it before its split into roles (format 1: a 3-D bias
    model with its `in_use` flags, ECEF fixes, a trust level and clock epochs, after scans 0..7)
    restores into today's engine, is written back the same, and corrects scans 8.. exactly as
    an engine that ran the whole feed."""
    import json
    from pathlib import Path

    from errxfer.services.correction import snapshot

    path = Path(__file__).parent / "data" / "snapshot-format1-bias-model.json"
    scenario = GEODETIC_3D.model_copy(update={"steps": 12})
    messages = [m for m in feed(scenario, seed=5) if isinstance(m, RadarPlot | GpsFix)]
    cut = next(i for i, m in enumerate(messages) if isinstance(m, RadarPlot) and m.scan == 8)
    settings = CorrectionSettings.from_scenario(scenario)
    _, whole = run_engine(scenario, messages, settings)

    restored = CorrectionEngine(settings.engine_config())
    assert snapshot.load(restored, path)
    assert json.loads(json.dumps(snapshot.export_state(restored))) == json.loads(path.read_text())
    after: list[CorrectedPlot] = []
    for m in messages[cut:]:
        after += take(restored, m)
    after += restored.on_tick(1e9)
    assert after
    assert [p.model_dump() for p in after] == [p.model_dump() for p in whole if p.scan >= 8]
