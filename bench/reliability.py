"""Faults on 127.0.0.1, one line of figures each: what was sent, delivered, corrected, rejected
(with reasons), lost, detected as missed, and how long the pipeline took to recover.

    python -m bench.reliability            # every case, and a soak of 1,000,000 plots
    python -m bench.reliability --quick    # the same, small

The router and the correction service run as processes (`errxfer router`, `errxfer correct`),
so that they can be killed and restarted and their memory read; this process feeds the plots
(labelled, 10 per scan, GPS at every scan) and watches corrected/** and rejected/**. `lost` is
the plots never corrected and never rejected; `missed` is what zenoh's recovery reported as
unrecoverable, and `gaps` the scan numbers the correction never saw (both from the state's
counters); recovery time is from the fault's end to the next plot corrected with status
`corrected`. Nothing may be lost that `missed` or `gaps` does not report.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from schemas import codec
from schemas.keys import Keys
from schemas.messages import GpsFix, RadarPlot
from services.bus.inbox import Inbox, Received
from services.bus.node import Node
from services.bus.settings import BusSettings
from services.core.geometry import cartesian_to_polar, wrap_angle
from services.demo import free_endpoint

KEYS = Keys()
ROOT = Path(__file__).resolve().parents[1]
PER_SCAN = 10  # T1 (the reference) and 9 others
SCAN_S = 1 / 50.0  # the scan period the feed stamps: the rate it streams at, so that its
T0_S = time.time()  # times stay near the wall clock, as a live feed's (the correction checks)


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Watch(Inbox):
    """Everything on corrected/** and rejected/**, by plot identity, with arrival times."""

    def __init__(self) -> None:
        super().__init__(1, "ring")
        self.corrected: dict[tuple[int, int], tuple[str, float]] = {}
        self.rejected: Counter[str] = Counter()
        self.lock = threading.Condition()

    def put(self, item: Received) -> None:
        doc = json.loads(item.payload)
        with self.lock:
            if "/rejected/" in item.key:
                self.rejected[doc["reason"]] += 1
            else:
                self.corrected.setdefault(
                    (doc["scan"], doc["plot_id"]), (doc["status"], time.monotonic())
                )
            self.lock.notify_all()

    def wait(self, n: int, timeout_s: float) -> None:
        with self.lock:
            self.lock.wait_for(lambda: len(self.corrected) >= n, timeout_s)


class Rig:
    """A router and a correction service as processes, a feeder and a watcher here."""

    def __init__(self, state_dir: str, env: dict[str, str] | None = None) -> None:
        self.endpoint = free_endpoint()
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("ERRXFER_")}
        self.env.update(env or {})
        self.state_dir = state_dir
        self.router = self.spawn("router", "--listen", self.endpoint)
        self.correction = self.start_correction()
        self.bus = BusSettings(mode="client", connect=[self.endpoint])
        self.node = Node(self.bus, "reliability").__enter__()
        self.watch = Watch()
        self.node.subscribe(KEYS.corrected("**"), self.watch)
        self.node.subscribe(KEYS.rejected("**"), self.watch)
        assert self.node.wait_alive(KEYS.alive("correction"), 1, 30)
        assert self.node.wait_subscribed(KEYS.radar("R1"), 30)

    def spawn(self, *args: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args],
            cwd=ROOT,
            env=self.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def start_correction(self) -> subprocess.Popen[bytes]:
        return self.spawn(
            "correct",
            "--connect",
            self.endpoint,
            "--reference",
            "T1",
            "--rho",
            "0.9",
            "--state-dir",
            self.state_dir,
            "--snapshot-interval",
            "0.5",
        )

    def counters(self) -> dict[str, int]:
        replies = self.node.query_now(KEYS.state("R1"), timeout_s=2.0)
        return json.loads(replies[0][1])["counters"] if replies else {}

    def close(self) -> None:
        self.node.close()
        for p in (self.correction, self.router):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def reference_x_m(scan: int) -> float:
    """Back and forth along one pass at 150 m/s (a plausible speed, and no jump at the turn)."""
    k = scan % 4000
    return 20_000.0 - 150.0 * SCAN_S * (k if k < 2000 else 4000 - k)


def plots(scan: int) -> list[RadarPlot]:
    rng = np.random.default_rng(scan)
    ref = np.array([reference_x_m(scan), 30_000.0])
    out = []
    for i in range(PER_SCAN):
        r, b = cartesian_to_polar(ref + np.array([0.0, 400.0 * i])) + rng.normal(0, [100.0, 0.001])
        b = float(wrap_angle(b))
        out.append(
            RadarPlot(
                sensor_id="R1",
                scan=scan,
                plot_id=i,
                t_s=T0_S + scan * SCAN_S,
                target_id=f"T{i + 1}",
                range_m=float(r),
                bearing_rad=float(b),
                sigma_range_m=100.0,
                sigma_bearing_rad=0.001,
            )
        )
    return out


def fix(scan: int) -> GpsFix:
    x = reference_x_m(scan)
    return GpsFix(target_id="T1", t_s=T0_S + scan * SCAN_S, x_m=x, y_m=30_000.0, sigma_m=1.0)


Hook = Callable[[Rig, int], None]


def stream(
    rig: Rig,
    scans: int,
    rate_scans: float,
    hook: Hook | None = None,
    gps: Callable[[int], bool] | None = None,
    bad: Callable[[int], list[tuple[str, bytes]]] | None = None,
) -> int:
    """Publish `scans` scans at `rate_scans` scans/s; returns the plots that expect a correction."""
    t0 = time.monotonic()
    for k in range(scans):
        if hook:
            hook(rig, k)
        if gps is None or gps(k):
            rig.node.publish(KEYS.gps("T1"), fix(k))
        for p in plots(k):
            rig.node.publish(KEYS.radar("R1"), p)
        for key, payload in bad(k) if bad else []:
            rig.node.session.put(key, payload)
        time.sleep(max(0.0, t0 + (k + 1) / rate_scans - time.monotonic()))
    return scans * (PER_SCAN - 1)


def report(
    name: str, rig: Rig, expected: int, sent: int, fault_end: float | None, wait_s: float = 10.0
) -> None:
    rig.watch.wait(expected, wait_s)
    counters = rig.counters()
    with rig.watch.lock:
        got = dict(rig.watch.corrected)
        rejected = dict(rig.watch.rejected)
    corrected = sum(1 for s, _ in got.values() if s == "corrected")
    recovery = "-"
    if fault_end is not None:
        after = [t for s, t in got.values() if s == "corrected" and t > fault_end]
        recovery = f"{min(after) - fault_end:.2f} s" if after else "never"
    lost = expected - len(got)
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())) or "-"
    print(
        f"{name:>24} | {sent:7d} | {len(got):9d} | {corrected:9d} | {max(lost, 0):5d} | "
        f"{counters.get('missed', 0):6d} | {counters.get('scans_skipped', 0):4d} | "
        f"{recovery:>8} | {reasons}",
        flush=True,
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--soak-plots", type=int, default=1_000_000)
    args = parser.parse_args(argv)
    scans = 60 if args.quick else 500
    rate = 1 / SCAN_S
    print(
        f"errxfer reliability: {scans} scans of {PER_SCAN} plots, {rate:.0f} scans/s, on 127.0.0.1"
    )
    print(
        f"{'case':>24} | {'sent':>7} | {'delivered':>9} | {'corrected':>9} | {'lost':>5} | "
        f"{'missed':>6} | {'gaps':>4} | "
        f"{'recovery':>8} | rejected, by reason"
    )

    def case(
        name: str,
        run: Callable[[Rig], tuple[int, int, float | None]],
        env: dict[str, str] | None = None,
    ) -> None:
        with tempfile.TemporaryDirectory() as state:
            rig = Rig(state, env=env)
            try:
                expected, sent, fault_end = run(rig)
                report(name, rig, expected, sent, fault_end)
            finally:
                rig.close()

    case("clean stream", lambda rig: (n := stream(rig, scans, rate), n, None))

    def bad_input(rig: Rig) -> tuple[int, int, float | None]:
        payloads = [
            b"{not json",
            b'{"schema_version": 1}',
            json.dumps({**plots(0)[1].model_dump(), "range_m": -1}).encode(),
            json.dumps({**plots(0)[1].model_dump(), "schema_version": 9}).encode(),
            b"x" * 70_000,
        ]
        n = stream(
            rig, scans, rate, bad=lambda k: [(KEYS.radar("R1"), payloads[k % len(payloads)])]
        )
        return n, n + scans, None

    case("bad input (1 per scan)", bad_input)

    def duplicates(rig: Rig) -> tuple[int, int, float | None]:
        n = stream(
            rig,
            scans,
            rate,
            bad=lambda k: [(KEYS.radar("R1"), codec.encode(plots(max(k - 3, 0))[2]))],
        )
        return n, n + scans, None

    case("duplicates and late", duplicates)

    outage = min(int(rate * 3), scans // 3)  # scans of an outage: 3 s, or a third of a short run
    gap = (scans // 3, scans // 3 + outage)
    ends: dict[str, float] = {}

    def gps_dropout(rig: Rig) -> tuple[int, int, float | None]:
        def hook(r: Rig, k: int) -> None:
            if k == gap[1]:
                ends["gps"] = time.monotonic()

        n = stream(rig, scans, rate, hook, gps=lambda k: not gap[0] <= k < gap[1])
        return n, n, ends.get("gps")

    case(f"GPS dropout {outage / rate:.1f} s", gps_dropout)

    def router_restart(rig: Rig) -> tuple[int, int, float | None]:
        def hook(r: Rig, k: int) -> None:
            if k == scans // 3:
                r.router.kill()
                r.router.wait(10)
            if k == scans // 3 + outage:
                r.router = r.spawn("router", "--listen", r.endpoint)
                ends["router"] = time.monotonic()

        n = stream(rig, scans, rate, hook)
        return n, n, ends.get("router")

    case(f"router restart {outage / rate:.1f} s", router_restart)

    def sigkill(rig: Rig) -> tuple[int, int, float | None]:
        def hook(r: Rig, k: int) -> None:
            if k == scans // 3:
                r.correction.kill()  # the stream goes on while it restarts
                r.correction.wait(10)
                r.correction = r.start_correction()
                ends["kill"] = time.monotonic()

        n = stream(rig, scans, rate, hook)
        return n, n, ends.get("kill")

    case("correction SIGKILL", sigkill)
    # A restart that outlasts the publishers' history: what is lost must show as gaps.
    case("SIGKILL, 0.3 s history", sigkill, env={"ERRXFER_HISTORY_S": "0.3"})

    soak = max(args.soak_plots // (100 if args.quick else 1), 10_000)
    with tempfile.TemporaryDirectory() as state:
        rig = Rig(state)
        try:
            rss = [rss_mib(rig.correction.pid)]
            soak_scans = soak // PER_SCAN
            tenth = max(soak_scans // 10, 1)

            def sample(r: Rig, k: int) -> None:
                if k and k % tenth == 0:
                    rss.append(rss_mib(r.correction.pid))

            t = time.monotonic()
            n = stream(rig, soak_scans, 1e9, sample)
            report(f"soak {soak:,} plots", rig, n, n, None, wait_s=120.0)
            rss.append(rss_mib(rig.correction.pid))
            print(
                f"{'':>24}   correction RSS {rss[0]:.1f} MiB at start, {rss[-1]:.1f} MiB at end;"
                f" {soak / (time.monotonic() - t):.0f} plots/s"
            )
            print(f"{'':>24}   RSS at each tenth, MiB: " + " ".join(f"{v:.0f}" for v in rss))
        finally:
            rig.close()


if __name__ == "__main__":
    main()
