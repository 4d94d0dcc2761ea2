"""ARCHITECTURE.md's import table holds: every room imports only the rooms its row names, zenoh
only in services/bus and Rerun only in services/viewer (the core's purity: test_core_purity)."""

import re
from pathlib import Path

import pytest

from tests.unit.test_core_purity import imported as imports

ROOT = Path(__file__).resolve().parents[2]
TABLE = (ROOT / "ARCHITECTURE.md").read_text(encoding="utf-8")


def allowed() -> dict[str, set[str] | None]:
    """Each room's row: the rooms it may import (None: every room)."""
    rows: dict[str, set[str] | None] = {}
    for line in TABLE.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        room = cells[0].strip("`")
        rows[room] = None if cells[2] == "every room" else set(re.findall(r"`([^`]+)`", cells[2]))
    return rows


def room_of(path: Path) -> str:
    rel = path.relative_to(ROOT)
    if rel.parts[0] == "schemas":
        return "schemas"
    name = rel.parts[1] if len(rel.parts) > 2 else rel.parts[1].removesuffix(".py")
    return f"services/{name}"


def project_room(module: str) -> str | None:
    parts = module.removeprefix("errxfer.").split(".")
    if parts[0] == "schemas":
        return "schemas"
    if parts[0] == "services" and len(parts) > 1:
        return f"services/{parts[1]}"
    return None


FILES = sorted(
    p
    for p in [*(ROOT / "schemas").rglob("*.py"), *(ROOT / "services").rglob("*.py")]
    if p.name != "__init__.py" or p.parent.name != "services"
)


def test_the_table_names_every_room():
    assert {room_of(p) for p in FILES} == set(allowed())


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_module_imports_only_what_its_room_may(path):
    room = room_of(path)
    may = allowed()[room]
    used = {r for m in imports(path) if (r := project_room(m)) is not None and r != room}
    if may is not None:
        assert used <= may, f"{room} may not import {sorted(used - may)}"
    third_party = {m.split(".")[0] for m in imports(path)}
    if room != "services/bus":
        assert "zenoh" not in third_party
    if room != "services/viewer":
        assert "rerun" not in third_party


def test_the_check_catches_a_room_that_reaches_too_far():
    may = allowed()["services/bus"]
    assert may is not None and project_room("errxfer.services.correction.engine") not in may
