"""The logging of every command, configured once in `main`: text lines or one JSON object per
line (`--log-format`, ERRXFER_LOG_FORMAT), on stderr.

Each long-running service's start-up line goes to the `errxfer.startup` logger at INFO: it is a
fact, not a warning, so it is not logged at WARNING, and it goes through logging, not a print, so
that it takes the chosen format (a JSON line among JSON lines). It shows under the default level
(WARNING) and under INFO or DEBUG, and is silenced with the rest by ERROR or CRITICAL.

Zenoh's own log follows RUST_LOG (`error` unless set), written by zenoh itself, in its own format,
on stdout (`services.bus.session`).
"""

from __future__ import annotations

import argparse
import json
import logging
from datetime import UTC, datetime
from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from errxfer.services.bus.settings import StrictSettings
from errxfer.services.cli.options import given, setting

TEXT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
STARTUP = "errxfer.startup"
#: A record's own attributes; any other is an extra field (`reason`, `key`, `service`).
RECORD = frozenset(vars(logging.makeLogRecord({}))) | {"message", "asctime"}


class LogSettings(StrictSettings):
    """How the commands log."""

    model_config = SettingsConfigDict(env_prefix="ERRXFER_LOG_", extra="forbid", frozen=True)

    format: Literal["text", "json"] = Field(
        default="text",
        description="log lines as text, or as one JSON object each (time, level, logger,"
        " message, and a record's extra fields such as a rejection's reason)",
    )


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time (ISO 8601, UTC), level, logger, message, the record's
    extra fields, `exc` (the traceback) and `stack` when it carries them."""

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, object] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        line.update((k, v) for k, v in vars(record).items() if k not in RECORD)
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        if record.stack_info:
            line["stack"] = self.formatStack(record.stack_info)
        return json.dumps(line, default=str)


def add_log_format_argument(parser: argparse.ArgumentParser) -> None:
    setting(
        parser,
        LogSettings,
        "format",
        "--log-format",
        choices=["text", "json"],
        help="log lines as text or as JSON objects",
    )


def log_settings(args: argparse.Namespace) -> LogSettings:
    return LogSettings(**given(args, LogSettings))


def configure_logging(level: str, settings: LogSettings) -> None:
    """The root logger at `level`, one stderr handler in the chosen format; the start-up line
    at INFO unless the level is above WARNING."""
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter() if settings.format == "json" else logging.Formatter(TEXT))
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)
    root = logging.getLogger().level
    logging.getLogger(STARTUP).setLevel(logging.INFO if root <= logging.WARNING else root)
