"""An independent offline computation of a feed's corrections: the core's `step`, scan by scan."""

from __future__ import annotations

import numpy as np

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.services.config import transfer_config
from errxfer.services.core.correction import Scan, initial_state, step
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
    """(sensor, scan, plot_id) -> (corrected z, variance, status), the reference found by label."""
    cfg = transfer_config(scenario)
    (reference_id,) = (t.id for t in scenario.references)  # the one-reference correction
    history = GpsHistory(1_000_000)
    for m in messages:
        if isinstance(m, GpsFix):
            assert m.x_m is not None and m.y_m is not None
            history.add(Fix(m.t_s, m.x_m, m.y_m, m.sigma_m))
    out: dict[Key, tuple[np.ndarray, np.ndarray, str]] = {}
    for sensor in scenario.sensor_specs:
        site = np.array([sensor.site.x_m, sensor.site.y_m])
        state = initial_state(cfg)
        plots = [m for m in messages if isinstance(m, RadarPlot) and m.sensor_id == sensor.id]
        for k in sorted({p.scan for p in plots}):
            scan = [p for p in plots if p.scan == k]
            ref = next((p for p in scan if p.target_id == reference_id), None)
            others = [p for p in scan if p is not ref]
            reference = None
            if ref is not None:
                reg = history.at(ref.t_s, max_gps_age_s)
                if reg.verdict is Verdict.OK:
                    assert reg.xy_m is not None
                    one = Reference(
                        z=np.array([ref.range_m, ref.bearing_rad]),
                        sigma=np.array([ref.sigma_range_m, ref.sigma_bearing_rad]),
                        gps_m=reg.xy_m - site,
                        gps_sigma_m=np.asarray(reg.sigma_m),
                    )
                    reference = stack_references([one])
            z = np.array([[p.range_m, p.bearing_rad] for p in others])
            sig = np.array([[p.sigma_range_m, p.sigma_bearing_rad] for p in others])
            state, corr = step(state, Scan(t_s=scan[0].t_s, z=z, sigma=sig), reference, cfg)
            for i, p in enumerate(others):
                out[(p.sensor_id, p.scan, p.plot_id)] = (
                    corr.z[i],
                    corr.variance[i],
                    corr.status.value,
                )
    return out
