"""The benchmark scripts run (small), so that they do not rot; their figures are not checked."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "args",
    [
        ["bench.memory", "--count", "20"],
        ["bench.pipeline", "--quick"],
        ["bench.reliability", "--quick"],
    ],
)
def test_benchmark_runs(args):
    # In its own process group: a script that runs out of time takes its routers and relays
    # with it, rather than leaving them to the rest of the suite.
    with subprocess.Popen(
        [sys.executable, "-m", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    ) as bench:
        try:
            stdout, stderr = bench.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            os.killpg(bench.pid, signal.SIGKILL)
            bench.communicate()
            raise
    assert bench.returncode == 0, stderr[-3000:]
    assert "lost" in stdout or "KiB" in stdout
    # Every fault recovered, under the shipped ACL and after a poisoning attack too.
    unrecovered = [line for line in stdout.splitlines() if "never" in line]
    assert not unrecovered
