"""deploy/ and docker-compose.yml: valid, complete, and consistent with the code they run."""

from __future__ import annotations

import importlib.metadata
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import json5
import pytest
import yaml

from schemas import Scenario
from services.bus.settings import BusSettings
from services.cli import build_parser
from services.correction.settings import CorrectionSettings
from services.tracker.service import TrackerSettings
from services.viewer.service import ViewerSettings

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_docker_compose_validates_the_file():
    exe = shutil.which("docker-compose")
    assert exe is not None, "install Debian's docker-compose (make test does, as root)"
    done = subprocess.run(
        [exe, "-f", str(COMPOSE), "--profile", "sim", "--profile", "tls", "config", "-q"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr


def test_every_file_directory_and_volume_the_compose_file_names_exists(compose):
    named = set(compose.get("volumes") or {})
    for name, svc in compose["services"].items():
        for volume in svc.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (REPO / source).exists(), f"{name}: {source}"
            else:
                assert source in named, f"{name}: volume {source} is not declared"
        for env_file in svc.get("env_file", []):
            assert (REPO / env_file).is_file(), f"{name}: {env_file}"
        build = svc.get("build")
        if build:
            assert (REPO / build["context"] / build["dockerfile"]).is_file()
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    for copied in re.findall(r"^COPY (\S+)", dockerfile, re.M):
        assert (REPO / copied).exists(), copied


def test_host_ports_are_distinct(compose):
    ports = [p.rsplit(":", 2)[-2] for s in compose["services"].values() for p in s.get("ports", [])]
    assert len(ports) == len(set(ports))


def test_the_router_image_matches_the_zenoh_library(compose):
    version = importlib.metadata.version("eclipse-zenoh")
    for name in ("router", "router-tls"):
        assert compose["services"][name]["image"] == f"eclipse/zenoh:{version}"
    command = compose["services"]["router"]["command"]
    assert command[:2] == ["-c", "/etc/zenoh/router.json5"]
    assert (REPO / "deploy" / "zenoh" / "router.json5").is_file()


def test_every_service_command_is_an_errxfer_command(compose):
    parser = build_parser()
    for name, svc in compose["services"].items():
        if "build" not in svc:
            continue
        args = parser.parse_args(svc["command"])
        assert args.command in {"correct", "track", "view", "simulate"}, name
        if args.command == "simulate":
            Scenario.load(REPO / args.scenario.relative_to("/app"))
        for check in (svc.get("healthcheck") or {}).get("test", [])[1:2]:
            assert check == "errxfer"
            assert parser.parse_args(svc["healthcheck"]["test"][2:]).command == "alive"


def load_env(*names: str) -> dict[str, str]:
    out = {}
    for name in names:
        for line in (REPO / "deploy" / "env" / name).read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                key, value = line.split("=", 1)
                out[key] = value
    return out


@pytest.mark.parametrize(
    ("env", "model"),
    [
        ("correction.env", CorrectionSettings),
        ("tracker.env", TrackerSettings),
        ("viewer.env", ViewerSettings),
        ("simulator.env", None),
    ],
)
def test_env_files_build_valid_settings_with_known_credentials(monkeypatch, env, model):
    values = load_env("common.env", env)
    for key, value in values.items():
        monkeypatch.setenv(key, value)
    bus = BusSettings()
    assert bus.connect == ["tcp/router:7447"]
    assert bus.connect_timeout_s == -1
    credentials = dict(
        line.split(":", 1) for line in (REPO / "deploy/zenoh/credentials.txt").read_text().split()
    )
    assert bus.user is not None
    assert bus.password is not None
    assert credentials[bus.user] == bus.password.get_secret_value()
    if model is not None:
        settings = model()
        if model is CorrectionSettings:
            assert str(settings.state_dir) == "/var/lib/errxfer"  # the correction-state volume


def test_every_acl_subject_has_credentials_and_multicast_is_off():
    router = json5.loads((REPO / "deploy/zenoh/router.json5").read_text())
    users = {
        line.split(":")[0] for line in (REPO / "deploy/zenoh/credentials.txt").read_text().split()
    }
    acl = router["access_control"]
    assert acl["default_permission"] == "deny"
    subjects = {u for s in acl["subjects"] for u in s["usernames"]}
    assert subjects == users
    rules = {r["id"] for r in acl["rules"]}
    assert {r for p in acl["policies"] for r in p["rules"]} <= rules
    assert router["scouting"]["multicast"]["enabled"] is False
    for path in REPO.glob("deploy/**/*.json5"):
        assert "multicast" in path.read_text(), path


def test_systemd_units_run_errxfer_commands():
    parser = build_parser()
    for unit in (REPO / "deploy" / "systemd").glob("*.service"):
        text = unit.read_text()
        (line,) = [x for x in text.splitlines() if x.startswith("ExecStart=")]
        words = shlex.split(line.removeprefix("ExecStart="))
        if "router" in words:
            assert parser.parse_args(words[words.index("router") :]).command == "router"
        assert "TimeoutStopSec" in text


def test_the_readme_shows_the_example_client_as_it_is():
    readme = (REPO / "README.md").read_text()
    shown = re.search(
        r"`deploy/examples/subscribe.py`, whole:\n\n```python\n(.*?)```", readme, re.S
    )
    assert shown is not None
    body = (REPO / "deploy/examples/subscribe.py").read_text().split('"""\n\n', 1)[1]
    assert shown.group(1) == body
