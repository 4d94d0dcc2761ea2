"""`errxfer <command>`: parses the command line, builds the settings once, runs one thing."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args

from schemas.scenario import GainName

if TYPE_CHECKING:
    from schemas.scenario import Scenario
    from services.bus.settings import BusSettings
    from services.correction.settings import CorrectionSettings
    from services.tracker.service import TrackerSettings
    from services.viewer.service import ViewerSettings

PAPER_RHOS = (0.2, 0.5, 0.9, 0.99)
GAINS = list(get_args(GainName))


def _experiment_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "experiment",
        help="the paper's Section 6 as a Monte-Carlo (Figs. 2 and 3)",
        description=(
            "Monte-Carlo of error transfer and correction. Defaults are the paper's; a scenario "
            "file (JSON or TOML) sets any field, and flags override the file. Without --rho and "
            "without a correlation in the file, ρ sweeps the paper's 0.2, 0.5, 0.9 and 0.99."
        ),
    )
    p.add_argument(
        "--scenario", type=Path, help="scenario file, JSON or TOML (schemas/json/Scenario.json)"
    )
    p.add_argument(
        "--rho", type=float, nargs="+", metavar="R", help="ρ values to sweep, each in [0, 1]"
    )
    p.add_argument("--runs", type=int, default=200, help="Monte-Carlo runs per ρ (default 200)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--gain", choices=GAINS, help="random-error gain (default: paper)")
    p.add_argument(
        "--correlation",
        choices=["variance_share", "coefficient"],
        help="what ρ means (default: variance_share)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the figures as JSON")
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="draw Figs. 2 and 3")


def _schema_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("schema", help="write the wire messages' JSON Schemas to schemas/json/")
    p.add_argument("--check", action="store_true", help="only report drift; exit 1 if any")


def _deploy_config_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "deploy-config",
        help="a deployment file -> the router config (ACL), credentials and one env file per"
        " identity",
    )
    p.add_argument("deployment", type=Path, help="the deployment, TOML (deploy/deployment.toml)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("deploy"),
        help="writes OUT/zenoh/router.json5 and OUT/secrets/ (default deploy)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="only compare OUT/zenoh/router.json5 with the deployment; exit 1 if it differs",
    )


def _bus_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bus (override ERRXFER_* variables)")
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447",
    )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable)",
    )
    g.add_argument(
        "--mode", choices=["peer", "client", "router"], help="zenoh mode (default client)"
    )
    g.add_argument("--zenoh-config", type=Path, metavar="FILE", help="zenoh json5 config file")
    g.add_argument("--root", help="root of the key expressions (default errxfer)")
    g.add_argument("--user", help="user name for the router (the password: ERRXFER_PASSWORD)")
    g.add_argument("--tls-root-ca", type=Path, metavar="PEM", help="CA certificate of the router's")
    g.add_argument(
        "--tls-certificate",
        type=Path,
        metavar="PEM",
        help="own certificate (mutual TLS; a router's)",
    )
    g.add_argument("--tls-private-key", type=Path, metavar="PEM", help="key of --tls-certificate")
    g.add_argument(
        "--zenoh-overrides",
        type=Path,
        metavar="FILE",
        help="json5 object of zenoh config entries written last",
    )
    g.add_argument(
        "--plain-tcp",
        action="store_const",
        const=True,
        help="allow unencrypted tcp/ endpoints beyond loopback (ERRXFER_ALLOW_PLAIN_TCP)",
    )
    g.add_argument(
        "--insecure-test-credentials",
        action="store_const",
        const=True,
        help="tests only: accept *-example-password credentials"
        " (ERRXFER_ALLOW_EXAMPLE_CREDENTIALS)",
    )


def bus_settings(args: argparse.Namespace, **defaults: object) -> BusSettings:
    """The bus settings: flags over ERRXFER_* variables over `defaults` over the model's own."""
    from services.bus.settings import BusSettings

    given = {
        "connect": [c for c in args.connect or [] if not c.startswith("rerun")] or None,
        "listen": args.listen,
        "mode": args.mode,
        "zenoh_config": args.zenoh_config,
        "root": args.root,
        "user": args.user,
        "tls_root_ca": args.tls_root_ca,
        "tls_certificate": args.tls_certificate,
        "tls_private_key": args.tls_private_key,
        "zenoh_overrides": _overrides(args.zenoh_overrides),
        "allow_plain_tcp": args.plain_tcp,
        "allow_example_credentials": args.insecure_test_credentials,
    }
    env = BusSettings()
    values: dict[str, Any] = {k: v for k, v in defaults.items() if k not in env.model_fields_set}
    return BusSettings(**values | _given(**given))


def _overrides(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    import json5

    data = json5.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise SystemExit(f"errxfer: {path} must hold one json5 object of config entries")
    return data


def _scenario_flags(p: argparse.ArgumentParser, speed_default: float | None) -> None:
    p.add_argument("--scenario", type=Path, help="scenario file, JSON or TOML")
    p.add_argument("--scans", type=int, metavar="N", help="scans to stream (the scenario's steps)")
    p.add_argument(
        "--rho", type=float, metavar="R", help="ρ of the simulated errors and of the correction"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--speed",
        type=float,
        default=speed_default,
        metavar="F",
        help=f"F times real time (default {speed_default})",
    )
    pace.add_argument("--fast", action="store_true", help="as fast as the bus takes it")


def load_scenario(args: argparse.Namespace) -> Scenario:
    from schemas.scenario import Scenario

    data = Scenario.load(args.scenario).model_dump(exclude_unset=True) if args.scenario else {}
    if args.scans is not None:
        data["steps"] = args.scans
    if args.rho is not None:
        data["correlation"] = {**data.get("correlation", {}), "rho": args.rho}
        data["correlation"].pop("alpha_per_m", None)
    return Scenario.model_validate(data)


def _correction_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("correct", help="the correction service (ERRXFER_CORRECT_* variables too)")
    p.add_argument(
        "--reference",
        action="append",
        metavar="TARGET",
        help="reference target id (repeatable; default T1)",
    )
    p.add_argument(
        "--sensor",
        action="append",
        metavar="SENSOR",
        help="own only these sensors (repeatable; default all)",
    )
    p.add_argument("--gain", choices=GAINS)
    p.add_argument("--correlation", choices=["variance_share", "coefficient"], help="what ρ means")
    p.add_argument("--rho", type=float, nargs="+", metavar="R", help="ρ, or ρ_r ρ_θ")
    p.add_argument(
        "--alpha", type=float, nargs="+", metavar="A", help="ρ = exp(-α·d): α, or α_r α_θ, 1/m"
    )
    p.add_argument(
        "--calibrator", choices=["cumulative", "window", "forgetting", "kalman", "bias_model"]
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
        "--c", type=float, nargs=2, metavar=("C_R", "C_THETA"), help="C = diag(C_r, C_θ)"
    )
    _site_flag(p)
    p.add_argument(
        "--azimuth",
        action="append",
        metavar="SENSOR=CONVENTION",
        help=(
            "the sensor's own azimuth convention, for its bias state (repeatable): east_ccw_rad"
            " (the bus's, the default), east_ccw_deg, north_cw_rad or north_cw_deg"
        ),
    )
    p.add_argument(
        "--gate-probability", type=float, help="gate for an unlabelled reference (default 0.999)"
    )
    p.add_argument(
        "--gate-prior-sigma",
        type=float,
        nargs=2,
        metavar=("M", "RAD"),
        help="bias sigma the unlabelled gate allows before the first calibration, range m and"
        " bearing rad (elevation takes the bearing's; default 300 m, 0.3° = 0.00524 rad)",
    )
    p.add_argument(
        "--gate-margin",
        type=float,
        metavar="D2",
        help="the nearest plot in the gate is the reference when every other one's d² exceeds"
        " its own by D2 (default 9.21 = 2·ln 100; inf: only a plot alone in the gate)",
    )
    p.add_argument(
        "--trust-gate-probability",
        type=float,
        metavar="P",
        help="gate on a reference sample's innovation against its recent level (default 0.99999)",
    )
    p.add_argument(
        "--trust-memory",
        type=float,
        metavar="N",
        help="reference samples the trust gate's level of the innovations remembers (default 10)",
    )
    p.add_argument(
        "--trust-after",
        type=int,
        metavar="N",
        help="reference samples before the trust gate applies (default 10)",
    )
    p.add_argument(
        "--observable-ratio",
        type=float,
        metavar="R",
        help="bias_model: use a parameter once the data bring its variance below R of its"
        " prior's (default 4e-4)",
    )
    p.add_argument(
        "--max-gps-age", type=float, metavar="S", help="GPS within this of a plot, s (default 1)"
    )
    p.add_argument(
        "--max-wait",
        type=float,
        metavar="S",
        help="longest a plot waits for its reference, s (default 1)",
    )
    p.add_argument("--instance", help="instance name in alive/correction/{instance}")
    p.add_argument(
        "--max-clock-skew",
        metavar="S|off",
        help="refuse t_s further than S from the receive time (default 180); off for data on"
        " its own clock (a replay of an old recording)",
    )
    p.add_argument(
        "--reorder-scans", type=int, metavar="N", help="scans a late plot may trail by (default 0)"
    )
    p.add_argument(
        "--scan-outputs",
        action="store_true",
        default=None,
        help="publish CorrectedScan for every sensor (cheaper at high rates than CorrectedPlot)",
    )
    p.add_argument(
        "--state-dir", type=Path, metavar="DIR", help="snapshot the state here; restored at start"
    )
    p.add_argument(
        "--snapshot-interval", type=float, metavar="S", help="snapshot period (default 5 s)"
    )
    _bus_flags(p)


def _site_flag(p: argparse.ArgumentParser) -> None:
    """The `Sites` flags, the same for every command that places radars (`_sites_given`)."""
    p.add_argument(
        "--site",
        action="append",
        metavar="ID=X,Y[,Z]",
        help="a radar site in the common frame, m (repeatable)",
    )
    p.add_argument(
        "--geodetic-site",
        action="append",
        metavar="ID=LAT,LON,ALT",
        help="a radar site, WGS-84 degrees and m, for geodetic GPS fixes (repeatable)",
    )
    p.add_argument(
        "--gps-origin",
        type=float,
        nargs=3,
        metavar=("LAT", "LON", "ALT"),
        help="WGS-84 position of the common frame's origin: geodetic fixes and sites on the map",
    )
    p.add_argument(
        "--ground-range",
        action="append",
        metavar="SENSOR",
        help="a 2-D sensor whose range is ground range (repeatable; default: slant range)",
    )
    p.add_argument(
        "--default-altitude",
        type=float,
        metavar="M",
        help="height of a target (or GPS fix) that gives none, for slant range (default 0)",
    )
    p.add_argument(
        "--sigma-default-altitude", type=float, metavar="M", help="its sigma, m (default 0)"
    )


def _sites_given(args: argparse.Namespace) -> dict[str, object]:
    """The `Sites` fields the `_site_flag` flags gave (None: not given)."""
    origin = getattr(args, "gps_origin", None)
    return {
        "sites": _sites(getattr(args, "site", None), sizes=(2, 3)),
        "geodetic_sites": _sites(getattr(args, "geodetic_site", None), "--geodetic-site", (3,)),
        "gps_origin": tuple(origin) if origin else None,
        "ground_range": getattr(args, "ground_range", None),
        "default_altitude_m": getattr(args, "default_altitude", None),
        "sigma_default_altitude_m": getattr(args, "sigma_default_altitude", None),
    }


def _wait_for_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--wait-for",
        action="append",
        default=[],
        metavar="SERVICE",
        help="first wait until this service is alive (repeatable)",
    )


def _given(**values: object) -> dict[str, Any]:
    """The settings a command line gave: flags left unset fall through to the environment."""
    return {k: v for k, v in values.items() if v is not None}


def _sites(
    values: list[str] | None, flag: str = "--site", sizes: tuple[int, ...] = (2,)
) -> dict[str, tuple[float, ...]] | None:
    """ID=A,B[,C] flags as {ID: (A, B[, C])}."""
    if not values:
        return None
    out = {}
    for v in values:
        try:
            name, numbers = v.split("=", 1)
            point = tuple(float(c) for c in numbers.split(","))
            if len(point) not in sizes:
                raise ValueError(point)
        except ValueError:
            forms = " or ".join(f"ID={','.join('XYZ'[:n])}" for n in sizes)
            if flag == "--geodetic-site":
                forms = "ID=LAT,LON,ALT"
            raise SystemExit(f"errxfer: {flag} takes {forms}, got {v!r}") from None
        out[name] = point
    return out


def _pairs(values: list[str] | None, flag: str, form: str) -> dict[str, str] | None:
    """NAME=VALUE flags as {NAME: VALUE}."""
    if not values:
        return None
    bad = [v for v in values if "=" not in v]
    if bad:
        raise SystemExit(f"errxfer: {flag} takes {form}, got {bad[0]!r}")
    return dict(v.split("=", 1) for v in values)


def correction_settings(args: argparse.Namespace) -> CorrectionSettings:
    from services.correction.settings import CorrectionSettings

    given: dict[str, object] = {
        "references": args.reference,
        "sensors": args.sensor,
        "gain": args.gain,
        "c": tuple(args.c) if args.c else None,
        "azimuth": _pairs(args.azimuth, "--azimuth", "SENSOR=CONVENTION"),
        **_sites_given(args),
        "gate_probability": args.gate_probability,
        "gate_prior_sigma": tuple(args.gate_prior_sigma) if args.gate_prior_sigma else None,
        "gate_margin": args.gate_margin,
        "trust_gate_probability": args.trust_gate_probability,
        "trust_memory": args.trust_memory,
        "trust_after": args.trust_after,
        "max_gps_age_s": args.max_gps_age,
        "max_wait_s": args.max_wait,
        "state_dir": args.state_dir,
        "max_clock_skew_s": args.max_clock_skew,
        "reorder_scans": args.reorder_scans,
        "scan_outputs": args.scan_outputs,
        "snapshot_interval_s": args.snapshot_interval,
    }
    corr: dict[str, object] = {}
    if args.correlation:
        corr["model"] = args.correlation
    if args.rho:
        corr["rho"] = args.rho[0] if len(args.rho) == 1 else tuple(args.rho[:2])
    if args.alpha:
        corr["alpha_per_m"] = args.alpha[0] if len(args.alpha) == 1 else tuple(args.alpha[:2])
    if corr:
        given["correlation"] = corr
    if args.calibrator:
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
        given["calibrator"] = cal
    return CorrectionSettings(**_given(**given))


def _service_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("router", help="a zenoh router for deployments without zenohd")
    _bus_flags(p)

    p = sub.add_parser("simulate", help="stream a scenario's radar, GPS and truth like live feeds")
    _scenario_flags(p, speed_default=1.0)
    _wait_for_flag(p)
    _bus_flags(p)

    _correction_parser(sub)

    p = sub.add_parser("track", help="constant-velocity tracks from raw and corrected plots")
    p.add_argument(
        "--accel-sigma",
        type=float,
        metavar="A",
        help="white-noise acceleration, m/s² (default 0.3)",
    )
    p.add_argument(
        "--max-missed", type=int, metavar="N", help="scans without update before a drop (default 3)"
    )
    _site_flag(p)
    _bus_flags(p)

    p = sub.add_parser("view", help="log everything on the bus to Rerun")
    _viewer_flags(p)
    _bus_flags(p)

    p = sub.add_parser("tail", help="print live messages from the bus, one JSON line each")
    p.add_argument(
        "key", metavar="KEY", help="key expression under the root, e.g. corrected/** or radar/R1"
    )
    p.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    _bus_flags(p)

    p = sub.add_parser("state", help="print a sensor's bias state (a query of state/SENSOR)")
    p.add_argument("sensor", metavar="SENSOR", help="sensor id, or * for every sensor")
    p.add_argument(
        "--timeout", type=float, default=2.0, metavar="S", help="query timeout (default 2 s)"
    )
    _bus_flags(p)

    p = sub.add_parser("alive", help="exit 0 if a service is alive on the bus (health checks)")
    p.add_argument("service", metavar="SERVICE[/INSTANCE]", help="e.g. correction or correction/a")
    p.add_argument(
        "--timeout", type=float, default=2.0, metavar="S", help="query timeout (default 2 s)"
    )
    _bus_flags(p)

    _recording_parsers(sub)

    p = sub.add_parser("demo", help="the whole pipeline on 127.0.0.1, with the RMSE table")
    _scenario_flags(p, speed_default=20.0)
    p.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="the embedded router's endpoint (default: a free 127.0.0.1 port)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the figures as JSON")
    p.add_argument(
        "--save",
        type=Path,
        default=Path("demo.rrd"),
        metavar="FILE.rrd",
        help="recording (default demo.rrd)",
    )
    p.add_argument("--no-save", action="store_true", help="keep no recording")
    p.add_argument("--serve-web", action="store_true", help="serve the web viewer on 127.0.0.1")
    p.add_argument("--spawn", action="store_true", help="start a local Rerun viewer")


def _recording_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("record", help="write everything on the bus to a file, one sample a line")
    p.add_argument("file", type=Path, metavar="FILE", help="the recording (JSON lines)")
    p.add_argument("--count", type=int, metavar="N", help="stop after N samples")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    _bus_flags(p)

    p = sub.add_parser("replay", help="publish a recording with its timing, or faster")
    p.add_argument("file", type=Path, metavar="FILE", help="a recording (record or import)")
    p.add_argument(
        "--speed", type=float, default=1.0, metavar="F", help="F times the recorded pace"
    )
    p.add_argument("--fast", action="store_true", help="as fast as the bus takes it")
    p.add_argument(
        "--all", action="store_true", help="every kind, not only the feeds (radar, GPS, truth)"
    )
    _wait_for_flag(p)
    _bus_flags(p)

    p = sub.add_parser(
        "import",
        help="radar plots and GPS fixes from CSV files, as a recording to replay",
        description=(
            "Columns are documented in services/recording/csvimport.py and the README; an"
            " example is deploy/examples/feed/."
        ),
    )
    p.add_argument("--radar", type=Path, action="append", default=[], metavar="CSV")
    p.add_argument("--gps", type=Path, action="append", default=[], metavar="CSV")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="the recording")
    p.add_argument("--sensor", help="sensor id of radar files without a sensor column")
    p.add_argument("--target", help="target id of GPS files without a target column")
    p.add_argument(
        "--azimuth",
        action="append",
        default=[],
        metavar="[SENSOR=]CONVENTION",
        help="east_ccw_rad (default), east_ccw_deg, north_cw_rad or north_cw_deg; per sensor",
    )
    p.add_argument("--scan-period", type=float, metavar="S", help="scans from plot times")
    p.add_argument("--sigma-range", type=float, metavar="M", help="default range sigma, m")
    p.add_argument("--sigma-azimuth", type=float, metavar="A", help="in the azimuth's unit")
    p.add_argument("--sigma-elevation", type=float, metavar="A", help="in the azimuth's unit")
    p.add_argument("--gps-sigma", type=float, metavar="M", help="default GPS sigma, m")
    p.add_argument(
        "--column",
        action="append",
        default=[],
        metavar="NAME=HEADER",
        help="the files' header for a column, radar and GPS alike (repeatable), e.g. time_s=Time",
    )
    p.add_argument(
        "--radar-column",
        action="append",
        default=[],
        metavar="NAME=HEADER",
        help="the radar files' header for a column (repeatable; over --column)",
    )
    p.add_argument(
        "--gps-column",
        action="append",
        default=[],
        metavar="NAME=HEADER",
        help="the GPS files' header for a column (repeatable; over --column)",
    )
    p.add_argument("--root", default="errxfer", help="root of the keys (default errxfer)")


def _viewer_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--save", type=Path, metavar="FILE.rrd", help="write the recording to a file")
    p.add_argument(
        "--serve-web",
        action="store_true",
        help="serve the web viewer (127.0.0.1 unless --web-bind)",
    )
    p.add_argument("--web-bind", help="address the web viewer binds to (default 127.0.0.1)")
    p.add_argument("--spawn", action="store_true", help="start a local Rerun viewer")
    p.add_argument("--log-hz", type=float, help="batches logged per second (default 10)")
    _site_flag(p)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="errxfer",
        description="Error transfer and correction between radar measurements, over Eclipse Zenoh.",
    )
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _experiment_parser(sub)
    _schema_parser(sub)
    _deploy_config_parser(sub)
    _service_parsers(sub)
    return parser


def run_experiment(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from schemas.scenario import Scenario
    from services.experiment import report
    from services.experiment.montecarlo import sweep

    if args.runs < 1:
        raise SystemExit("errxfer experiment: --runs must be >= 1")
    if args.rho is not None and not all(0.0 <= r <= 1.0 for r in args.rho):
        raise SystemExit(f"errxfer experiment: every --rho must be in [0, 1], got {args.rho}")
    data = Scenario.load(args.scenario).model_dump(exclude_unset=True) if args.scenario else {}
    correlation = dict(data.get("correlation", {}))
    if args.correlation:
        correlation["model"] = args.correlation
    data["correlation"] = correlation
    if args.gain:
        data["gain"] = args.gain
    scenario = Scenario.model_validate(data)
    rhos: Sequence[float] | None = args.rho
    if rhos is None and "rho" not in correlation and "alpha_per_m" not in correlation:
        rhos = PAPER_RHOS

    start = time.perf_counter()
    total = scenario.steps * (len(rhos) if rhos is not None else 1)
    with tqdm(total=total, desc="experiment", unit="scan", disable=None, leave=False) as bar:
        try:
            results = sweep(scenario, rhos, args.runs, args.seed, progress=bar.update)
        except ValueError as exc:
            raise SystemExit(f"errxfer experiment: {exc}") from None
    elapsed = time.perf_counter() - start

    print(
        f"errxfer experiment: {args.runs} runs x {scenario.steps} scans x {len(results)} rho, "
        f"gain {scenario.gain}, correlation {scenario.correlation.model}, seed {args.seed}, "
        f"calibrator {scenario.calibrator.kind}"
    )
    print(report.table(results))
    print(f"\ntook {elapsed:.2f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = report.document(results, args.runs, args.seed, rhos)
        args.json.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    if args.plot:
        report.plot(results, args.plot)
        print(f"wrote {args.plot}")
    return 0


def run_schema(args: argparse.Namespace) -> int:
    from schemas import jsonschema

    if args.check:
        stale = jsonschema.drift()
        for name in stale:
            print(f"schemas/json/{name} differs from its model; run `errxfer schema`")
        return 1 if stale else 0
    for path in jsonschema.write():
        print(f"wrote {path}")
    return 0


def run_deploy_config(args: argparse.Namespace) -> int:
    from services.deploy import files
    from services.deploy.plan import router_json5

    deployment = files.load(args.deployment)
    if args.check:
        router = args.out / "zenoh" / "router.json5"
        expected = router_json5(deployment, str(args.deployment))
        if not router.is_file() or router.read_text(encoding="utf-8") != expected:
            print(f"{router} differs from {args.deployment}; run errxfer deploy-config")
            return 1
        return 0
    for path in files.write(deployment, str(args.deployment), args.out):
        print(f"wrote {path}")
    return 0


def run_router(args: argparse.Namespace) -> int:
    from services.bus.lifecycle import stop_on_signals
    from services.bus.node import Node

    bus = bus_settings(args, mode="router", listen=["tcp/127.0.0.1:7447"], connect=[])
    stop = stop_on_signals()
    with Node(bus, "router") as node:
        node.declare_alive()
        print(f"errxfer router: {bus.mode} on {', '.join(bus.listen) or '-'}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


def run_simulate(args: argparse.Namespace) -> int:
    from services.bus.lifecycle import stop_on_signals
    from services.simulator.service import publish_feed

    scenario = load_scenario(args)
    if "start_s" not in scenario.feed.model_fields_set:
        scenario = near_wall_clock(scenario, None if args.fast else args.speed)
    stop = stop_on_signals()
    counts = publish_feed(
        scenario,
        args.seed,
        bus_settings(args),
        stop,
        None if args.fast else args.speed,
        tuple(args.wait_for),
    )
    print("errxfer simulate: published " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0


def near_wall_clock(scenario: Scenario, speed: float | None) -> Scenario:
    """The scenario stamped as a live feed would be: its data time runs at `speed` times the
    wall clock (None: as fast as the bus takes it), and is nearest it half-way, so that a
    correction checking the clock (`max_clock_skew_s`) takes it."""
    ahead_s = scenario.steps * scenario.dt_s * (1.0 - 1.0 / speed if speed else 1.0)
    feed = scenario.feed.model_copy(update={"start_s": max(0.0, time.time() - ahead_s / 2)})
    return scenario.model_copy(update={"feed": feed})


def run_correct(args: argparse.Namespace) -> int:
    from services.bus.lifecycle import stop_on_signals
    from services.correction.service import CorrectionService

    service = CorrectionService(correction_settings(args), bus_settings(args), args.instance)
    service.run(stop_on_signals())
    return 0


def tracker_settings(args: argparse.Namespace) -> TrackerSettings:
    from services.tracker.service import TrackerSettings

    given = {
        "accel_sigma_mps2": args.accel_sigma,
        "max_missed_scans": args.max_missed,
        **_sites_given(args),
    }
    return TrackerSettings(**_given(**given))


def run_track(args: argparse.Namespace) -> int:
    from services.bus.lifecycle import stop_on_signals
    from services.tracker.service import TrackerService

    TrackerService(tracker_settings(args), bus_settings(args)).run(stop_on_signals())
    return 0


def viewer_settings(args: argparse.Namespace, **extra: object) -> ViewerSettings:
    from services.viewer.service import ViewerSettings

    rerun_urls = [c for c in getattr(args, "connect", None) or [] if c.startswith("rerun")]
    given = {
        "save": args.save,
        "connect": rerun_urls[0] if rerun_urls else None,
        "serve_web": args.serve_web or None,
        "web_bind": getattr(args, "web_bind", None),
        "spawn": args.spawn or None,
        "log_hz": getattr(args, "log_hz", None),
        **_sites_given(args),
    } | extra
    return ViewerSettings(**_given(**given))


def run_view(args: argparse.Namespace) -> int:
    from services.bus.lifecycle import stop_on_signals
    from services.viewer.service import ViewerService

    ViewerService(viewer_settings(args), bus_settings(args)).run(stop_on_signals())
    return 0


def run_demo_command(args: argparse.Namespace) -> int:
    from services import demo
    from services.bus.lifecycle import stop_on_signals

    scenario = load_scenario(args)
    viewer = viewer_settings(args, save=None if args.no_save else args.save)
    stop = stop_on_signals()
    result = demo.run_demo(
        scenario, args.seed, None if args.fast else args.speed, args.listen, viewer, stop=stop
    )
    print(
        f"errxfer demo: {result.scans} scans, {sum(result.published.values())} messages published, "
        f"{result.rejected} rejected, {'drained' if result.drained else 'NOT drained'}"
    )
    print(demo.table(result))
    print(f"\ntook {result.wall_s:.2f} s")
    if viewer.save is not None:
        print(f"wrote {viewer.save}")
    if args.json:
        demo.write_json(result, args.json)
        print(f"wrote {args.json}")
    return 0 if result.drained or stop.is_set() else 1


def run_tail(args: argparse.Namespace) -> int:
    from services.bus.inbox import Inbox
    from services.bus.lifecycle import stop_on_signals
    from services.bus.node import Node

    bus = bus_settings(args)
    stop = stop_on_signals()
    inbox = Inbox(10_000, "ring")
    shown = 0
    with Node(bus, "tail") as node:
        node.subscribe(f"{bus.root}/{args.key}", inbox)
        while not stop.is_set() and (args.count is None or shown < args.count):
            item = inbox.get(0.2)
            if item is None:
                continue
            text = item.payload.decode("utf-8", errors="replace")
            try:
                payload: object = json.loads(text)
            except ValueError:  # not JSON: shown as it came
                payload = text
            line = {
                "key": item.key,
                "encoding": item.encoding,
                "t_recv": item.t_recv,
                "payload": payload,
            }
            print(json.dumps(line), flush=True)
            shown += 1
    if inbox.dropped:
        print(
            f"errxfer tail: {inbox.dropped} messages dropped (printing was slower than the bus)",
            file=sys.stderr,
        )
    return 0


def bearing_summary(state: Any) -> str:
    """A BiasState's bearing offset in the sensor's own azimuth convention, beside the bus's."""
    sigma = state.sigma_azimuth_offset
    unit = "deg" if state.azimuth_convention.endswith("_deg") else "rad"
    pm = "" if sigma is None else f" ± {sigma:.4g}"
    return (
        f"{state.sensor_id}: azimuth offset {state.azimuth_offset:+.4g}{pm} {unit}"
        f" ({state.azimuth_convention}); bus bearing offset {state.bearing_rad:+.4g} rad"
        " (east_ccw_rad)"
    )


def run_state(args: argparse.Namespace) -> int:
    from schemas import codec
    from schemas.keys import Keys
    from schemas.messages import BiasState
    from services.bus.node import Node

    bus = bus_settings(args)
    with Node(bus, "state") as node:
        replies = node.query_now(Keys(bus.root).state(args.sensor), timeout_s=args.timeout)
    for _, payload in sorted(replies):
        state = codec.decode(BiasState, payload)
        print(state.model_dump_json(indent=2))
        print(bearing_summary(state), file=sys.stderr)
    if not replies:
        print(f"errxfer state: no correction service answered for {args.sensor!r}", file=sys.stderr)
    return 0 if replies else 1


def run_alive(args: argparse.Namespace) -> int:
    from schemas.keys import Keys
    from services.bus.node import Node

    bus = bus_settings(args)
    service, _, instance = args.service.partition("/")
    with Node(bus, "health") as node:
        alive = node.alive(Keys(bus.root).alive(service, instance or "*"), timeout_s=args.timeout)
    for key in alive:
        print(key)
    return 0 if alive else 1


def run_record(args: argparse.Namespace) -> int:
    from services.bus.lifecycle import stop_on_signals
    from services.recording.service import RecorderService

    stop = stop_on_signals()
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    with args.file.open("w", encoding="utf-8") as out:
        recorder = RecorderService(out, bus_settings(args), stop, args.count)
        recorder.run(stop)
    print(f"errxfer record: {recorder.written} samples to {args.file}", file=sys.stderr)
    return 0


def run_replay(args: argparse.Namespace) -> int:
    from services.bus.lifecycle import stop_on_signals
    from services.recording.format import RecordingError
    from services.recording.service import FEEDS, replay

    try:
        counts = replay(
            args.file,
            bus_settings(args),
            stop_on_signals(),
            None if args.fast else args.speed,
            None if args.all else FEEDS,
            tuple(args.wait_for),
        )
    except RecordingError as exc:
        print(f"errxfer replay: {exc}", file=sys.stderr)
        return 2
    print("errxfer replay: published " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0


def run_import(args: argparse.Namespace) -> int:
    from schemas.keys import Keys
    from services.core.frames import AzimuthConvention
    from services.recording import csvimport, format

    try:
        per_sensor = dict(a.split("=", 1) for a in args.azimuth if "=" in a)
        default = [a for a in args.azimuth if "=" not in a]
        radar_columns, gps_columns = csvimport.column_maps(
            _pairs(args.column, "--column", "NAME=HEADER") or {},
            _pairs(args.radar_column, "--radar-column", "NAME=HEADER") or {},
            _pairs(args.gps_column, "--gps-column", "NAME=HEADER") or {},
        )
        mapping = csvimport.CsvMapping(
            radar_columns=radar_columns,
            gps_columns=gps_columns,
            azimuth={k: AzimuthConvention(v) for k, v in per_sensor.items()},
            default_azimuth=AzimuthConvention(default[-1] if default else "east_ccw_rad"),
            sensor=args.sensor,
            target=args.target,
            scan_period_s=args.scan_period,
            sigma_range_m=args.sigma_range,
            sigma_azimuth=args.sigma_azimuth,
            sigma_elevation=args.sigma_elevation,
            gps_sigma_m=args.gps_sigma,
        )
    except ValueError as exc:
        print(f"errxfer import: {exc}", file=sys.stderr)
        return 2
    plots, errors = csvimport.radar_plots(
        [row for path in args.radar for row in csvimport.read_rows(path)], mapping
    )
    fixes, gps_errors = csvimport.gps_fixes(
        [row for path in args.gps for row in csvimport.read_rows(path)], mapping
    )
    for error in errors + gps_errors:
        print(f"errxfer import: skipped {error}", file=sys.stderr)
    with args.out.open("w", encoding="utf-8") as out:
        n = format.write(out, args.root, csvimport.records(plots, fixes, Keys(args.root)))
    skipped = len(errors) + len(gps_errors)
    print(
        f"errxfer import: {len(plots)} plots and {len(fixes)} GPS fixes ({n} samples) to "
        f"{args.out}; {skipped} rows skipped"
    )
    return 1 if skipped else 0


COMMANDS = {
    "experiment": run_experiment,
    "schema": run_schema,
    "deploy-config": run_deploy_config,
    "router": run_router,
    "simulate": run_simulate,
    "correct": run_correct,
    "track": run_track,
    "view": run_view,
    "demo": run_demo_command,
    "tail": run_tail,
    "state": run_state,
    "alive": run_alive,
    "record": run_record,
    "replay": run_replay,
    "import": run_import,
}


def main(argv: Sequence[str] | None = None) -> int:
    import logging

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from services.bus.settings import InsecureBus

    try:
        return COMMANDS[args.command](args)
    except InsecureBus as e:
        print(f"errxfer: refusing to start: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
