"""The key expressions of the bus: this module alone spells them.

    {root}/radar/{sensor_id}                      RadarPlot, one per detection
    {root}/radar_scan/{sensor_id}                 RadarScan, a whole scan in one message
    {root}/gps/{target_id}                        GpsFix
    {root}/truth/{target_id}                      TruthState (simulation only)
    {root}/corrected/{sensor_id}                  CorrectedPlot
    {root}/corrected_scan/{sensor_id}             CorrectedScan (for sensors that send scans)
    {root}/tracks/{sensor_id}/{source}/{target}   TrackState, source `raw` or `corrected`
    {root}/state/{sensor_id}                      queryable: the sensor's BiasState
    {root}/quality/{sensor_id}                    Quality: the leave-one-out accuracy, as it changes
    {root}/rejected/{service}                     Rejection
    {root}/missed/{service}                       Loss: samples or scans lost for good
    {root}/alive/{service}/{instance}             liveliness tokens

Payloads are the schemas' JSON, with encoding `application/json;{SchemaName}`. The viewer's Rerun
entity paths mirror these keys.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from errxfer.schemas.messages import (
    BiasState,
    CorrectedPlot,
    CorrectedScan,
    GpsFix,
    Loss,
    Message,
    Quality,
    RadarPlot,
    RadarScan,
    Rejection,
    TrackState,
    TruthState,
)

ROOT_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")

#: The message each kind of key carries, and how many chunks follow the kind.
SCHEMAS: dict[str, tuple[type[Message], int]] = {
    "radar": (RadarPlot, 1),
    "radar_scan": (RadarScan, 1),
    "gps": (GpsFix, 1),
    "truth": (TruthState, 1),
    "corrected": (CorrectedPlot, 1),
    "corrected_scan": (CorrectedScan, 1),
    "tracks": (TrackState, 3),
    "state": (BiasState, 1),
    "quality": (Quality, 1),
    "rejected": (Rejection, 1),
    "missed": (Loss, 1),
}


@dataclass(frozen=True, slots=True)
class Parsed:
    kind: str
    chunks: tuple[str, ...]


@dataclass(frozen=True)
class Keys:
    """Key expressions under a configurable root; `*` (the default) matches any one chunk."""

    root: str = "errxfer"

    def __post_init__(self) -> None:
        if not ROOT_PATTERN.match(self.root):
            raise ValueError(
                f"root must be chunks of [A-Za-z0-9_.-] joined by '/', got {self.root!r}"
            )

    def radar(self, sensor_id: str = "*") -> str:
        return f"{self.root}/radar/{sensor_id}"

    def radar_scan(self, sensor_id: str = "*") -> str:
        return f"{self.root}/radar_scan/{sensor_id}"

    def corrected_scan(self, sensor_id: str = "*") -> str:
        return f"{self.root}/corrected_scan/{sensor_id}"

    def gps(self, target_id: str = "*") -> str:
        return f"{self.root}/gps/{target_id}"

    def truth(self, target_id: str = "*") -> str:
        return f"{self.root}/truth/{target_id}"

    def corrected(self, sensor_id: str = "*") -> str:
        return f"{self.root}/corrected/{sensor_id}"

    def tracks(self, sensor_id: str = "*", source: str = "*", target_id: str = "*") -> str:
        return f"{self.root}/tracks/{sensor_id}/{source}/{target_id}"

    def state(self, sensor_id: str = "*") -> str:
        return f"{self.root}/state/{sensor_id}"

    def quality(self, sensor_id: str = "*") -> str:
        return f"{self.root}/quality/{sensor_id}"

    def rejected(self, service: str = "*") -> str:
        return f"{self.root}/rejected/{service}"

    def missed(self, service: str = "*") -> str:
        return f"{self.root}/missed/{service}"

    def alive(self, service: str = "*", instance: str = "*") -> str:
        return f"{self.root}/alive/{service}/{instance}"

    def everything(self) -> str:
        return f"{self.root}/**"

    def parse(self, key: str) -> Parsed | None:
        """The kind and chunks of a concrete key under this root, or None if it is not one."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        kind, *chunks = key[len(prefix) :].split("/")
        expected = SCHEMAS.get(kind, (None, -1))[1] if kind != "alive" else 2
        if len(chunks) != expected:
            return None
        return Parsed(kind, tuple(chunks))

    def schema(self, key: str) -> type[Message] | None:
        parsed = self.parse(key)
        return SCHEMAS[parsed.kind][0] if parsed and parsed.kind in SCHEMAS else None


def subject(message: Message) -> tuple[str, ...]:
    """The chunks after the kind of the key a message belongs on: its sensor's id (plots,
    scans, states, Quality), its target's (fixes, truth), its track's (sensor, source, target),
    or its service's (Rejection, Loss). A message on a key that names another is not that
    one's: a feed allowed to put on radar/R1 alone must not speak for R2."""
    if isinstance(message, TrackState):
        return (message.sensor_id, message.source, message.target_id)
    if isinstance(message, GpsFix | TruthState):
        return (message.target_id,)
    if isinstance(message, Rejection | Loss):
        return (message.service,)
    return (getattr(message, "sensor_id", ""),)
