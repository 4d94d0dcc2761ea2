"""The core is pure maths: no IO, no wire, no settings, no files, directly or through others.

It imports no zenoh, rerun, pydantic or pydantic-settings, nothing of `schemas` (the wire and the
scenario files) and nothing of `services` outside `services.core`; and it reads no files (`open`,
`Path.read_text`/`read_bytes`, `json.load`, `np.load`, `tomllib`, `pathlib`, `io`).
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[2] / "services" / "core"
FORBIDDEN = {
    "zenoh",
    "rerun",
    "pydantic",
    "pydantic_settings",
    "schemas",
    "tomllib",
    "pathlib",
    "io",
}
FILE_READERS = {"read_text", "read_bytes", "load", "loadtxt", "genfromtxt", "fromfile", "fromregex"}
MODULES = sorted(CORE.glob("*.py"))


def imported(path: Path) -> set[str]:
    """Every module a file imports, by its full dotted name."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def forbidden(name: str) -> bool:
    """An IO or wire module, or a module of `services` outside the core (the project's modules
    by their names under the `errxfer` package)."""
    local = name.removeprefix("errxfer.")
    root = local.split(".")[0]
    outside_core = root == "services" and not local.startswith("services.core")
    return root in FORBIDDEN or outside_core


def file_reads(path: Path) -> list[str]:
    """Calls that read a file: `open(...)`, `x.read_text(...)`, `json.load(...)`, ..."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Name) and f.id == "open":
            found.append(f"open() at line {node.lineno}")
        elif isinstance(f, ast.Attribute) and f.attr in FILE_READERS | {"open"}:
            found.append(f".{f.attr}() at line {node.lineno}")
    return found


def test_there_are_core_modules():
    assert len(MODULES) >= 8


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_core_module_imports_no_io_wire_or_service(path):
    assert sorted(n for n in imported(path) if forbidden(n)) == []


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_core_module_reads_no_files(path):
    assert file_reads(path) == []


def test_the_checks_catch_what_they_forbid(tmp_path):
    """The checks themselves, on a module that does everything the core must not."""
    bad = tmp_path / "impure.py"
    bad.write_text(
        "import json\nfrom pathlib import Path\nfrom errxfer.schemas.scenario import Scenario\n"
        "from errxfer.services.config import calibrator\n"
        "from errxfer.services.core import transfer\n"
        "Path('x').read_text()\nopen('y')\njson.load(None)\n",
        encoding="utf-8",
    )
    assert sorted(n for n in imported(bad) if forbidden(n)) == [
        "errxfer.schemas.scenario",
        "errxfer.services.config",
        "pathlib",
    ]
    assert [r.split()[0] for r in file_reads(bad)] == [".read_text()", "open()", ".load()"]


def test_core_pulls_in_no_io_transitively():
    names = [f"errxfer.services.core.{p.stem}" for p in MODULES if p.stem != "__init__"]
    code = (
        "import importlib, sys\n"
        f"for n in {names!r}: importlib.import_module(n)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in"
        f" {sorted(FORBIDDEN - {'pathlib', 'io'})!r} or m.startswith('errxfer.schemas')"
        " or m.startswith('errxfer.services.') and not m.startswith('errxfer.services.core')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
