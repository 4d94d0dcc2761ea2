"""Faults on 127.0.0.1, one line of figures each: what was sent, delivered, corrected, rejected
(with reasons), lost, announced as lost, and how long the pipeline took to recover.

    python -m bench.reliability            # every case, and a soak of 1,000,000 plots
    python -m bench.reliability --quick    # the same, small
    python -m bench.reliability --quick --only ACL    # the cases whose name holds ACL

The router and the correction service run as processes (`errxfer router`, `errxfer correct`),
so that they can be killed and restarted and their memory read; this process feeds the plots
(labelled, 10 per scan, GPS at every scan, stamped at the wall clock) and watches corrected/**,
rejected/** and missed/**. `sent` counts every sample put (good, bad and attacking); `delivered`
the good plots that came out corrected with any status, `lost` those that never did; `announced`
the losses the correction announced on missed/correction, samples/scans (`unrecovered` and `shed`
samples, `scans_skipped` scans); recovery time is from the fault's end to the next good plot
corrected with status `corrected`; p99 is the latency of the delivered plots. Nothing may be lost
that `announced` does not tell. Rows marked ACL run under the shipped deploy/zenoh/router.json5,
every session with its identity.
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
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.services.bus.inbox import Inbox, Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.geometry import cartesian_to_polar, wrap_angle
from errxfer.services.demo import free_endpoint
from errxfer.services.deploy import files

KEYS = Keys()
ROOT = Path(__file__).resolve().parents[1]
PER_SCAN = 10  # T1 (the reference) and 9 others
ROUTER_CONFIG = ROOT / "deploy" / "zenoh" / "router.json5"
DEPLOYMENT = ROOT / "deploy" / "deployment.toml"
EPOCH = time.time()  # the reference's pass starts here
FLOOD_RATE = 100_000.0  # samples/s of the flood row: 1 KB junk and repeats, 100 MB/s


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


Plot = tuple[str, int, int]  # sensor, scan, plot id


class Watch(Inbox):
    """Everything on corrected/**, rejected/** and missed/**: the corrected plots by identity,
    with arrival times; rejections by reason (with those suppressed); losses announced."""

    def __init__(self) -> None:
        super().__init__(1, "ring")
        self.corrected: dict[Plot, tuple[str, float]] = {}
        self.rejected: Counter[str] = Counter()
        self.announced: Counter[str] = Counter()  # samples (scans for scans_skipped), by cause
        self.lock = threading.Condition()

    def put_many(self, items: Iterable[Received]) -> None:  # (`put` comes here too)
        for item in items:
            doc = json.loads(item.payload)
            with self.lock:
                if "/rejected/" in item.key:
                    self.rejected[doc["reason"]] += 1 + doc.get("suppressed", 0)
                elif "/missed/" in item.key:
                    self.announced[doc["cause"]] += doc["samples"]
                else:
                    self.corrected.setdefault(
                        (doc["sensor_id"], doc["scan"], doc["plot_id"]),
                        (doc["status"], time.monotonic()),
                    )
                self.lock.notify_all()

    def wait(self, plots: set[Plot], timeout_s: float) -> None:
        with self.lock:
            self.lock.wait_for(lambda: plots <= self.corrected.keys(), timeout_s)


class Rig:
    """A router and a correction service as processes, a feed and a watcher here.

    With `acl`, the router loads the shipped deploy/zenoh/router.json5 (only its listen endpoint
    and the credentials file's path written over it), the credentials are generated from
    deploy/deployment.toml as `errxfer deploy-config` makes them, and every session has its
    identity: the feeds `radar-R1` and `gps-T1`, the correction `correction-a`, the watcher
    `remote`."""

    def __init__(self, state_dir: str, env: dict[str, str] | None = None, acl: bool = False):
        self.endpoint = free_endpoint()
        self.acl = acl
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("ERRXFER_")}
        self.env.update(env or {})
        self.state_dir = state_dir
        self.log = Path(state_dir) / "correction.log"  # its stderr, over its restarts
        secrets = Path(state_dir) / "deploy"
        files.write(files.load(DEPLOYMENT), str(DEPLOYMENT), secrets)
        credentials = secrets / "secrets" / "credentials.txt"
        self.passwords = files.read_credentials(credentials)
        self.overrides = Path(state_dir) / "router-overrides.json5"
        self.overrides.write_text(
            json.dumps({"transport/auth/usrpwd/dictionary_file": str(credentials)})
        )
        self.router = self.start_router()
        self.correction = self.start_correction()
        self.feed = Node(self.client("radar-R1"), "reliability").__enter__()
        self.gps = Node(self.client("gps-T1"), "reliability").__enter__()
        self.watcher = Node(self.client("remote"), "reliability").__enter__()
        self.watch = Watch()
        for key_expr in (KEYS.corrected("**"), KEYS.rejected("**"), KEYS.missed("**")):
            self.watcher.subscribe(key_expr, self.watch)
        self.sent: dict[Plot, float] = {}  # the good plots that expect a correction, sent when
        assert self.watcher.wait_alive(KEYS.alive("correction"), 1, 30)
        assert self.feed.wait_subscribed(KEYS.radar("R1"), 30)

    def client(self, user: str) -> BusSettings:
        if not self.acl:
            return BusSettings(mode="client", connect=[self.endpoint])
        return BusSettings(
            mode="client", connect=[self.endpoint], user=user, password=self.passwords[user]
        )

    def spawn(
        self, *args: str, user: str | None = None, log: Path | None = None
    ) -> subprocess.Popen[bytes]:
        env = dict(self.env)
        if user is not None and self.acl:
            env.update(ERRXFER_USER=user, ERRXFER_PASSWORD=self.passwords[user])
        with open(log or os.devnull, "ab") as stderr:
            return subprocess.Popen(
                [sys.executable, "-m", "errxfer", *args],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=stderr,
            )

    def start_router(self) -> subprocess.Popen[bytes]:
        if not self.acl:
            return self.spawn("router", "--listen", self.endpoint)
        return self.spawn(
            "router",
            "--zenoh-config",
            str(ROUTER_CONFIG),
            "--listen",
            self.endpoint,
            "--zenoh-overrides",
            str(self.overrides),
        )

    def start_correction(self) -> subprocess.Popen[bytes]:
        return self.spawn(
            "correct",
            "--connect",
            self.endpoint,
            "--instance",  # correction-a's own liveliness key, R1 its sensor
            "a",
            "--reference",
            "T1",
            "--rho",
            "0.9",
            "--state-dir",
            self.state_dir,
            "--snapshot-interval",
            "0.5",
            user="correction-a",
            log=self.log,
        )

    def close(self) -> None:
        self.feed.close()
        self.gps.close()
        self.watcher.close()
        for p in (self.correction, self.router):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def position(t_s: float) -> np.ndarray:
    """T1's position at t_s: back and forth along one pass at 150 m/s (a plausible speed, and
    no jump where it turns, every 200 s)."""
    k = (t_s - EPOCH) % 400.0
    return np.array([20_000.0 - 150.0 * (k if k < 200.0 else 400.0 - k), 30_000.0])


def plots(scan: int, t_s: float, sensor: str = "R1") -> list[RadarPlot]:
    rng = np.random.default_rng(scan)
    ref = position(t_s)
    out = []
    for i in range(PER_SCAN):
        r, b = cartesian_to_polar(ref + np.array([0.0, 400.0 * i])) + rng.normal(0, [100.0, 0.001])
        b = float(wrap_angle(b))
        out.append(
            RadarPlot(
                sensor_id=sensor,
                scan=scan,
                plot_id=i,
                t_s=t_s,
                target_id=f"T{i + 1}",
                range_m=float(r),
                bearing_rad=float(b),
                sigma_range_m=100.0,
                sigma_bearing_rad=0.001,
            )
        )
    return out


def fix(t_s: float) -> GpsFix:
    x, y = position(t_s)
    return GpsFix(target_id="T1", t_s=t_s, x_m=float(x), y_m=float(y), sigma_m=1.0)


Hook = Callable[[Rig, int], None]


def stream(
    rig: Rig,
    scans: int,
    rate_scans: float,
    hook: Hook | None = None,
    gps: Callable[[int, float], list[GpsFix]] | None = None,
    bad: Callable[[int], list[tuple[str, bytes]]] | None = None,
    sensors: tuple[str, ...] = ("R1",),
) -> int:
    """Publish `scans` scans of each sensor at `rate_scans` scans/s, stamped at the wall clock,
    with T1's fixes (`gps(k, t_s)`, default: its true one), then the `bad` payloads; the plots
    that expect a correction go in `rig.sent`. Returns the samples sent."""
    t0 = time.monotonic()
    sent = 0
    for k in range(scans):
        if hook:
            hook(rig, k)
        t_s = time.time()
        for gps_fix in gps(k, t_s) if gps else [fix(t_s)]:
            rig.gps.publish(KEYS.gps("T1"), gps_fix)
            sent += 1
        for sensor in sensors:
            for p in plots(k, t_s, sensor):
                rig.feed.publish(KEYS.radar(sensor), p)
                if p.plot_id:
                    rig.sent[(sensor, k, p.plot_id)] = time.monotonic()
                sent += 1
        for key, payload in bad(k) if bad else []:
            rig.feed.session.put(key, payload)
            sent += 1
        time.sleep(max(0.0, t0 + (k + 1) / rate_scans - time.monotonic()))
    return sent


def p99_ms(rig: Rig, plots: set[Plot]) -> float:
    with rig.watch.lock:
        got = [rig.watch.corrected[p][1] - rig.sent[p] for p in plots if p in rig.watch.corrected]
    return float(np.percentile(got, 99)) * 1e3 if got else float("nan")


def report(
    name: str, rig: Rig, sent: int, fault_end: float | None, wait_s: float = 10.0, note: str = ""
) -> None:
    """One line: samples sent, good plots delivered (corrected with any status) and corrected,
    lost, losses announced (samples, and scans skipped), recovery time, p99 latency, rejections.
    """
    expected = set(rig.sent)
    rig.watch.wait(expected, wait_s)
    time.sleep(0.5)  # the announcements of the last losses (flushed every 0.25 s)
    with rig.watch.lock:
        got = {p: v for p, v in rig.watch.corrected.items() if p in expected}
        forged = len(rig.watch.corrected) - len(got)
        rejected = dict(rig.watch.rejected)
        announced = dict(rig.watch.announced)
    corrected = sum(1 for s, _ in got.values() if s == "corrected")
    recovery = "-"
    if fault_end is not None:
        after = [t for s, t in got.values() if s == "corrected" and t > fault_end]
        recovery = f"{min(after) - fault_end:.2f} s" if after else "never"
    samples = announced.get("unrecovered", 0) + announced.get("shed", 0)
    told = f"{samples}/{announced.get('scans_skipped', 0)}"
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())) or "-"
    if forged:
        note += f"; {forged} plots not sent as good published"
    lost = len(expected) - len(got)
    print(
        f"{name:>26} | {sent:7d} | {len(got):9d} | {corrected:9d} | {lost:5d} | "
        f"{told:>9} | {recovery:>8} | {p99_ms(rig, set(got)):7.1f} | {reasons}"
        + (f"\n{'':>26}   {note.lstrip('; ')}" if note else ""),
        flush=True,
    )


def flood(endpoint: str, key: str, seconds: float, rate: float, repeat: bytes) -> None:
    """Put 1 KB of junk, and a repeat of a valid plot, on key at `rate` samples/s."""
    junk = [b"{" + bytes([48 + i]) * 1023 for i in range(10)]
    with Node(BusSettings(mode="client", connect=[endpoint]), "flood") as node:
        n, t0 = 0, time.monotonic()
        while time.monotonic() < t0 + seconds:
            for payload in [*junk, repeat]:
                node.session.put(key, payload)
            n += len(junk) + 1
            time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
    print(n, flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--soak-plots", type=int, default=1_000_000)
    parser.add_argument("--only", metavar="TEXT", help="only the cases whose name holds TEXT")
    args = parser.parse_args(argv)
    scans = 60 if args.quick else 500
    rate = 50.0
    print(
        f"errxfer reliability: {scans} scans of {PER_SCAN} plots, {rate:.0f} scans/s, on 127.0.0.1"
    )
    print(
        f"{'case':>26} | {'sent':>7} | {'delivered':>9} | {'corrected':>9} | {'lost':>5} | "
        f"{'announced':>9} | {'recovery':>8} | {'p99 ms':>7} | rejected, by reason"
    )

    def case(
        name: str,
        run: Callable[[Rig], tuple[int, float | None, str]],
        env: dict[str, str] | None = None,
        acl: bool = False,
    ) -> None:
        if args.only is not None and args.only not in name:
            return
        with tempfile.TemporaryDirectory() as state:
            rig = Rig(state, env=env, acl=acl)
            try:
                sent, fault_end, note = run(rig)
                report(name, rig, sent, fault_end, note=note)
            finally:
                rig.close()

    case("clean stream", lambda rig: (stream(rig, scans, rate), None, ""))

    def bad_input(rig: Rig) -> tuple[int, float | None, str]:
        payloads = [
            b"{not json",
            b'{"schema_version": 1}',
            json.dumps({**plots(0, EPOCH)[1].model_dump(), "range_m": -1}).encode(),
            json.dumps({**plots(0, EPOCH)[1].model_dump(), "schema_version": 9}).encode(),
            b"x" * 70_000,
        ]
        bad = [(KEYS.radar("R1"), p) for p in payloads]
        return stream(rig, scans, rate, bad=lambda k: [bad[k % len(bad)]]), None, ""

    case("bad input (1 per scan)", bad_input)

    def duplicates(rig: Rig) -> tuple[int, float | None, str]:
        def bad(k: int) -> list[tuple[str, bytes]]:
            return [(KEYS.radar("R1"), codec.encode(plots(max(k - 3, 0), EPOCH)[2]))]

        return stream(rig, scans, rate, bad=bad), None, ""

    case("duplicates and late", duplicates)

    outage = min(int(rate * 3), scans // 3)  # scans of an outage: 3 s, or a third of a short run
    gap = (scans // 3, scans // 3 + outage)
    ends: dict[str, float] = {}

    def gps_dropout(rig: Rig) -> tuple[int, float | None, str]:
        def hook(r: Rig, k: int) -> None:
            if k == gap[1]:
                ends["gps"] = time.monotonic()

        def gps(k: int, t_s: float) -> list[GpsFix]:
            return [] if gap[0] <= k < gap[1] else [fix(t_s)]

        return stream(rig, scans, rate, hook, gps), ends["gps"], ""

    case(f"GPS dropout {outage / rate:.1f} s", gps_dropout)

    def router_restart(rig: Rig) -> tuple[int, float | None, str]:
        def hook(r: Rig, k: int) -> None:
            if k == scans // 3:
                r.router.kill()
                r.router.wait(10)
            if k == scans // 3 + outage:
                r.router = r.start_router()
                ends["router"] = time.monotonic()

        return stream(rig, scans, rate, hook), ends["router"], ""

    case(f"router restart {outage / rate:.1f} s", router_restart)
    case(f"router restart {outage / rate:.1f} s, ACL", router_restart, acl=True)

    def sigkill(rig: Rig) -> tuple[int, float | None, str]:
        def hook(r: Rig, k: int) -> None:
            if k == scans // 3:
                r.correction.kill()  # the stream goes on while it restarts
                r.correction.wait(10)
                r.correction = r.start_correction()
                ends["kill"] = time.monotonic()

        return stream(rig, scans, rate, hook), ends["kill"], ""

    case("correction SIGKILL", sigkill)
    case("correction SIGKILL, ACL", sigkill, acl=True)
    # A restart that outlasts the publishers' history: what is lost must show as gaps.
    case("SIGKILL, 0.3 s history", sigkill, env={"ERRXFER_HISTORY_S": "0.3"})

    def poisoning(rig: Rig) -> tuple[int, float | None, str]:
        """Schema-valid but implausible input from the sensor's own identity, in one scan, then
        good data: T1's fixes of that scan at the radar site and stamped 9.9e9 s (its true fix
        left out), a plot stamped an hour ago, a plot of scan 10**15."""
        attack = scans // 3

        def gps(k: int, t_s: float) -> list[GpsFix]:
            if k != attack:
                return [fix(t_s)]
            site = GpsFix(target_id="T1", t_s=t_s, x_m=0.0, y_m=0.0, sigma_m=1.0)
            return [site, fix(t_s).model_copy(update={"t_s": 9.9e9})]

        def bad(k: int) -> list[tuple[str, bytes]]:
            if k != attack:
                return []
            now = time.time()
            old = plots(k, now - 3600.0)[1].model_copy(update={"plot_id": 100})
            huge = plots(10**15, now)[1]
            ends["poison"] = time.monotonic()
            return [(KEYS.radar("R1"), codec.encode(old)), (KEYS.radar("R1"), codec.encode(huge))]

        sent = stream(rig, scans, rate, gps=gps, bad=bad)
        rig.watch.wait(set(rig.sent), 10.0)
        after = {p for p in rig.sent if p[1] > attack}
        with rig.watch.lock:
            good = sum(rig.watch.corrected.get(p, ("", 0))[0] == "corrected" for p in after)
        note = f"after the attack's scan: {good} of {len(after)} good plots corrected"
        return sent, ends["poison"], note

    case("poisoning, then good data", poisoning)

    def flooding(rig: Rig) -> tuple[int, float | None, str]:
        """1 KB junk and repeats on radar/R1 (FLOOD_RATE samples/s) from a third of the run, for
        at least a second, while R1 and R2 stream; R2's p99 latency before and during."""
        start = scans // 3
        seconds = max(1.0, (scans - start) / rate)
        flooder: list[subprocess.Popen[str]] = []

        def hook(r: Rig, k: int) -> None:
            if k == start:
                repeat = codec.encode(plots(0, EPOCH, "R1")[1])
                call = (r.endpoint, KEYS.radar("R1"), seconds, FLOOD_RATE, repeat)
                code = f"from bench.reliability import flood; flood(*{call!r})"
                flooder.append(
                    subprocess.Popen(
                        [sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True
                    )
                )
                ends["flood"] = time.monotonic()

        sent = stream(rig, scans, rate, hook, sensors=("R1", "R2"))
        out, _ = flooder[0].communicate(timeout=60)
        rig.watch.wait(set(rig.sent), 10.0)
        r2 = [p for p in rig.sent if p[0] == "R2"]
        calm = p99_ms(rig, {p for p in r2 if p[1] < start})
        flooded = p99_ms(rig, {p for p in r2 if p[1] >= start})
        note = (
            f"R2's p99: {calm:.1f} ms before the flood, {flooded:.1f} ms during it"
            f" ({int(out)} samples on radar/R1); the correction logged"
            f" {rig.log.stat().st_size:,} bytes"
        )
        return sent + int(out), None, note

    case("flood on R1, R2 beside it", flooding)

    soak = max(args.soak_plots // (100 if args.quick else 1), 10_000)
    if args.only is not None and args.only not in "soak":
        return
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
            report(f"soak {soak:,} plots", rig, n, None, wait_s=120.0)
            rss.append(rss_mib(rig.correction.pid))
            print(
                f"{'':>26}   correction RSS {rss[0]:.1f} MiB at start, {rss[-1]:.1f} MiB at end;"
                f" {soak / (time.monotonic() - t):.0f} plots/s"
            )
            print(f"{'':>26}   RSS at each tenth, MiB: " + " ".join(f"{v:.0f}" for v in rss))
        finally:
            rig.close()


if __name__ == "__main__":
    main()
