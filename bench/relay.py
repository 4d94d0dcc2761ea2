"""The baseline beside the correction service: decode each plot (or scan: row-wise, columnar JSON
or Arrow), re-encode it in its encoding, publish it on corrected/{sensor} (corrected_scan/), nothing
else, on the same Service loop. `python -m bench.relay --connect EP`."""

from __future__ import annotations

import argparse

from errxfer.schemas import columns
from errxfer.schemas.codec import Refused
from errxfer.schemas.columns import ARROW_ENCODING, Columns
from errxfer.schemas.keys import Parsed
from errxfer.schemas.messages import Message, RadarPlot, RadarScan
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.lifecycle import stop_on_signals
from errxfer.services.bus.service import Service
from errxfer.services.bus.settings import BusSettings


class Relay(Service):
    name = "correction"  # it stands where the correction service stands: same keys, same waits
    policy = "shed"

    def __init__(self, bus: BusSettings, inbox_capacity: int = 100_000) -> None:
        super().__init__(bus, inbox_capacity, "relay")

    def subscriptions(self) -> list[str]:
        return [self.keys.radar(), self.keys.radar_scan()]

    def handle(self, message: Message, parsed: Parsed, received: Received, now: float) -> None:
        if isinstance(message, RadarPlot):
            self.node.publish(self.keys.corrected(message.sensor_id), message)
        elif isinstance(message, RadarScan):
            self.node.publish(self.keys.corrected_scan(message.sensor_id), message)
        else:
            raise Refused("unexpected_schema", type(message).__name__)

    def handle_columns(
        self, message: Columns, parsed: Parsed, received: Received, now: float
    ) -> None:
        """A columnar scan, decoded and encoded again in its own encoding."""
        payload, encoding = columns.encode(message, arrow=received.encoding == ARROW_ENCODING)
        self.node.publish_raw(self.keys.corrected_scan(message.sensor_id), payload, encoding)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    args = parser.parse_args()
    Relay(BusSettings(mode="client", connect=[args.connect])).run(stop_on_signals())


if __name__ == "__main__":
    main()
