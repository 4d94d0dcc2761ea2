"""An independent offline computation of a feed's corrections: the core's `calibrate` and
`apply` (the halves of `step`) and `leave_one_out`, scan by scan."""

from __future__ import annotations

import numpy as np

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.services.config import transfer_config
from errxfer.services.core.correction import apply, calibrate, initial_state, leave_one_out
from errxfer.services.core.reference import Reference, stack_references
from errxfer.services.core.registration import Fix, GpsHistory, Verdict
from errxfer.services.correction.engine import CorrectionEngine

Key = tuple[str, int, int]


def take(
    engine: CorrectionEngine, message: RadarPlot | GpsFix, now: float = 0.0
) -> list[CorrectedPlot]:
    """One message filed, then a tick: what the service does with a message that comes alone."""
    if isinstance(message, RadarPlot):
        engine.take_plot(message, now)
    else:
        engine.take_gps(message, now)
    return engine.on_tick(now)


def offline_corrections(
    scenario: Scenario, messages: list, max_gps_age_s: float = 1.0
) -> dict[Key, tuple[np.ndarray, np.ndarray, str]]:
    """(sensor, scan, plot_id) -> (corrected z, variance, status), the references found by label:
    each scan calibrated once with every reference whose GPS registers (in the scenario's order,
    at the latest of their plots' times), the other plots corrected by `apply`, and with two or
    more references each reference's own plot by `leave_one_out` (one not used, by `apply`)."""
    cfg = transfer_config(scenario)
    reference_ids = [t.id for t in scenario.references]
    history = {r: GpsHistory(1_000_000) for r in reference_ids}
    for m in messages:
        if isinstance(m, GpsFix):
            assert m.x_m is not None and m.y_m is not None
            history[m.target_id].add(Fix(m.t_s, m.x_m, m.y_m, m.sigma_m))
    out: dict[Key, tuple[np.ndarray, np.ndarray, str]] = {}
    for sensor in scenario.sensor_specs:
        site = np.array([sensor.site.x_m, sensor.site.y_m])
        state = initial_state(cfg)
        plots = [m for m in messages if isinstance(m, RadarPlot) and m.sensor_id == sensor.id]
        for k in sorted({p.scan for p in plots}):
            scan = [p for p in plots if p.scan == k]
            used, refs = [], []
            for r in reference_ids:
                ref = next((p for p in scan if p.target_id == r), None)
                reg = None if ref is None else history[r].at(ref.t_s, max_gps_age_s)
                if ref is not None and reg is not None and reg.verdict is Verdict.OK:
                    assert reg.xy_m is not None
                    used.append(ref)
                    refs.append(
                        Reference(
                            z=np.array([ref.range_m, ref.bearing_rad]),
                            sigma=np.array([ref.sigma_range_m, ref.sigma_bearing_rad]),
                            gps_m=reg.xy_m - site,
                            gps_sigma_m=np.asarray(reg.sigma_m),
                        )
                    )
            # with several references, one not used in the scan is a target of it like any other
            kept = {p.target_id for p in used} if len(reference_ids) > 1 else set(reference_ids)
            others = [p for p in scan if p.target_id not in kept]
            t_s = max((p.t_s for p in used), default=scan[0].t_s)
            reference = stack_references(refs) if refs else None
            state, scan_cal = calibrate(state, reference, t_s, cfg)
            z = np.array([[p.range_m, p.bearing_rad] for p in others])
            sig = np.array([[p.sigma_range_m, p.sigma_bearing_rad] for p in others])
            corr = apply(scan_cal, z, sig, cfg)
            for i, p in enumerate(others):
                out[(p.sensor_id, p.scan, p.plot_id)] = (
                    corr.z[i],
                    corr.variance[i],
                    corr.status.value,
                )
            loo = leave_one_out(scan_cal, cfg)
            if loo is not None:
                for i, p in enumerate(used):
                    out[(p.sensor_id, p.scan, p.plot_id)] = (loo.z[i], loo.variance[i], "corrected")
    return out
