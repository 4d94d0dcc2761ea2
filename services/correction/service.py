"""`errxfer correct`: radar and GPS in, corrected plots out, bias state on a queryable."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

from errxfer.schemas import codec
from errxfer.schemas.codec import Refused
from errxfer.schemas.keys import Parsed
from errxfer.schemas.messages import (
    BiasState,
    CorrectedPlot,
    CorrectedScan,
    GpsFix,
    Message,
    Quality,
    RadarPlot,
    RadarScan,
)
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.metrics import SensorReading
from errxfer.services.bus.node import Node
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings
from errxfer.services.correction import snapshot
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings

log = logging.getLogger(__name__)
RADAR_ENCODING = codec.encoding(RadarPlot)


class CorrectionService(Service):
    """Thin adapter: subscribe -> `CorrectionEngine` -> publish. A feed that floods sheds its own
    excess (`shed` inbox), never another feed's samples."""

    name = "correction"
    policy = "shed"

    def __init__(self, settings: CorrectionSettings, bus: BusSettings, instance: str | None = None):
        super().__init__(bus, settings.inbox_capacity, instance)
        self.settings = settings
        self.linger_s = settings.batch_linger_s
        self.engine = CorrectionEngine(settings.engine_config())
        self._lock = threading.Lock()  # the queryable reads the engine from zenoh's thread
        self.batched: set[str] = set()  # sensors that send RadarScan: answered with CorrectedScan
        self.snapshot_path = (
            None if settings.state_dir is None else snapshot.path_for(settings.state_dir, instance)
        )
        self._next_snapshot = 0.0
        self._tokens: dict[str, Any] = {}
        self._quality_due: dict[str, Quality] = {}  # each sensor's latest, not yet published
        self._quality_sent: dict[str, tuple[float, bool]] = {}  # when, and with what alarm
        # (sensor, scan, plot) -> receive time of each plot filed and not yet out (its latency)
        self._received: dict[tuple[str, int, int], float] = {}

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
            f" {super().describe()}; publishes {self.keys.corrected()}, answers {self.keys.state()}"
        )

    def sensor_readings(self) -> Mapping[str, SensorReading]:
        with self._lock:
            states = [self.engine.bias_state(s) for s in list(self.engine.sensors)]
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
        with self._lock:
            counters = dict(self.node.counters)
            states = {}
            now = time.time()
            for sensor_id in list(self.engine.sensors):
                state = self.engine.bias_state(sensor_id, now)
                merged = {**counters, **state.counters}
                states[self.keys.state(sensor_id)] = state.model_copy(update={"counters": merged})
            return states

    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        """File one message; `tick`, after the batch, corrects what can be corrected."""
        sender = getattr(message, "sensor_id", None) or getattr(message, "target_id", None)
        if parsed.chunks[0] != sender:
            raise Refused("key_mismatch", f"{type(message).__name__} of {sender} on {received.key}")
        skew = self.settings.max_clock_skew_s
        times = (
            [p.t_s for p in message.plots]
            if isinstance(message, RadarScan)
            else [getattr(message, "t_s", now)]
        )
        if skew is not None and any(abs(t - received.t_recv) > skew for t in times):
            raise Refused(
                "clock_skew",
                f"t_s {times[0]} is more than {skew} s from the receive time {received.t_recv:.3f}",
            )
        with self._lock:
            if isinstance(message, RadarPlot):
                self.engine.take_plot(message, now)
                self._filed([message], received.t_recv)
            elif isinstance(message, RadarScan):
                self.batched.add(message.sensor_id)
                refused = self.engine.take_scan(message, now)
                for plot, exc in refused:
                    self.node.reject(received, exc.reason, f"plot {plot.plot_id}: {exc.detail}")
                ids = {plot.plot_id for plot, _ in refused}
                self._filed([p for p in message.plots if p.plot_id not in ids], received.t_recv)
            elif isinstance(message, GpsFix):
                self.engine.take_gps(message, now)
            else:
                raise Refused("unexpected_schema", f"{type(message).__name__} on {received.key}")

    def _filed(self, plots: list[RadarPlot], t_recv: float) -> None:
        """Remember when plots came in, until they go out (`_publish`) or never will."""
        for p in plots:
            self._received[(p.sensor_id, p.scan, p.plot_id)] = t_recv

    def _forget_received(self, now: float) -> None:
        """A plot goes out within `max_wait_s` of its arrival, a tick later at most; one that
        has not within twice that and a second never will (a reference's own plot, a plot
        refused when its scan was calibrated): forgotten, the oldest first."""
        horizon = now - (2 * self.settings.max_wait_s + 1.0)
        received = self._received
        while received and next(iter(received.values())) < horizon:
            del received[next(iter(received))]

    def tick(self, now: float) -> None:
        with self._lock:
            out = self.engine.on_tick(now)
            fresh = {s for s in self.engine.sensors if not self.engine.stale(s, now)}
            skipped, self.engine.skipped = self.engine.skipped, []
        self._publish(out)
        self._publish_quality(now)
        self._forget_received(now)
        for sensor, first, last in skipped:
            self.node.lost_scans(self.keys.radar(sensor), first, last)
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
        with self._lock:
            out = self.engine.on_tick(float("inf"))
        self._publish(out)
        self._publish_quality(float("inf"))
        self._reject_refused(time.time())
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

    def _reject_refused(self, now: float) -> None:
        """Rejections of the plots the engine refused only when their scan was calibrated (a
        reference at the radar site, a scan that failed): each as it came on its key."""
        with self._lock:
            refused, self.engine.rejected = self.engine.rejected, []
        for plot, exc in refused:
            payload = codec.encode(plot)
            received = Received(self.keys.radar(plot.sensor_id), payload, RADAR_ENCODING, now)
            self.node.reject(received, exc.reason, f"plot {plot.plot_id}: {exc.detail}")

    def _publish(self, plots: list[CorrectedPlot]) -> None:
        """One CorrectedPlot each, or one CorrectedScan per scan (of what this tick corrected)
        to sensors that send scans, and to every sensor with `scan_outputs`."""
        scans: dict[tuple[str, int], list[CorrectedPlot]] = {}
        sent, latency = time.time(), self.metrics.latency
        for plot in plots:
            t_recv = self._received.pop((plot.sensor_id, plot.scan, plot.plot_id), None)
            if t_recv is not None:
                latency.observe(sent - t_recv)
            if self.settings.scan_outputs or plot.sensor_id in self.batched:
                scans.setdefault((plot.sensor_id, plot.scan), []).append(plot)
            else:
                self.node.publish(self.keys.corrected(plot.sensor_id), plot)
        for (sensor, scan), group in scans.items():
            # the plots are validated already (`corrected_plots`), and sensor and scan are theirs
            batch = CorrectedScan.model_construct(sensor_id=sensor, scan=scan, plots=group)
            self.node.publish(self.keys.corrected_scan(sensor), batch)


def _pair(values: tuple[float, float] | None) -> str:
    """A per-channel (range, bearing) pair as typed: one value when both are the same."""
    if values is None:
        return "none"
    return f"{values[0]:g}" if values[0] == values[1] else f"{values[0]:g} {values[1]:g}"
