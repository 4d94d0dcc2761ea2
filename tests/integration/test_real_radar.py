"""A real radar's terms through the real services on 127.0.0.1: a 2-D radar's slant range, Mode C
altitudes on the map, the live default ρ, and the bias state in the sensor's own convention."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from errxfer.schemas import (
    BiasState,
    CorrectedPlot,
    RadarPlot,
    Rejection,
    Scenario,
    TrackState,
    codec,
)
from errxfer.schemas.keys import Keys
from errxfer.schemas.scenario import Correlation
from errxfer.services import cli
from errxfer.services.bus.node import Node
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import heights_at, states_at
from errxfer.services.simulator.service import publish_feed
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from tests.integration.conftest import running

KEYS = Keys()
BIAS_RANGE_M = 150.0
BIAS_BEARING_RAD = float(np.radians(0.08))


def airliners(steps: int, mode_c: bool, rho: float = 0.0) -> Scenario:
    """A 2-D radar at the origin, a GPS-carrying airliner and two others at 100-150 km and
    about 10 km altitude, range offset 150 m and azimuth offset +0.08° (bearing -0.0014 rad)."""
    return Scenario.model_validate(
        {
            "steps": steps,
            "dt_s": 4.0,
            "bias": {"range_m": BIAS_RANGE_M, "bearing_rad": -BIAS_BEARING_RAD},
            "noise": {"sigma_range_m": 50.0, "sigma_bearing_rad": 0.0005},
            "correlation": {"rho": rho},
            "feed": {"mode_c": mode_c, "gps_rate_hz": 1.0, "gps_phase_s": 0.0},
            "targets": [
                {
                    "id": "T1",
                    "reference": True,
                    "start_m": [20_000, 118_000],
                    "velocity_mps": [-220, 0],
                    "altitude_m": 10_000,
                },
                {
                    "id": "T2",
                    "start_m": [90_000, 60_000],
                    "velocity_mps": [0, 230],
                    "altitude_m": 11_000,
                },
                {
                    "id": "T3",
                    "start_m": [-95_000, 110_000],
                    "velocity_mps": [200, 20],
                    "altitude_m": 9_000,
                    "climb_mps": 5,
                },
            ],
        }
    )


def stream(client, observe, scenario: Scenario, settings: CorrectionSettings, seed: int = 5):
    """The scenario's feed through a correction service: its corrected plots and bias state."""
    n = scenario.steps * (len(scenario.targets) - 1)
    watch = observe(KEYS.corrected("**"))
    with running(CorrectionService(settings, client)):
        publish_feed(scenario, seed, client, threading.Event(), wait_for=("correction",))
        assert watch.wait_for(lambda s: len(s) >= n), f"got {len(watch.samples)} of {n}"
        with Node(client, "probe") as node:
            replies = node.query_now(KEYS.state("R1"), timeout_s=5.0)
    plots: list[CorrectedPlot] = watch.messages(KEYS.corrected(""), KEYS)
    return plots, codec.decode(BiasState, replies[0][1])


def truth_at(scenario: Scenario, plot: CorrectedPlot) -> tuple[float, float]:
    """The target's true ground and slant range at the plot's time."""
    i = [t.id for t in scenario.targets].index(str(plot.target_id))
    t = np.array([plot.t_s - scenario.feed.start_s])
    ground = float(np.hypot(*states_at(scenario, t)[0, i, :2]))
    return ground, float(np.hypot(ground, heights_at(scenario, t)[0, i]))


def test_a_2d_radar_s_slant_range_leaves_the_range_offset_and_the_targets_ground_right(
    client, observe
):
    scenario = airliners(steps=60, mode_c=True)
    plots, state = stream(client, observe, scenario, CorrectionSettings.from_scenario(scenario))

    # the reference's slant excess (~420 m at 118 km and 10 km) is not in the range offset
    assert state.variance_range_m2 is not None
    assert abs(state.range_m - BIAS_RANGE_M) < 3 * np.sqrt(state.variance_range_m2)
    # every target's corrected range is its own slant range, and on the ground (Mode C) its
    # ground range: no slant excess (300-600 m here) left in either
    tracker = TrackerSettings.from_scenario(scenario)
    slant_err, ground_err = [], []
    for p in plots:
        assert p.status == "corrected" and p.altitude_m is not None, p.reason
        ground, slant = truth_at(scenario, p)
        slant_err.append(p.range_m - slant)
        ground_err.append(float(np.hypot(*tracker.measurement(p)[0])) - ground)
    for errors in (slant_err, ground_err):
        sigma_mean = np.sqrt(50.0**2 / len(errors) + state.variance_range_m2)
        assert abs(np.mean(errors)) < 4 * sigma_mean, np.mean(errors)
        assert np.std(errors) < 1.2 * 50.0 * np.sqrt(1 + 1 / 10)


def test_the_tracker_puts_a_mode_c_plot_at_its_ground_range(client, observe):
    site = (1_000.0, -2_000.0, 300.0)
    r, theta, altitude = 120_000.0, 0.7, 10_300.0
    sigma_r, sigma_theta, sigma_h = 50.0, 0.001, 30.0
    settings = TrackerSettings(sites={"R1": site}, sigma_altitude_m=sigma_h)
    watch = observe(KEYS.tracks())
    refused = observe(KEYS.rejected("tracker"))
    plot = RadarPlot(
        sensor_id="R1",
        scan=0,
        plot_id=0,
        t_s=10.0,
        target_id="A1",
        range_m=r,
        bearing_rad=theta,
        sigma_range_m=sigma_r,
        sigma_bearing_rad=sigma_theta,
        altitude_m=altitude,
    )
    overhead = plot.model_copy(update={"target_id": "A2", "plot_id": 1, "range_m": 9_000.0})
    with running(TrackerService(settings, client)), Node(client, "feed") as node:
        node.publish(KEYS.radar("R1"), overhead)  # shorter than its height: refused, said why
        node.publish(KEYS.radar("R1"), plot)
        assert watch.wait_for(lambda s: len(s) >= 1)
        assert refused.wait_for(lambda s: len(s) >= 1)
    rejection = codec.decode(Rejection, refused.samples[0].payload)
    assert rejection.reason == "out_of_range" and "height" in rejection.detail
    track: TrackState = watch.messages(f"{KEYS.root}/tracks/", KEYS)[0]
    dh = altitude - site[2]
    rho = np.sqrt(r**2 - dh**2)  # 119,583.7 m: the slant excess is 416 m
    assert track.x_m == pytest.approx(site[0] + rho * np.cos(theta), abs=1e-6)
    assert track.y_m == pytest.approx(site[1] + rho * np.sin(theta), abs=1e-6)
    # ground-range variance (r/ρ)²σ_r² + (Δh/ρ)²σ_h² + σ_h⁴/(2ρ²), cross-range ρ²σ_θ²
    var_rho = (r / rho) ** 2 * sigma_r**2 + (dh / rho) ** 2 * sigma_h**2 + sigma_h**4 / (2 * rho**2)
    c, s = np.cos(theta), np.sin(theta)
    want = np.array(
        [
            [
                var_rho * c * c + (rho * sigma_theta * s) ** 2,
                (var_rho - (rho * sigma_theta) ** 2) * c * s,
            ],
            [
                (var_rho - (rho * sigma_theta) ** 2) * c * s,
                var_rho * s * s + (rho * sigma_theta * c) ** 2,
            ],
        ]
    )
    p = np.array(track.covariance)
    np.testing.assert_allclose(p[np.ix_([0, 2], [0, 2])], want, rtol=1e-9)


def test_a_default_live_correction_does_not_move_the_reference_s_noise_onto_targets(
    client, observe
):
    """Independent plot errors (ρ = 0 in the radar): the default service corrects the bias
    alone, its targets' horizontal RMSE no worse than the raw plots' with the true bias
    subtracted (and the calibration's own error, σ²/k at scan k); ρ = 0.9 makes it worse."""
    scenario = airliners(steps=80, mode_c=True)
    # the live defaults but for the clock check: the feed is a prepared stream, stamped from 0
    live = CorrectionSettings(sites={"R1": (0.0, 0.0, 0.0)}, max_clock_skew_s=None)
    default, _ = stream(client, observe, scenario, live)
    # the same feed through a service told ρ = 0.9, as the default was before
    rho09 = live.model_copy(update={"correlation": Correlation(rho=0.9)})
    rho09_out, _ = stream(client, observe, scenario, rho09)
    unbiased = {
        (m.scan, m.plot_id): m.model_copy(
            update={
                "range_m": m.range_m - BIAS_RANGE_M,
                "bearing_rad": m.bearing_rad + BIAS_BEARING_RAD,
            }
        )
        for m in feed(scenario, 5)
        if isinstance(m, RadarPlot) and m.target_id != "T1"
    }
    project = TrackerSettings.from_scenario(scenario).measurement

    def rmse(plots: list) -> float:
        errors = []
        for p in plots:
            i = [t.id for t in scenario.targets].index(str(p.target_id))
            truth = states_at(scenario, np.array([p.t_s]))[0, i, :2]
            errors.append(np.sum(np.square(project(p)[0] - truth)))
        return float(np.sqrt(np.mean(errors)))

    later = [p for p in default if p.scan >= 10]  # past the calibration's first scans
    raw_minus_bias = rmse([unbiased[(p.scan, p.plot_id)] for p in later])
    got = rmse(later)
    assert got <= raw_minus_bias * np.sqrt(1 + 1 / 10)
    assert got < 0.85 * rmse([p for p in rho09_out if p.scan >= 10])


def test_errxfer_state_gives_the_bearing_offset_in_the_sensor_s_convention(
    client, observe, router, capsys
):
    scenario = airliners(steps=40, mode_c=True)
    settings = CorrectionSettings.from_scenario(scenario, azimuth={"R1": "north_cw_deg"})
    with running(CorrectionService(settings, client)):
        watch = observe(KEYS.corrected("**"))
        publish_feed(scenario, 5, client, threading.Event(), wait_for=("correction",))
        assert watch.wait_for(lambda s: len(s) >= 2 * scenario.steps)
        capsys.readouterr()
        assert cli.main(["state", "R1", "--connect", router, "--timeout", "5"]) == 0
    out, err = capsys.readouterr()
    state = json.loads(out)
    assert state["azimuth_convention"] == "north_cw_deg"
    assert state["bearing_rad"] < 0  # the bus's: counter-clockwise from east
    assert state["azimuth_offset"] == pytest.approx(-np.degrees(state["bearing_rad"]), rel=1e-12)
    assert abs(state["azimuth_offset"] - 0.08) < 3 * state["sigma_azimuth_offset"]
    assert "(north_cw_deg); bus bearing offset" in err


def test_the_viewer_plots_the_bias_in_the_sensor_s_convention_beside_the_bus_s(
    client, observe, tmp_path
):
    from errxfer.services.viewer.service import ViewerService, ViewerSettings
    from tests.integration.test_viewer import read

    scenario = airliners(steps=30, mode_c=True)
    settings = CorrectionSettings.from_scenario(scenario, azimuth={"R1": "north_cw_deg"})
    path = tmp_path / "v.rrd"
    watch = observe(KEYS.corrected("**"))
    # the viewer stops first, and its last state query is answered by the correction
    correction, viewer = (
        CorrectionService(settings, client),
        ViewerService(ViewerSettings(save=path, max_clock_skew_s=None), client),
    )
    with running(correction), running(viewer):
        publish_feed(scenario, 5, client, threading.Event(), wait_for=("correction",))
        assert watch.wait_for(lambda s: len(s) >= 2 * scenario.steps)
    data = read(path)

    def last(entity: str) -> float:
        return data[entity]["Scalars:scalars"][-1][1][0]

    own = last("bias/azimuth_north_cw_deg/R1/estimate")
    bus_mrad = last("bias/bearing_mrad/R1/estimate")
    assert own == pytest.approx(-np.degrees(bus_mrad * 1e-3), rel=1e-9)
    sigma = last("bias/azimuth_north_cw_deg/R1/plus_sigma") - own
    assert abs(own - 0.08) < 3 * sigma
