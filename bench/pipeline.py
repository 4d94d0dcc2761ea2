"""Throughput and latency of the correction over zenoh on 127.0.0.1, beside a bare relay.

    python -m bench.pipeline            # the figures of the performance issue (a few minutes)
    python -m bench.pipeline --quick    # the same cases, small (seconds)

Processes: a zenoh router (`errxfer router`), the system under test in its own process
(`errxfer correct`, or `bench/relay.py`: decode, re-encode, publish, no correction), and this
process, which publishes pre-encoded plots (congestion control BLOCK) and timestamps every
corrected plot that arrives. Every scan: the reference's GPS fix at the scan time, then the
reference's plot, then the others, so no plot waits for its reference; a latency figure is the
time from a plot's put to its corrected sample's arrival, both on this process's clock.
Each case prints medians over its runs and the ratio to the relay measured in the same run;
`CPU µs` is the CPU time (user + system) the system under test spent per plot delivered, a
figure that the machine's other load disturbs far less than a rate, and `loop | drain | zenoh`
where it went (`Pipeline.thread_cpu_s`): the service loop's thread, the node's drain threads,
zenoh's own threads. The relay and the correction join the bus with the same settings (the
defaults: advanced publishers and subscribers, recovery on), so the two differ by their own work.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import zenoh

from bench.relay import Relay
from errxfer.schemas import codec, columns
from errxfer.schemas.columns import RadarScanColumns
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot, RadarScan
from errxfer.schemas.scenario import Correlation
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.demo import free_endpoint

KEYS = Keys()
PLOT_ENCODING = codec.encoding(RadarPlot)
RHO = 0.9  # the correction's rho, live (`--rho`) and in-process alike
PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Stream:
    """Pre-encoded messages in publication order; `index[(sensor, scan, plot_id)]` numbers the
    plots that come back corrected (all but the reference's)."""

    messages: list[tuple[str, bytes, str, int]]  # key, payload, encoding, first plot index (-1)
    counts: list[int]  # plots each message carries back (0 for GPS)
    n_out: int
    n_plots: int


FORMS = ("plot", "rows", "json", "arrow")  # a plot per message; a scan: row-wise, columnar, Arrow


def make_stream(scans: int, plots_per_scan: int, sensors: int, form: str) -> Stream:
    """`sensors` radars at the origin, each seeing `plots_per_scan` targets (T1 the reference),
    their plots sent in `form` (FORMS)."""
    rng = np.random.default_rng(0)
    messages: list[tuple[str, bytes, str, int]] = []
    counts: list[int] = []
    out_index = 0
    for k in range(scans):
        t = float(k)
        ref_xy = np.array([20_000.0 - 150 * t, 30_000.0])
        for s in range(sensors):
            sensor = f"R{s + 1}"
            if s == 0:
                fix = GpsFix(target_id="T1", t_s=t, x_m=ref_xy[0], y_m=ref_xy[1], sigma_m=1.0)
                messages.append((KEYS.gps("T1"), codec.encode(fix), codec.encoding(GpsFix), -1))
                counts.append(0)
            plots = []
            for i in range(plots_per_scan):
                xy = ref_xy + np.array([0.0, 500.0 * i])
                r, b = cartesian_to_polar(xy) + rng.normal(0, [100.0, 0.001])
                plots.append(
                    RadarPlot(
                        sensor_id=sensor,
                        scan=k,
                        plot_id=i,
                        t_s=t,
                        target_id=f"T{i + 1}",
                        range_m=float(r),
                        bearing_rad=float(b),
                        sigma_range_m=100.0,
                        sigma_bearing_rad=0.001,
                    )
                )
            if form == "plot":
                for i, p in enumerate(plots):
                    first = out_index + i - 1 if i else -1
                    messages.append((KEYS.radar(sensor), codec.encode(p), PLOT_ENCODING, first))
                    counts.append(1 if i else 0)
                out_index += plots_per_scan - 1
                continue
            if form == "rows":
                scan = RadarScan(sensor_id=sensor, scan=k, plots=plots)
                payload, encoding = codec.encode(scan), codec.encoding(RadarScan)
            else:
                batch = columns.of_rows(RadarScanColumns, sensor, k, plots)
                payload, encoding = columns.encode(batch, arrow=form == "arrow")
            messages.append((KEYS.radar_scan(sensor), payload, encoding, out_index))
            counts.append(plots_per_scan - 1)
            out_index += plots_per_scan - 1
    n_plots = scans * plots_per_scan * sensors
    return Stream(messages, counts, out_index, n_plots)


class Sink:
    """Arrival times of corrected plots (and of relayed plots: the relay returns the reference's
    too, which are not counted), on this process's perf_counter. A sample's plots are marked
    as one array (`_arrived`), so that the sink keeps up with the relay's scans of hundreds of
    plots."""

    def __init__(self, session: zenoh.Session, n: int, plots_per_scan: int, sensors: int) -> None:
        self.arrived = np.full(n, np.nan)
        self.count = 0
        self.pps, self.sensors = plots_per_scan, sensors
        self.done = threading.Event()
        self.last = time.perf_counter()
        self.subs = [
            session.declare_subscriber(KEYS.corrected(), self._on),
            session.declare_subscriber(KEYS.corrected_scan(), self._on),
        ]

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        payload, encoding = sample.payload.to_bytes(), str(sample.encoding)
        if encoding == columns.ARROW_ENCODING:  # (the relay's are RadarScanColumns)
            batch = pa.ipc.open_stream(payload).read_next_batch()
            meta = batch.schema.metadata
            sensor, scan = meta[b"sensor_id"].decode(), int(meta[b"scan"])
            ids = batch.column("plot_id").to_numpy()
        elif encoding.endswith("Columns"):
            doc = json.loads(payload)
            sensor, scan, ids = doc["sensor_id"], doc["scan"], np.asarray(doc["plot_id"])
        else:
            doc = json.loads(payload)
            plots = doc.get("plots", [doc])
            if not plots:
                return
            sensor, scan = plots[0]["sensor_id"], plots[0]["scan"]
            ids = [p["plot_id"] for p in plots]
        self._arrived(sensor, scan, ids, now)
        self.last = now
        if self.count >= len(self.arrived):
            self.done.set()

    def _arrived(
        self, sensor: str, scan: int, plot_ids: list[int] | np.ndarray, now: float
    ) -> None:
        """Mark the plots of one scan (but the reference's, plot 0) that arrived first now: plot
        i of sensor R{s + 1}'s scan k is number (k * sensors + s) * (plots_per_scan - 1) + i - 1
        (`make_stream`'s numbering). A scan's as one array; a plot alone (the per-plot wire,
        tens of thousands a second) without numpy's cost per call, several µs."""
        s = int(sensor[1:]) - 1
        first = (scan * self.sensors + s) * (self.pps - 1) - 1
        arrived = self.arrived
        if len(plot_ids) == 1:
            plot_id = int(plot_ids[0])
            if plot_id and arrived[first + plot_id] != arrived[first + plot_id]:  # NaN: not yet
                arrived[first + plot_id] = now
                self.count += 1
            return
        ids = np.asarray(plot_ids)
        index = first + ids[ids != 0]
        new = index[np.isnan(arrived[index])]
        arrived[new] = now
        self.count += new.size  # (a message holds each of its plots once)

    def wait(self, idle_s: float = 5.0) -> None:
        while not self.done.wait(0.2):
            if time.perf_counter() - self.last > idle_s:
                return


class Pipeline:
    """A router and one or more systems under test, each in its own process."""

    def __init__(
        self,
        kind: str,
        instances: list[list[str]],
        env_extra: dict[str, str] | None = None,
        profile: Path | None = None,
    ) -> None:
        """`profile`: the (single) system under test runs under `profiled`, its main thread's
        profile written there when it stops."""
        self.endpoint = free_endpoint()
        env = {k: v for k, v in os.environ.items() if not k.startswith("ERRXFER_")}
        env.update(env_extra or {})
        self.procs = [self._spawn(["-m", "errxfer", "router", "--listen", self.endpoint], env)]
        for sensors in instances:
            if kind == "relay":
                args = ["-m", "bench.relay", "--connect", self.endpoint]
            else:
                args = [
                    "-m",
                    "errxfer",
                    "correct",
                    "--connect",
                    self.endpoint,
                    "--reference",
                    "T1",
                    "--rho",
                    str(RHO),
                    "--max-clock-skew",
                    "off",  # a stream made in advance, replayed at the rate of the case
                ]
                args += [a for s in sensors for a in ("--sensor", s)]
            if profile is not None:
                args = ["-m", "bench.pipeline", "--profiled", str(profile), "--", *args]
            self.procs.append(self._spawn(args, env))
        self.bus = BusSettings(mode="client", connect=[self.endpoint])
        self.n_instances = len(instances)

    @staticmethod
    def _spawn(args: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [PY, *args], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )

    def cpu_s(self) -> float:
        """CPU time (user + system) used so far by the systems under test, not the router."""
        return sum(_cpu_s(Path(f"/proc/{p.pid}/stat")) for p in self.procs[1:])

    def thread_cpu_s(self) -> dict[str, float]:
        """The same by thread, in THREADS: `loop`, the process's main thread (the service
        loop's); `drain`, its other Python threads (a thread started by Python keeps its
        parent's name: the node's drain threads, one per subscription); `zenoh`, the threads
        that zenoh's runtime names (rx, tx, app, net: the links, the timers). A thread gone
        before the second reading takes its time with it (none do in a case)."""
        spent = dict.fromkeys(THREADS, 0.0)
        for p in self.procs[1:]:
            main = Path(f"/proc/{p.pid}/comm").read_text()
            for task in Path(f"/proc/{p.pid}/task").iterdir():
                try:
                    comm, cpu = (task / "comm").read_text(), _cpu_s(task / "stat")
                except OSError:  # gone meanwhile
                    continue
                role = "loop" if task.name == str(p.pid) else "drain" if comm == main else "zenoh"
                spent[role] += cpu
        return spent

    def close(self) -> None:
        for p in reversed(self.procs):
            p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


THREADS = ("loop", "drain", "zenoh")  # `Pipeline.thread_cpu_s`


def _cpu_s(stat: Path) -> float:
    """utime + stime of a /proc stat file (a process's or a thread's), s."""
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_case(
    kind: str,
    stream: Stream,
    plots_per_scan: int,
    sensors: int,
    rate: float | None,
    instances: list[list[str]] | None = None,
    env_extra: dict[str, str] | None = None,
    profile: Path | None = None,
) -> dict[str, float]:
    """Publish the stream (as fast as BLOCK allows, or at `rate` plots/s) and measure."""
    pipe = Pipeline(kind, instances or [[]], env_extra, profile)
    try:
        with Node(pipe.bus, "bench") as node:
            assert node.wait_alive(KEYS.alive("correction"), pipe.n_instances, 30.0), (
                "no system under test"
            )
            sink = Sink(node.session, stream.n_out, plots_per_scan, sensors)
            assert node.wait_subscribed(KEYS.corrected("R1"), 30.0)  # the sink, at the router
            for sensor in {f"R{s + 1}" for s in range(sensors)}:
                for key in (KEYS.radar(sensor), KEYS.radar_scan(sensor)):
                    assert node.wait_subscribed(key, 30.0)
            publishers: dict[str, zenoh.Publisher] = {}
            sent = np.full(stream.n_out, np.nan)
            cpu0, threads0 = pipe.cpu_s(), pipe.thread_cpu_s()
            t0 = time.perf_counter()
            n_sent = 0
            for (key, payload, encoding, first), count in zip(
                stream.messages, stream.counts, strict=True
            ):
                if rate is not None and count:
                    due = t0 + n_sent / rate
                    while (wait := due - time.perf_counter()) > 0:
                        time.sleep(min(wait, 0.002))
                pub = publishers.get(key)
                if pub is None:
                    pub = publishers[key] = node.session.declare_publisher(
                        key,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        encoding=zenoh.Encoding(encoding),
                    )
                pub.put(payload)
                if count:
                    sent[first : first + count] = time.perf_counter()
                    n_sent += count
            t_sent = time.perf_counter() - t0
            sink.wait()
            cpu, threads = pipe.cpu_s() - cpu0, pipe.thread_cpu_s()
            latency = (sink.arrived - sent) * 1e3
            ok = ~np.isnan(latency)
            t_all = np.nanmax(sink.arrived) - t0
            delivered = max(int(ok.sum()), 1)
            return {
                "sent_per_s": n_sent / t_sent,
                "out_per_s": int(ok.sum()) / t_all,
                "lost": int((~ok).sum()),
                "p50_ms": float(np.percentile(latency[ok], 50)),
                "p99_ms": float(np.percentile(latency[ok], 99)),
                "max_ms": float(latency[ok].max()),
                "cpu_us": cpu / delivered * 1e6,
                **{f"{t}_us": (threads[t] - threads0[t]) / delivered * 1e6 for t in THREADS},
            }
    finally:
        pipe.close()


def median_of(results: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in results) for k in results[0]}


def show(title: str, rows: dict[str, dict[str, float]], base: str = "relay") -> None:
    print(f"\n{title}")
    heads = ("sent/s", "out/s", "lost", "p50 ms", "p99 ms", "max ms", "CPU µs")
    widths = (9, 9, 5, 7, 7, 7, 6)
    print(
        f"{'':>22} | "
        + " | ".join(f"{h:>{w}}" for h, w in zip(heads, widths, strict=True))
        + " = loop | drain | zenoh"
    )
    for name, r in rows.items():
        ratio = (
            f"  ({r['out_per_s'] / rows[base]['out_per_s']:.2f} x {base},"
            f" CPU {r['cpu_us'] / rows[base]['cpu_us']:.2f} x)"
            if base in rows and name != base
            else ""
        )
        print(
            f"{name:>22} | {r['sent_per_s']:9.0f} | {r['out_per_s']:9.0f} | {r['lost']:5.0f} | "
            f"{r['p50_ms']:7.2f} | {r['p99_ms']:7.2f} | {r['max_ms']:7.1f} | "
            f"{r['cpu_us']:6.1f} = {r['loop_us']:4.1f} | {r['drain_us']:5.1f} |"
            f" {r['zenoh_us']:5.1f}{ratio}"
        )


def in_process(plots_per_scan: int, form: str, scans: int, gain: str = "paper") -> dict[str, float]:
    """CPU µs per scan through decode (`columns.decode_sample`, as the service loop), the engine
    (file, settle) and encode (the service's output for the form), in this process (CPU time:
    what the machine's other load disturbs least), with the random-error `gain`. A scan per
    message (a plot per message: `in_service`)."""
    stream = make_stream(scans, plots_per_scan, 1, form)
    settings = CorrectionSettings(
        references=["T1"], correlation=Correlation(rho=RHO), max_clock_skew_s=None, gain=gain
    )
    engine = CorrectionEngine(settings.engine_config())
    spent = {"decode": 0.0, "engine": 0.0, "encode": 0.0}
    for n, (key, payload, encoding, _) in enumerate(stream.messages):
        t0 = time.process_time()
        message = columns.decode_sample(KEYS.schema(key), payload, encoding)  # type: ignore[arg-type]
        t1 = time.process_time()
        if isinstance(message, GpsFix):
            engine.take_gps(message, 0.0)
        else:
            assert isinstance(message, RadarScan | columns.Columns)
            engine.take_scan(message, 0.0)
        out = engine.settle(0.0)
        t2 = time.process_time()
        for batch in out:
            if form == "rows":
                batch.row_wise_payload()
            else:
                columns.encode(batch, arrow=form == "arrow")
        t3 = time.process_time()
        if n >= 6:  # a radar's first 3 scans (and their fixes) warm it up
            for phase, dt in zip(spent, (t1 - t0, t2 - t1, t3 - t2), strict=True):
                spent[phase] += dt
    timed = scans - 3
    return {k: v / timed * 1e6 for k, v in spent.items()}


def in_service(kind: str, plots_per_scan: int, scans: int, batch: int) -> float:
    """CPU µs per plot out of one plot per message the way a service takes them, the correction
    (`kind`) or the relay beside it: its own pass (`Service.serve`: each sample decoded and
    handled; for the correction the plots of a pass filed a run of one scan at a time, then one
    tick: settle, the corrected plots' payloads, their puts), over `batch` samples a pass (what
    the loop finds queued: 1 at a trickle, `batch_max` under a backlog), on a real node (peer,
    127.0.0.1), its puts heard by a subscriber in a second session (as live: a put that no
    one hears costs less), with the settings of the live case (rho; the relay is not given
    the GPS fixes, which it does not subscribe to). CPU time of the calling thread: the
    figure to hold against the live case's `loop` column (what the live loop spends beyond
    its pass is the bus's: waiting for samples, the hand-over between threads)."""
    stream = make_stream(scans, plots_per_scan, 1, "plot")
    endpoint = free_endpoint()
    bus = BusSettings(mode="peer", listen=[endpoint], connect=[])
    settings = CorrectionSettings(
        references=["T1"], correlation=Correlation(rho=RHO), max_clock_skew_s=None
    )
    service = CorrectionService(settings, bus, "bench") if kind == "correction" else Relay(bus)
    fixes = kind == "correction"  # (the relay does not subscribe to GPS)
    t0 = time.time()
    items = [
        Received(key, payload, encoding, t0 + n * 1e-5)
        for n, (key, payload, encoding, _) in enumerate(stream.messages)
        if fixes or KEYS.schema(key) is not GpsFix
    ]
    warm = 3 * (plots_per_scan + fixes)  # a radar's first 3 scans (and their fixes)
    hearer = BusSettings(mode="peer", connect=[endpoint])
    with service.opened() as node, Node(hearer, "bench") as other:
        # zenoh keeps the last sample only, on its own thread: no Python per sample here
        sub = other.session.declare_subscriber(KEYS.corrected(), zenoh.handlers.RingChannel(1))
        assert node.wait_subscribed(KEYS.corrected("R1"), 30.0)
        service.serve(items[:warm])
        cpu = time.thread_time()
        for i in range(warm, len(items), batch):
            service.serve(items[i : i + batch])
        cpu = time.thread_time() - cpu
        sub.undeclare()
    return cpu / ((scans - 3) * (plots_per_scan - 1)) * 1e6


def show_in_process(sizes: tuple[int, ...], scans: int) -> None:
    """Each scan form at each size with the default gain, and Arrow at the largest with `mmse`
    (the kriging's solve, once per scan and channel); then a plot per message through the
    service's pass, at several samples a pass."""
    print("\nin-process, CPU µs per scan (decode | engine | encode = total; µs per plot)")
    runs = [(form, size, "paper") for form in FORMS[1:] for size in sizes]
    for form, size, gain in [*runs, ("arrow", sizes[-1], "mmse")]:
        r = in_process(size, form, max(scans, 8) if size <= 50 else max(scans // 5, 8), gain)
        total = sum(r.values())
        name = form if gain == "paper" else f"{form} {gain}"
        print(
            f"{name:>10} {size:4d} plots | {r['decode']:8.1f} | {r['engine']:8.1f} |"
            f" {r['encode']:8.1f} = {total:8.1f}; {total / size:6.2f}"
        )
    print("\na plot per message, the service's own pass (`Service.serve`), CPU µs per plot out")
    for batch in PASS_SIZES:
        cpu = {k: in_service(k, 50, max(scans, 8), batch) for k in ("relay", "correction")}
        print(
            f"{batch:4d} samples a pass | relay {cpu['relay']:6.1f} | correction"
            f" {cpu['correction']:6.1f} ({cpu['correction'] / cpu['relay']:.2f} x)"
        )


PASS_SIZES = (1, 4, 16, 64, Service.batch_max)  # samples a pass of the loop: a trickle to a backlog


# the steps of one plot's way through the live service (item 1 of the performance issue), as
# (label, the file, the function) in its profile: the loop's main thread, CPU time
STEPS = (
    ("loop, all", "bus/service.py", "run"),
    ("  inbox get_many", "bus/inbox.py", "get_many"),
    ("  take", "bus/service.py", "take"),
    ("    decode", "schemas/columns.py", "decode_sample"),
    ("    handle (relay)", "bench/relay.py", "handle"),
    ("    handle", "correction/service.py", "handle"),
    ("  take_rows (plots in a row on a key)", "bus/service.py", "take_rows"),
    ("    decode_many", "schemas/codec.py", "decode_many"),
    ("    handle_rows", "correction/service.py", "handle_rows"),
    ("  file plots", "correction/service.py", "_file_plots"),
    ("    of_rows", "schemas/columns.py", "of_rows"),
    ("    Columns.of_many", "schemas/columns.py", "of_many"),
    ("    engine take_plots", "correction/engine.py", "take_plots"),
    ("    _filed", "correction/service.py", "_filed"),
    ("  tick", "correction/service.py", "tick"),
    ("    engine settle", "correction/engine.py", "settle"),
    ("    _publish", "correction/service.py", "_publish"),
    ("      latency observe", "prometheus_client/metrics.py", "observe"),
    ("      row payloads", "schemas/columns.py", "row_payloads"),
    ("  node publish (relay)", "bus/node.py", "publish"),
    ("  node publish_raw", "bus/node.py", "publish_raw"),
    ("  node publish_many", "bus/node.py", "publish_many"),
    ("    zenoh put", "~", "<method 'put' of 'builtins.Publisher' objects>"),
    ("    zenoh put", "~", "<method 'put' of 'builtins.AdvancedPublisher' objects>"),
    ("  node flush", "bus/node.py", "flush"),
)


def profiled(out: str, argv: list[str]) -> None:
    """`python -m MODULE ARGS` (argv) under cProfile on the calling thread's CPU clock (the
    service loop's: zenoh's and the drain's threads are not in it), its stats written to `out`
    when the module returns (a service stops on SIGTERM)."""
    import cProfile
    import runpy

    assert argv[0] == "-m", argv
    sys.argv = [argv[1], *argv[2:]]
    profile = cProfile.Profile(time.thread_time)
    profile.enable()
    try:
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
    except SystemExit:
        pass
    finally:
        profile.disable()
        profile.dump_stats(out)


def step_costs(path: Path, plots: int) -> dict[str, float]:
    """CPU µs per plot delivered of each of STEPS in a profile (cumulative: a step includes
    the steps under it)."""
    import pstats

    stats: dict[tuple[str, int, str], tuple[int, int, float, float, object]]
    stats = pstats.Stats(str(path)).stats  # type: ignore[attr-defined]
    costs: dict[str, float] = {}
    for label, file, function in STEPS:
        ct = sum(v[3] for (f, _, fn), v in stats.items() if fn == function and f.endswith(file))
        if ct:
            costs[label] = costs.get(label, 0.0) + ct / plots * 1e6
    return costs


def show_steps(n_scans: int, pps: int, where: Path) -> None:
    """One plot per message as fast as BLOCK allows, each system under test profiled; CPU µs
    per plot of each step (`STEPS`), the profiler's own cost in them."""
    where.mkdir(parents=True, exist_ok=True)
    costs = {}
    for kind in ("relay", "correction"):
        out = where / f"{kind}.prof"
        r = run_case(kind, make_stream(n_scans, pps, 1, "plot"), pps, 1, None, profile=out)
        for _ in range(100):  # written as the process stops (Pipeline.close waits for it)
            if out.exists():
                break
            time.sleep(0.1)
        costs[kind] = step_costs(out, n_scans * (pps - 1))
        print(f"  {kind}: {r['out_per_s']:.0f} plots/s under the profiler, profile {out}")
    print("\nsteps of one plot per message, CPU µs per plot under cProfile (main thread)")
    print(f"{'step':>26} | {'relay':>8} | {'correction':>10}")
    for label in dict.fromkeys(label for label, _, _ in STEPS):
        relay, corr = costs["relay"].get(label), costs["correction"].get(label)
        if relay is None and corr is None:
            continue
        cells = [f"{x:8.1f}" if x is not None else f"{'-':>8}" for x in (relay, corr)]
        print(f"{label:<26} | {cells[0]} | {cells[1]:>10}")


BATCH_CASES = {"batch": "rows", "batch-json": "json", "batch-arrow": "arrow"}
# the performance issue's goals per case: least rate ratio, most CPU ratio, least plots/s
GOALS: dict[str, tuple[float | None, float | None, float | None]] = {
    "throughput": (0.8, 1.25, None),
    "batch-json": (0.5, None, None),
    "batch-arrow": (None, 2.0, 250_000.0),
}


def judge(case: str, rows: dict[str, dict[str, float]]) -> None:
    """Print the case's goals, each met or missed by how much."""
    if case not in GOALS:
        return
    least_ratio, most_cpu, least_rate = GOALS[case]
    r, base = rows["correction"], rows["relay"]
    verdicts = []
    if least_ratio is not None:
        ratio = r["out_per_s"] / base["out_per_s"]
        verdicts.append(_verdict(f">= {least_ratio} x relay", ratio, ratio - least_ratio))
    if most_cpu is not None:
        cpu = r["cpu_us"] / base["cpu_us"]
        verdicts.append(_verdict(f"CPU <= {most_cpu} x relay", cpu, most_cpu - cpu))
    if least_rate is not None:
        rate = r["out_per_s"]
        verdicts.append(_verdict(f">= {least_rate:,.0f} plots/s", rate, rate - least_rate))
    print("  goals: " + "; ".join(verdicts))


def _verdict(goal: str, got: float, margin: float) -> str:
    def text(x: float) -> str:
        return f"{x:,.0f}" if abs(x) >= 1000 else f"{x:.2f}"

    return f"{goal}: {text(got)} ({'met' if margin >= 0 else f'missed by {text(-margin)}'})"


CASES = [
    "in-process",
    "throughput",
    *BATCH_CASES,
    "steady",
    "burst",
    "burst-scan-out",
    "burst-batch",
    "scale-out",
]


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--profiled"]:  # a system under test, profiled (`Pipeline`)
        return profiled(argv[1], argv[3:])
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument("--runs", type=int, default=3, help="runs per throughput case (median)")
    parser.add_argument("--plots-per-scan", type=int, default=50)
    parser.add_argument("--steady-s", type=float, default=15.0, help="seconds at 2,000 plots/s")
    parser.add_argument("--burst-s", type=float, default=60.0, help="seconds at 20,000 plots/s")
    parser.add_argument(
        "--only",
        action="append",
        choices=CASES,
        help="run only these cases (repeatable; default all)",
    )
    parser.add_argument(
        "--profile",
        type=Path,
        metavar="DIR",
        help="also profile one run of each system under test, one plot per message, and print"
        " the CPU µs per plot of each step (profiles written to DIR)",
    )
    args = parser.parse_args(argv)
    cases = set(args.only or CASES)
    pps = args.plots_per_scan
    scale = 0.05 if args.quick else 1.0
    runs = 1 if args.quick else args.runs
    print(
        f"errxfer pipeline benchmark: {os.cpu_count()} cores, {pps} plots/scan, medians of {runs}"
    )

    if "in-process" in cases:
        show_in_process((10, 50, 500), max(8, int(400 * scale)))
    n_scans = max(4, int(800 * scale))  # 40,000 plots at full size
    if args.profile is not None:
        show_steps(n_scans, pps, args.profile)
    titles = {
        "rows": "row-wise JSON (RadarScan -> CorrectedScan)",
        "json": "columnar JSON (RadarScanColumns -> CorrectedScanColumns)",
        "arrow": "Arrow IPC (RadarScanColumns -> CorrectedScanColumns)",
    }
    for case, form, title in (
        (
            "throughput",
            "plot",
            f"throughput, one plot per message, {n_scans * pps} plots as fast as BLOCK allows",
        ),
        *((c, f, f"throughput, one scan per message, {titles[f]}") for c, f in BATCH_CASES.items()),
    ):
        if case not in cases:
            continue
        rows: dict[str, list[dict[str, float]]] = {"relay": [], "correction": []}
        for _ in range(runs):
            for kind in ("relay", "correction"):
                stream = make_stream(n_scans * (4 if form == "arrow" else 1), pps, 1, form)
                rows[kind].append(run_case(kind, stream, pps, 1, None))
        medians = {k: median_of(v) for k, v in rows.items()}
        show(title, medians)
        judge(case, medians)

    scan_out = {"ERRXFER_CORRECT_SCAN_OUTPUTS": "true"}
    for rate, seconds, label, form, env in (
        (2_000.0, args.steady_s, "steady", "plot", None),
        (20_000.0, args.burst_s, "burst", "plot", None),
        (20_000.0, args.burst_s, "burst-scan-out", "plot", scan_out),
        (20_000.0, args.burst_s, "burst-batch", "rows", None),
    ):
        if label not in cases:
            continue
        scans = max(4, int(rate * seconds * scale / pps))
        lat = {
            kind: run_case(kind, make_stream(scans, pps, 1, form), pps, 1, rate, None, env)
            for kind in ("relay", "correction")
        }
        form = {
            "burst-batch": "one scan per message",
            "burst-scan-out": "plots in, the correction's scan_outputs out",
        }.get(label, "one plot per message")
        show(
            f"latency, {label}: {rate:.0f} plots/s for {scans * pps / rate:.0f} s, {form}",
            lat,
        )
        if label == "steady":
            added = lat["correction"]["p99_ms"] - lat["relay"]["p99_ms"]
            lost = lat["correction"]["lost"]
            print(f"  goals: {_verdict('p99 added <= 2 ms', added, 2.0 - added)}; lost {lost:.0f}")

    if "scale-out" not in cases:
        return
    two = max(4, int(400 * scale))
    scale_rows = {
        "correction x1": median_of(
            [
                run_case(
                    "correction", make_stream(two, pps, 2, "plot"), pps, 2, None, [["R1", "R2"]]
                )
                for _ in range(runs)
            ]
        ),
        "correction x2": median_of(
            [
                run_case(
                    "correction", make_stream(two, pps, 2, "plot"), pps, 2, None, [["R1"], ["R2"]]
                )
                for _ in range(runs)
            ]
        ),
    }
    show(
        f"scale-out: two radars, {2 * two * pps} plots, one instance or two on disjoint sensors",
        scale_rows,
        base="correction x1",
    )


if __name__ == "__main__":
    main()
