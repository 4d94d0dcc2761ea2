"""A client written from the published contract alone (deploy/examples/contract_client.py: plain
zenoh, json, pyarrow, jsonschema; no errxfer import) against `errxfer router` and `errxfer
correct` started from the command line as the README says. It feeds every form of radar feed and
GPS, makes a client's mistakes, and validates everything that comes back against the checked-in
schema files; here its verdicts are held to the contract."""

from __future__ import annotations

import ast
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

from errxfer.schemas.keys import Keys
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.demo import free_endpoint
from tests.integration.conftest import TIMEOUT_S
from tests.integration.test_processes import spawn, stop

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "examples" / "contract_client.py"
KEYS = Keys()


def _example():  # its constants: the sites and references the correction must be told
    spec = importlib.util.spec_from_file_location("contract_client", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_contract_client_imports_nothing_of_errxfer():
    tree = ast.parse(EXAMPLE.read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not [n for n in names if n.split(".")[0] == "errxfer"]
    assert {"zenoh", "pyarrow", "jsonschema"} <= {n.split(".")[0] for n in names}


def test_a_client_from_the_contract_alone_feeds_and_reads_every_form():
    example = _example()
    endpoint = free_endpoint()
    sites = [f"--site={s}={x:g},{y:g}" for s, (x, y) in example.SITES.items()]
    references = [f"--reference={r}" for r in example.REFERENCES]
    router = spawn("router", "--listen", endpoint)
    correct = None
    try:
        with Node(BusSettings(mode="client", connect=[endpoint]), "probe") as probe:
            assert probe.wait_alive(KEYS.alive("router"), 1, TIMEOUT_S)
            correct = spawn("correct", "--connect", endpoint, *references, *sites)
            assert probe.wait_alive(KEYS.alive("correction"), 1, TIMEOUT_S)
            run = subprocess.run(
                [sys.executable, str(EXAMPLE), endpoint],
                capture_output=True,
                text=True,
                timeout=4 * TIMEOUT_S,
            )
    finally:
        codes = [stop(p)[0] for p in (correct, router) if p is not None]
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert codes == [0] * len(codes)
    summary = json.loads(run.stdout)
    assert summary["problems"] == []
    scans, targets = example.SCANS, len(example.TARGETS)
    # every plot of every form back (the references' too: two references, each from the
    # other); a plot per message on corrected/, each scan one message in its own form
    assert summary["plots_out"]["R1"] >= scans * targets
    assert summary["received"]["corrected"] == summary["plots_out"]["R1"]
    for sensor in ("R2", "R3", "R4"):
        assert summary["plots_out"][sensor] >= scans * targets
        assert summary["scan_messages"][sensor] >= scans
    assert summary["statuses"] == ["corrected"]
    assert summary["worst_m"] < 1e-6
    # the mistakes: the harmless ones corrected, the others answered with their reason
    for name, verdict in summary["mistakes"].items():
        assert verdict is not None, name
    # a row-wise scan's bad plot costs itself, not its scan, which comes back as rows
    assert summary["bad_row"] == {
        "rejected": ["out_of_range"],
        "kept": targets - 1,
        "as rows": True,
    }
    # the scan R3 skipped, on the key R3 sends on
    (loss,) = summary["losses"]
    assert loss["cause"] == "scans_skipped"
    assert loss["key"] == "errxfer/radar_scan/R3"
    assert (loss["first_scan"], loss["last_scan"]) == (example.SCANS, example.SCANS)
    assert summary["quality"] == sorted(example.SITES)
    assert set(summary["states"]) == set(example.SITES)
    assert all(s["samples"] >= scans for s in summary["states"].values())
