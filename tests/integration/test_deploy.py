"""deploy/ and docker-compose.yml: valid, complete, and consistent with the code they run."""

from __future__ import annotations

import importlib.metadata
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import json5
import pytest
import yaml

from errxfer.schemas import Scenario
from errxfer.services.bus.settings import BusSettings
from errxfer.services.cli import build_parser, correction_settings
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.deploy import files
from errxfer.services.tracker.service import TrackerSettings
from errxfer.services.viewer.service import ViewerSettings

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


@pytest.fixture(scope="module")
def set_up(tmp_path_factory) -> Path:
    """The compose file and deploy/ copied into a temporary directory and set up there as
    deploy/README.md says: `errxfer deploy-config` and `make-certs.sh` (nothing is written into
    the repository)."""
    root = tmp_path_factory.mktemp("compose")
    shutil.copy(COMPOSE, root / COMPOSE.name)
    shutil.copytree(REPO / "deploy", root / "deploy", ignore=shutil.ignore_patterns("secrets"))
    for command in (
        [sys.executable, "-m", "errxfer", "deploy-config", "deploy/deployment.toml"],
        ["bash", "deploy/tls/make-certs.sh", "deploy/secrets/tls"],
    ):
        subprocess.run(command, cwd=root, check=True, capture_output=True, timeout=60)
    return root


def test_docker_compose_validates_the_file(set_up):
    exe = shutil.which("docker-compose")
    assert exe is not None, "install Debian's docker-compose (make test does, as root)"
    done = subprocess.run(
        [exe, "-f", COMPOSE.name, "--profile", "sim", "config", "-q"],
        capture_output=True,
        text=True,
        cwd=set_up,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr


def test_every_service_starts_once_the_router_is_healthy(set_up):
    """In the configuration docker-compose resolves (anchors merged): every service depends on
    the router being healthy; the router's healthcheck connects to the port its config listens
    on, with the image's busybox nc; every service that stays up checks its own liveliness."""
    exe = shutil.which("docker-compose")
    assert exe is not None, "install Debian's docker-compose (make test does, as root)"
    done = subprocess.run(
        [exe, "-f", COMPOSE.name, "--profile", "sim", "config"],
        capture_output=True,
        text=True,
        cwd=set_up,
        timeout=60,
        check=True,
    )
    services = yaml.safe_load(done.stdout)["services"]
    router = services.pop("router")
    assert services and "depends_on" not in router
    for name, svc in services.items():
        assert svc["depends_on"] == {"router": {"condition": "service_healthy"}}, name
    (listen,) = json5.loads((REPO / "deploy/zenoh/router.json5").read_text())["listen"]["endpoints"]
    port = listen.rsplit(":", 1)[1]
    assert router["healthcheck"]["test"] == ["CMD-SHELL", f"nc -z -w 2 127.0.0.1 {port}"]
    parser = build_parser()
    for name, svc in services.items():
        if svc["restart"] == "no":  # one-shot (the simulator)
            continue
        check = svc["healthcheck"]["test"]
        assert check[:3] == ["CMD", "errxfer", "alive"], name
        args = parser.parse_args(svc["command"])
        wanted = {"correct": "correction", "track": "tracker", "view": "viewer"}[args.command]
        instance = getattr(args, "instance", None)
        assert check[3] == (f"{wanted}/{instance}" if instance else wanted), name


def test_every_file_directory_and_volume_the_compose_file_names_exists(compose, set_up):
    assert "version" not in compose  # obsolete in the compose specification
    named = set(compose.get("volumes") or {})
    for name, svc in compose["services"].items():
        for volume in svc.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (set_up / source).exists(), f"{name}: {source}"
                assert "ca/" not in source and "key" not in source, f"{name}: {source}"
            else:
                assert source in named, f"{name}: volume {source} is not declared"
        for env_file in svc.get("env_file", []):
            assert (set_up / env_file).is_file(), f"{name}: {env_file}"
        build = svc.get("build")
        if build:
            assert (REPO / build["context"] / build["dockerfile"]).is_file()
    mounted = [v.split(":")[0] for v in compose["services"]["router"]["volumes"]]
    tls = next(set_up / m for m in mounted if m.endswith("tls/router"))
    assert sorted(p.name for p in tls.iterdir()) == ["ca.pem", "router-key.pem", "router.pem"]
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    for copied in re.findall(r"^COPY (\S+)", dockerfile, re.M):
        assert (REPO / copied).exists(), copied


def test_host_ports_are_distinct(compose):
    ports = [p.rsplit(":", 2)[-2] for s in compose["services"].values() for p in s.get("ports", [])]
    assert len(ports) == len(set(ports))


def test_the_router_image_matches_the_zenoh_library(compose):
    version = importlib.metadata.version("eclipse-zenoh")
    assert compose["services"]["router"]["image"] == f"eclipse/zenoh:{version}"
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


def load_env(root: Path, *names: str) -> dict[str, str]:
    out = {}
    for name in names:
        for line in (root / name).read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                key, value = line.split("=", 1)
                out[key] = value
    return out


MODELS = {"correct": CorrectionSettings, "track": TrackerSettings, "view": ViewerSettings}


@pytest.mark.parametrize(
    "service", ["correction-a", "correction-b", "tracker", "viewer", "simulator"]
)
def test_env_files_build_valid_settings_with_generated_credentials(
    monkeypatch, compose, set_up, service
):
    svc = compose["services"][service]
    for key, value in load_env(set_up, *svc["env_file"]).items():
        monkeypatch.setenv(key, value)
    bus = BusSettings()
    assert bus.connect == ["tls/router:7447"]  # TLS, with the CA that every service mounts
    assert str(bus.tls_root_ca) == "/etc/errxfer/ca.pem"
    assert any(v == f"./deploy/secrets/tls/ca.pem:{bus.tls_root_ca}:ro" for v in svc["volumes"])
    assert bus.connect_timeout_s == -1
    credentials = files.read_credentials(set_up / "deploy/secrets/credentials.txt")
    assert bus.user == service
    assert bus.password is not None
    assert credentials[service] == bus.password.get_secret_value()
    command = build_parser().parse_args(svc["command"])
    if command.command in MODELS:
        settings = MODELS[command.command]()
        if command.command == "correct":
            assert str(settings.state_dir) == "/var/lib/errxfer"  # the correction-state volume
            owned = files.load(set_up / "deploy/deployment.toml").corrections[command.instance]
            assert correction_settings(command).sensors == owned


def test_a_service_refuses_to_start_with_an_example_password():
    env = {k: v for k, v in os.environ.items() if not k.startswith("ERRXFER_")}
    env["ERRXFER_PASSWORD"] = "tracker-example-password"
    args = [sys.executable, "-m", "errxfer", "alive", "tracker", "--user", "tracker"]
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("errxfer: refusing to start:") and "example password" in line


def test_every_acl_subject_has_credentials_and_multicast_is_off(set_up):
    router = json5.loads((REPO / "deploy/zenoh/router.json5").read_text())
    users = set(files.read_credentials(set_up / "deploy/secrets/credentials.txt"))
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


def test_the_deployment_file_names_what_the_compose_services_run(compose, set_up):
    """deploy/deployment.toml, the compose file, the env files and the simulator's scenario agree:
    every correction instance runs with the sensors it owns, every feed the scenario sends has
    its identity, and the correction's references are the deployment's."""
    deployment = files.load(REPO / "deploy" / "deployment.toml")
    parser = build_parser()
    instances = {}
    for svc in compose["services"].values():
        if "build" in svc and svc["command"][0] == "correct":
            args = parser.parse_args(svc["command"])
            instances[args.instance] = correction_settings(args).sensors
    assert instances == deployment.corrections
    sim = parser.parse_args(compose["services"]["simulator"]["command"])
    scenario = Scenario.load(REPO / sim.scenario.relative_to("/app"))
    assert {s.id for s in scenario.sensor_specs} <= set(deployment.sensors)
    assert [t.id for t in scenario.targets if t.reference] == deployment.references
    env = load_env(set_up, "deploy/env/correction.env")
    assert json5.loads(env["ERRXFER_CORRECT_REFERENCES"]) == deployment.references
