"""The streaming pipeline over real zenoh on 127.0.0.1."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from errxfer.schemas import BiasState, RadarPlot, Rejection, Scenario, codec
from errxfer.schemas.jsonschema import JSON_DIR
from errxfer.schemas.keys import Keys
from errxfer.services.bus.node import Node
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.service import publish_feed
from tests.integration.conftest import TIMEOUT_S, running
from tests.offline import offline_corrections

KEYS = Keys()
SCENARIO = Scenario.model_validate(
    {
        "steps": 40,
        "bias": {"range_m": 60.0, "bearing_rad": 0.0015},
        "correlation": {"rho": 0.9},
        "targets": [
            {"id": "T1", "reference": True, "start_m": [20000, 30000], "velocity_mps": [-150, 0]},
            {"id": "T2", "start_m": [20000, 30500], "velocity_mps": [-150, 0]},
            {"id": "T3", "start_m": [19000, 31000], "velocity_mps": [-120, 30]},
        ],
    }
)
TWO_SENSORS = Scenario.model_validate(
    {
        **SCENARIO.model_dump(exclude={"radar", "noise", "bias"}),
        "sensors": [
            {"id": "R1", "bias": {"range_m": 60.0, "bearing_rad": 0.0015}},
            {"id": "R2", "site": {"x_m": 5000.0, "y_m": -2000.0}, "noise": {"sigma_range_m": 50.0}},
        ],
    }
)


def corrected_count(scenario: Scenario) -> int:
    return scenario.steps * (len(scenario.targets) - 1) * len(scenario.sensor_specs)


@pytest.mark.parametrize("scenario", [SCENARIO, TWO_SENSORS], ids=["one-sensor", "two-sensors"])
def test_streamed_corrections_equal_the_offline_core(client, observe, scenario):
    seed = 3
    watch = observe(KEYS.corrected("**"))
    correction = CorrectionService(CorrectionSettings.from_scenario(scenario), client)
    with running(correction):
        publish_feed(
            scenario, seed, client, threading.Event(), speed=None, wait_for=("correction",)
        )
        n = corrected_count(scenario)
        assert watch.wait_for(lambda s: len(s) >= n), f"got {len(watch.samples)} of {n}"
    want = offline_corrections(scenario, feed(scenario, seed))
    got = watch.messages(KEYS.corrected(""), KEYS)
    assert len(got) == len(want) == corrected_count(scenario)
    assert len({(p.sensor_id, p.scan, p.plot_id) for p in got}) == len(got)  # exactly once each
    for plot in got:
        z, var, status = want[(plot.sensor_id, plot.scan, plot.plot_id)]
        assert plot.status == status
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
        np.testing.assert_allclose([plot.covariance[0][0], plot.covariance[1][1]], var, rtol=1e-9)
    assert sum(p.status == "corrected" for p in got) >= 0.9 * len(got)


CLIENT = """
import json, sys, zenoh, jsonschema
endpoint, schema_path, want = sys.argv[1], sys.argv[2], int(sys.argv[3])
schema = json.load(open(schema_path))
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
valid = []
with zenoh.open(conf) as session:
    sub = session.declare_subscriber("errxfer/corrected/**")
    print("ready", flush=True)
    for sample in sub:
        jsonschema.validate(json.loads(sample.payload.to_bytes()), schema)
        valid.append(str(sample.encoding))
        if len(valid) == want:
            break
print(json.dumps({"valid": len(valid), "encodings": sorted(set(valid))}), flush=True)
"""


def test_a_client_in_another_process_gets_payloads_that_validate_against_the_json_schema(
    client, router
):
    n = corrected_count(SCENARIO)
    proc = subprocess.Popen(
        [sys.executable, "-c", CLIENT, router, str(JSON_DIR / "CorrectedPlot.json"), str(n)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        correction = CorrectionService(CorrectionSettings.from_scenario(SCENARIO), client)
        with running(correction), Node(client, "probe") as probe:
            assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
            time.sleep(0.5)  # the other process's subscription is declared; let the router learn it
            publish_feed(
                SCENARIO, 1, client, threading.Event(), speed=None, wait_for=("correction",)
            )
            out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    result = json.loads(out.strip().splitlines()[-1])
    assert result == {"valid": n, "encodings": ["application/json;CorrectedPlot"]}


def test_state_query_and_liveliness(client):
    scenario = SCENARIO.model_copy(update={"steps": 10})
    correction = CorrectionService(CorrectionSettings.from_scenario(scenario), client, "q1")
    with Node(client, "probe") as probe:
        with running(correction):
            assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
            assert probe.alive(KEYS.alive("correction")) == ["errxfer/alive/correction/q1"]
            publish_feed(scenario, 2, client, threading.Event(), None)
            assert correction.wait_until(
                lambda: (
                    "R1" in correction.engine.sensors
                    and correction.engine.bias_state("R1").samples == 9
                ),  # scan 0 precedes GPS
                TIMEOUT_S,
            )
            replies = probe.query_now(KEYS.state("R1"))
            assert [k for k, _ in replies] == ["errxfer/state/R1"]
            state = codec.decode(BiasState, replies[0][1])
            assert (state.sensor_id, state.samples, state.calibrator) == ("R1", 9, "cumulative")
            assert state.reference_target_id == "T1"
            assert state.counters["received"] > 0
            assert [k for k, _ in probe.query_now(KEYS.state("**"))] == ["errxfer/state/R1"]
            assert probe.query_now(KEYS.state("R9"), timeout_s=0.5) == []
        # the service has stopped: its token is gone
        assert probe.wait_alive(KEYS.alive("correction"), 0, TIMEOUT_S, exactly=True)
        assert probe.alive(KEYS.alive("correction")) == []


def test_a_malformed_plot_is_rejected_and_the_good_ones_around_it_are_corrected(client, observe):
    watch = observe(KEYS.corrected("**"), KEYS.rejected("**"))
    scenario = SCENARIO.model_copy(update={"steps": 20})
    correction = CorrectionService(CorrectionSettings.from_scenario(scenario), client)
    messages = feed(scenario, 4)
    half = len(messages) // 2
    plot = next(m for m in messages[half:] if isinstance(m, RadarPlot))
    with running(correction), Node(client, "feeder") as feeder:
        assert feeder.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
        for m in messages[:half]:
            feeder.publish(_key(m), m)
        bad = [
            b"{not json",
            b'{"schema_version": 1}',
            json.dumps({**plot.model_dump(), "range_m": -5}).encode(),
        ]
        for payload in bad:
            feeder.session.put(KEYS.radar("R1"), payload)
        for m in messages[half:]:
            feeder.publish(_key(m), m)
        n = corrected_count(scenario)
        assert watch.wait_for(lambda s: len([x for x in s if "/corrected/" in x.key]) >= n)
        assert watch.wait_for(lambda s: len([x for x in s if "/rejected/" in x.key]) >= 3)
    rejections = [codec.decode(Rejection, s.payload) for s in watch.on(KEYS.rejected(""))]
    assert [r.reason for r in rejections] == ["invalid_json", "missing_field", "out_of_range"]
    assert all(r.service == "correction" and r.key == "errxfer/radar/R1" for r in rejections)
    assert rejections[0].payload_prefix == "{not json"
    got = watch.messages(KEYS.corrected(""), KEYS)
    assert len(got) == n
    assert correction.counters["rejected"] == 3


def _key(m) -> str:
    from errxfer.services.simulator.service import key_of

    return key_of(KEYS, m)


def test_clutter_does_not_move_the_bias_estimate(client):
    base = {
        "steps": 60,
        "bias": {"range_m": 80.0, "bearing_rad": 0.002},
        "feed": {"labelled": False},
    }
    clean = Scenario.model_validate(base)
    cluttered = Scenario.model_validate(
        {**base, "feed": {"labelled": False, "clutter_per_scan": 5, "clutter_radius_m": 3000}}
    )

    def bias(scenario: Scenario) -> BiasState:
        # The paper's formation flies T2 500 m from the reference, which a first-start bias
        # prior cannot tell apart: the bias is known to be small here.
        settings = CorrectionSettings.from_scenario(scenario, gate_prior_sigma=(0.0, 0.0))
        correction = CorrectionService(settings, client)
        with running(correction):
            publish_feed(scenario, 1, client, threading.Event(), None, wait_for=("correction",))
            assert correction.wait_until(
                lambda: (
                    "R1" in correction.engine.sensors
                    and correction.engine.idle()
                    and correction.engine.sensors["R1"].closed_through >= scenario.steps - 2
                ),
                TIMEOUT_S,
            )
            return correction.engine.bias_state("R1")

    a, b = bias(clean), bias(cluttered)
    assert b.samples >= 0.9 * a.samples
    assert a.variance_range_m2 is not None
    assert a.variance_bearing_rad2 is not None
    assert b.variance_range_m2 is not None
    assert abs(b.range_m - a.range_m) <= 3 * np.sqrt(a.variance_range_m2)
    assert abs(b.bearing_rad - a.bearing_rad) <= 3 * np.sqrt(a.variance_bearing_rad2)
    assert abs(b.range_m - 80.0) <= 4 * np.sqrt(b.variance_range_m2)


EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "examples" / "subscribe.py"


def test_the_readme_client_subscribes_to_a_running_pipeline(client, router):
    """deploy/examples/subscribe.py (shown in the README), in its own process."""
    proc = subprocess.Popen(
        [sys.executable, str(EXAMPLE), router], stdout=subprocess.PIPE, text=True
    )
    stdout = proc.stdout
    assert stdout is not None
    lines: list[str] = []

    def read() -> None:
        lines.extend(stdout.readline() for _ in range(10))

    reader = threading.Thread(target=read, daemon=True)
    try:
        correction = CorrectionService(CorrectionSettings.from_scenario(SCENARIO), client)
        with running(correction), Node(client, "probe") as probe:
            reader.start()
            assert probe.wait_subscribed(KEYS.corrected("R1"), TIMEOUT_S)  # the example's
            scenario = SCENARIO.model_copy(update={"steps": 6})
            publish_feed(scenario, 1, client, threading.Event(), None)
            reader.join(TIMEOUT_S)
            if reader.is_alive():
                proc.kill()
                pytest.fail(
                    f"the example printed {len(lines)} lines: {proc.communicate()[1][-2000:]}"
                )
    finally:
        proc.kill()
        proc.wait(10)
    for line in lines:
        sensor, _, target, status, rng, _ = line.split()
        assert sensor == "R1"
        assert target in {"T2", "T3"}
        assert status in {"corrected", "uncorrected"}
        assert 30_000 < float(rng) < 40_000


def test_two_instances_on_disjoint_sensors_correct_every_plot_exactly_once(client, observe):
    watch = observe(KEYS.corrected("**"))
    make = CorrectionSettings.from_scenario
    a = CorrectionService(make(TWO_SENSORS, sensors=["R1"]), client, "a")
    b = CorrectionService(make(TWO_SENSORS, sensors=["R2"]), client, "b")
    with running(a, b), Node(client, "probe") as probe:
        assert probe.wait_alive(KEYS.alive("correction"), 2, TIMEOUT_S)
        publish_feed(TWO_SENSORS, 5, client, threading.Event(), None, wait_for=("correction",))
        n = corrected_count(TWO_SENSORS)
        assert watch.wait_for(lambda s: len(s) >= n)
        states = {k for k, _ in probe.query_now(KEYS.state("**"))}
    got = watch.messages(KEYS.corrected(""), KEYS)
    ids = [(p.sensor_id, p.scan, p.plot_id) for p in got]
    assert len(ids) == len(set(ids)) == n
    assert {s for s, _, _ in ids} == {"R1", "R2"}
    assert set(a.engine.sensors) == {"R1"}
    assert set(b.engine.sensors) == {"R2"}
    assert states == {"errxfer/state/R1", "errxfer/state/R2"}
    want = offline_corrections(TWO_SENSORS, feed(TWO_SENSORS, 5))
    for p in got:
        np.testing.assert_allclose(
            p.range_m, want[(p.sensor_id, p.scan, p.plot_id)][0][0], atol=1e-9
        )


def test_a_silent_sensor_loses_its_liveliness_and_the_state_says_stale(client):
    settings = CorrectionSettings.from_scenario(SCENARIO, stale_after_s=0.5)
    correction = CorrectionService(settings, client, "st")
    with running(correction), Node(client, "probe") as probe:
        publish_feed(SCENARIO.model_copy(update={"steps": 5}), 1, client, threading.Event(), None)
        assert probe.wait_alive(KEYS.alive("sensor", "R1"), 1, TIMEOUT_S)
        # silence: the state says stale, on the correction's own progress (its ticks) ...
        assert correction.wait_until(
            lambda: correction.bias_states()[KEYS.state("R1")].stale, TIMEOUT_S
        )
        state = codec.decode(BiasState, probe.query_now(KEYS.state("R1"))[0][1])
        assert state.stale
        assert state.samples == 4  # kept
        # ... and the sensor's liveliness token is gone
        assert probe.wait_alive(KEYS.alive("sensor", "R1"), 0, TIMEOUT_S, exactly=True)
        publish_feed(SCENARIO.model_copy(update={"steps": 8}), 1, client, threading.Event(), None)
        assert probe.wait_alive(
            KEYS.alive("sensor", "R1"), 1, TIMEOUT_S
        )  # plots again (late ones too)


SLOW_CLIENT = """
import json, sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(conf) as session:
    sub = session.declare_subscriber("errxfer/corrected/**", lambda sample: time.sleep(0.01))
    print("ready", flush=True)
    sys.stdin.read()
"""


def test_a_slow_consumer_never_slows_the_correction(client, router, observe):
    """A consumer taking 10 ms a sample would need ~98 s for these 9,800 corrected plots; the
    others get every one, far sooner: its own queue drops, the pipeline does not wait for it."""
    from bench.pipeline import make_stream

    slow = subprocess.Popen(
        [sys.executable, "-c", SLOW_CLIENT, router],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert slow.stdout is not None
        assert slow.stdout.readline().strip() == "ready"
        watch = observe(KEYS.corrected("**"))
        settings = CorrectionSettings(references=["T1"], max_clock_skew_s=None)  # t_s from 0
        correction = CorrectionService(settings, client)
        stream = make_stream(200, 50, 1, "plot")
        with running(correction), Node(client, "feeder") as feeder:
            assert feeder.wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
            for key, payload, _, _ in stream.messages:
                feeder.session.put(key, payload)
            assert watch.wait_for(lambda s: len(s) >= stream.n_out, timeout_s=TIMEOUT_S)
        assert len(watch.samples) == stream.n_out
    finally:
        slow.kill()
        slow.wait(10)


def test_scan_outputs_carry_every_plot_once_with_the_corrections_of_plot_outputs(client, observe):
    from errxfer.schemas import CorrectedScan

    seed = 3
    watch = observe(KEYS.corrected_scan("**"), KEYS.corrected("**"))
    settings = CorrectionSettings.from_scenario(SCENARIO, scan_outputs=True)
    with running(CorrectionService(settings, client)):
        publish_feed(SCENARIO, seed, client, threading.Event(), wait_for=("correction",))
        n = corrected_count(SCENARIO)

        def plots(samples) -> int:
            return sum(len(codec.decode(CorrectedScan, s.payload).plots) for s in samples)

        assert watch.wait_for(lambda s: plots(s) >= n), f"got {plots(watch.samples)} of {n}"
    assert not watch.on(KEYS.corrected(""))  # no CorrectedPlot messages
    got = [p for m in watch.messages(KEYS.corrected_scan(""), KEYS) for p in m.plots]
    want = offline_corrections(SCENARIO, feed(SCENARIO, seed))
    assert sorted((p.scan, p.plot_id) for p in got) == sorted((k[1], k[2]) for k in want)
    for plot in got:
        z, _, status = want[(plot.sensor_id, plot.scan, plot.plot_id)]
        assert plot.status == status
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
