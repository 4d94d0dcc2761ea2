"""The commands as separate processes: they join the bus, work, and end cleanly on signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.keys import Keys
from services.bus.node import Node
from services.bus.settings import BusSettings
from services.demo import free_endpoint
from tests.integration.conftest import TIMEOUT_S

ERRXFER = [sys.executable, "-m", "services.cli"]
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
    assert "position RMSE from the stream, m" in done.stdout
    doc = json.loads(out_json.read_text())
    assert doc["scans"] == 30
    assert set(doc["rmse_position_m"]) == {"raw", "corrected", "kf_raw", "kf_corrected"}
    assert doc["published"]["radar"] == 60
    assert doc["published"]["corrected"] == 30
    assert doc["rejected"] == 0
