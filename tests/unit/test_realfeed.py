"""A real range's feeds through the real engine, against truth known in the simulation: what
a radar's first start, its clutter and its scan did, and what must come of it."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from scipy.stats import chi2

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Scenario
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.scenario import states_at
from errxfer.services.simulator.theory import floor_rmse_m
from tests.offline import take

BIAS_RANGE_M = 2000.0
BIAS_BEARING_RAD = float(np.radians(1.5))


def first_start(clutter_per_scan: float) -> Scenario:
    """A 4-s 2-D radar off by 2 km in range and 1.5° in azimuth (2.6 km across at 100 km, far
    beyond the default bias prior of 300 m and 0.3°), an unlabelled feed with clutter within
    5 km of the targets, a reference at 100 km and a target at 98 km."""
    return Scenario.model_validate(
        {
            "steps": 80,
            "dt_s": 4.0,
            "bias": {"range_m": BIAS_RANGE_M, "bearing_rad": BIAS_BEARING_RAD},
            "noise": {"sigma_range_m": 50.0, "sigma_bearing_rad": 0.001},
            "correlation": {"rho": 0.0},
            "feed": {
                "labelled": False,
                "clutter_per_scan": clutter_per_scan,
                "clutter_radius_m": 5000.0,
                "gps_rate_hz": 1.0,
                "gps_phase_s": 0.0,
                "truth": False,
            },
            "targets": [
                {"id": "T1", "reference": True, "start_m": [60e3, 80e3], "velocity_mps": [-200, 0]},
                {"id": "T2", "start_m": [-90e3, 40e3], "velocity_mps": [0, 220]},
            ],
        }
    )


def through_engine(
    scenario: Scenario, seed: int, **settings: object
) -> tuple[CorrectionEngine, list[CorrectedPlot], dict[tuple[int, int], str | None]]:
    """The feed, labelled for the test and sent unlabelled, through the engine: its state, its
    corrected plots and each plot's true target (None: clutter) by (scan, plot id)."""
    engine = CorrectionEngine(
        CorrectionSettings.from_scenario(scenario, **settings).engine_config()
    )
    labelled = scenario.model_copy(
        update={"feed": scenario.feed.model_copy(update={"labelled": True})}
    )
    truth: dict[tuple[int, int], str | None] = {}
    out: list[CorrectedPlot] = []
    for m in feed(labelled, seed):  # the same draws as unlabelled: the labels only are not sent
        if isinstance(m, RadarPlot):
            truth[(m.scan, m.plot_id)] = m.target_id
            m = m.model_copy(update={"target_id": None})
        if isinstance(m, RadarPlot | GpsFix):  # (truth off)
            out += take(engine, m, now=m.t_s)
    return engine, out + engine.on_tick(now=1e9), truth


def test_a_bias_beyond_the_gate_s_prior_never_makes_a_calibration_of_clutter():
    """The reference is out of the first gate (its bias is beyond the prior), and now and then a
    clutter plot is alone in it. Before, that plot was taken as the reference: the bias
    estimated from 2-4 clutter plots (-910 m .. +873 m, ±0.6°), its plots published `corrected`
    (3-23 a run) and every later one `bias_only` with it, the true reference never found again
    in the gate narrowed around it. Now a first gated plot is used only once the plots of
    `acquire_scans` (3) scans agree: every plot goes out `uncorrected`, saying why."""
    for seed in range(4):
        engine, out, truth = through_engine(first_start(2.0), seed)
        assert {p.status for p in out} == {"uncorrected"}, Counter(p.status for p in out)
        assert sorted((p.scan, p.plot_id) for p in out) == sorted(truth)  # each plot, once
        reasons = Counter(str(p.reason).split(":")[0] for p in out)
        assert set(reasons) <= {
            "not calibrated yet; reference T1 gated out",
            "not calibrated yet; reference T1 acquiring",
            "not calibrated yet; reference T1 ambiguous",
            "not calibrated yet; reference T1",  # scan 0: no GPS fix after its plot yet
        }, reasons
        state = engine.bias_state("R1")
        assert state.variance_range_m2 is None  # never calibrated


def test_the_same_first_start_with_its_bias_inside_the_prior_is_found_and_corrected():
    """The prior widened to 3 km and 2°: the reference is acquired after its third agreeing
    scan, the bias found within 4 sd, and the target's corrected errors are its radar noise
    (the calibration's own error beside it) with a NEES that holds its 2 degrees of freedom."""
    scenario = first_start(2.0)
    engine, out, truth = through_engine(scenario, 1, gate_prior_sigma=(3000.0, 0.035))
    state = engine.bias_state("R1")
    assert state.variance_range_m2 is not None and state.variance_bearing_rad2 is not None
    assert abs(state.range_m - BIAS_RANGE_M) < 4 * np.sqrt(state.variance_range_m2)
    assert abs(state.bearing_rad - BIAS_BEARING_RAD) < 4 * np.sqrt(state.variance_bearing_rad2)
    t2 = [p for p in out if truth[(p.scan, p.plot_id)] == "T2" and p.scan >= 10]
    assert {p.status for p in t2} == {"corrected"} and len(t2) == scenario.steps - 10
    errors = []
    for p in t2:
        x, y = states_at(scenario, np.array([p.t_s]))[0, 1, :2]
        errors.append([p.range_m - np.hypot(x, y), p.bearing_rad - np.arctan2(y, x)])
    e = np.array(errors)
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv([p.covariance for p in t2]), e)
    lo, hi = chi2.ppf([0.005, 0.995], 2 * len(nees)) / len(nees)
    assert lo < np.mean(nees) < hi, np.mean(nees)
    # corrected: the radar's noise alone (ρ = 0), within the calibration's own error
    assert np.sqrt(np.mean(e[:, 0] ** 2)) < 50.0 * 1.25
    assert np.sqrt(np.mean(e[:, 1] ** 2)) < 0.001 * 1.25


STANDARD_RATE = float(np.radians(3.0))  # rad/s: a 360° turn in 2 minutes
THREE_G = 3 * 9.80665 / 250.0  # rad/s at 250 m/s


def proving_range(**feed: object) -> Scenario:
    """A long-range radar's test range: 12 s scans, 2 km and 1.5° off, range noise 90 m and
    bearing 1.4 mrad; the reference in a holding pattern (straight legs and standard-rate
    turns) at 150 km and 7 km, a target crossing it with 3-g turns, one descending at 330 km,
    one climbing behind the radar; 1 Hz GPS, Mode C altitudes; labelled."""
    hold = [{"duration_s": 60.0}, {"duration_s": 60.0, "turn_rate_rad_per_s": STANDARD_RATE}]
    return Scenario.model_validate(
        {
            "steps": 60,
            "dt_s": 12.0,
            "bias": {"range_m": BIAS_RANGE_M, "bearing_rad": BIAS_BEARING_RAD},
            "noise": {"sigma_range_m": 90.0, "sigma_bearing_rad": 0.0014},
            "correlation": {"rho": 0.0},
            "feed": {"gps_rate_hz": 1.0, "gps_phase_s": 0.0, "truth": False, "mode_c": True} | feed,
            "targets": [
                {
                    "id": "T1",
                    "reference": True,
                    "start_m": [100e3, 110e3],
                    "velocity_mps": [-150, 0],
                    "legs": hold * 3,
                    "altitude_m": 7000,
                },
                {
                    "id": "T2",
                    "start_m": [60e3, 150e3],
                    "velocity_mps": [0, -250],
                    "legs": [
                        {"duration_s": 200.0},
                        {"duration_s": 30.0, "turn_rate_rad_per_s": THREE_G},
                        {"duration_s": 200.0},
                        {"duration_s": 30.0, "turn_rate_rad_per_s": -THREE_G},
                    ],
                    "altitude_m": 5000,
                },
                {
                    "id": "T3",
                    "start_m": [330e3, -80e3],
                    "velocity_mps": [0, 220],
                    "altitude_m": 11000,
                    "climb_mps": -5,
                },
                {
                    "id": "T4",
                    "start_m": [-200e3, -250e3],
                    "velocity_mps": [180, 100],
                    "altitude_m": 6000,
                    "climb_mps": 8,
                },
            ],
        }
    )


def test_a_rotating_radar_measures_each_target_when_its_beam_passes_it():
    """Each plot's time is t_k + (azimuth / 2π)·Δt of its target then (clockwise from north),
    and its range and bearing are the target's then, plus the bias (noise made negligible)."""
    scenario = proving_range(rotating=True).model_copy(
        update={"noise": Scenario().noise.model_copy(update={"sigma_range_m": 1e-3})}
    )
    plots = [m for m in feed(scenario, 2) if isinstance(m, RadarPlot)]
    assert len(plots) == 4 * scenario.steps
    ids = [t.id for t in scenario.targets]
    spread = []
    for p in plots:
        i = ids.index(str(p.target_id))
        x, y = states_at(scenario, np.array([p.t_s]))[0, i, :2]
        azimuth = np.mod(np.arctan2(x, y), 2 * np.pi)
        assert p.t_s == pytest.approx(p.scan * 12.0 + azimuth / (2 * np.pi) * 12.0, abs=1e-6)
        h = scenario.targets[i].altitude_m + scenario.targets[i].climb_mps * p.t_s
        assert p.range_m - BIAS_RANGE_M == pytest.approx(np.sqrt(x * x + y * y + h * h), abs=0.05)
        assert p.altitude_m == pytest.approx(h, abs=1e-6)
        spread.append(p.t_s - p.scan * 12.0)
    assert min(spread) >= 0.0 and max(spread) < 12.0 and np.ptp(spread) > 6.0


def test_pd_gps_latency_and_the_lever_arm_are_as_the_feed_says():
    scenario = proving_range(detection_probability=0.8, gps_latency_s=3.0)
    scenario = scenario.model_copy(
        update={"gps": scenario.gps.model_copy(update={"lever_arm_m": 30.0, "sigma_m": 0.5})}
    )
    messages = feed(scenario, 4)
    plots = [m for m in messages if isinstance(m, RadarPlot)]
    n = 4 * scenario.steps
    assert abs(len(plots) - 0.8 * n) < 4 * np.sqrt(n * 0.8 * 0.2)  # binomial, 4 sd
    assert 0.6 * scenario.steps < sum(p.target_id == "T1" for p in plots) < scenario.steps
    # every fix comes after every plot of up to 3 s after its time
    latest_plot = -np.inf
    for m in messages:
        if isinstance(m, RadarPlot):
            latest_plot = max(latest_plot, m.t_s)
        else:
            assert isinstance(m, GpsFix) and latest_plot <= m.t_s + 3.0
    fixes = [m for m in messages if isinstance(m, GpsFix)]
    # the antenna 30 m ahead along the heading: the mean offset, to 4 sd of its noise
    state = states_at(scenario, np.array([f.t_s for f in fixes]))[:, 0]
    offset = np.array([[f.x_m, f.y_m] for f in fixes]) - state[:, :2]
    along = np.sum(offset * state[:, 2:], axis=1) / np.linalg.norm(state[:, 2:], axis=1)
    assert abs(np.mean(along) - 30.0) < 4 * 0.5 / np.sqrt(len(fixes))


def rotating_run(
    scenario: Scenario, seed: int, **settings: object
) -> tuple[CorrectionEngine, list[CorrectedPlot], list[RadarPlot]]:
    """A labelled feed through the engine on the feed's clock: a plot comes at its time, a fix
    `gps_latency_s` after its own (the order the feed gives)."""
    engine = CorrectionEngine(
        CorrectionSettings.from_scenario(scenario, **settings).engine_config()
    )
    messages = [m for m in feed(scenario, seed) if isinstance(m, RadarPlot | GpsFix)]
    out: list[CorrectedPlot] = []
    for m in messages:
        now = m.t_s + (scenario.feed.gps_latency_s if isinstance(m, GpsFix) else 0.0)
        out += take(engine, m, now=now)
    return engine, out + engine.on_tick(now=1e9), [m for m in messages if isinstance(m, RadarPlot)]


def ground_error(scenario: Scenario, p: CorrectedPlot | RadarPlot) -> np.ndarray:
    """The plot on the ground (its slant range by its Mode C altitude) less its target's true
    position at the plot's time."""
    i = [t.id for t in scenario.targets].index(str(p.target_id))
    assert p.altitude_m is not None
    ground = np.sqrt(p.range_m**2 - p.altitude_m**2)
    truth = states_at(scenario, np.array([p.t_s]))[0, i, :2]
    return ground * np.array([np.cos(p.bearing_rad), np.sin(p.bearing_rad)]) - truth


def test_a_12_s_rotating_radar_with_pd_gps_latency_and_a_lever_arm_is_corrected_to_its_floor():
    """The test range as a real long-range radar feeds it: each plot at its own detection time
    in the 12 s scan, Pd 0.9 (the reference's plot missing in some scans), 1 Hz GPS 3 s behind
    the plots, its antenna 30 m ahead of the reflecting centre. With `max_wait_s` one scan
    period (a rotating radar's scan takes its period to come in; the default 1 s would refuse
    as late every plot that comes more than 1 s after its scan's first), every plot is
    answered; a scan without the reference's plot goes out `bias_only`, saying so; the targets'
    corrected ground RMSE is the radar's random-error floor (ρ = 0: its noise, `theory`)
    within 10 %, 2-km-off raw plots are 10-30 times worse, and the NEES holds its band. GPS
    3 s late changes no number: the same feed on time gives the same corrections (1e-9)."""
    late = proving_range(rotating=True, detection_probability=0.9, gps_latency_s=3.0)
    late = late.model_copy(update={"gps": late.gps.model_copy(update={"lever_arm_m": 30.0})})
    _, out, plots = rotating_run(late, 3, max_wait_s=12.0)
    assert sorted((p.scan, p.plot_id) for p in out) == sorted(
        (p.scan, p.plot_id) for p in plots if p.target_id != "T1"
    )
    scans_without_t1 = {p.scan for p in plots} - {p.scan for p in plots if p.target_id == "T1"}
    assert scans_without_t1  # Pd < 1 took the reference's plot out of some scans
    for p in out:
        if p.scan in scans_without_t1 and p.scan > 0:
            assert (
                p.status == "bias_only" and p.reason == f"no plot of reference T1 in scan {p.scan}"
            )
        elif p.scan > 0:
            assert p.status == "corrected", p.reason

    raw = {(p.scan, p.plot_id): p for p in plots}
    floor = floor_rmse_m(late)
    ratios = []
    for target in ("T2", "T3", "T4"):
        got = [p for p in out if p.target_id == target and p.status == "corrected"]
        assert len(got) > 0.75 * late.steps
        corrected = np.sqrt(np.mean([np.sum(ground_error(late, p) ** 2) for p in got]))
        biased = np.sqrt(
            np.mean([np.sum(ground_error(late, raw[(p.scan, p.plot_id)]) ** 2) for p in got])
        )
        # one run's RMSE of ~55 plots is within ±15 % of its expectation (1 sd ~7 %); over 12
        # seeds 1.05, 1.02, 1.04 of the floor (the calibration's σ²/k beside it)
        ratios.append(corrected / floor[target])
        assert abs(ratios[-1] - 1.0) < 0.25, (target, corrected, floor[target])
        assert 10 * corrected < biased < 30 * corrected, (target, biased, corrected)
    assert abs(np.sqrt(np.mean(np.square(ratios))) - 1.0) < 0.12, ratios
    e = []
    for p in out:
        if p.status == "corrected":
            i = [t.id for t in late.targets].index(str(p.target_id))
            x, y = states_at(late, np.array([p.t_s]))[0, i, :2]
            h = late.targets[i].altitude_m + late.targets[i].climb_mps * p.t_s
            r, theta = np.sqrt(x * x + y * y + h * h), np.arctan2(y, x)
            e.append(([p.range_m - r, p.bearing_rad - theta], p.covariance))
    errors = np.array([a for a, _ in e])
    nees = np.einsum("ki,kij,kj->k", errors, np.linalg.inv([c for _, c in e]), errors)
    lo, hi = chi2.ppf([0.005, 0.995], 2 * len(nees)) / len(nees)
    assert lo < np.mean(nees) < hi, np.mean(nees)

    on_time = late.model_copy(update={"feed": late.feed.model_copy(update={"gps_latency_s": 0.0})})
    _, out_on_time, _ = rotating_run(on_time, 3, max_wait_s=12.0)
    by_key = {(p.scan, p.plot_id): p for p in out_on_time}
    for p in out:
        q = by_key[(p.scan, p.plot_id)]
        assert p.status == q.status
        assert p.range_m == pytest.approx(q.range_m, abs=1e-9)
        assert p.bearing_rad == pytest.approx(q.bearing_rad, abs=1e-12)


def short_range(lever_arm_m: float) -> Scenario:
    """A 1 s short-range radar (20 m, 0.5 mrad), 300 m and 0.23° off; the reference at 15 km
    in a holding pattern at 1.5 km (standard-rate turns), 1 Hz GPS whose antenna is
    `lever_arm_m` ahead of the reflecting centre; a target in a 3-g turn at 16 km; Pd 0.9."""
    hold = [{"duration_s": 20.0}, {"duration_s": 60.0, "turn_rate_rad_per_s": STANDARD_RATE}]
    return Scenario.model_validate(
        {
            "steps": 200,
            "dt_s": 1.0,
            "bias": {"range_m": 300.0, "bearing_rad": 0.004},
            "noise": {"sigma_range_m": 20.0, "sigma_bearing_rad": 0.0005},
            "correlation": {"rho": 0.0},
            "gps": {"lever_arm_m": lever_arm_m, "sigma_m": 2.0},
            "feed": {
                "gps_rate_hz": 1.0,
                "gps_phase_s": 0.3,
                "truth": False,
                "rotating": True,
                "detection_probability": 0.9,
            },
            "targets": [
                {
                    "id": "T1",
                    "reference": True,
                    "start_m": [8e3, 12e3],
                    "velocity_mps": [-120, 0],
                    "legs": hold * 3,
                    "altitude_m": 1500,
                },
                {
                    "id": "T2",
                    "start_m": [-15e3, 5e3],
                    "velocity_mps": [100, 60],
                    "altitude_m": 2000,
                    "legs": [
                        {"duration_s": 50.0},
                        {"duration_s": 30.0, "turn_rate_rad_per_s": 3 * 9.80665 / 117},
                    ],
                },
            ],
        }
    )


def target_errors(scenario: Scenario, out: list[CorrectedPlot]) -> tuple[np.ndarray, np.ndarray]:
    """T2's corrected (range, bearing) errors against truth at each plot's time, and their NEES."""
    got = [p for p in out if p.target_id == "T2" and p.status == "corrected"]
    e = []
    for p in got:
        x, y = states_at(scenario, np.array([p.t_s]))[0, 1, :2]
        e.append([p.range_m - np.sqrt(x * x + y * y + 2000.0**2), p.bearing_rad - np.arctan2(y, x)])
    errors = np.array(e)
    inv = np.linalg.inv([p.covariance for p in got])
    return errors, np.einsum("ki,kij,kj->k", errors, inv, errors)


def test_a_gps_antenna_ahead_of_the_reflecting_centre_is_moved_back_along_the_track():
    """At 15 km a 60 m lever arm is 4 mrad across, 8 of the radar's bearing sigmas, turning with
    the heading in every turn of the holding pattern: before, the trust gate took it for GPS
    jumps (62 of 179 samples refused), the bearing offset settled 3.1 mrad off, the target's
    bearing RMSE was 3.28 mrad against 0.48 and its NEES 43 (30 m: 1.09 mrad, NEES 5.3).
    With `lever_arm_m` the fixes are moved back along the GPS velocity to the centre the radar
    sees: the correction is the one of an antenna at the centre (to the heading's own noise:
    1.5 m and 0.08 mrad after 20 scans, 4 sd), its NEES in its band."""
    at_centre = short_range(0.0)
    _, want, _ = rotating_run(at_centre, 1, max_wait_s=4.0)
    ahead = short_range(60.0)
    unset, _, _ = rotating_run(ahead, 1, max_wait_s=4.0)
    assert unset.bias_state("R1").counters["reference_untrusted"] > 50  # the fault, unset
    engine, got, _ = rotating_run(ahead, 1, max_wait_s=4.0, lever_arm_m={"T1": 60.0})
    assert "reference_untrusted" not in engine.bias_state("R1").counters
    by_key = {(p.scan, p.plot_id): p for p in want}
    assert len(got) == len(want)
    for p in got:
        q = by_key[(p.scan, p.plot_id)]
        assert p.status == q.status
        # the heading from 1 Hz fixes of 2 m is 0.02 rad off: 1.4 m of 60 m a sample, averaged
        # over the calibration's samples
        close = (1.5, 8e-5) if p.scan >= 20 else (4.0, 3e-4)  # 4 sd of it
        assert abs(p.range_m - q.range_m) < close[0]
        assert abs(p.bearing_rad - q.bearing_rad) < close[1]
    errors, nees = target_errors(ahead, got)
    lo, hi = chi2.ppf([0.005, 0.995], 2 * len(nees)) / len(nees)
    assert lo < np.mean(nees) < hi, np.mean(nees)
    assert np.sqrt(np.mean(errors[:, 1] ** 2)) < 0.0005 * 1.15
