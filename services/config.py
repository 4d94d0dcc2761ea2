"""Settings and scenarios as the core's configuration: the one place that turns one into the other.

The core (`services/core`) takes frozen parameter objects and knows nothing of scenario files or
settings; the wire's descriptions (`schemas.scenario`) know nothing of the core. Here they meet,
in one vocabulary: a calibrator spec's `kind` names the core class (`CALIBRATORS`) and its fields
are the class's parameters, word for word (a test holds them equal).
"""

from __future__ import annotations

from typing import Any, get_args

from pydantic import BaseModel

from errxfer.schemas.scenario import CalibratorSpec, Correlation, Scenario
from errxfer.services.core.biasmodel import BiasModel
from errxfer.services.core.calibration import (
    Calibrator,
    CumulativeMean,
    ExponentialForgetting,
    RandomWalkKalman,
    SlidingWindowMean,
)
from errxfer.services.core.correction import TransferConfig
from errxfer.services.core.tracking import CvModel
from errxfer.services.core.transfer import CorrelationModel, Gain

CALIBRATORS: dict[str, type[Calibrator[Any]]] = {
    cls.kind: cls
    for cls in (
        CumulativeMean,
        SlidingWindowMean,
        ExponentialForgetting,
        RandomWalkKalman,
        BiasModel,
    )
}

#: The `[calibrator]` entry's model of each kind in CALIBRATORS: its fields, the class's parameters.
CALIBRATOR_SPECS: dict[str, type[BaseModel]] = {
    spec.model_fields["kind"].default: spec for spec in get_args(get_args(CalibratorSpec)[0])
}


def calibrator(spec: CalibratorSpec) -> Calibrator[Any]:
    """The core calibrator a `[calibrator]` entry names: its class by `kind`, its fields as is."""
    return CALIBRATORS[spec.kind](**spec.model_dump(exclude={"kind"}))


def make_transfer_config(
    gain: str, correlation: Correlation, spec: CalibratorSpec, c: tuple[float, float]
) -> TransferConfig[Any]:
    """The core's transfer configuration from the wire's descriptions of it."""
    return TransferConfig(
        calibrator=calibrator(spec),
        gain=Gain(gain),
        correlation=CorrelationModel(correlation.model),
        rho=correlation.rho_pair,
        alpha_per_m=correlation.alpha_pair,
        c=c,
    )


def transfer_config(scenario: Scenario) -> TransferConfig[Any]:
    """The correction the scenario asks for, with the scenario's own correlation."""
    return make_transfer_config(
        scenario.gain, scenario.correlation, scenario.calibrator, scenario.c
    )


def cv_model(scenario: Scenario) -> CvModel:
    """The scenario's constant-velocity tracking model."""
    return CvModel(
        accel_sigma_mps2=scenario.tracker.accel_sigma_mps2,
        initial_speed_sigma_mps=scenario.tracker.initial_speed_sigma_mps,
    )
