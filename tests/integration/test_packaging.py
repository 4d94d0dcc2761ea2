"""The distribution: one import package, errxfer, in the wheel and in a fresh venv; its commands.

The wheel is built offline (`pip wheel --no-build-isolation`) from what deploy/Dockerfile copies
into its image, so the image's `pip install .` is checked too. The fresh venv gets the wheel alone
(`--no-deps`) and sees the dependencies of this environment through a path line in a .pth file
(a path line runs none of that folder's own .pth hooks, so this environment's editable errxfer
stays out): what imports there comes from the wheel.
"""

import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

from errxfer.services.cli import main

REPO = Path(__file__).resolve().parents[2]
VERSION = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]


def image_sources(dest: Path) -> None:
    """Copy into dest what deploy/Dockerfile's COPY lines copy into /app."""
    for line in re.findall(r"^COPY (.+)$", (REPO / "deploy" / "Dockerfile").read_text(), re.M):
        *sources, target = line.split()
        for source in sources:
            to = dest / target / Path(source).name if target.endswith("/") else dest / target
            if (REPO / source).is_dir():
                ignore = shutil.ignore_patterns("__pycache__")
                shutil.copytree(REPO / source, to, symlinks=True, ignore=ignore)
            else:
                to.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(REPO / source, to)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src, out = tmp_path_factory.mktemp("image"), tmp_path_factory.mktemp("dist")
    image_sources(src)
    pip = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index"]
    subprocess.run([*pip, "-q", "-w", str(out), str(src)], check=True, timeout=120)
    (built,) = out.glob("errxfer-*.whl")
    return built


@pytest.fixture(scope="module")
def fresh(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A new venv holding the wheel; returns its bin/ folder."""
    root = tmp_path_factory.mktemp("venv")
    venv.create(root, with_pip=False)
    python = root / "bin" / "python"
    install = [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps"]
    subprocess.run([*install, "--no-index", "-q", str(wheel)], check=True, timeout=120)
    site = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    ours = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (Path(site) / "errxfer-test-deps.pth").write_text("".join(f"{p}\n" for p in sorted(ours)))
    return root / "bin"


def wheel_names(wheel: Path) -> list[str]:
    with zipfile.ZipFile(wheel) as z:
        return z.namelist()


def test_the_wheel_holds_only_errxfer_at_the_top(wheel):
    names = wheel_names(wheel)
    assert {n.split("/")[0] for n in names} == {"errxfer", f"errxfer-{VERSION}.dist-info"}
    rooms = [p for d in ("services", "schemas") for p in (REPO / d).rglob("*") if p.is_file()]
    kept = {p.relative_to(REPO).as_posix() for p in rooms if p.suffix in (".py", ".json")}
    assert {f"errxfer/{k}" for k in kept} <= set(names)
    assert "errxfer/schemas/json/RadarPlot.json" in names


def test_every_module_of_the_wheel_imports_from_the_fresh_venv(fresh, wheel, tmp_path):
    modules = sorted(
        n.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
        for n in wheel_names(wheel)
        if n.endswith(".py") and not n.endswith("__main__.py")
    )
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "import errxfer.services.core.transfer as t\n"
        "print(t.__file__)\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'services', 'schemas'}))\n"
    )
    out = subprocess.run(
        [fresh / "python", "-I", "-c", code], cwd=tmp_path, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    where, stray = out.stdout.splitlines()
    assert Path(where).is_relative_to(fresh.parent) and "site-packages" in Path(where).parts
    assert stray == "[]"


def test_the_fresh_venv_runs_the_command_and_finds_its_schemas(fresh, tmp_path):
    for cmd in ([fresh / "errxfer"], [fresh / "python", "-I", "-m", "errxfer"]):
        out = subprocess.run([*cmd, "--version"], cwd=tmp_path, capture_output=True, text=True)
        assert (out.returncode, out.stdout) == (0, f"errxfer {VERSION}\n"), out.stderr
    check = subprocess.run([fresh / "errxfer", "schema", "--check"], cwd=tmp_path)
    assert check.returncode == 0


def test_version_is_the_projects(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == f"errxfer {VERSION}\n"


def test_python_m_errxfer_is_the_command(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "errxfer", "--help"], cwd=tmp_path, capture_output=True, text=True
    )
    assert out.returncode == 0
    assert out.stdout.startswith("usage: errxfer ") and "--version" in out.stdout
