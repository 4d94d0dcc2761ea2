"""`errxfer correct`: radar and GPS in, corrected plots out, bias state on a queryable."""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Mapping
from typing import Any, Literal

from errxfer.schemas import codec, columns
from errxfer.schemas.codec import Refused
from errxfer.schemas.columns import ARROW_ENCODING, Columns, RadarScanColumns, concat, of_rows
from errxfer.schemas.keys import Parsed
from errxfer.schemas.messages import (
    SCHEMA_VERSION,
    BiasState,
    CorrectedPlot,
    CorrectedScan,
    GpsFix,
    Message,
    Quality,
    RadarPlot,
    RadarScan,
)
from errxfer.services.bus import clock
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.metrics import SensorReading
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.skew import off_clock, skew_detail
from errxfer.services.correction import snapshot
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings

log = logging.getLogger(__name__)
RADAR_ENCODING = codec.encoding(RadarPlot)
CORRECTED_ENCODING = codec.encoding(CorrectedPlot)
CORRECTED_SCAN_ENCODING = codec.encoding(CorrectedScan)
STATE_REUSE = 9.0  # a `state/` answer is reused for this many times what it took to make
ScanForm = Literal["rows", "json", "arrow"]  # how a sensor sends its scans, and gets them back


class CorrectionService(Service):
    """Thin adapter: subscribe -> `CorrectionEngine` -> publish. A feed that floods sheds its own
    excess (`shed` inbox), never another feed's samples."""

    name = "correction"
    policy = "shed"
    row_models = frozenset({RadarPlot})

    def __init__(self, settings: CorrectionSettings, bus: BusSettings, instance: str | None = None):
        super().__init__(bus, settings.inbox_capacity, instance)
        self.settings = settings
        self.linger_s = settings.batch_linger_s
        self.engine = CorrectionEngine(settings.engine_config())
        self._lock = threading.Lock()  # the queryable reads the engine from zenoh's thread
        # sensors that send scans, and in which form: answered with corrected scans in it
        self.scan_form: dict[str, ScanForm] = {}
        self.snapshot_path = (
            None if settings.state_dir is None else snapshot.path_for(settings.state_dir, instance)
        )
        self._next_snapshot = 0.0
        self._tokens: dict[str, Any] = {}
        self._answer: tuple[float, float, dict[str, BiasState]] | None = None  # when, how long
        # it is good for, and the answer (`bias_states`)
        self._quality_due: dict[str, Quality] = {}  # each sensor's latest, not yet published
        self._quality_sent: dict[str, tuple[float, bool]] = {}  # when, and with what alarm
        # (sensor, scan) -> (when its last plot was filed, plot -> receive time) of each plot
        # filed and not yet out (its latency), the scan filed into last at the end
        self._received: dict[tuple[str, int], tuple[float, dict[int, float]]] = {}
        # plots that came one by one, of one scan and form, not filed yet (`_file_plots`), and
        # each one's sample
        self._plots: list[RadarPlot] = []
        self._plots_received: list[Received] = []
        self._plots_run: tuple[str, int, bool, bool] | None = None  # what they share

    def subscriptions(self) -> list[str]:
        owned = self.settings.sensors or ["*"]
        radar = [k for s in owned for k in (self.keys.radar(s), self.keys.radar_scan(s))]
        return [*radar, self.keys.gps()]

    def describe(self) -> str:
        s = self.settings
        correlation = s.correlation
        alpha, rho = correlation.alpha_pair, correlation.rho_pair
        rho_text = f"alpha {_pair(alpha)} /m" if alpha is not None else f"rho {_pair(rho)}"
        return (
            f"sensors {', '.join(s.sensors) or 'all'}, references {', '.join(s.references)},"
            f" gain {s.gain} ({correlation.model}, {rho_text}), calibrator {s.calibrator.kind};"
            f" {super().describe()}; publishes {self.keys.corrected()},"
            f" {self.keys.corrected_scan()}, {self.keys.quality()},"
            f" {self.keys.rejected(self.name)}, {self.keys.missed(self.name)},"
            f" answers {self.keys.state()}"
        )

    def sensor_readings(self) -> Mapping[str, SensorReading]:
        with self._lock:
            states = self._states(None)
        return {s.sensor_id: SensorReading(s.counters, s.samples) for s in states}

    def setup(self, node: Node) -> None:
        if not self.settings.transfers_random_error:
            log.warning(
                "rho = 0: no random-error transfer, bias correction only (one reference cannot"
                " measure rho; set --rho or --alpha only for plot errors known to be correlated)"
            )
        if self.snapshot_path is not None:
            snapshot.load(self.engine, self.snapshot_path)
        node.answer(self.keys.state(), self.bias_states)

    def bias_states(self) -> dict[str, BiasState]:
        """Every sensor's state, by its key: the `state/` queryable's answer. Made again only
        once the last one is older than `STATE_REUSE` times what making it took (on the
        service's clock), so that a flood of queries (any reader may ask) holds the engine's
        lock, which the loop needs, a tenth of the time at most, however many sensors: a few
        ms old with ten sensors, 0.2 s with a thousand. Before, each query made every state
        afresh under the lock: 25 ms for 1,000 sensors, and a reader asking 40 times a second
        held the loop up all the time."""
        with self._lock:
            start = clock.now()
            if self._answer is not None and start - self._answer[0] < self._answer[1]:
                return self._answer[2]
            states = self._states(start)
            counters = {**self.node.counters, **self.engine.counters}
            answer = {
                self.keys.state(state.sensor_id): state.model_copy(
                    update={
                        "counters": {**counters, **state.counters},
                        "last_plot_recv_s": _wall(state.last_plot_recv_s),
                    }
                )
                for state in states
            }
            self._answer = (start, STATE_REUSE * (clock.now() - start), answer)
            return answer

    def _states(self, now: float | None) -> list[BiasState]:
        """Each sensor's `BiasState` (the caller holds the lock). A sensor whose state makes
        none (a number not finite, a bug's) is left out, logged and counted as an
        `internal_error`: the others still answer the query and the metrics."""
        states = []
        for sensor_id in list(self.engine.sensors):
            try:
                states.append(self.engine.bias_state(sensor_id, now))
            except ValueError:  # pydantic's ValidationError
                self.counters["internal_error"] += 1
                log.error("the state of %s makes no BiasState: left out", sensor_id, exc_info=True)
        return states

    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        """File one message; `tick`, after the batch, corrects what can be corrected. A row-wise
        scan goes in as its columns (`handle_columns`); plots come in runs (`handle_rows`)."""
        if isinstance(message, RadarScan):
            batch = of_rows(RadarScanColumns, message.sensor_id, message.scan, message.plots)
            return self._take_scan(batch, parsed, received, now, "rows")
        sender = getattr(message, "sensor_id", None) or getattr(message, "target_id", None)
        self._check_key(sender, type(message).__name__, parsed, received)
        skew = self.settings.max_clock_skew_s
        if skew is not None:
            at = clock.wall(received.t_recv)  # (the senders' clock is a wall clock)
            t_s = getattr(message, "t_s", at)
            if off_clock(t_s, at, skew):
                raise Refused("clock_skew", skew_detail(t_s, skew, at))
        self._file_plots()
        with self._lock:
            if isinstance(message, GpsFix):
                self.engine.take_gps(message, now)
            else:
                raise Refused("unexpected_schema", f"{type(message).__name__} on {received.key}")

    def handle_rows(
        self, messages: list[Message], parsed: Parsed, received: list[Received]
    ) -> None:
        """Plots that came alone, in a row on one key: each with its key and clock checked (a
        plot refused is rejected alone), kept with the plots before it of the same run (what
        they share: sensor, scan, and which optional numbers they give), the run before it
        filed first when it starts another (`_file_plots`)."""
        sender = parsed.chunks[0]
        skew = self.settings.max_clock_skew_s
        plots, came = self._plots, self._plots_received
        # (row_models: plots; a cast is a call a pass)
        taken: list[RadarPlot] = messages  # type: ignore[assignment]
        for plot, item in zip(taken, received, strict=True):
            if plot.sensor_id != sender:
                detail = f"RadarPlot of {plot.sensor_id} on {item.key}"
                self.node.reject(item, "key_mismatch", detail)
                continue
            if skew is not None and off_clock(plot.t_s, at := clock.wall(item.t_recv), skew):
                self.node.reject(item, "clock_skew", skew_detail(plot.t_s, skew, at))
                continue
            run = (sender, plot.scan, plot.elevation_rad is None, plot.altitude_m is None)
            if run != self._plots_run:
                self._file_plots()
                plots, came = self._plots, self._plots_received
                self._plots_run = run
            plots.append(plot)
            came.append(item)

    def _file_plots(self) -> None:
        """File the plots taken one by one since the last call, of one scan, as one batch
        (`engine.take_plots`: as if filed in turn, each at the first's receive time): called
        before anything else is filed, and before the tick. Each refused is rejected as it
        came, alone."""
        plots, came = self._plots, self._plots_received
        if not plots:
            return
        self._plots, self._plots_received = [], []
        try:
            batch = Columns.of_many(RadarScanColumns, plots)
            with self._lock:
                refused = self.engine.take_plots(batch, came[0].t_recv)
        except Refused as exc:  # the sensor's own (too many sensors, another dimension)
            refused = [(row, exc) for row in range(len(plots))]
        except Exception as exc:  # a bug costs these plots, not the service
            for received in came:
                self.node.reject(received, "internal_error", repr(exc), exc_info=True)
            return
        ids, times = [p.plot_id for p in plots], [r.t_recv for r in came]
        if refused:
            for row, why in refused:
                self.node.reject(came[row], why.reason, why.detail)
            out = {row for row, _ in refused}
            ids = [i for row, i in enumerate(ids) if row not in out]
            times = [t for row, t in enumerate(times) if row not in out]
        self._filed(plots[0].sensor_id, plots[0].scan, ids, times)

    def handle_columns(
        self, message: Columns, parsed: Parsed, received: Received, now: float
    ) -> None:
        """A columnar scan, answered in its own encoding (Arrow or JSON)."""
        if message.model is not RadarScanColumns:
            raise Refused("unexpected_schema", f"{message.model.__name__} on {received.key}")
        form: ScanForm = "arrow" if received.encoding == ARROW_ENCODING else "json"
        if message.schema_version == SCHEMA_VERSION:  # rows, some of its plots refused
            form = "rows"
        self._take_scan(message, parsed, received, now, form)

    def _take_scan(
        self, batch: Columns, parsed: Parsed, received: Received, now: float, form: ScanForm
    ) -> None:
        """File a scan's plots; each that is refused (its clock, late, implausible) is
        rejected alone, and the others go on."""
        self._file_plots()
        self._check_key(batch.sensor_id, "a scan", parsed, received)
        skew = self.settings.max_clock_skew_s
        if skew is not None:
            at = clock.wall(received.t_recv)
            off = off_clock(batch.data["t_s"], at, skew)
            if off.any():
                for plot_id, t_s in zip(
                    batch.data["plot_id"][off].tolist(),
                    batch.data["t_s"][off].tolist(),
                    strict=True,
                ):
                    detail = f"plot {plot_id}: {skew_detail(t_s, skew, at)}"
                    self.node.reject(received, "clock_skew", detail)
                batch = batch.select(~off)
        with self._lock:
            refused = self.engine.take_scan(batch, now)
            if len(refused) < len(batch):  # (a scan of which nothing was taken leaves no trace)
                self.scan_form[batch.sensor_id] = form
        for plot_id, exc in refused:
            self.node.reject(received, exc.reason, f"plot {plot_id}: {exc.detail}")
        ids = batch.data["plot_id"].tolist()
        if refused:
            out = {plot_id for plot_id, _ in refused}
            ids = [i for i in ids if i not in out]
        self._filed(batch.sensor_id, batch.scan, ids, [received.t_recv] * len(ids))

    @staticmethod
    def _check_key(sender: str | None, what: str, parsed: Parsed, received: Received) -> None:
        if parsed.chunks[0] != sender:
            raise Refused("key_mismatch", f"{what} of {sender} on {received.key}")

    def _filed(
        self, sensor_id: str, scan: int, plot_ids: Iterable[int], t_recv: Iterable[float]
    ) -> None:
        """Remember when plots came in (each plot's receive time, s), until they go out
        (`_publish`) or never will (`_forget_received`)."""
        key = (sensor_id, scan)
        entry = self._received.pop(key, None)
        times = {} if entry is None else entry[1]
        times.update(zip(plot_ids, t_recv, strict=True))
        if times:
            wait = self.engine.longest_wait_s(sensor_id)
            self._received[key] = (max(times.values()) + 2 * wait + 1.0, times)

    def _forget_received(self, now: float) -> None:
        """A plot goes out at most the engine's `longest_wait_s` after its scan's latest plot,
        a tick later; one that has not within twice that and a second never will (a
        reference's own plot, a plot refused when its scan was calibrated): forgotten with its
        scan, the oldest first. (With `max_wait_s` alone, a 12 s radar's plots that waited
        for the next scan went out unmeasured.)"""
        received = self._received
        while received and next(iter(received.values()))[0] < now:
            del received[next(iter(received))]

    def tick(self, now: float) -> None:
        self._file_plots()
        with self._lock:
            out = self.engine.settle(now)
            fresh = set(self.engine.fresh(now))
            skipped, self.engine.skipped = self.engine.skipped, []
        self._publish(out)
        self._publish_quality(now)
        self._forget_received(now)
        for sensor, first, last in skipped:
            self.node.lost_scans(self._feed_key(sensor), first, last)
        self._reject_refused(now)
        self._sensor_liveliness(fresh)
        if self.snapshot_path is not None and now >= self._next_snapshot:
            self._next_snapshot = now + self.settings.snapshot_interval_s
            with self._lock:
                snapshot.save(self.engine, self.snapshot_path)

    def _sensor_liveliness(self, fresh: set[str]) -> None:
        """alive/sensor/{id} while the sensor sends plots; gone while it is stale."""
        for sensor in fresh - self._tokens.keys():
            self._tokens[sensor] = self.node.token(self.keys.alive("sensor", sensor))
        for sensor in self._tokens.keys() - fresh:
            self.node.drop(self._tokens.pop(sensor))

    def finish(self) -> None:
        """On a graceful stop: every plot still waiting goes out now, then the snapshot."""
        self._file_plots()
        with self._lock:
            out = self.engine.settle(float("inf"))
        self._publish(out)
        self._publish_quality(float("inf"))
        self._reject_refused(clock.now())
        if self.snapshot_path is not None:
            with self._lock:
                snapshot.save(self.engine, self.snapshot_path)

    def _publish_quality(self, now: float) -> None:
        """Each sensor's latest Quality on quality/{sensor}: at most one per `quality_interval_s`
        (the latest one waits), at once when its alarm is raised or cleared."""
        with self._lock:
            fresh, self.engine.qualities = self.engine.qualities, {}
        self._quality_due.update(fresh)
        for sensor, quality in list(self._quality_due.items()):
            sent = self._quality_sent.get(sensor)
            if (
                sent is None
                or quality.alarm != sent[1]
                or now - sent[0] >= self.settings.quality_interval_s
            ):
                self.node.publish(self.keys.quality(sensor), quality)
                self._quality_sent[sensor] = (now, quality.alarm)
                del self._quality_due[sensor]

    def _feed_key(self, sensor: str) -> str:
        """The key a sensor's plots come on: radar_scan/ once it has sent a scan, else radar/."""
        return self.keys.radar_scan(sensor) if sensor in self.scan_form else self.keys.radar(sensor)

    def _reject_refused(self, now: float) -> None:
        """Rejections of the plots the engine refused only when their scan was calibrated (a
        reference at the radar site, a scan that failed): each as it came on its key."""
        with self._lock:
            refused, self.engine.rejected = self.engine.rejected, []
        for plot, exc in refused:
            payload = codec.encode(plot)
            received = Received(self._feed_key(plot.sensor_id), payload, RADAR_ENCODING, now)
            self.node.reject(received, exc.reason, f"plot {plot.plot_id}: {exc.detail}")

    def _publish(self, batches: list[Columns]) -> None:
        """One CorrectedPlot per plot, or one scan per scan (of what this tick corrected) to
        sensors that send scans, in the form they send (row-wise JSON, columnar JSON, Arrow),
        and row-wise to every other sensor with `scan_outputs`."""
        scans: dict[tuple[str, int], list[Columns]] = {}
        sent, received = clock.now(), self._received
        waited: list[float | None] = []  # receive times of the plots going out (None: not kept)
        for batch in batches:
            entry = received.get((batch.sensor_id, batch.scan))
            if entry is not None:
                times = entry[1]
                waited += [times.pop(i, None) for i in batch.data["plot_id"].tolist()]
                if not times:
                    del received[(batch.sensor_id, batch.scan)]
            if self.settings.scan_outputs or batch.sensor_id in self.scan_form:
                scans.setdefault((batch.sensor_id, batch.scan), []).append(batch)
            else:
                key = self.keys.corrected(batch.sensor_id)
                self.node.publish_many(key, batch.row_payloads(), CORRECTED_ENCODING)
        for (sensor, _), parts in scans.items():
            for payload, encoding in _answers(concat(parts), self.scan_form.get(sensor, "rows")):
                self.node.publish_raw(self.keys.corrected_scan(sensor), payload, encoding)
        if waited:
            self.metrics.observe_latency([sent - t for t in waited if t is not None])


def _answers(batch: Columns, form: ScanForm) -> list[tuple[bytes, str]]:
    """A scan's corrections as payloads of its form, each one a subscriber decodes (at most
    `MAX_ROWS` rows and `MAX_BATCH_BYTES`): one, unless the scan is larger (a corrected plot
    takes 2-3 times its plot's bytes, and a scan's plots may come in several messages): then
    its halves, in order, as a scan's parts."""
    if form == "rows":
        payload, encoding = batch.row_wise_payload(), CORRECTED_SCAN_ENCODING
    else:
        payload, encoding = columns.encode(batch, arrow=form == "arrow")
    n = len(batch)
    if n < 2 or (n <= columns.MAX_ROWS and len(payload) <= codec.MAX_BATCH_BYTES):
        return [(payload, encoding)]
    half = slice(0, n // 2), slice(n // 2, n)
    return [a for part in half for a in _answers(batch.select(part), form)]


def _wall(t: float | None) -> float | None:
    """A time of the service's clock as the wall clock's, for a message (`clock.wall`)."""
    return None if t is None else clock.wall(t)


def _pair(values: tuple[float, float] | None) -> str:
    """A per-channel (range, bearing) pair as typed: one value when both are the same."""
    if values is None:
        return "none"
    return f"{values[0]:g}" if values[0] == values[1] else f"{values[0]:g} {values[1]:g}"
