"""Finding a scan's references, the trust gate computed for all of them at once."""

import math

import pytest

from errxfer.schemas.messages import GpsFix, RadarPlot, RadarScan
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings


def _plot(i: int, target: str) -> RadarPlot:
    return RadarPlot(
        sensor_id="R1",
        scan=0,
        plot_id=i,
        t_s=0.0,
        target_id=target,
        range_m=1000.0,
        bearing_rad=0.0,
        sigma_range_m=10.0,
        sigma_bearing_rad=0.001,
    )


def test_a_reference_gps_at_the_site_itself_contains_the_scan_with_that_references_error():
    """With no site range bound a fix at the antenna is taken; the references' errors, computed
    together, fail with that reference's own position (not the stack's) and the scan is
    contained as when each was computed alone."""
    engine = CorrectionEngine(
        CorrectionSettings(references=["T1", "T2"], min_site_range_m=0.0).engine_config()
    )
    engine.take_gps(GpsFix(target_id="T1", t_s=0.0, x_m=1000.0, y_m=0.0, sigma_m=1.0), 0.0)
    engine.take_gps(GpsFix(target_id="T2", t_s=0.0, x_m=0.0, y_m=0.0, sigma_m=1.0), 0.0)
    for i, target in enumerate(["T1", "T2", "T3"]):
        engine.take_plot(_plot(i, target), 0.0)
    out = engine.on_tick(0.0)
    why = "internal error in scan 0: ValueError('GPS position at the radar site: [0. 0. 0.]')"
    assert [(p.target_id, p.status, p.reason) for p in out] == [
        ("T3", "uncorrected", f"not calibrated yet; {why}")
    ]
    assert [(p.target_id, r.reason, r.detail) for p, r in engine.rejected] == [
        ("T1", "internal_error", why),
        ("T2", "internal_error", why),
    ]


# -- a new reference's first samples, gated against the sensor's estimate -----------------------
BIAS = (20.0, 0.002)  # the radar's range (m) and bearing (rad) bias
SIGMA = (10.0, 0.001)  # the plots' stated sigmas
TRUST_AFTER = 4


def _polar(x: float, y: float) -> tuple[float, float]:
    return math.hypot(x, y), math.atan2(y, x)


def _scan_engine() -> CorrectionEngine:
    settings = CorrectionSettings(
        references=["T1", "T2"],
        trust_after=TRUST_AFTER,
        gate_prior_sigma=(10.0, 0.001),
        max_clock_skew_s=None,
        max_speed_mps=1e5,  # the speed bound would refuse a spoof at intake: the gate's own test
    )
    return CorrectionEngine(settings.engine_config())


def _feed(engine: CorrectionEngine, k: int, spoof_t2_m: float | None) -> None:
    """Scan k at t = k + 1 s: T1 at (8 km, 1 km), T2 (from the caller's scans) at (6 km, -3 km),
    both plots biased by BIAS with no noise, and T2's fixes spoofed `spoof_t2_m` m east (None:
    no T2 this scan); the fixes 0.4 s either side of the plots."""
    t = k + 1.0
    where = {"T1": (8000.0, 1000.0)}
    if spoof_t2_m is not None:
        where["T2"] = (6000.0, -3000.0)
    for target, (x, y) in where.items():
        shift = spoof_t2_m if target == "T2" and spoof_t2_m else 0.0
        for dt in (-0.4, 0.4):
            fix = GpsFix(target_id=target, t_s=t + dt, x_m=x + shift, y_m=y, sigma_m=1.0)
            engine.take_gps(fix, t)
    plots = []
    for i, (target, (x, y)) in enumerate(where.items()):
        r, b = _polar(x, y)
        plots.append(
            RadarPlot(
                sensor_id="R1",
                scan=k,
                plot_id=i,
                t_s=t,
                target_id=target,
                range_m=r + BIAS[0],
                bearing_rad=b + BIAS[1],
                sigma_range_m=SIGMA[0],
                sigma_bearing_rad=SIGMA[1],
            )
        )
    engine.take_scan(RadarScan(sensor_id="R1", scan=k, plots=plots), t)
    engine.settle(t)


def _calibrated_on_t1(scans: int = 2 * TRUST_AFTER) -> CorrectionEngine:
    engine = _scan_engine()
    for k in range(scans):  # T2 configured but absent: the sensor calibrated from T1 alone
        _feed(engine, k, None)
    state = engine.bias_state("R1")
    assert state.references == ["T1"]
    assert state.range_m == pytest.approx(BIAS[0], abs=1e-6)
    return engine


def test_a_genuine_new_reference_is_used_at_its_first_sample():
    engine = _calibrated_on_t1()
    _feed(engine, 2 * TRUST_AFTER, 0.0)
    state = engine.bias_state("R1")
    assert state.references == ["T1", "T2"] and state.dropped == {}
    assert state.counters.get("reference_untrusted", 0) == 0


def test_a_new_references_spoofed_first_sample_is_not_used_and_is_counted():
    """T2's first fixes 50 σ east of it, σ² = var v + var δ̄ + the bias prior's variance in range
    (the gate's variance, here about 14.2² m²): not used, counted, T1 still used; then T2's true
    fixes are used at once (the spoof left no level behind)."""
    engine = _calibrated_on_t1()
    cal = engine.config.transfer.calibrator
    var_est = cal.estimate(engine.sensors["R1"].state.calibration)[1][0]
    sigma = math.sqrt(SIGMA[0] ** 2 + 1.0 + var_est + 10.0**2)
    _feed(engine, 2 * TRUST_AFTER, 50 * sigma)
    state = engine.bias_state("R1")
    assert state.references == ["T1"]
    assert (
        "off the sensor's estimate, a new reference (1/4): spoofed? not used" in state.dropped["T2"]
    )
    assert state.counters["reference_untrusted"] == 1
    assert state.range_m == pytest.approx(BIAS[0], abs=1e-6)
    _feed(engine, 2 * TRUST_AFTER + 1, 0.0)
    state = engine.bias_state("R1")
    assert state.references == ["T1", "T2"]
    assert state.counters["reference_untrusted"] == 1


def test_a_new_reference_off_beyond_the_prior_is_taken_at_its_trust_after_th_sample():
    """A genuine reference the calibrator cannot model (800 m off, beyond the prior) is refused
    only `trust_after` - 1 times in a row, never for ever."""
    engine = _calibrated_on_t1()
    k0 = 2 * TRUST_AFTER
    for k in range(k0, k0 + TRUST_AFTER - 1):
        _feed(engine, k, 800.0)
        assert engine.bias_state("R1").references == ["T1"]
    _feed(engine, k0 + TRUST_AFTER - 1, 800.0)
    state = engine.bias_state("R1")
    assert state.references == ["T1", "T2"]
    assert state.counters["reference_untrusted"] == TRUST_AFTER - 1


# -- a reference flying over the radar -----------------------------------------------------------
@pytest.mark.parametrize("channels", [2, 3])
def test_a_reference_flying_over_the_radar_is_not_used_overhead_and_loses_nothing(channels):
    """A reference at 3 km height crosses straight over the site (y = 0 at scan 30): where it
    is within min_site_range_m (100 m) across the ground its bearing is undefined (σ_g²/d²
    without bound), so those scans go bias_only with the reason instead of leaving the
    estimate's variance infinite; every plot comes out, none is rejected, later scans are
    corrected and the state stays finite."""
    engine = CorrectionEngine(
        CorrectionSettings(references=["T1"], max_clock_skew_s=None).engine_config()
    )
    height, speed = 3000.0, 60.0
    statuses: dict[int, set[str]] = {}
    reasons: dict[int, set[str]] = {}
    for k in range(60):
        y1 = (k - 30) * speed
        engine.take_gps(
            GpsFix(target_id="T1", t_s=float(k), x_m=0.0, y_m=y1, z_m=height, sigma_m=1.0), 0.0
        )
        for i, (x, y) in enumerate([(0.0, y1), (5000.0, y1), (-8000.0, 4000.0)]):
            slant = math.sqrt(x * x + y * y + height * height)
            bearing = math.atan2(y, x) if (x, y) != (0.0, 0.0) else 0.0
            extra = {}
            if channels == 3:
                ground = math.hypot(x, y)
                extra = {"elevation_rad": math.atan2(height, ground), "sigma_elevation_rad": 0.001}
            engine.take_plot(
                RadarPlot(
                    sensor_id="R1",
                    scan=k,
                    plot_id=i,
                    t_s=float(k),
                    target_id=f"T{i + 1}",
                    range_m=slant + BIAS[0],
                    bearing_rad=bearing + BIAS[1],
                    sigma_range_m=SIGMA[0],
                    sigma_bearing_rad=SIGMA[1],
                    **extra,
                ),
                0.0,
            )
        for p in engine.on_tick(0.0):
            statuses.setdefault(p.scan, set()).add(p.status)
            reasons.setdefault(p.scan, set()).add(p.reason or "")
    assert engine.rejected == []
    assert sorted(statuses) == list(range(60))  # every scan's two targets out
    over = {k for k in range(60) if abs((k - 30) * speed) < 100.0}  # scans 29, 30, 31
    assert over == {29, 30, 31}
    for k in over:
        assert statuses[k] == {"bias_only"}
        (reason,) = reasons[k]
        assert "overhead, its bearing undefined" in reason
    assert all(statuses[k] == {"corrected"} for k in range(1, 60) if k not in over)
    state = engine.bias_state("R1")
    assert state.counters["references_dropped"] == len(over)
    assert state.variance_bearing_rad2 is not None
    assert math.isfinite(state.variance_bearing_rad2)
