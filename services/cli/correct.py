"""`errxfer correct`: the correction service, its flags and their translation into
`CorrectionSettings` (flags over ERRXFER_CORRECT_* variables over the model's defaults)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, get_args

from pydantic import BaseModel

from errxfer.schemas.scenario import Correlation, GainName
from errxfer.services.cli.bus import add_bus_arguments, add_metrics_arguments, bus_settings
from errxfer.services.cli.options import (
    UsageError,
    command,
    given,
    name_field,
    pairs,
    setting,
    setting_help,
    shown,
    variable,
)
from errxfer.services.cli.sites import add_site_arguments, site_settings
from errxfer.services.config import CALIBRATOR_SPECS
from errxfer.services.correction.settings import LIVE_RHO, CorrectionSettings

S = CorrectionSettings


def calibrator_flags() -> dict[str, tuple[str, str]]:
    """Each calibrator kind's flag for each of its spec's fields, `--KIND-FIELD` (read from the
    registry, `services.config.CALIBRATOR_SPECS`): {flag: (kind, field)}."""
    return {
        f"--{kind}-{name}".replace("_", "-"): (kind, name)
        for kind, spec in CALIBRATOR_SPECS.items()
        for name in spec.model_fields
        if name != "kind"
    }


def add_calibrator_arguments(p: argparse.ArgumentParser) -> None:
    """--calibrator KIND and the flags of each kind's parameters, their help from its spec."""
    g = p.add_argument_group(
        "calibrator", "--calibrator KIND, then only that kind's flags (--KIND-PARAMETER)"
    )
    default = S.model_fields["calibrator"].get_default(call_default_factory=True)
    g.add_argument(
        "--calibrator",
        choices=list(CALIBRATOR_SPECS),
        help=f"the bias calibrator (default {default.kind}; {variable(S, 'calibrator')})",
    )
    name_field(g, S, "calibrator", "--calibrator", "calibrator", variable(S, "calibrator"))
    for flag, (kind, name) in calibrator_flags().items():
        spec: type[BaseModel] = CALIBRATOR_SPECS[kind]
        field = spec.model_fields[name]
        many = "list" in str(field.annotation)
        about = f": {field.description}" if field.description else ""
        g.add_argument(
            flag,
            dest=flag,
            nargs="+" if many else None,
            metavar="V",
            help=f"{kind}'s {name}{about} (default {shown(field.default)})",
        )
        name_field(g, S, f"calibrator.{kind}.{name}", flag, flag, variable(S, "calibrator"))


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "correct",
        "the correction service (ERRXFER_CORRECT_* variables too)",
        [
            "errxfer correct --reference T1  # correct every sensor's plots by T1's GPS",
            "errxfer correct --reference T1 --rho 0.9 --gain mmse --calibrator window"
            " --window-length 30",
            "errxfer correct --reference T1 --sensor R1 --instance a --state-dir /var/lib/errxfer",
        ],
        description="The correction service: each sensor's plots corrected by the error of its"
        " reference targets' GPS (the paper's eqs. 4-13), published on corrected/SENSOR.",
    )
    p.set_defaults(run=run)
    setting(
        p,
        S,
        "references",
        "--reference",
        action="append",
        metavar="TARGET",
        help="reference target id (repeatable); auto: every target whose GPS arrives too",
    )
    setting(
        p,
        S,
        "sensors",
        "--sensor",
        action="append",
        metavar="SENSOR",
        help="own only these sensors (repeatable; none: all)",
    )
    setting(p, S, "gain", "--gain", choices=list(get_args(GainName)), help="random-error gain")
    p.add_argument(
        "--correlation",
        choices=list(get_args(Correlation.model_fields["model"].annotation)),
        help=f"what ρ means (default {Correlation.model_fields['model'].default})",
    )
    p.add_argument(
        "--rho",
        type=float,
        nargs="+",
        metavar="R",
        help=f"ρ the correction assumes between the reference's and the other targets' random"
        f" errors, or ρ_r ρ_θ (default {LIVE_RHO:g}: bias correction only)",
    )
    p.add_argument(
        "--alpha", type=float, nargs="+", metavar="A", help="ρ = exp(-α·d): α, or α_r α_θ, 1/m"
    )
    correlation = variable(S, "correlation")
    name_field(p, S, "correlation.model", "--correlation", "correlation", correlation)
    name_field(p, S, "correlation.rho", "--rho", "rho", correlation)
    name_field(p, S, "correlation.alpha_per_m", "--alpha", "alpha", correlation)
    add_calibrator_arguments(p)
    setting(
        p, S, "c", "--c", type=float, nargs=2, metavar=("C_R", "C_THETA"), help="C = diag(C_r, C_θ)"
    )
    add_site_arguments(p, S)
    p.add_argument(
        "--azimuth",
        action="append",
        metavar="SENSOR=CONVENTION",
        help=setting_help(
            S,
            "azimuth",
            "the sensor's own azimuth convention, for its bias state (repeatable): east_ccw_rad"
            " (the bus's, for sensors not given), east_ccw_deg, north_cw_rad or north_cw_deg",
        ),
    )
    p.add_argument(
        "--lever-arm",
        action="append",
        metavar="REFERENCE=M",
        help=setting_help(
            S,
            "lever_arm_m",
            "the reference's GPS antenna M metres ahead of its reflecting centre along its"
            " track (repeatable): its fixes are moved back by it",
        ),
    )
    setting(
        p,
        S,
        "gate_probability",
        "--gate-probability",
        type=float,
        metavar="P",
        help="gate for an unlabelled reference",
    )
    setting(
        p,
        S,
        "gate_prior_sigma",
        "--gate-prior-sigma",
        type=float,
        nargs=2,
        metavar=("M", "RAD"),
        help="bias sigma the unlabelled gate allows before the first calibration, range m and"
        " bearing rad (elevation takes the bearing's)",
    )
    setting(
        p,
        S,
        "gate_margin",
        "--gate-margin",
        type=float,
        metavar="D2",
        help="the nearest plot in the gate is the reference when every other one's d² exceeds"
        " its own by D2 (2·ln 100; inf: only a plot alone in the gate)",
    )
    setting(
        p,
        S,
        "acquire_scans",
        "--acquire-scans",
        type=int,
        metavar="N",
        help="before the first calibration, an unlabelled reference's gated plots of N scans"
        " must agree before one is used (1: the first)",
    )
    setting(
        p,
        S,
        "trust_gate_probability",
        "--trust-gate-probability",
        type=float,
        metavar="P",
        help="gate on a reference sample's innovation against its recent level",
    )
    setting(
        p,
        S,
        "trust_memory",
        "--trust-memory",
        type=float,
        metavar="N",
        help="reference samples the trust gate's level of the innovations remembers",
    )
    setting(
        p,
        S,
        "trust_after",
        "--trust-after",
        type=int,
        metavar="N",
        help="reference samples before the trust gate applies",
    )
    setting(
        p,
        S,
        "max_gps_age_s",
        "--max-gps-age",
        type=float,
        metavar="S",
        help="GPS within this of a plot, s",
    )
    setting(
        p,
        S,
        "max_wait_s",
        "--max-wait",
        type=float,
        metavar="S",
        help="a scan times out S after its last plot or, until the next scan begins, after"
        " that one's due time (its first plot plus the radar's longest recent period) if later,"
        " s; a plot of it before the next scan's, or its reference's fix, opens it again",
    )
    p.add_argument("--instance", help="instance name in alive/correction/{instance}")
    setting(
        p,
        S,
        "max_clock_skew_s",
        "--max-clock-skew",
        metavar="S|off",
        help="refuse t_s further than S from the receive time; off for data on its own clock"
        " (a replay of an old recording)",
    )
    setting(
        p,
        S,
        "reorder_scans",
        "--reorder-scans",
        type=int,
        metavar="N",
        help="scans a late plot may trail by",
    )
    setting(
        p,
        S,
        "scan_outputs",
        "--scan-outputs",
        action="store_const",
        const=True,
        help="publish CorrectedScan for every sensor (cheaper at high rates than CorrectedPlot)",
    )
    setting(
        p,
        S,
        "max_references",
        "--max-references",
        type=int,
        metavar="N",
        help="references whose GPS is kept, named and auto ones",
    )
    setting(
        p,
        S,
        "mode_c_offset",
        "--no-mode-c-offset",
        action="store_const",
        const=False,
        help="carry Mode C through as reported, not as a height by the references' GPS heights",
    )
    for field, flag, metavar, text in (
        ("qnh_hpa", "--qnh", "HPA", "the range's sea-level pressure, hPa: Mode C's datum"),
        ("sigma_qnh_hpa", "--sigma-qnh", "HPA", "its sigma, hPa"),
        ("delta_t_k", "--delta-t", "K", "the air's temperature off the ISA's, K"),
        ("sigma_delta_t_k", "--sigma-delta-t", "K", "its sigma, K"),
        ("geoid_m", "--geoid", "M", "the geoid's undulation at the range, m"),
    ):
        setting(p, S, field, flag, type=float, metavar=metavar, help=text)
    setting(
        p,
        S,
        "fit_alpha",
        "--fit-alpha",
        action="store_const",
        const=True,
        help="fit α of ρ = exp(-α·d) online from the references seen together, and use it",
    )
    setting(
        p,
        S,
        "quality_window_scans",
        "--quality-window",
        type=int,
        metavar="N",
        help="scans with a leave-one-out the quality is taken over",
    )
    setting(
        p,
        S,
        "quality_alarm_s",
        "--quality-alarm",
        type=float,
        metavar="S",
        help="NEES out of its band this long raises the quality alarm, s",
    )
    setting(
        p,
        S,
        "quality_interval_s",
        "--quality-interval",
        type=float,
        metavar="S",
        help="least time between two Quality messages of a sensor, s",
    )
    setting(
        p,
        S,
        "state_dir",
        "--state-dir",
        type=Path,
        metavar="DIR",
        help="snapshot the state here; restored at start",
    )
    setting(
        p,
        S,
        "snapshot_interval_s",
        "--snapshot-interval",
        type=float,
        metavar="S",
        help="snapshot period, s",
    )
    add_bus_arguments(p)
    add_metrics_arguments(p)


def correction_settings(args: argparse.Namespace) -> CorrectionSettings:
    values: dict[str, Any] = given(args, S) | site_settings(args)
    azimuth = pairs(args.azimuth, "--azimuth", "SENSOR=CONVENTION")
    if azimuth:
        values["azimuth"] = azimuth
    lever = pairs(args.lever_arm, "--lever-arm", "REFERENCE=M")
    if lever:
        values["lever_arm_m"] = lever
    correlation: dict[str, object] = {}
    if args.correlation:
        correlation["model"] = args.correlation
    if args.rho and args.alpha:
        raise UsageError("give --rho or --alpha (ρ = exp(-α·d)), not both")
    for flag, field in (("--rho", "rho"), ("--alpha", "alpha_per_m")):
        value = getattr(args, flag[2:])
        if value and len(value) > 2:
            raise UsageError(f"{flag} takes one value or one per channel (two), got {len(value)}")
        if value:
            correlation[field] = value[0] if len(value) == 1 else tuple(value)
    if correlation:
        values["correlation"] = correlation
    calibrator = _calibrator(args)
    if calibrator:
        values["calibrator"] = calibrator
    return CorrectionSettings(**values)


def _calibrator(args: argparse.Namespace) -> dict[str, object]:
    """The calibrator spec of --calibrator and the flags of its kind; another kind's flag is
    refused (it would be ignored)."""
    cal: dict[str, object] = {"kind": args.calibrator} if args.calibrator else {}
    for flag, (kind, name) in calibrator_flags().items():
        value = getattr(args, flag)
        if value is None:
            continue
        if kind != args.calibrator:
            chosen = f"not {args.calibrator}" if args.calibrator else "which is not given"
            raise UsageError(f"{flag} applies to --calibrator {kind}, {chosen}")
        cal[name] = value
    return cal


def run(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.correction.service import CorrectionService

    service = CorrectionService(correction_settings(args), bus_settings(args), args.instance)
    service.run(stop_on_signals())
    return 0
