"""Where each radar stands and what its range means: the site flags of correct, track, view and
demo, and their one translation into settings fields (`site_settings`)."""

from __future__ import annotations

import argparse
from typing import Any

from pydantic_settings import BaseSettings

from errxfer.services.cli.options import UsageError, setting_help, unset_dropped


def add_site_arguments(p: argparse.ArgumentParser, model: type[BaseSettings]) -> None:
    """The `services.sites.Sites` flags, the same for every command that places radars."""
    p.add_argument(
        "--site",
        action="append",
        metavar="ID=X,Y[,Z]",
        help=setting_help(model, "sites", "a radar site in the common frame, m (repeatable)"),
    )
    p.add_argument(
        "--geodetic-site",
        action="append",
        metavar="ID=LAT,LON,ALT",
        help=setting_help(
            model,
            "geodetic_sites",
            "a radar site, WGS-84 degrees and m, for geodetic GPS fixes (repeatable)",
        ),
    )
    p.add_argument(
        "--gps-origin",
        type=float,
        nargs=3,
        metavar=("LAT", "LON", "ALT"),
        help=setting_help(
            model,
            "gps_origin",
            "WGS-84 position of the common frame's origin: geodetic fixes and sites on the map",
        ),
    )
    p.add_argument(
        "--ground-range",
        action="append",
        metavar="SENSOR",
        help=setting_help(
            model,
            "ground_range",
            "a 2-D sensor whose range is ground range (repeatable; others: slant range)",
        ),
    )
    p.add_argument(
        "--default-altitude",
        type=float,
        metavar="M",
        help=setting_help(
            model,
            "default_altitude_m",
            "height of a target (or GPS fix) that gives none, for slant range",
        ),
    )
    p.add_argument(
        "--sigma-default-altitude",
        type=float,
        metavar="M",
        help=setting_help(model, "sigma_default_altitude_m", "its sigma, m"),
    )


def site_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The settings fields the site flags gave (those of `add_site_arguments`)."""
    return unset_dropped(
        sites=_sites(getattr(args, "site", None), "--site", (2, 3)),
        geodetic_sites=_sites(getattr(args, "geodetic_site", None), "--geodetic-site", (3,)),
        gps_origin=tuple(args.gps_origin) if getattr(args, "gps_origin", None) else None,
        ground_range=getattr(args, "ground_range", None),
        default_altitude_m=getattr(args, "default_altitude", None),
        sigma_default_altitude_m=getattr(args, "sigma_default_altitude", None),
    )


def _sites(
    values: list[str] | None, flag: str, sizes: tuple[int, ...]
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
            raise UsageError(f"{flag} takes {forms}, got {v!r}") from None
        out[name] = point
    return out
