"""The correction engine against an independent offline loop over the same feed."""

import json

import numpy as np
import pytest

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.schemas.codec import Refused
from errxfer.schemas.messages import Quality
from errxfer.services.core.trend import predict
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
    say the bias is known to be small (the gate holds the radar covariance alone), and take
    the first plot found at once, as a labelled feed's (`acquire_scans` 1)."""
    return CorrectionSettings.from_scenario(scenario, gate_prior_sigma=(0.0, 0.0), acquire_scans=1)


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
    with pytest.raises(Refused, match="again"):  # (the scan, timed out, opens for a new plot)
        take(engine, other, now=10.6)
    nxt = next(p for p in feed(SCENARIO, seed=5) if isinstance(p, RadarPlot) and p.scan == 4)
    take(engine, nxt, now=10.7)
    late = next(p for p in plots if p.plot_id != other.plot_id)
    with pytest.raises(Refused, match="closed"):  # a later scan began: scan 3 is over
        take(engine, late, now=10.8)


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
    for m in by_scans(messages, "rows"):
        if isinstance(m, RadarScan):
            assert engine.take_scan(m, 0.0) == []
            got.extend(engine.on_tick(0.0))
        else:
            got.extend(take(engine, m, 0.0))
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
            corrected(plots, corr, ["T1"] * len(plots))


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
    restores into today's engine, is written back the same in format 2 (its trust level as its
    one reference's, a level with no trend of the same mean and variance; each clock epoch's scan
    start its latest data time), and corrects scans 8.. exactly as an engine that ran the whole
    feed."""
    import json
    from pathlib import Path

    from errxfer.services.correction import snapshot

    path = Path(__file__).parent / "data" / "snapshot-format1-bias-model.json"
    scenario = GEODETIC_3D.model_copy(update={"steps": 12})
    # the feed the file was written from (the simulator's of then, its heights above the origin's
    # tangent plane), kept beside it, and its site (then 1e-9 m from today's): today's simulator
    # puts heights above the ellipsoid
    kinds: dict[str, type[RadarPlot] | type[GpsFix]] = {"RadarPlot": RadarPlot, "GpsFix": GpsFix}
    lines = (path.parent / "snapshot-format1-feed.jsonl").read_text().splitlines()
    messages = [kinds[m.pop("type")].model_validate(m) for m in map(json.loads, lines)]
    cut = next(i for i, m in enumerate(messages) if isinstance(m, RadarPlot) and m.scan == 8)
    settings = CorrectionSettings.from_scenario(scenario).model_copy(
        update={
            "geodetic_sites": {"R1": (48.00000000000001, 10.999999999999998, 500.0000000012299)}
        }
    )
    _, whole = run_engine(scenario, messages, settings)

    restored = CorrectionEngine(settings.engine_config())
    assert snapshot.load(restored, path)
    old = json.loads(path.read_text())
    written = json.loads(json.dumps(snapshot.export_state(restored)))
    for sid, sensor in old["sensors"].items():
        level = sensor.pop("trust")
        trend = restored.sensors[sid].trust["T1"]
        mean, var = predict(trend, sensor["last_update_s"] + 1.0)  # no trend: the same later
        a, b = np.asarray(level["weight_sum"]), np.asarray(level["variance_sum"])
        assert mean.tolist() == pytest.approx(level["mean"], rel=1e-12)
        assert var.tolist() == pytest.approx((b / a**2).tolist(), rel=1e-12)
        assert trend.n == level["n"]
        del written["sensors"][sid]["trust"]
        assert written["sensors"][sid].pop("refused") == {}  # (no run of refusals in format 1)
        assert written["sensors"][sid].pop("untrusted") == {}
        sensor["alpha_fit"] = None
    for epoch in [e for s in old["sensors"].values() for e in s["epochs"]] + [
        e for epochs in old["gps_epochs"].values() for e in epochs
    ]:
        epoch["scan_t_s"] = epoch["t_s"]  # its latest data time, as its periods were measured
    assert written == {**old, "format": 2}
    after: list[CorrectedPlot] = []
    for m in messages[cut:]:
        after += take(restored, m)
    after += restored.on_tick(1e9)
    assert after
    # equal to rounding: the file's state was computed on another machine, whose numpy may round
    # the last bit of a sine or a sum differently (seen: 1 ulp of a bearing)
    expected = [p for p in whole if p.scan >= 8]
    assert [_numbers(p) for p in after] == [
        pytest.approx(_numbers(p), rel=1e-12, abs=1e-12) for p in expected
    ]
    assert [_others(p) for p in after] == [_others(p) for p in expected]


def _numbers(plot: CorrectedPlot) -> list[float]:
    """A plot's float fields (its covariance's entries among them), in order."""
    values = []
    for value in plot.model_dump().values():
        if isinstance(value, float):
            values.append(value)
        elif isinstance(value, tuple | list):
            values += [float(x) for row in value for x in row]
    return values


def _others(plot: CorrectedPlot) -> dict[str, object]:
    """A plot's fields that are not floats: ids, status, reasons, flags."""
    return {k: v for k, v in plot.model_dump().items() if not isinstance(v, float | tuple | list)}


# several references -----------------------------------------------------------------------------
SQUARE = [
    {"id": "A", "reference": True, "start_m": [18_000, 28_000], "velocity_mps": [-150, 40]},
    {"id": "B", "reference": True, "start_m": [22_000, 28_000], "velocity_mps": [-150, 40]},
    {"id": "C", "reference": True, "start_m": [18_000, 32_000], "velocity_mps": [-150, 40]},
    {"id": "D", "reference": True, "start_m": [22_000, 32_000], "velocity_mps": [-150, 40]},
    {"id": "X", "start_m": [20_000, 30_000], "velocity_mps": [-150, 40]},
    {"id": "Y", "start_m": [26_000, 30_000], "velocity_mps": [-120, 60]},
]
MULTI = Scenario.model_validate(
    {
        "steps": 40,
        "bias": {"range_m": 80.0, "bearing_rad": 0.002},
        "gain": "mmse",
        "correlation": {"alpha_per_m": 1e-4},
        "targets": SQUARE,
    }
)


def test_engine_equals_the_offline_core_with_four_references():
    """Every plot, the references' own ones included (each corrected from the three others),
    as `calibrate`, `apply` and `leave_one_out` give them offline, to 1e-9."""
    messages = feed(MULTI, seed=7)
    want = offline_corrections(MULTI, messages)
    engine, got = run_engine(MULTI, messages)
    assert len(got) == len(want) == 6 * 40  # scan 0 has no GPS yet: its references uncorrected
    by_id = {(p.sensor_id, p.scan, p.plot_id): p for p in got}
    assert len(by_id) == len(got)
    for key, (z, var, status) in want.items():
        plot = by_id[key]
        assert plot.status == status
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
        np.testing.assert_allclose([plot.covariance[0][0], plot.covariance[1][1]], var, rtol=1e-9)
    own = [p for p in got if p.target_id in "ABCD" and p.scan == 10]
    assert sorted(p.target_id for p in own) == ["A", "B", "C", "D"]
    assert all(p.reference_target_id not in (None, p.target_id) for p in own)  # never itself
    state = engine.bias_state("R1")
    assert state.references == ["A", "B", "C", "D"] and state.dropped == {}
    assert state.quality is not None and state.quality.references == ["A", "B", "C", "D"]


def test_with_one_reference_configured_the_others_are_targets_as_today():
    """Only A configured: B, C, D are plots like X and Y, and nothing of the leave-one-out."""
    one = MULTI.model_copy(
        update={
            "targets": [
                MULTI.targets[0],
                *[t.model_copy(update={"reference": False}) for t in MULTI.targets[1:]],
            ]
        }
    )
    messages = [m for m in feed(one, seed=7) if not (isinstance(m, GpsFix) and m.target_id != "A")]
    want = offline_corrections(one, messages)
    engine, got = run_engine(one, messages)
    assert len(got) == len(want) == 5 * 40
    for plot in got:
        z, _, status = want[(plot.sensor_id, plot.scan, plot.plot_id)]
        assert plot.status == status
        assert plot.reference_target_id == ("A" if plot.scan > 0 else None)
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
    assert engine.bias_state("R1").quality is None


def test_a_reference_that_jumps_or_stops_is_dropped_and_the_others_carry_on():
    """C's GPS (1 Hz) jumps 600 m for scans 20-24 (its trust gate drops it), D's stops after
    scan 30 (dropped once its scan times out, and once it has been silent for max_gps_age_s +
    max_wait_s, from every scan at once): the other references calibrate every scan, the
    dropped ones' reasons are in the state, and X is corrected throughout, not held up."""
    scenario = MULTI.model_copy(update={"feed": MULTI.feed.model_copy(update={"gps_rate_hz": 1.0})})
    messages = []
    for m in feed(scenario, seed=7):
        if isinstance(m, GpsFix) and m.target_id == "C" and 19.5 <= m.t_s <= 24.5:
            m = m.model_copy(update={"x_m": (m.x_m or 0.0) + 600.0})
        if isinstance(m, GpsFix) and m.target_id == "D" and m.t_s > 30.5:
            continue
        messages.append(m)
    engine = CorrectionEngine(CorrectionSettings.from_scenario(MULTI).engine_config())
    got: list[CorrectedPlot] = []
    states = {}
    out_at: dict[int, float] = {}  # X's scan -> when its corrected plot came out
    for m in messages:
        if isinstance(m, RadarPlot | GpsFix):
            out = take(engine, m, now=m.t_s)
            out_at |= {p.scan: m.t_s for p in out if p.target_id == "X"}
            got += out
            states[int(m.t_s)] = engine.bias_state("R1")
    got += engine.on_tick(now=1e9)
    x = [p for p in got if p.target_id == "X" and p.scan >= 1]
    assert len(x) == 39 and {p.status for p in x} == {"corrected"}
    at_jump = states[22]
    assert at_jump.references == ["A", "B", "D"]
    assert "GPS jump" in at_jump.dropped["C"]
    assert engine.bias_state("R1").counters["reference_untrusted"] >= 1
    last = engine.bias_state("R1")
    assert last.references == ["A", "B", "C"] and "no GPS fix after the plot" in last.dropped["D"]
    # while dropped, C's plot is a target of its scan like X: corrected from A, B and D
    jumped = [p for p in got if p.target_id == "C" and 20 <= p.scan <= 24]
    assert len(jumped) == 5 and {p.status for p in jumped} == {"corrected"}
    assert {p.reference_target_id for p in jumped} <= {"A", "B", "D"}
    # X waits for D's GPS in the scans just after it stopped (31 and 32, till their time-out);
    # once D has been silent for max_gps_age_s + max_wait_s (2 s), its scans wait for it no more
    held = {p.scan: out_at[p.scan] - p.t_s for p in x}
    assert held[31] > 0.5 and held[32] > 0.5, held
    assert all(held[k] < 0.5 for k in range(33, 40)) and held[30] < 0.5, held


LONG = MULTI.model_copy(
    update={"steps": 300, "feed": MULTI.feed.model_copy(update={"gps_rate_hz": 1.0})}
)  # the errors share ρ = exp(-1e-4·d) between every pair of targets


def run_quality(correlation: dict, fit_alpha: bool = False):
    """LONG through the engine with a model (its ρ or α), the quality over 20 scans and the
    alarm after 40 s; the sensor's state after every scan with a leave-one-out."""
    settings = CorrectionSettings.from_scenario(
        LONG,
        correlation=correlation,
        quality_window_scans=20,
        quality_alarm_s=40.0,
        fit_alpha=fit_alpha,
    )
    engine = CorrectionEngine(settings.engine_config())
    qualities: list[Quality] = []
    for m in feed(LONG, seed=3):
        if isinstance(m, RadarPlot | GpsFix):
            take(engine, m, now=m.t_s)
            qualities += engine.qualities.values()
            engine.qualities.clear()
    return engine, qualities


def test_the_quality_alarm_stays_quiet_on_the_right_model_and_fires_on_a_wrong_one():
    """ρ = exp(-1e-4·d), as simulated: NEES in its band, no alarm in 300 scans. ρ = 0.999 or
    α ten times too small: the covariance is too optimistic (NEES above its band); α ten times
    too large: too pessimistic (below); the alarm fires, with the reason, after 40 s."""
    _, right = run_quality({"alpha_per_m": 1e-4})
    assert len(right) == 299 and not any(q.alarm for q in right)
    last = right[-1]
    assert last.nees_low <= last.nees <= last.nees_high and last.samples == 20 * 4
    for correlation, side, what in (
        ({"rho": 0.999}, "above", "optimistic"),
        ({"alpha_per_m": 1e-5}, "above", "optimistic"),
        ({"alpha_per_m": 1e-3}, "below", "pessimistic"),
    ):
        _, wrong = run_quality(correlation)
        first = next(i for i, q in enumerate(wrong) if q.alarm)
        assert 40 <= first < 120, correlation
        reason = wrong[-1].reason
        assert reason is not None and f"{side} its band" in reason and f"too {what}" in reason


def test_alpha_fitted_online_comes_within_20_percent_and_is_used():
    """From a wrong start (ρ = 0.999), --fit-alpha: after 300 scans of four references the fit
    is within 20 % of the simulated α = 1e-4 /m in both channels (within 3 sd), the state says
    so, the correction uses it (the quality is back in its band), and the snapshot keeps it."""
    from errxfer.services.correction import snapshot

    engine, qualities = run_quality({"rho": 0.999}, fit_alpha=True)
    alpha = engine.bias_state("R1").alpha
    assert alpha is not None and alpha.source == "fitted" and alpha.pairs == 299 * 6
    for value, sd in (
        (alpha.range_per_m, alpha.sd_range_per_m),
        (alpha.bearing_per_m, alpha.sd_bearing_per_m),
    ):
        assert value == pytest.approx(1e-4, rel=0.2)
        assert sd is not None and abs(value - 1e-4) < 3 * sd
    assert not qualities[-1].alarm
    rec = engine.sensors["R1"]
    assert rec.alpha_fit is not None
    restored = CorrectionEngine(engine.config)
    snapshot.import_state(restored, json.loads(json.dumps(snapshot.export_state(engine))))
    assert restored.bias_state("R1").alpha == alpha


def unlabelled(messages: list) -> list:
    return [
        m.model_copy(update={"target_id": None}) if isinstance(m, RadarPlot) else m
        for m in messages
    ]


def test_an_unlabelled_feed_gates_each_reference_and_gives_the_labelled_numbers():
    labelled = [m for m in feed(MULTI, seed=7) if isinstance(m, RadarPlot | GpsFix)]
    _, got_l = run_engine(MULTI, labelled)
    engine, got_u = run_engine(MULTI, unlabelled(labelled), known_small_bias(MULTI))
    by_u = {(p.scan, p.plot_id): p for p in got_u}
    for a in got_l:
        b = by_u[(a.scan, a.plot_id)]
        # a reference's plot is labelled by the gate that found it; in scan 0 (no GPS yet) none
        # is found, and its plot goes out as it came, unlabelled
        label = (None if a.scan == 0 else a.target_id) if a.target_id in "ABCD" else b.target_id
        assert (a.status, label, a.reference_target_id) == (
            b.status,
            b.target_id,
            b.reference_target_id,
        )
        assert a.range_m == pytest.approx(b.range_m, abs=1e-9)
        assert a.bearing_rad == pytest.approx(b.bearing_rad, abs=1e-12)
    assert engine.bias_state("R1").references == ["A", "B", "C", "D"]


def test_a_plot_two_references_choose_serves_neither():
    """B's plots are missing and its GPS is A's: A's plot is both references' choice, so
    neither uses it (C and D calibrate), and it goes out as a plot corrected from them."""
    messages: list[RadarPlot | GpsFix] = []
    for m in feed(MULTI, seed=7):
        if isinstance(m, RadarPlot) and m.target_id == "B":
            continue
        if isinstance(m, GpsFix) and m.target_id == "B":
            continue
        if isinstance(m, GpsFix) and m.target_id == "A":
            messages.append(m.model_copy(update={"target_id": "B"}))
        if isinstance(m, RadarPlot | GpsFix):
            messages.append(m)
    engine, got = run_engine(MULTI, unlabelled(messages), known_small_bias(MULTI))
    state = engine.bias_state("R1")
    assert state.references == ["C", "D"]
    assert set(state.dropped) == {"A", "B"}
    assert all("another reference's choice" in why for why in state.dropped.values())
    assert state.counters["reference_shared"] == 2 * (MULTI.steps - 1)
    a_plot = [p for p in got if p.scan == 10 and p.target_id is None]
    assert len(a_plot) == 3 and {p.status for p in a_plot} == {"corrected"}  # A's, X's, Y's


def test_references_auto_takes_every_target_whose_gps_arrives():
    """`--reference auto`: the four GPS-carrying targets become references as their fixes come,
    and the correction is the one that names them (to 1e-9); without `auto` the GPS of a target
    not named is refused, and with it beyond `max_references` too."""
    messages = [m for m in feed(MULTI, seed=7) if isinstance(m, RadarPlot | GpsFix)]
    _, named = run_engine(MULTI, messages)
    auto = CorrectionSettings.from_scenario(MULTI, references=["auto"])
    engine, got = run_engine(MULTI, messages, auto)
    assert engine.config.references == () and engine.gps.references == ("A", "B", "C", "D")
    by_id = {(p.scan, p.plot_id): p for p in got}
    first = [p for p in got if p.scan == 0]  # before their first fix, targets like the others
    assert len(first) == 6 and {p.reason for p in first} == {
        "not calibrated yet; no reference in scan 0"
    }
    assert len(got) - 6 == len([p for p in named if p.scan > 0])
    for a in [p for p in named if p.scan > 0]:
        b = by_id[(a.scan, a.plot_id)]
        assert (a.status, a.target_id, a.reference_target_id) == (
            b.status,
            b.target_id,
            b.reference_target_id,
        )
        np.testing.assert_allclose(
            [a.range_m, a.bearing_rad], [b.range_m, b.bearing_rad], atol=1e-9
        )
    assert sorted(engine.bias_state("R1").references) == ["A", "B", "C", "D"]

    fix = next(m for m in messages if isinstance(m, GpsFix))
    only_a = CorrectionEngine(
        CorrectionSettings.from_scenario(MULTI, references=["A"]).engine_config()
    )
    with pytest.raises(Refused, match="not_a_reference"):
        only_a.take_gps(fix.model_copy(update={"target_id": "B"}), 0.0)
    two = CorrectionEngine(
        CorrectionSettings.from_scenario(
            MULTI, references=["auto"], max_references=2
        ).engine_config()
    )
    two.take_gps(fix, 0.0)
    two.take_gps(fix.model_copy(update={"target_id": "B"}), 0.0)
    with pytest.raises(Refused, match="too_many_references"):
        two.take_gps(fix.model_copy(update={"target_id": "C"}), 0.0)


def by_scans(messages: list, form: str) -> list:
    """The feed's GPS fixes as they come, and its plots a scan per message once its last plot is
    in: a row-wise RadarScan, or its columns read back from Arrow IPC."""
    from errxfer.schemas import RadarScan, columns
    from errxfer.schemas.columns import RadarScanColumns, of_rows

    out: list = []
    scan: list[RadarPlot] = []

    def flush() -> None:
        if scan:
            rows = RadarScan(sensor_id=scan[0].sensor_id, scan=scan[0].scan, plots=scan)
            if form == "arrow":
                batch = of_rows(RadarScanColumns, rows.sensor_id, rows.scan, rows.plots)
                payload, encoding = columns.encode(batch, arrow=True)
                out.append(columns.decode_sample(RadarScan, payload, encoding))
            else:
                out.append(rows)
            scan.clear()

    for m in messages:
        if isinstance(m, RadarPlot):
            if scan and m.scan != scan[0].scan:
                flush()
            scan.append(m)
        elif isinstance(m, GpsFix):
            out.append(m)
    flush()
    return out


@pytest.mark.parametrize("labelled", [True, False], ids=["labelled", "unlabelled"])
@pytest.mark.parametrize("form", ["rows", "arrow"])
def test_four_references_in_whole_scans_give_the_plot_by_plot_corrections_and_quality(
    form, labelled
):
    """A scan filed as one batch files every reference's plot (not the first one found), so its
    corrections, the references' own ones from the three others included, each naming its
    nearest reference, and the leave-one-out quality are those of the same plots one by one."""
    messages = [m for m in feed(MULTI, seed=7) if isinstance(m, RadarPlot | GpsFix)]
    settings = None
    if not labelled:
        messages, settings = unlabelled(messages), known_small_bias(MULTI)
    one, by_plot = run_engine(MULTI, messages, settings)
    engine = CorrectionEngine((settings or CorrectionSettings.from_scenario(MULTI)).engine_config())
    got: list[CorrectedPlot] = []
    for m in by_scans(messages, form):
        if isinstance(m, GpsFix):
            got += take(engine, m, 0.0)
        else:
            assert engine.take_scan(m, 0.0) == []
            got += engine.on_tick(0.0)
    got += engine.on_tick(1e9)
    key = lambda p: (p.scan, p.plot_id)  # noqa: E731
    assert [p.model_dump() for p in sorted(got, key=key)] == [
        p.model_dump() for p in sorted(by_plot, key=key)
    ]
    tenth = [p for p in got if p.scan == 10]
    assert len(tenth) == 6 and len({p.reference_target_id for p in tenth}) > 1  # the nearest
    own = [p for p in tenth if p.target_id is not None and p.target_id in "ABCD"]  # gated: named
    assert len(own) == 4
    assert all(p.reference_target_id not in (None, p.target_id) for p in own)  # never itself
    state, want = engine.bias_state("R1"), one.bias_state("R1")
    assert state.references == ["A", "B", "C", "D"] and state.dropped == {}
    assert state.quality is not None and state.quality == want.quality
    assert state.quality.samples == want.quality.samples > 0
