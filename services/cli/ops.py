"""Looking at a running bus: `tail` (live messages), `state` (a sensor's bias), `alive`."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from errxfer.services.cli.bus import add_bus_arguments, bus_settings


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("tail", help="print live messages from the bus, one JSON line each")
    p.set_defaults(run=run_tail)
    p.add_argument(
        "key", metavar="KEY", help="key expression under the root, e.g. corrected/** or radar/R1"
    )
    p.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    add_bus_arguments(p)

    p = sub.add_parser("state", help="print a sensor's bias state (a query of state/SENSOR)")
    p.set_defaults(run=run_state)
    p.add_argument("sensor", metavar="SENSOR", help="sensor id, or * for every sensor")
    p.add_argument(
        "--timeout", type=float, default=2.0, metavar="S", help="query timeout (default 2 s)"
    )
    add_bus_arguments(p)

    p = sub.add_parser("alive", help="exit 0 if a service is alive on the bus (health checks)")
    p.set_defaults(run=run_alive)
    p.add_argument("service", metavar="SERVICE[/INSTANCE]", help="e.g. correction or correction/a")
    p.add_argument(
        "--timeout", type=float, default=2.0, metavar="S", help="query timeout (default 2 s)"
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
