"""A Scenario as the messages live feeds would send, in time order (pure: no IO).

Per sensor and scan k at t_k = start + k·Δt: one RadarPlot per target (the core's measurement
model, `scenario.simulate`), each present with probability `detection_probability` (Pd), and
Poisson(`clutter_per_scan`) clutter plots without a target_id, uniformly within
`clutter_radius_m` of a random target; the scan's plots in a random order. A geodetic
scenario's target below the radar's horizon (the 4/3 Earth) has no plot. A `rotating` radar
stamps each plot at its detection time within the scan, when its beam (clockwise from north)
passes the plot, the target measured there (`detection_times`); else every plot at t_k. A 2-D
radar's range is the slant range when the scenario has heights (the GPS fixes then carry one),
and its plots carry each target's altitude with `feed.mode_c` (SSR Mode C: its true height, or
its pressure altitude with `feed.pressure_altitude`, `scenario.mode_c`). Target labels
only when the feed labels them. GpsFix of every reference at the feed's rate and phase, from
`start + phase` to one period past the last scan (its end, rotating), each with its own errors,
its antenna `gps.lever_arm_m` ahead of the reflecting centre the radar sees, and each in the
feed `gps_latency_s` after its time (behind the plots of that time). TruthState of every target
at each scan. One seed gives the same feed every time; each sensor has its own noise.
"""

from __future__ import annotations

import numpy as np

from errxfer.schemas.messages import GpsFix, RadarPlot, TruthState
from errxfer.schemas.scenario import Scenario, SensorSpec
from errxfer.services.core.frames import map_to_geodetic
from errxfer.services.core.transfer import wrap_channels
from errxfer.services.simulator.scenario import (
    Measurements,
    detection_times,
    has_height,
    heights_at,
    hidden,
    mode_c,
    positions_at,
    radar_polar,
    reference_indices,
    relative_to_site,
    simulate,
    states_at,
)

ORDER = {GpsFix: 0, TruthState: 1, RadarPlot: 2}  # at equal times: GPS, truth, then plots


def feed(scenario: Scenario, seed: int) -> list[RadarPlot | GpsFix | TruthState]:
    sensors = scenario.sensor_specs
    seeds = np.random.SeedSequence(seed).spawn(2 * len(sensors) + 1)
    start = scenario.feed.start_s
    refs = reference_indices(scenario)
    events: list[tuple[float, int, int, RadarPlot | GpsFix | TruthState]] = []
    slant = has_height(scenario)

    dt = scenario.dt_s
    latency = scenario.feed.gps_latency_s

    def add(message: RadarPlot | GpsFix | TruthState) -> None:
        arrives = message.t_s + (latency if isinstance(message, GpsFix) else 0.0)
        events.append((arrives, ORDER[type(message)], len(events), message))

    for j, sensor in enumerate(sensors):
        m = simulate(scenario, 1, np.random.default_rng(seeds[2 * j]), sensor)
        rng = np.random.default_rng(seeds[2 * j + 1])
        sig = (sensor.noise.sigma_range_m, sensor.noise.sigma_bearing_rad)
        sig_el = sensor.noise.sigma_elevation_rad if sensor.elevation else None
        n = 3 if sensor.elevation else 2
        with_mode_c = scenario.feed.mode_c and n == 2
        assert m.height is not None
        z_all, height, t_plot = m.z[0], m.height, np.repeat(m.t_s[:, None], len(m.height[0]), 1)
        if scenario.feed.rotating:
            t_plot, z_all, height = _rotated(scenario, sensor, m, n, slant)
        pd = scenario.feed.detection_probability
        reported = mode_c(scenario, height)
        detected = ~hidden(scenario, sensor, t_plot - sensor.bias.time_offset_s)
        if pd < 1.0:  # its own draws: a feed with Pd = 1 stays as it was
            pd_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1 << 20, j)))
            detected &= pd_rng.uniform(size=height.shape) < pd
        for k, t_rel in enumerate(m.t_s):
            plots: list[tuple[np.ndarray, str | None, float | None, float]] = [
                (z_all[k, i], tg.id, float(reported[k, i]) if with_mode_c else None, t_plot[k, i])
                for i, tg in enumerate(scenario.targets)
                if detected[k, i]
            ]
            for _ in range(rng.poisson(scenario.feed.clutter_per_scan)):
                near_id = rng.integers(len(scenario.targets))
                near = np.append(m.truth[k, near_id, :2], m.height[k, near_id])
                radius = scenario.feed.clutter_radius_m * np.sqrt(rng.uniform())
                angle = rng.uniform(-np.pi, np.pi)
                p = near + radius * np.array([np.cos(angle), np.sin(angle), 0.0])
                rel = relative_to_site(scenario, sensor, p)
                seen = t_rel
                if scenario.feed.rotating:  # the beam passes it at its azimuth too
                    seen += np.mod(np.arctan2(rel[0], rel[1]), 2 * np.pi) / (2 * np.pi) * dt
                plots.append((wrap_channels(radar_polar(rel, n, slant)), None, None, seen))
            for plot_id, i in enumerate(rng.permutation(len(plots))):
                z, target, altitude, t_seen = plots[i]
                add(
                    RadarPlot(
                        sensor_id=sensor.id,
                        scan=k,
                        plot_id=plot_id,
                        t_s=start + float(t_seen),
                        target_id=target if scenario.feed.labelled else None,
                        range_m=float(z[0]),
                        bearing_rad=float(z[1]),
                        sigma_range_m=sig[0],
                        sigma_bearing_rad=sig[1],
                        elevation_rad=float(z[2]) if n == 3 else None,
                        sigma_elevation_rad=sig_el,
                        altitude_m=altitude,
                    )
                )

    t_truth = np.arange(scenario.steps, dtype=np.float64) * scenario.dt_s
    if scenario.feed.truth:
        states = states_at(scenario, t_truth)
        for k, t_rel in enumerate(t_truth):
            for i, tg in enumerate(scenario.targets):
                x, y, vx, vy = (float(v) for v in states[k, i])
                add(
                    TruthState(
                        target_id=tg.id,
                        t_s=start + float(t_rel),
                        x_m=x,
                        y_m=y,
                        vx_mps=vx,
                        vy_mps=vy,
                    )
                )

    period = 1.0 / scenario.feed.gps_rate_hz
    # to a period past the last scan's end: a rotating radar's last plots come up to Δt after it
    last = float(t_truth[-1]) + (dt if scenario.feed.rotating else 0.0) + period
    t_gps: np.ndarray = scenario.feed.gps_phase_s + period * np.arange(
        int(np.floor((last - scenario.feed.gps_phase_s) / period)) + 1
    )
    grng = np.random.default_rng(seeds[-1])
    states = states_at(scenario, t_gps)[:, refs]
    pos = states[..., :2] + grng.standard_normal((len(t_gps), len(refs), 2)) * scenario.gps.sigma_m
    if scenario.gps.lever_arm_m:  # the antenna ahead of the reflecting centre, along the heading
        speed = np.linalg.norm(states[..., 2:], axis=-1, keepdims=True)
        velocity = states[..., 2:]
        heading = np.divide(velocity, speed, out=np.zeros_like(velocity), where=speed > 0)
        pos = pos + scenario.gps.lever_arm_m * heading
    heights = heights_at(scenario, t_gps)[:, refs]
    three_d = any(s.elevation for s in sensors) or slant
    if three_d:  # drawn after the horizontal noise: a flat 2-D scenario's fixes stay as they were
        heights = heights + grng.standard_normal(heights.shape) * scenario.gps.sigma_m
    origin = scenario.feed.gps_origin
    geodetic = (
        None
        if origin is None
        else map_to_geodetic(np.concatenate([pos, heights[..., None]], axis=-1), origin)
    )
    for i, t_rel in enumerate(t_gps):
        for j, target in enumerate(scenario.references):
            x, y = pos[i, j].tolist()
            where: dict[str, float] = {"x_m": x, "y_m": y}
            if geodetic is not None:
                lat, lon, alt = geodetic[i, j].tolist()
                where = {"lat_deg": lat, "lon_deg": lon, "alt_m": alt}
            elif three_d:
                where["z_m"] = float(heights[i, j])
            add(
                GpsFix(
                    target_id=target.id,
                    t_s=start + float(t_rel),
                    sigma_m=scenario.gps.sigma_m,
                    **where,
                )
            )
    events.sort(key=lambda e: (e[0], e[1], e[2]))
    return [e[3] for e in events]


def _rotated(
    scenario: Scenario, sensor: SensorSpec, m: Measurements, n: int, slant: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rotating radar's plots: each target's detection time in its scan
    (`detection_times`), the scan's measurement moved to it, z + h(p(t_d - τ)) - h(p(t_k - τ))
    with h the radar's polar measurement (the range gain on it), so that the noise and the bias
    are the scan's, and the targets' heights then (Mode C). Times from the first scan."""
    t_k = np.repeat(m.t_s[:, None], len(scenario.targets), 1)
    t_d = detection_times(scenario, sensor, m.t_s)

    def seen(t: np.ndarray) -> np.ndarray:
        p = positions_at(scenario, t - sensor.bias.time_offset_s)
        polar = radar_polar(relative_to_site(scenario, sensor, p), n, slant)
        polar[..., 0] *= 1.0 + sensor.bias.range_gain
        return polar

    z = wrap_channels(m.z[0] + wrap_channels(seen(t_d) - seen(t_k)))
    return t_d, z, positions_at(scenario, t_d)[..., 2]
