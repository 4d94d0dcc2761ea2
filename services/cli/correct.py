"""`errxfer correct`: the correction service, its flags and their translation into
`CorrectionSettings` (flags over ERRXFER_CORRECT_* variables over the model's defaults)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, get_args

from errxfer.schemas.scenario import GainName
from errxfer.services.cli.bus import add_bus_arguments, add_metrics_arguments, bus_settings
from errxfer.services.cli.options import given, pairs, setting, setting_help
from errxfer.services.cli.sites import add_site_arguments, site_settings
from errxfer.services.correction.settings import LIVE_RHO, CorrectionSettings

S = CorrectionSettings


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("correct", help="the correction service (ERRXFER_CORRECT_* variables too)")
    p.set_defaults(run=run)
    setting(
        p,
        S,
        "references",
        "--reference",
        action="append",
        metavar="TARGET",
        help="reference target id (repeatable)",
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
        choices=["variance_share", "coefficient"],
        help="what ρ means (default variance_share)",
    )
    p.add_argument(
        "--rho",
        type=float,
        nargs="+",
        metavar="R",
        help=f"ρ, or ρ_r ρ_θ (default {LIVE_RHO:g}: bias correction only)",
    )
    p.add_argument(
        "--alpha", type=float, nargs="+", metavar="A", help="ρ = exp(-α·d): α, or α_r α_θ, 1/m"
    )
    p.add_argument(
        "--calibrator",
        choices=["cumulative", "window", "forgetting", "kalman", "bias_model"],
        help="the bias calibrator (default cumulative)",
    )
    p.add_argument(
        "--bias-parameters",
        metavar="P,P,...",
        help=(
            "bias_model: range_offset_m,bearing_offset_rad (always) and any of"
            " elevation_offset_rad, range_gain, time_offset_s (default all but elevation)"
        ),
    )
    p.add_argument("--window", type=int, metavar="N", help="window length, scans")
    p.add_argument("--forgetting", type=float, metavar="F", help="forgetting factor in (0, 1]")
    p.add_argument(
        "--kalman-q",
        type=float,
        nargs=2,
        metavar=("Q_R", "Q_THETA"),
        help="random-walk q, m²/s and rad²/s",
    )
    p.add_argument(
        "--observable-ratio",
        type=float,
        metavar="R",
        help="bias_model: use a parameter once the data bring its variance below R of its"
        " prior's (default 4e-4)",
    )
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
        help="longest a plot waits for its reference, s",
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
    correlation: dict[str, object] = {}
    if args.correlation:
        correlation["model"] = args.correlation
    if args.rho:
        correlation["rho"] = args.rho[0] if len(args.rho) == 1 else tuple(args.rho[:2])
    if args.alpha:
        correlation["alpha_per_m"] = (
            args.alpha[0] if len(args.alpha) == 1 else tuple(args.alpha[:2])
        )
    if correlation:
        values["correlation"] = correlation
    if args.calibrator:
        values["calibrator"] = _calibrator(args)
    return CorrectionSettings(**values)


def _calibrator(args: argparse.Namespace) -> dict[str, object]:
    """The calibrator spec of --calibrator and the flags of its kind."""
    cal: dict[str, object] = {"kind": args.calibrator}
    if args.calibrator == "window" and args.window:
        cal["length"] = args.window
    if args.calibrator == "forgetting" and args.forgetting:
        cal["factor"] = args.forgetting
    if args.calibrator == "bias_model" and args.bias_parameters:
        cal["parameters"] = args.bias_parameters.split(",")
    if args.calibrator == "bias_model" and args.observable_ratio:
        cal["observable_ratio"] = args.observable_ratio
    if args.calibrator == "kalman" and args.kalman_q:
        cal["q_range_m2_per_s"], cal["q_bearing_rad2_per_s"] = args.kalman_q
    return cal


def run(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.correction.service import CorrectionService

    service = CorrectionService(correction_settings(args), bus_settings(args), args.instance)
    service.run(stop_on_signals())
    return 0
