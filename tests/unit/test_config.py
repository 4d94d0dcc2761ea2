"""One vocabulary from the scenario file to the core: a calibrator spec's `kind` names its core
class and its fields are that class's parameters, word for word."""

import dataclasses
import typing

import pytest
from pydantic import ValidationError

from errxfer.schemas.scenario import CalibratorSpec, Scenario
from errxfer.services.bus.settings import BusSettings
from errxfer.services.cli.logs import LogSettings
from errxfer.services.config import CALIBRATORS, calibrator, transfer_config
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.sites import Sites
from errxfer.services.tracker.service import TrackerSettings
from errxfer.services.viewer.service import ViewerSettings

SPECS = typing.get_args(typing.get_args(CalibratorSpec)[0])
KINDS = [spec.model_fields["kind"].default for spec in SPECS]


def parameters(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls) if f.init}


def test_every_spec_kind_is_a_core_calibrator_and_every_core_calibrator_a_spec_kind():
    assert sorted(KINDS) == sorted(CALIBRATORS)
    assert all(cls.kind == kind for kind, cls in CALIBRATORS.items())


@pytest.mark.parametrize("spec", SPECS, ids=KINDS)
def test_a_specs_fields_are_its_core_calibrators_parameters(spec):
    kind = spec.model_fields["kind"].default
    assert set(spec.model_fields) - {"kind"} == parameters(CALIBRATORS[kind])


# Each kind with every field given a value other than its default (the README's names).
GIVEN = [
    {"kind": "cumulative"},
    {"kind": "window", "length": 7},
    {"kind": "forgetting", "factor": 0.9},
    {
        "kind": "kalman",
        "q_range_m2_per_s": 0.5,
        "q_bearing_rad2_per_s": 2e-12,
        "initial_sigma_range_m": 400.0,
        "initial_sigma_bearing_rad": 0.02,
    },
    {
        "kind": "bias_model",
        "parameters": ["range_offset_m", "bearing_offset_rad", "time_offset_s"],
        "initial_sigma": [300.0, 0.01, 2.0],
        "forgetting": 0.99,
        "observable_ratio": 1e-3,
    },
]


@pytest.mark.parametrize("given", GIVEN, ids=lambda g: g["kind"])
def test_a_scenario_files_calibrator_reaches_the_core_as_written(given):
    """From a scenario file's `[calibrator]` to the core object, each value under its own name."""
    scenario = Scenario.model_validate({"calibrator": given})
    core = transfer_config(scenario).calibrator
    assert type(core) is CALIBRATORS[given["kind"]]
    for name, value in given.items():
        got = getattr(core, name)
        assert (list(got) if isinstance(got, tuple) else got) == value, name
    assert core == calibrator(scenario.calibrator)


MODELS = [CorrectionSettings, BusSettings, TrackerSettings, ViewerSettings, LogSettings]


@pytest.mark.parametrize("settings", [*MODELS, Sites])
def test_a_misspelt_setting_is_refused_not_ignored(settings):
    """Every service's settings refuse a name they do not have (a `rho=` given to the
    correction, whose field is `correlation`, was dropped without a word)."""
    settings()
    with pytest.raises(ValidationError, match="no_such_setting"):
        settings(no_such_setting=1)


@pytest.mark.parametrize("settings", MODELS)
def test_a_misspelt_variable_is_refused_with_the_setting_it_is_near(settings, monkeypatch):
    """A variable under a model's prefix that names none of its settings stops it (read field
    by field, the environment would drop it without a word); another model's variable, under
    a longer prefix, and the systemd unit's ERRXFER_COMMAND, are not its business."""
    prefix = settings.model_config["env_prefix"]
    field = sorted(settings.model_fields)[0]
    for other in ("ERRXFER_CORRECT_X", "ERRXFER_TRACK_X", "ERRXFER_VIEW_X", "ERRXFER_LOG_X"):
        if other.removesuffix("X") != prefix:
            monkeypatch.setenv(other, "1")
    monkeypatch.setenv("ERRXFER_COMMAND", "correct")
    settings()
    misspelt = f"{prefix}{field}S".upper()
    monkeypatch.setenv(misspelt, "1")
    with pytest.raises(ValidationError) as refused:
        settings()
    assert f"{misspelt} (did you mean {prefix}{field.upper()}?)" in str(refused.value)
