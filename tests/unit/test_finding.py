"""Finding a scan's references, the trust gate computed for all of them at once."""

from errxfer.schemas.messages import GpsFix, RadarPlot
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
