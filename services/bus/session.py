"""BusSettings -> zenoh.Config -> zenoh.Session."""

from __future__ import annotations

import json
from pathlib import Path

import json5
import zenoh

from services.bus.settings import BusSettings


def file_enables_multicast(path: Path) -> bool:
    """True only when the json5 file itself sets scouting.multicast.enabled to true."""
    data = json5.loads(path.read_text(encoding="utf-8"))
    scouting = data.get("scouting", {}) if isinstance(data, dict) else {}
    multicast = scouting.get("multicast", {}) if isinstance(scouting, dict) else {}
    return isinstance(multicast, dict) and multicast.get("enabled") is True


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """The zenoh configuration for these settings, multicast scouting off unless a file says on."""
    explicit = settings.model_fields_set
    if settings.zenoh_config is not None:
        conf = zenoh.Config.from_file(str(settings.zenoh_config))
        multicast = file_enables_multicast(settings.zenoh_config)
    else:
        conf = zenoh.Config()
        multicast = False
        explicit = explicit | {"mode", "connect", "listen", "connect_timeout_s"}
    if "mode" in explicit:
        conf.insert_json5("mode", json.dumps(settings.mode))
    if "connect" in explicit:
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if "listen" in explicit:
        conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    if "connect_timeout_s" in explicit:
        timeout_ms = (
            -1 if settings.connect_timeout_s < 0 else int(settings.connect_timeout_s * 1000)
        )
        conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5(
            "connect/retry",
            '{"period_init_ms": 100, "period_max_ms": 2000, "period_increase_factor": 2}',
        )
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    return conf


def open_session(settings: BusSettings) -> zenoh.Session:
    return zenoh.open(zenoh_config(settings))
