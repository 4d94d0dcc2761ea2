"""Generate, write and check the contract's schema files: the JSON Schemas in `schemas/json/`,
and beside them the Arrow schemas of the columnar messages in `schemas/arrow/` (IPC schema
messages, `pyarrow.ipc.read_schema`), all from the pydantic models."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel

from errxfer.schemas.columns import COLUMNAR, arrow_schema
from errxfer.schemas.messages import MESSAGES
from errxfer.schemas.scenario import Scenario

JSON_DIR = Path(__file__).parent / "json"
ARROW_DIR = Path(__file__).parent / "arrow"
MODELS: tuple[type[BaseModel], ...] = (*MESSAGES, *COLUMNAR, Scenario)


def render(model: type[BaseModel]) -> str:
    """The model's JSON Schema (validation mode) as stable, indented text."""
    schema = model.model_json_schema(mode="validation")
    schema["$id"] = f"errxfer/{model.__name__}.json"
    return json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def generated() -> dict[Path, bytes]:
    """Every schema file, by its path under `schemas/`."""
    files = {Path("json", f"{m.__name__}.json"): render(m).encode("utf-8") for m in MODELS}
    for m in COLUMNAR:
        files[Path("arrow", f"{m.__name__}.arrow")] = arrow_schema(m).serialize().to_pybytes()
    return files


def write(directory: Path = JSON_DIR.parent) -> list[Path]:
    paths = []
    for name, content in generated().items():
        path = directory / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content)
        paths.append(path)
    return paths


def drift(directory: Path = JSON_DIR.parent) -> list[str]:
    """Schema files (under `schemas/`) that are missing, stale, or not generated from a model."""
    want = generated()
    have = {
        p.relative_to(directory) for d in ("json", "arrow") for p in (directory / d).glob("*.*")
    }
    stale = [
        str(n)
        for n, content in want.items()
        if not (directory / n).is_file() or (directory / n).read_bytes() != content
    ]
    return sorted(stale + [str(n) for n in sorted(have - set(want))])
