"""The benchmark scripts run (small), so that they do not rot; their figures are not checked."""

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
    done = subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "lost" in done.stdout or "KiB" in done.stdout
    # Every fault recovered, under the shipped ACL and after a poisoning attack too.
    unrecovered = [line for line in done.stdout.splitlines() if "never" in line]
    assert not unrecovered
