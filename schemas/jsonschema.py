"""Generate, write and check the JSON Schemas in `schemas/json/`."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel

from errxfer.schemas.messages import MESSAGES
from errxfer.schemas.scenario import Scenario

JSON_DIR = Path(__file__).parent / "json"
MODELS: tuple[type[BaseModel], ...] = (*MESSAGES, Scenario)


def render(model: type[BaseModel]) -> str:
    """The model's JSON Schema (validation mode) as stable, indented text."""
    schema = model.model_json_schema(mode="validation")
    schema["$id"] = f"errxfer/{model.__name__}.json"
    return json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def generated() -> dict[str, str]:
    return {f"{m.__name__}.json": render(m) for m in MODELS}


def write(directory: Path = JSON_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in generated().items():
        path = directory / name
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    return paths


def drift(directory: Path = JSON_DIR) -> list[str]:
    """Names of schema files that are missing, stale, or not generated from a model."""
    want = generated()
    have = {p.name for p in directory.glob("*.json")}
    stale = [
        n
        for n, t in want.items()
        if not (directory / n).is_file() or (directory / n).read_text(encoding="utf-8") != t
    ]
    return sorted(stale + sorted(have - set(want)))
