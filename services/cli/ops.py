"""Looking at a running bus: `tail` (live messages), `state` (a sensor's bias), `alive`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from errxfer.services.cli.bus import add_bus_arguments, bus_settings
from errxfer.services.cli.options import bounded, command


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = command(
        sub,
        "tail",
        "print live messages from the bus, one JSON line each",
        [
            "errxfer tail 'corrected/**'  # every corrected plot and scan",
            "errxfer tail 'rejected/**' --count 10  # the next ten rejections",
            "errxfer tail radar/R1 --connect tcp/10.0.0.2:7447 --plain-tcp",
        ],
    )
    p.set_defaults(run=run_tail)
    p.add_argument(
        "key", metavar="KEY", help="key expression under the root, e.g. corrected/** or radar/R1"
    )
    p.add_argument("--count", type=bounded(int, ge=1), metavar="N", help="stop after N messages")
    add_bus_arguments(p)

    _query(
        command(
            sub,
            "state",
            "print a sensor's bias state (a query of state/SENSOR)",
            ["errxfer state R1  # R1's bias, as JSON", "errxfer state '*' --timeout 5"],
        ),
        run_state,
        "sensor",
        "SENSOR",
        "sensor id, or * for every sensor",
    )
    _query(
        command(
            sub,
            "alive",
            "exit 0 if a service is alive on the bus (health checks)",
            [
                "errxfer alive correction  # any correction service",
                "errxfer alive correction/a --timeout 5 --connect-timeout 5",
            ],
        ),
        run_alive,
        "service",
        "SERVICE[/INSTANCE]",
        "e.g. correction or correction/a",
    )


def _query(
    p: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], int],
    name: str,
    metavar: str,
    help: str,
) -> None:
    """A command that asks the bus one question (state, alive): its subject, its timeout."""
    p.set_defaults(run=run)
    p.add_argument(name, metavar=metavar, help=help)
    p.add_argument(
        "--timeout", type=bounded(float, gt=0), default=2.0, metavar="S", help="query timeout, s"
    )
    add_bus_arguments(p)


def run_tail(args: argparse.Namespace) -> int:
    from errxfer.services.bus.lifecycle import stop_on_signals
    from errxfer.services.recording.tail import tail

    result = tail(bus_settings(args), args.key, sys.stdout, stop_on_signals(), args.count)
    if result.dropped:
        print(
            f"errxfer tail: {result.dropped} messages dropped (printing was slower than the bus)",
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


def quality_summary(state: Any) -> str | None:
    """A BiasState's references, α and leave-one-out quality in a line (None before any)."""
    parts = []
    if state.references or state.dropped:
        dropped = "".join(f"; {r} dropped: {why}" for r, why in state.dropped.items())
        parts.append(f"references {', '.join(state.references) or 'none'}{dropped}")
    if state.alpha is not None and state.alpha.range_per_m is not None:
        a = state.alpha
        sd = "" if a.sd_range_per_m is None else f" ± {a.sd_range_per_m:.2g}"
        pairs = "" if a.source == "configured" else f", {a.pairs} pairs"
        parts.append(f"α {a.range_per_m:.3g}{sd} /m in range ({a.source}{pairs})")
    q = state.quality
    if q is not None:
        parts.append(
            f"leave-one-out RMSE {q.rmse_position_m:.1f} m, NEES {q.nees:.2f} in"
            f" [{q.nees_low:.2f}, {q.nees_high:.2f}] over {q.samples}"
            + (f"; ALARM: {q.reason}" if q.alarm else "")
        )
    return f"{state.sensor_id}: " + "; ".join(parts) if parts else None


def run_state(args: argparse.Namespace) -> int:
    from errxfer.schemas import codec
    from errxfer.schemas.keys import Keys
    from errxfer.schemas.messages import BiasState
    from errxfer.services.bus.node import Node

    bus = bus_settings(args)
    with Node(bus, "state") as node:
        replies = node.query_now(Keys(bus.root).state(args.sensor), timeout_s=args.timeout)
    for _, payload in sorted(replies):
        state = codec.decode(BiasState, payload)
        print(state.model_dump_json(indent=2))
        print(bearing_summary(state), file=sys.stderr)
        summary = quality_summary(state)
        if summary is not None:
            print(summary, file=sys.stderr)
    if not replies:
        print(f"errxfer state: no correction service answered for {args.sensor!r}", file=sys.stderr)
    return 0 if replies else 1


def run_alive(args: argparse.Namespace) -> int:
    from errxfer.schemas.keys import Keys
    from errxfer.services.bus.node import Node

    bus = bus_settings(args)
    service, _, instance = args.service.partition("/")
    with Node(bus, "health") as node:
        alive = node.alive(Keys(bus.root).alive(service, instance or "*"), timeout_s=args.timeout)
    for key in alive:
        print(key)
    return 0 if alive else 1
