"""The demo's scenario, its table and its refusals, without running the pipeline."""

from __future__ import annotations

import socket
from collections import Counter

import pytest

from errxfer.schemas import Scenario
from errxfer.services.cli import main
from errxfer.services.demo import (
    DEMO_BIAS,
    DEMO_BIAS_MODEL_STEPS,
    DemoResult,
    scene,
    table,
    with_demo_bias,
)


def test_the_demo_s_scenario_carries_a_bias_unless_it_gives_its_own():
    plain = with_demo_bias(Scenario())
    assert plain.bias == DEMO_BIAS and plain.bias.range_m > 0 and plain.bias.bearing_rad > 0
    assert plain.steps == 200
    model = with_demo_bias(Scenario.model_validate({"calibrator": {"kind": "bias_model"}}))
    assert model.bias.range_gain != 0 and model.bias.time_offset_s != 0
    assert model.steps == DEMO_BIAS_MODEL_STEPS
    told = with_demo_bias(
        Scenario.model_validate({"steps": 50, "calibrator": {"kind": "bias_model"}})
    )
    assert told.steps == 50
    own = Scenario.model_validate({"bias": {"range_m": 5.0}})
    assert with_demo_bias(own) == own
    sensors = Scenario.model_validate({"sensors": [{"id": "R1"}]})
    assert with_demo_bias(sensors) == sensors


def test_the_scene_gives_the_viewer_the_injected_bias_the_references_and_the_floor():
    s = with_demo_bias(Scenario())
    view = scene(s)
    assert view.references == {"T1"}
    assert view.injected["R1"]["range_m"] == DEMO_BIAS.range_m
    assert view.injected["R1"]["bearing_rad"] == DEMO_BIAS.bearing_rad
    assert set(view.floor_m) == {"T2"}
    # the truth runs x from 20 km - 150 m/s * 199 s to 20 km at y 30 and 30.5 km; the site 0, 0
    assert view.extent_m == pytest.approx((20_000.0 - 150.0 * 199, 0.0, 20_000.0, 30_500.0))


def _result(per_target: dict[str, dict[str, float]], references: list[str]) -> DemoResult:
    return DemoResult(
        scans=10,
        wall_s=1.0,
        published=Counter(),
        rejected=0,
        rmse_position_m={"raw": 9.0, "corrected": 4.0, "kf_raw": None, "kf_corrected": None},
        per_target=per_target,
        drained=True,
        bias={},
        references=references,
        floor_m={t: 3.0 for t in per_target if t not in references},
    )


def test_the_table_marks_the_reference_and_pools_others_only_when_there_are_several():
    one = table(_result({"T1": {"raw": 10.0}, "T2": {"raw": 9.0, "corrected": 4.0}}, ["T1"]))
    rows = one.splitlines()
    assert any(r.strip().startswith("T1 (ref) |") for r in rows)
    t2 = next(r for r in rows if r.strip().startswith("T2 |"))
    assert t2.split("|")[1:] == [
        f" {'9.00':>12} ",
        f" {'4.00':>12} ",
        f" {'-':>12} ",
        f" {'-':>12} ",
        f" {'3.00':>12}",
    ]
    assert "others" not in one
    assert "(ref): a reference target" in one
    two = table(_result({"T1": {"raw": 10.0}, "T2": {"raw": 9.0}, "T3": {"raw": 9.0}}, ["T1"]))
    assert any(r.strip().startswith("others |") for r in two.splitlines())


def test_a_busy_web_port_is_refused_in_one_line_before_anything_starts(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code = main(["demo", "--serve-web", "--web-port", str(port), "--no-save", "--fast"])
    out = capsys.readouterr()
    assert code == 2
    assert out.err == (
        f"errxfer demo: port {port} on 127.0.0.1 is in use: the web viewer cannot serve there"
        " (choose another with --web-port or ERRXFER_VIEW_WEB_PORT)\n"
    )
    assert out.out == ""  # nothing ran
