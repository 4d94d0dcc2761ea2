"""`errxfer deploy-config`: the deployment model, the ACL it generates, the files it writes."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import json5
import pytest
from pydantic import ValidationError

from errxfer.services.deploy import files
from errxfer.services.deploy.plan import Deployment, access_control, router_json5

REPO = Path(__file__).resolve().parents[2]


def rules_of(acl: dict, user: str) -> dict[str, dict]:
    (policy,) = [p for p in acl["policies"] if p["subjects"] == [user]]
    by_id = {r["id"]: r for r in acl["rules"]}
    return {rid: by_id[rid] for rid in policy["rules"]}


def ingress(acl: dict, user: str, message: str) -> set[str]:
    """Every key expression `user` may send `message` on."""
    return {
        k
        for r in rules_of(acl, user).values()
        if "ingress" in r["flows"] and message in r["messages"]
        for k in r["key_exprs"]
    }


@pytest.mark.parametrize("n", [1, 7, 30])
def test_every_feed_may_put_and_reply_on_its_own_keys_only(n):
    sensors = [f"R{i}" for i in range(1, n + 1)]
    acl = access_control(
        Deployment(sensors=sensors, references=["T1", "T2"], corrections={"a": sensors})
    )
    for s in sensors:
        own = {f"errxfer/radar/{s}", f"errxfer/radar_scan/{s}"}
        assert ingress(acl, f"radar-{s}", "put") == own | {f"{k}/@adv/pub/**" for k in own}
        assert ingress(acl, f"radar-{s}", "reply") == own  # the cache's replies: recovery
        assert ingress(acl, f"radar-{s}", "liveliness_token") == {f"{k}/@adv/pub/**" for k in own}
        assert ingress(acl, f"radar-{s}", "declare_subscriber") == set()  # reads nothing
    assert ingress(acl, "gps-T2", "put") == {"errxfer/gps/T2", "errxfer/gps/T2/@adv/pub/**"}
    assert [s["usernames"] for s in acl["subjects"]] == [
        [p["subjects"][0]] for p in acl["policies"]
    ]


def test_a_correction_instance_writes_and_declares_only_for_its_sensors():
    acl = access_control(
        Deployment(sensors=["R1", "R2", "R3"], corrections={"a": ["R1", "R3"], "b": ["R2"]})
    )
    assert ingress(acl, "correction-a", "reply") == {
        "errxfer/corrected/R1",
        "errxfer/corrected_scan/R1",
        "errxfer/quality/R1",
        "errxfer/corrected/R3",
        "errxfer/corrected_scan/R3",
        "errxfer/quality/R3",
        "errxfer/rejected/correction",
        "errxfer/missed/correction",
        "errxfer/state/R1",
        "errxfer/state/R3",
    }
    assert ingress(acl, "correction-b", "liveliness_token") >= {
        "errxfer/alive/correction/b",
        "errxfer/alive/sensor/R2",
    }
    tokens = ingress(acl, "correction-b", "liveliness_token")
    assert not {t for t in tokens if "/alive/" in t} - {
        "errxfer/alive/correction/b",
        "errxfer/alive/sensor/R2",
    }
    assert ingress(acl, "tracker", "liveliness_token") & {"errxfer/alive/correction/*"} == set()


@pytest.mark.parametrize(
    ("fields", "error"),
    [
        ({"sensors": ["R1"], "corrections": {"a": ["R2"]}}, "not in `sensors`"),
        ({"sensors": ["R1"], "corrections": {"a": ["R1"], "b": ["R1"]}}, "more than one"),
        ({"sensors": ["R1"], "corrections": {"a": []}}, "own no sensor"),
        ({"readers": ["tracker"]}, "identities named twice"),
        ({"sensors": ["R/1"]}, "pattern"),
        ({"root": "a//b"}, "root"),
        ({"sensor": ["R1"]}, "Extra inputs"),
    ],
)
def test_an_inconsistent_deployment_is_refused_with_the_reason(fields, error):
    with pytest.raises(ValidationError, match=error):
        Deployment.model_validate(fields)


def test_files_are_secret_and_passwords_survive_a_rerun(tmp_path):
    deployment = files.load(REPO / "deploy" / "deployment.toml")
    files.write(deployment, "x", tmp_path)
    first = files.read_credentials(tmp_path / "secrets" / "credentials.txt")
    assert len(set(first.values())) == len(first)  # one random password each
    assert all(len(pw) >= 32 for pw in first.values())
    bigger = deployment.model_copy(update={"readers": ["remote", "recorder"]})
    files.write(bigger, "x", tmp_path)
    second = files.read_credentials(tmp_path / "secrets" / "credentials.txt")
    assert {u: second[u] for u in first} == first and "recorder" in second
    for path in (tmp_path / "secrets").rglob("*.*"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    env = (tmp_path / "secrets" / "env" / "radar-R1.env").read_text()
    assert f"ERRXFER_PASSWORD={second['radar-R1']}\n" in env
    assert json5.loads(router_json5(deployment, "x"))["access_control"]["enabled"] is True


def test_deploy_config_check_reports_drift(tmp_path):
    (tmp_path / "zenoh").mkdir()
    shipped = (REPO / "deploy" / "zenoh" / "router.json5").read_text()
    args = [sys.executable, "-m", "errxfer", "deploy-config", "deploy/deployment.toml"]
    args += ["--out", str(tmp_path), "--check"]
    (tmp_path / "zenoh" / "router.json5").write_text(shipped)
    assert subprocess.run(args, cwd=REPO, capture_output=True).returncode == 0
    (tmp_path / "zenoh" / "router.json5").write_text(shipped.replace("radar/R2", "radar/R*"))
    assert subprocess.run(args, cwd=REPO, capture_output=True).returncode == 1
    assert not (tmp_path / "secrets").exists()  # --check writes nothing
