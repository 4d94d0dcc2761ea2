import json
import math
import typing

import pytest
from pydantic import TypeAdapter, ValidationError

from errxfer.schemas import CorrectedPlot, GpsFix, RadarPlot, Rejection, Scenario, jsonschema
from errxfer.schemas.messages import PlotStatus, TrackSource
from errxfer.schemas.scenario import Correlation
from errxfer.services.core.correction import Status
from errxfer.services.core.transfer import CorrelationModel, Gain

PLOT = dict(
    sensor_id="R1",
    scan=3,
    plot_id=0,
    t_s=12.5,
    target_id="T2",
    range_m=36_000.0,
    bearing_rad=0.98,
    sigma_range_m=100.0,
    sigma_bearing_rad=0.001,
)


def test_checked_in_json_schemas_are_what_the_models_generate():
    assert jsonschema.drift() == [], "run `errxfer schema`"


def test_every_model_has_a_schema_file_with_a_version_field():
    for model in jsonschema.MODELS:
        schema = json.loads((jsonschema.JSON_DIR / f"{model.__name__}.json").read_text())
        assert "schema_version" in schema["properties"]
        assert schema["additionalProperties"] is False


def test_wire_enums_match_the_core():
    assert set(typing.get_args(PlotStatus)) == {s.value for s in Status}
    assert set(typing.get_args(TrackSource)) == {"raw", "corrected"}
    assert set(typing.get_args(Scenario.model_fields["gain"].annotation)) == {g.value for g in Gain}
    assert set(typing.get_args(Correlation.model_fields["model"].annotation)) == {
        m.value for m in CorrelationModel
    }


def test_round_trip_through_json_bytes():
    plot = RadarPlot(**PLOT)
    assert TypeAdapter(RadarPlot).validate_json(plot.model_dump_json().encode()) == plot


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"range_m": -1.0}, "range_m"),
        ({"bearing_rad": 3.5}, "bearing_rad"),
        ({"bearing_rad": -math.pi}, "bearing_rad"),
        ({"sigma_range_m": 0.0}, "sigma_range_m"),
        ({"range_m": math.nan}, "range_m"),
        ({"t_s": math.inf}, "t_s"),
        ({"schema_version": 2}, "schema_version"),
        ({"sensor_id": "a/b"}, "sensor_id"),
        ({"colour": "red"}, "colour"),
        ({"scan": "three"}, "scan"),
    ],
)
def test_bad_plots_are_refused_with_the_field_named(change, fragment):
    with pytest.raises(ValidationError) as info:
        RadarPlot(**{**PLOT, **change})
    assert fragment in str(info.value)


def test_missing_fields_are_refused():
    with pytest.raises(ValidationError, match="sigma_m"):
        GpsFix.model_validate({"target_id": "T1", "t_s": 0.0, "x_m": 0.0, "y_m": 0.0})


def test_messages_are_frozen():
    plot = RadarPlot(**PLOT)
    with pytest.raises(ValidationError):
        plot.range_m = 1.0  # type: ignore[misc]


CORRECTED = dict(
    sensor_id="R1",
    scan=3,
    plot_id=1,
    t_s=12.5,
    range_m=36_000.0,
    bearing_rad=0.98,
    covariance=((100.0, 0.0), (0.0, 1e-7)),
    systematic_range_m=1.0,
    systematic_bearing_rad=0.0,
    random_range_m=2.0,
    random_bearing_rad=0.0,
    rho_range=0.9,
    rho_bearing=0.9,
    reference_target_id="T1",
)


def test_a_reason_is_given_exactly_when_not_corrected():
    CorrectedPlot(**CORRECTED, status="corrected")
    CorrectedPlot(**CORRECTED, status="bias_only", reason="gps stale")
    with pytest.raises(ValidationError, match="reason"):
        CorrectedPlot(**CORRECTED, status="bias_only")
    with pytest.raises(ValidationError, match="reason"):
        CorrectedPlot(**CORRECTED, status="corrected", reason="why")


def test_rejection_bounds_its_payload_prefix():
    with pytest.raises(ValidationError, match="payload_prefix"):
        Rejection(
            service="correction",
            key="errxfer/radar/R1",
            reason="schema",
            detail="x",
            payload_prefix="x" * 2000,
            payload_bytes=2000,
            t_s=1.0,
        )


def test_scenario_defaults_are_the_papers():
    s = Scenario()
    assert (s.noise.sigma_range_m, s.noise.sigma_bearing_rad, s.gps.sigma_m) == (100.0, 0.001, 1.0)
    assert (s.steps, s.dt_s, s.c) == (200, 1.0, (1.0, 1.0))
    assert [t.id for t in s.references] == ["T1"] and [t.id for t in s.others] == ["T2"]
    sep = math.dist(s.targets[0].start_m, s.targets[1].start_m)
    assert sep == 500.0
    assert s.correlation.rho_pair == (0.9, 0.9) and s.correlation.alpha_pair is None


def test_scenario_loads_from_json_and_toml(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps({"steps": 7, "correlation": {"rho": [0.5, 0.6]}}))
    (tmp_path / "s.toml").write_text(
        'steps = 7\ngain = "mmse"\n[correlation]\nmodel = "coefficient"\nalpha_per_m = 0.001\n'
        '[calibrator]\nkind = "window"\nlength = 5\n'
    )
    a = Scenario.load(tmp_path / "s.json")
    b = Scenario.load(tmp_path / "s.toml")
    assert a.steps == b.steps == 7
    assert a.correlation.rho_pair == (0.5, 0.6)
    assert b.correlation.alpha_pair == (0.001, 0.001) and b.correlation.rho_pair is None
    assert b.calibrator.kind == "window" and b.calibrator.length == 5


@pytest.mark.parametrize(
    "data",
    [
        {"correlation": {"rho": 0.5, "alpha_per_m": 0.001}},
        {"correlation": {"rho": 1.5}},
        {"targets": [{"id": "A", "start_m": [0, 1]}, {"id": "B", "start_m": [1, 1]}]},
        {"calibrator": {"kind": "median"}},
        {"stepz": 3},
    ],
)
def test_bad_scenarios_are_refused(data):
    with pytest.raises(ValidationError):
        Scenario.model_validate(data)


# -- strict types and the declared encoding, at the codec -----------------------------------------
from errxfer.schemas import codec  # noqa: E402
from errxfer.schemas.messages import (  # noqa: E402
    MESSAGES,
    BiasState,
    CorrectedScan,
    Loss,
    Message,
    Quality,
    RadarScan,
    TrackState,
    TruthState,
)

_P = RadarPlot(**PLOT)
_C = CorrectedPlot(**CORRECTED, status="corrected")
EXAMPLES: dict[type[Message], Message] = {
    RadarPlot: _P,
    RadarScan: RadarScan(sensor_id="R1", scan=3, plots=[_P]),
    GpsFix: GpsFix(target_id="T1", t_s=1.0, x_m=1.0, y_m=2.0, sigma_m=1.0),
    TruthState: TruthState(target_id="T1", t_s=1.0, x_m=1.0, y_m=2.0, vx_mps=0.0, vy_mps=1.0),
    CorrectedPlot: _C,
    CorrectedScan: CorrectedScan(sensor_id="R1", scan=3, plots=[_C]),
    TrackState: TrackState(
        sensor_id="R1",
        source="raw",
        target_id="T2",
        t_s=1.0,
        x_m=1.0,
        y_m=2.0,
        vx_mps=0.0,
        vy_mps=0.0,
        covariance=tuple(tuple(float(i == j) for j in range(4)) for i in range(4)),
        updates=3,
    ),
    BiasState: BiasState(
        sensor_id="R1",
        calibrator="cumulative",
        range_m=1.0,
        bearing_rad=0.0,
        variance_range_m2=1.0,
        variance_bearing_rad2=1e-8,
        samples=4,
        stale=False,
    ),
    Quality: Quality(
        sensor_id="R1",
        t_s=1.0,
        references=["T1", "T2"],
        window_scans=50,
        samples=8,
        dof=2,
        rmse_range_m=20.0,
        rmse_bearing_rad=1e-3,
        rmse_position_m=25.0,
        nees=2.1,
        nees_low=1.0,
        nees_high=3.2,
        alarm=False,
    ),
    Rejection: Rejection(
        service="correction",
        key="errxfer/radar/R1",
        reason="late",
        detail="d",
        payload_prefix="{",
        payload_bytes=1,
        t_s=1.0,
    ),
    Loss: Loss(
        service="correction",
        instance="a",
        cause="scans_skipped",
        key="errxfer/radar/R1",
        samples=10,
        first_scan=10,
        last_scan=19,
        t_s=1.0,
    ),
}


def _coercions(value: object) -> list[object]:
    """What a lax decoder would coerce to the value's type, and must not."""
    if isinstance(value, bool):
        return [int(value), str(value).lower()]
    if isinstance(value, int):
        return [str(value), float(value)]
    if isinstance(value, str):
        return [7] if not value.isdigit() else [int(value)]
    return []


def test_every_message_is_an_example():
    assert set(EXAMPLES) == set(MESSAGES)


@pytest.mark.parametrize("model", MESSAGES, ids=lambda m: m.__name__)
def test_no_field_of_any_message_is_coerced_on_the_wire(model):
    """ "902" or 903.0 for an integer, 7 for a string, 1 or "true" for a boolean: wrong_type."""
    doc = json.loads(codec.encode(EXAMPLES[model]))
    assert codec.decode(model, json.dumps(doc).encode()) == EXAMPLES[model]
    schema = model.model_json_schema()
    literals = {  # one of some values (a Literal, an enum): a value, not a type
        name
        for name, prop in schema["properties"].items()
        if "enum" in prop or "const" in prop or "$ref" in prop
    }
    tried = 0
    for name, value in doc.items():
        if name in literals:
            continue
        for bad in _coercions(value):
            with pytest.raises(codec.DecodeError) as exc:
                codec.decode(model, json.dumps({**doc, name: bad}).encode())
            assert exc.value.reason == "wrong_type", (name, bad, exc.value.detail)
            tried += 1
    assert tried > 0


def test_a_float_field_still_takes_a_json_integer():
    doc = {**PLOT, "range_m": 36000, "t_s": 12}
    plot = codec.decode(RadarPlot, json.dumps(doc).encode())
    assert (plot.range_m, plot.t_s) == (36000.0, 12.0)
    with pytest.raises(codec.DecodeError, match="number") as exc:
        codec.decode(RadarPlot, json.dumps({**PLOT, "range_m": "36000"}).encode())
    assert exc.value.reason == "wrong_type"


@pytest.mark.parametrize(
    ("encoding", "ok"),
    [
        ("application/json;RadarPlot", True),
        ("application/json", True),
        ("zenoh/bytes", True),  # declared nothing
        ("text/plain", False),
        ("application/json;GpsFix", False),
        ("application/octet-stream", False),
        ("", False),
    ],
)
def test_the_declared_encoding_is_checked(encoding, ok):
    payload = codec.encode(_P)
    if ok:
        assert codec.decode(RadarPlot, payload, encoding) == _P
    else:
        with pytest.raises(codec.DecodeError) as exc:
            codec.decode(RadarPlot, payload, encoding)
        assert exc.value.reason == "wrong_encoding"


def test_a_quality_gives_a_reason_exactly_when_its_alarm_is_raised():
    quality = EXAMPLES[Quality].model_dump()
    with pytest.raises(ValidationError, match="reason"):
        Quality.model_validate({**quality, "alarm": True})
    with pytest.raises(ValidationError, match="reason"):
        Quality.model_validate({**quality, "reason": "NEES 9 above its band"})
    assert Quality.model_validate({**quality, "alarm": True, "reason": "r"}).alarm
