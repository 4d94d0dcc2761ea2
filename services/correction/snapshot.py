"""The correction's state on disk: written atomically, read back at start-up.

The file is `{state_dir}/correction-{instance}.json`; it is written to a temporary file beside it,
flushed to disk, and renamed over the old one, so that a crash (even SIGKILL) leaves either the
old snapshot or the new one, never half of one.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from services.correction.engine import CorrectionEngine

log = logging.getLogger(__name__)


def path_for(state_dir: Path, instance: str | None) -> Path:
    return state_dir / f"correction-{instance or 'default'}.json"


def save(engine: CorrectionEngine, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(engine.export_state(), f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load(engine: CorrectionEngine, path: Path) -> bool:
    """Restore the engine from path if there is a snapshot; False if there is none."""
    if not path.is_file():
        return False
    engine.import_state(json.loads(path.read_text(encoding="utf-8")))
    log.info("restored %d sensors from %s", len(engine.sensors), path)
    return True
