"""`errxfer correct`: radar and GPS in, corrected plots out, bias state on a queryable."""

from __future__ import annotations

import threading

from schemas.codec import Refused
from schemas.keys import Parsed
from schemas.messages import BiasState, CorrectedPlot, GpsFix, Message, RadarPlot
from services.bus.inbox import Received
from services.bus.node import Node
from services.bus.service import Service
from services.bus.settings import BusSettings
from services.correction.engine import CorrectionEngine
from services.correction.settings import CorrectionSettings


class CorrectionService(Service):
    """Thin adapter: subscribe -> `CorrectionEngine` -> publish. Loses nothing (`block` inbox)."""

    name = "correction"
    policy = "block"

    def __init__(self, settings: CorrectionSettings, bus: BusSettings, instance: str | None = None):
        super().__init__(bus, settings.inbox_capacity, instance)
        self.settings = settings
        self.engine = CorrectionEngine(settings.engine_config())
        self._lock = threading.Lock()  # the queryable reads the engine from zenoh's thread

    def subscriptions(self) -> list[str]:
        radar = [self.keys.radar(s) for s in self.settings.sensors] or [self.keys.radar()]
        return [*radar, self.keys.gps()]

    def setup(self, node: Node) -> None:
        node.answer(self.keys.state(), self.bias_states)

    def bias_states(self) -> dict[str, BiasState]:
        with self._lock:
            counters = dict(self.node.counters)
            states = {}
            for sensor_id in list(self.engine.sensors):
                state = self.engine.bias_state(sensor_id)
                merged = {**counters, **state.counters}
                states[self.keys.state(sensor_id)] = state.model_copy(update={"counters": merged})
            return states

    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        with self._lock:
            if isinstance(message, RadarPlot):
                if parsed.chunks[0] != message.sensor_id:
                    raise Refused("key_mismatch", f"plot of {message.sensor_id} on {received.key}")
                out = self.engine.on_plot(message, now)
            elif isinstance(message, GpsFix):
                if parsed.chunks[0] != message.target_id:
                    raise Refused("key_mismatch", f"fix of {message.target_id} on {received.key}")
                out = self.engine.on_gps(message, now)
            else:
                raise Refused("unexpected_schema", f"{type(message).__name__} on {received.key}")
        self._publish(out)

    def tick(self, now: float) -> None:
        with self._lock:
            out = self.engine.on_tick(now)
        self._publish(out)

    def _publish(self, plots: list[CorrectedPlot]) -> None:
        for plot in plots:
            self.node.publish(self.keys.corrected(plot.sensor_id), plot)
