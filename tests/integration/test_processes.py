"""The commands as separate processes: they join the bus, work, and end cleanly on signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.demo import free_endpoint
from tests.integration.conftest import TIMEOUT_S

ERRXFER = [sys.executable, "-m", "errxfer"]
KEYS = Keys()


def spawn(*args: str) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ERRXFER_")}
    return subprocess.Popen(
        [*ERRXFER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> tuple[int, str, str]:
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"{proc.args!r} did not end within 10 s of {sig}: {err[-2000:]}")
    return proc.returncode, out, err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_services_run_as_processes_and_stop_cleanly_on_signals(tmp_path: Path, sig: int):
    endpoint = free_endpoint()
    router = spawn("router", "--listen", endpoint)
    services = []
    try:
        with Node(BusSettings(mode="client", connect=[endpoint]), "probe") as probe:
            assert probe.wait_alive(KEYS.alive("router"), 1, TIMEOUT_S)
            services = [
                spawn("correct", "--connect", endpoint, "--reference", "T1", "--rho", "0.9"),
                spawn("track", "--connect", endpoint),
                spawn("view", "--connect", endpoint, "--save", str(tmp_path / "v.rrd")),
            ]
            for name in ("correction", "tracker", "viewer"):
                assert probe.wait_alive(KEYS.alive(name), 1, TIMEOUT_S), name
            tail = spawn("tail", "corrected/**", "--count", "3", "--connect", endpoint)
            assert probe.wait_subscribed(KEYS.corrected("R1"), TIMEOUT_S)  # the tail's
            sim = spawn(
                "simulate",
                "--connect",
                endpoint,
                "--fast",
                "--scans",
                "15",
                "--wait-for",
                "correction",
                "--wait-for",
                "tracker",
            )
            out, err = sim.communicate(timeout=TIMEOUT_S)
            assert sim.returncode == 0, err
            assert "radar 30" in out
            assert probe.wait_alive(KEYS.alive("simulator"), 0, TIMEOUT_S, exactly=True)
            replies = probe.query_now(KEYS.state("R1"))
            assert [k for k, _ in replies] == ["errxfer/state/R1"]
            assert json.loads(replies[0][1])["samples"] >= 10
            out, err = tail.communicate(timeout=TIMEOUT_S)
            lines = [json.loads(line) for line in out.splitlines()]
            assert len(lines) == 3, err
            assert all(
                x["key"] == "errxfer/corrected/R1" and x["payload"]["sensor_id"] == "R1"
                for x in lines
            )
            state = subprocess.run(
                [*ERRXFER, "state", "R1", "--connect", endpoint],
                capture_output=True,
                text=True,
                timeout=TIMEOUT_S,
            )
            assert state.returncode == 0, state.stderr
            assert json.loads(state.stdout)["sensor_id"] == "R1"
            none = subprocess.run(
                [*ERRXFER, "state", "R9", "--connect", endpoint, "--timeout", "0.5"],
                capture_output=True,
                text=True,
                timeout=TIMEOUT_S,
            )
            assert none.returncode == 1
        for proc in services:
            code, _, err = stop(proc, sig)
            assert code == 0, err[-2000:]
    finally:
        for proc in [*services, router]:
            if proc.poll() is None:
                stop(proc, sig)
    assert (tmp_path / "v.rrd").stat().st_size > 0


def test_demo_command_prints_the_table_and_writes_json(tmp_path: Path):
    out_json = tmp_path / "demo.json"
    done = subprocess.run(
        [
            *ERRXFER,
            "demo",
            "--scans",
            "30",
            "--fast",
            "--json",
            str(out_json),
            "--save",
            str(tmp_path / "d.rrd"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "position RMSE from the stream against truth, m" in done.stdout
    doc = json.loads(out_json.read_text())
    assert doc["scans"] == 30
    assert set(doc["rmse_position_m"]) == {"raw", "corrected", "kf_raw", "kf_corrected"}
    assert doc["published"]["radar"] == 60
    assert doc["published"]["corrected"] == 30
    assert doc["rejected"] == 0


def test_a_correction_service_killed_with_sigkill_restarts_from_its_snapshot(tmp_path: Path):
    """Half a feed, SIGKILL, restart on the same state directory, the other half: the corrected
    values after the restart match an uninterrupted run within the calibrator's own sigma."""
    import threading

    from errxfer.schemas import Scenario, codec
    from errxfer.schemas.messages import BiasState
    from errxfer.services.simulator.feed import feed
    from errxfer.services.simulator.service import key_of
    from tests.integration.conftest import Observer

    scenario = Scenario.model_validate(
        {"steps": 40, "bias": {"range_m": 80.0, "bearing_rad": 0.002}}
    )
    messages = [m for m in feed(scenario, 2) if isinstance(m, RadarPlot | GpsFix)]
    cut = next(i for i, m in enumerate(messages) if getattr(m, "scan", -1) == 20)
    endpoint = free_endpoint()
    router = spawn("router", "--listen", endpoint)
    args = (
        "correct",
        "--connect",
        endpoint,
        "--reference",
        "T1",
        "--rho",
        "0.9",
        "--instance",
        "k",
        "--state-dir",
        str(tmp_path),
        "--snapshot-interval",
        "0.1",
        "--max-clock-skew",
        "off",  # the feed runs on the scenario's clock, from 0 s
    )
    first = second = None
    try:
        with Node(BusSettings(mode="client", connect=[endpoint]), "probe") as probe:
            watch = Observer(probe, KEYS.corrected("**"))
            first = spawn(*args)
            assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
            for m in messages[:cut]:
                probe.publish(key_of(KEYS, m), m)
            assert watch.wait_for(lambda s: len(s) >= 20)  # scans 0..19 (0 uncorrected: no GPS yet)

            def snapshot_samples() -> int:
                path = tmp_path / "correction-k.json"
                try:
                    return int(json.loads(path.read_text())["sensors"]["R1"]["calibration"]["n"])
                except (OSError, ValueError, KeyError):
                    return -1

            # The snapshot file is the event here: poll it, bounded in time.
            give_up = time.monotonic() + TIMEOUT_S
            while snapshot_samples() < 19:
                assert time.monotonic() < give_up, "no snapshot with 19 samples was written"
                threading.Event().wait(0.05)
            first.kill()  # SIGKILL: no shutdown code runs
            first.wait(10)
            assert probe.wait_alive(KEYS.alive("correction"), 0, TIMEOUT_S, exactly=True)
            second = spawn(*args)
            assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
            state = codec.decode(BiasState, probe.query_now(KEYS.state("R1"))[0][1])
            assert state.samples == 19  # restored, not started afresh
            for m in messages[cut:]:
                probe.publish(key_of(KEYS, m), m)
            assert watch.wait_for(lambda s: len(s) >= 40)
            got = watch.messages(KEYS.corrected(""), KEYS)
    finally:
        for proc in (second, first, router):
            if proc is not None and proc.poll() is None:
                stop(proc)
    from errxfer.services.correction.engine import CorrectionEngine
    from errxfer.services.correction.settings import CorrectionSettings
    from tests.offline import take

    engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    whole = []
    for m in messages:
        whole += take(engine, m, 0.0)
    whole += engine.on_tick(1e9)
    want = {(p.scan, p.plot_id): p for p in whole}
    sigma = np.sqrt(engine.bias_state("R1").variance_range_m2 or 0.0)
    after = list({(p.scan, p.plot_id): p for p in got if p.scan >= 20}.values())  # distinct plots
    assert len(after) == 20
    for p in after:
        assert abs(p.range_m - want[(p.scan, p.plot_id)].range_m) <= 3 * sigma


def test_sigterm_under_load_ends_the_service_within_seconds_with_its_snapshot(tmp_path: Path):
    import threading

    from errxfer.schemas import Scenario
    from errxfer.services.simulator.feed import feed
    from errxfer.services.simulator.service import key_of

    targets = [
        {"id": "T1", "reference": True, "start_m": [20000, 30000], "velocity_mps": [-150, 0]}
    ] + [
        {"id": f"T{i}", "start_m": [20000 + 200 * i, 31000], "velocity_mps": [-150, 0]}
        for i in range(2, 40)
    ]
    scenario = Scenario.model_validate({"steps": 400, "targets": targets})
    messages = [m for m in feed(scenario, 1) if isinstance(m, RadarPlot | GpsFix)]
    endpoint = free_endpoint()
    router = spawn("router", "--listen", endpoint)
    service = None
    try:
        with Node(BusSettings(mode="client", connect=[endpoint]), "probe") as probe:
            service = spawn(
                "correct",
                "--connect",
                endpoint,
                "--reference",
                "T1",
                "--instance",
                "load",
                "--state-dir",
                str(tmp_path),
                "--snapshot-interval",
                "60",
                "--max-clock-skew",
                "off",
            )
            assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
            stop_feeding = threading.Event()

            def flood() -> None:
                for m in messages:
                    if stop_feeding.is_set():
                        return
                    probe.publish(key_of(KEYS, m), m)

            feeder = threading.Thread(target=flood)
            feeder.start()
            assert probe.wait_alive(KEYS.alive("sensor", "R1"), 1, TIMEOUT_S)  # plots are flowing
            give_up = time.monotonic() + TIMEOUT_S
            while not any(
                json.loads(p)["samples"] >= 5 for _, p in probe.query_now(KEYS.state("R1"))
            ):
                assert time.monotonic() < give_up, "the service calibrated nothing"
            t0 = time.monotonic()
            code, _, err = stop(service)  # SIGTERM, at most 10 s
            elapsed = time.monotonic() - t0
            stop_feeding.set()
            feeder.join(TIMEOUT_S)
        assert code == 0, err[-2000:]
        assert elapsed < 5.0
        doc = json.loads((tmp_path / "correction-load.json").read_text())
        assert doc["sensors"]["R1"]["calibration"]["n"] >= 5
    finally:
        for proc in (service, router):
            if proc is not None and proc.poll() is None:
                stop(proc)


def test_a_router_restart_mid_stream_loses_no_plot():
    """The router is killed (SIGKILL) and restarted on its port 1.5 s later while plots flow:
    the services reconnect on their own and recovery (advanced publishers and subscribers)
    brings back every plot published in the outage; nothing is reported missed."""
    from errxfer.schemas import Scenario
    from errxfer.services.correction.service import CorrectionService
    from errxfer.services.correction.settings import CorrectionSettings
    from errxfer.services.simulator.feed import feed
    from errxfer.services.simulator.service import key_of
    from tests.integration.conftest import Observer, running

    scenario = Scenario.model_validate({"steps": 60})
    messages = [m for m in feed(scenario, 4) if isinstance(m, RadarPlot | GpsFix)]
    endpoint = free_endpoint()
    router = spawn("router", "--listen", endpoint)
    bus = BusSettings(mode="client", connect=[endpoint])
    correction = CorrectionService(CorrectionSettings.from_scenario(scenario), bus)
    try:
        with Node(bus, "feeder") as feeder, Node(bus, "observer") as watcher, running(correction):
            watch = Observer(watcher, KEYS.corrected("**"))
            assert feeder.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
            assert feeder.wait_subscribed(KEYS.radar("R1"), TIMEOUT_S)
            third = len(messages) // 3
            for i, m in enumerate(messages):
                if i == third:
                    router.kill()
                    router.wait(10)
                    restart_at = time.monotonic() + 1.5
                if i == 2 * third:
                    time.sleep(max(0.0, restart_at - time.monotonic()))  # the outage lasts 1.5 s
                    router = spawn("router", "--listen", endpoint)
                feeder.publish(key_of(KEYS, m), m)
                time.sleep(0.002)
            assert watch.wait_for(lambda s: len(s) >= 60, timeout_s=TIMEOUT_S), len(watch.samples)
            got = watch.messages(KEYS.corrected(""), KEYS)
        assert sorted(p.scan for p in got) == list(range(60))  # every plot, once
        assert correction.counters["missed"] == 0
    finally:
        if router.poll() is None:
            stop(router)
