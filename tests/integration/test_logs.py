"""What the services say: one start-up line each (what they joined, what they serve), shown under
the default level; `--log-format json` (or ERRXFER_LOG_FORMAT) one JSON object per line, with a
record's extra fields; zenoh's own log by RUST_LOG."""

from __future__ import annotations

import io
import json
import logging
import os
import signal
import subprocess
import sys
import threading

import pytest

from errxfer.schemas import Scenario
from errxfer.schemas.keys import Keys
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.cli.logs import STARTUP, JsonFormatter, LogSettings, configure_logging
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.demo import free_endpoint
from errxfer.services.recording.service import RecorderService
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.service import publish_feed
from errxfer.services.tracker.service import TrackerService, TrackerSettings
from tests.integration.conftest import TIMEOUT_S, Observer, running

KEYS = Keys()
SCENARIO = Scenario.model_validate({"steps": 3})


def startup_lines(caplog: pytest.LogCaptureFixture) -> dict[str, str]:
    records = [r for r in caplog.records if r.name == "errxfer.startup"]
    assert all(r.levelno == logging.INFO for r in records)
    return {getattr(r, "service"): r.getMessage() for r in records}  # noqa: B009


def test_each_service_says_once_what_it_joined_and_what_it_serves(client, caplog):
    caplog.set_level(logging.INFO, logger="errxfer.startup")
    settings = CorrectionSettings(
        references=["T1", "T9"],
        sensors=["R1"],
        gain="mmse",
        correlation={"model": "coefficient", "rho": [0.5, 0.2]},
        calibrator={"kind": "kalman"},
    )
    bus = client.model_copy(update={"metrics_port": 0})
    correction = CorrectionService(settings, bus, "a")
    tracker = TrackerService(TrackerSettings(), client, "t")
    recorder = RecorderService(io.StringIO(), client, threading.Event())
    with running(correction, tracker, recorder):
        url = correction.node.metrics_url
        publish_feed(SCENARIO, 1, client, threading.Event(), None)
    lines = startup_lines(caplog)
    assert sorted(lines) == ["correction", "recorder", "simulator", "tracker"]
    assert len([r for r in caplog.records if r.name == "errxfer.startup"]) == 4
    endpoint = client.connect[0]
    for line in lines.values():
        assert f"client, connect {endpoint}, root errxfer" in line
    assert lines["correction"].startswith("errxfer correction a: ")
    for said in (
        "sensors R1",
        "references T1, T9",
        "gain mmse (coefficient, rho 0.5 0.2)",
        "calibrator kalman",
        f"metrics {url}",
        "reads errxfer/radar/R1, errxfer/radar_scan/R1, errxfer/gps/*",
        "publishes errxfer/corrected/*",
        "answers errxfer/state/*",
    ):
        assert said in lines["correction"], said
    assert "metrics" not in lines["tracker"]  # off unless a port is given
    assert "publishes errxfer/tracks/*/*/*" in lines["tracker"]
    assert "reads errxfer/**" in lines["recorder"]
    n = len(feed(SCENARIO, 1))
    assert f"publishes {n} messages of 1 sensor(s) and 2 targets" in lines["simulator"]


def spawn(*args: str, **env: str) -> subprocess.Popen[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("ERRXFER_", "RUST_LOG"))}
    return subprocess.Popen(
        [sys.executable, "-m", "errxfer", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=base | env,
    )


def stop(proc: subprocess.Popen[str]) -> tuple[str, str]:
    proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"{proc.args!r} did not end on SIGTERM: {err[-2000:]}")
    assert proc.returncode == 0, err
    return out, err


@pytest.fixture
def router_process():
    endpoint = free_endpoint()
    proc = spawn("router", "--listen", endpoint)
    with Node(BusSettings(connect=[endpoint]), "probe") as probe:
        assert probe.wait_alive(KEYS.alive("router"), 1, TIMEOUT_S)
        yield endpoint, probe
    stop(proc)


def test_the_start_up_line_shows_under_the_default_level(router_process):
    endpoint, probe = router_process
    proc = spawn("correct", "--connect", endpoint, "--reference", "T1", "--sensor", "R1")
    assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
    _, err = stop(proc)
    said = [line for line in err.splitlines() if " INFO errxfer.startup: " in line]
    assert len(said) == 1, err
    assert "errxfer correction " in said[0] and f"client, connect {endpoint}" in said[0]
    assert "sensors R1, references T1, gain paper (variance_share, rho 0)" in said[0]


@pytest.mark.parametrize("how", ["flag", "variable"])
def test_json_logs_are_one_object_per_line_with_the_records_fields(router_process, how):
    endpoint, probe = router_process
    flag = ["--log-format", "json"] if how == "flag" else []
    env = {"ERRXFER_LOG_FORMAT": "json"} if how == "variable" else {}
    proc = spawn("--log-level", "info", *flag, "correct", "--connect", endpoint, **env)
    watch = Observer(probe, KEYS.rejected("**"))
    assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
    probe.session.put(KEYS.radar("R1"), b"{not json")
    assert watch.wait_for(lambda s: len(s) == 1)
    _, err = stop(proc)
    lines = [json.loads(line) for line in err.splitlines()]  # every line is one object
    assert all({"time", "level", "logger", "message"} <= set(line) for line in lines)
    (start,) = [line for line in lines if line["logger"] == "errxfer.startup"]
    assert start["level"] == "INFO" and start["service"] == "correction"
    (rejected,) = [line for line in lines if line.get("reason") == "invalid_json"]
    assert rejected["level"] == "WARNING" and rejected["key"] == "errxfer/radar/R1"
    assert rejected["service"] == "correction"
    assert rejected["message"].startswith("correction rejected a sample on errxfer/radar/R1")


def test_the_json_formatter_keeps_a_traceback_and_any_value():
    try:
        raise ValueError("boom")
    except ValueError:
        record = logging.LogRecord("x", logging.ERROR, "f.py", 1, "failed %d", (3,), sys.exc_info())
    record.key = "errxfer/radar/R1"
    record.stack_info = "Stack (most recent call last):\n  here"
    record.where = object()  # not JSON: written as its str
    line = json.loads(JsonFormatter().format(record))
    assert (line["level"], line["logger"], line["message"]) == ("ERROR", "x", "failed 3")
    assert line["key"] == "errxfer/radar/R1" and line["where"].startswith("<object")
    assert "ValueError: boom" in line["exc"]
    assert line["stack"].endswith("here")
    assert line["time"].endswith("+00:00")


@pytest.mark.parametrize("rust_log", [None, "info"], ids=["default", "RUST_LOG=info"])
def test_zenohs_own_log_follows_rust_log(rust_log):
    endpoint = free_endpoint()
    proc = spawn("router", "--listen", endpoint, **({"RUST_LOG": rust_log} if rust_log else {}))
    with Node(BusSettings(connect=[endpoint]), "probe") as probe:
        assert probe.wait_alive(KEYS.alive("router"), 1, TIMEOUT_S)
    out, _ = stop(proc)
    reached = f"Zenoh can be reached at: {endpoint}"
    if rust_log is None:  # left off
        assert "zenoh::" not in out, out
    else:
        assert reached in out, out


@pytest.mark.parametrize(
    ("level", "shown"),
    [("debug", True), ("info", True), ("warning", True), ("error", False), ("critical", False)],
)
def test_the_start_up_line_shows_unless_the_level_is_above_warning(level, shown):
    root, startup = logging.getLogger(), logging.getLogger(STARTUP)
    saved = (root.handlers[:], root.level, startup.level)
    try:
        configure_logging(level, LogSettings())
        assert startup.isEnabledFor(logging.INFO) is shown
        assert root.isEnabledFor(logging.INFO) is (level in ("debug", "info"))
    finally:
        root.handlers[:], root.level = saved[0], saved[1]
        startup.setLevel(saved[2])
