"""Schema-valid but implausible messages, as a faulty feed or an attacker would send them, and
the good stream they are thrown into (for the property tests of the correction service).

The good stream: two radars, R1 at the origin and R2 at (3 km, -2 km), a labelled reference T1
with GPS at 10 Hz and a second target T2, stamped near the wall clock. Each attack is made at
its place in the stream, from what the stream is there (its time, its scans), so that it is
implausible for sure: a time further than the bounds from its source's, a scan number beyond
what the time allows or going back while time goes on, a fix at a radar site or implying an
impossible speed, a radar or a reference nobody configured, anything at all from a radar
nobody else uses.
"""

from __future__ import annotations

from dataclasses import dataclass

from hypothesis import strategies as st

from errxfer.schemas import codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.schemas.scenario import Scenario
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed

SITES = {"R1": (0.0, 0.0), "R2": (3000.0, -2000.0)}
JUMP_S = CorrectionSettings.model_fields["max_time_jump_s"].default
SCAN_JUMP = CorrectionSettings.model_fields["max_scan_jump"].default


def scenario(start_s: float, steps: int) -> Scenario:
    return Scenario.model_validate(
        {
            "steps": steps,
            "correlation": {"rho": 0.9},
            "targets": [
                {
                    "id": "T1",
                    "reference": True,
                    "start_m": [20000, 30000],
                    "velocity_mps": [-150, 0],
                },
                {"id": "T2", "start_m": [20000, 30500], "velocity_mps": [-150, 0]},
            ],
            "sensors": [
                {"id": "R1", "bias": {"range_m": 80.0, "bearing_rad": 0.002}},
                {"id": "R2", "site": {"x_m": 3000.0, "y_m": -2000.0}, "bias": {"range_m": -60.0}},
            ],
            "feed": {"start_s": start_s, "truth": False},
        }
    )


def good_stream(start_s: float, steps: int) -> list[RadarPlot | GpsFix]:
    return [m for m in feed(scenario(start_s, steps), 3) if isinstance(m, RadarPlot | GpsFix)]


def settings(**overrides: object) -> CorrectionSettings:
    """The service as deployed (its default bounds, the clock check on), for this range."""
    values = {"references": ["T1", "T5"], "sites": SITES, "correlation": {"rho": 0.9}}
    return CorrectionSettings.model_validate(values | overrides)


@dataclass(frozen=True)
class Recipe:
    """How to forge one message at its place: which kind, and numbers in [0, 1) that place it
    within the kind's implausible region (hypothesis shrinks them, not the messages)."""

    position: int
    kind: str
    u: tuple[float, float, float, float]
    big: int


KINDS = (
    "plot_time",
    "plot_scan_ahead",
    "plot_scan_back",
    "plot_new_sensor",
    "fix_time",
    "fix_at_site",
    "fix_speed",
    "fix_other_reference",
    "fix_unknown_reference",
)


def established(stream: list[RadarPlot | GpsFix]) -> int:
    """The first position at which every source of the stream has sent: attacks come after it
    (before a source's first sample there is nothing to judge a sample by but the service's
    clock, and a forged first sample within its skew is the source's until the real one has
    confirmed itself, `confirm_samples` later)."""
    firsts: dict[str, int] = {}
    for i, m in enumerate(stream):
        firsts.setdefault(m.sensor_id if isinstance(m, RadarPlot) else m.target_id, i)
    return max(firsts.values())


def recipes(stream: list[RadarPlot | GpsFix]) -> st.SearchStrategy[Recipe]:
    unit = st.floats(min_value=0.0, max_value=1.0, exclude_max=True)
    return st.builds(
        Recipe,
        st.integers(established(stream), len(stream) - 1),
        st.sampled_from(KINDS),
        st.tuples(unit, unit, unit, unit),
        st.integers(0, 10**15),
    )


def forge(r: Recipe, stream: list[RadarPlot | GpsFix], keys: Keys) -> tuple[str, bytes]:
    """The key and payload of the recipe's message, made at its place in the stream."""
    here = stream[: r.position + 1]
    t = here[-1].t_s
    last_fix = next(m for m in reversed(here) if isinstance(m, GpsFix))
    plot = next((m for m in reversed(here) if isinstance(m, RadarPlot)), None)
    u0, u1, u2, u3 = r.u
    sign = 1.0 if u1 < 0.5 else -1.0
    # from its source's time: 40-170 s (the sensor's own times refuse it), or 200 s to 4e9 s
    # (the service's clock does first)
    far = JUMP_S + 10.0 + 260.0 * u0 if u0 < 0.5 else 200.0 * (1.0 + 2e7 * (2 * u0 - 1) ** 4)
    sensor = "R1" if u3 < 0.5 else "R2"
    if r.kind.startswith("plot"):
        mine = [m for m in here if isinstance(m, RadarPlot) and m.sensor_id == sensor]
        base = mine[-1] if mine else (plot or next(m for m in stream if isinstance(m, RadarPlot)))
        scan = mine[-1].scan if mine else 0
        fields: dict[str, object] = {"sensor_id": sensor, "plot_id": r.big % 1000}
        if r.kind == "plot_time" or (r.kind != "plot_new_sensor" and not mine):
            fields |= {"t_s": _clip(t + sign * far), "scan": r.big}
        elif r.kind == "plot_scan_ahead":
            fields |= {"t_s": t + u2, "scan": scan + SCAN_JUMP + 10 + r.big}
        elif r.kind == "plot_scan_back":
            # later than any plot of the sensor, with a scan number before its latest
            fields |= {"t_s": t + 1.0 + u2 * 20.0, "scan": r.big % max(scan, 1)}
            if scan == 0:
                fields |= {"t_s": _clip(t + sign * far)}
        else:  # a radar nobody configured: anything goes, and it touches no other
            fields |= {"sensor_id": "R7", "t_s": t + 100.0 * (u2 - 0.5), "scan": r.big}
        fields |= {
            "target_id": (None, "T1", "T2", "T5")[int(u2 * 4)],
            "range_m": 1e6 * u0,
            "bearing_rad": 3.14159 * (2 * u1 - 1),
        }
        message = base.model_copy(update=fields)
        return keys.radar(message.sensor_id), codec.encode(message)
    x, y = last_fix.x_m or 0.0, last_fix.y_m or 0.0
    if r.kind == "fix_time":
        fix = last_fix.model_copy(
            update={"t_s": _clip(t + sign * far), "x_m": 1e5 * (u2 - 0.5), "y_m": 1e5 * u3}
        )
    elif r.kind == "fix_at_site":
        sx, sy = SITES[sensor]
        fix = last_fix.model_copy(
            update={"t_s": t + u2 * 0.09, "x_m": sx + 50.0 * u0, "y_m": sy - 50.0 * u1}
        )
    elif r.kind == "fix_speed":
        dt = 0.001 + u2
        jump = 1500.0 * (t + dt - last_fix.t_s) + 60.0 + 1e6 * u0  # 60 m > 5·√2 GPS sigmas
        fix = last_fix.model_copy(update={"t_s": t + dt, "x_m": x + jump, "y_m": y - 1e3 * u1})
    else:
        target = "T5" if r.kind == "fix_other_reference" else "T9"
        fix = last_fix.model_copy(
            update={"target_id": target, "t_s": _clip(t + 400 * (u2 - 0.5)), "x_m": 1e5 * u3}
        )
    return keys.gps(fix.target_id), codec.encode(fix)


def _clip(t_s: float) -> float:
    return min(max(t_s, 0.0), 1.0e10)


def interleave(
    stream: list[RadarPlot | GpsFix], attacks: list[Recipe], keys: Keys
) -> list[tuple[str, bytes, bool]]:
    """The good stream's (key, payload, True) with every attack's (key, payload, False) right
    after its position, in the order drawn."""
    out: list[tuple[str, bytes, bool]] = []
    after: dict[int, list[Recipe]] = {}
    for r in attacks:
        after.setdefault(r.position, []).append(r)
    for i, m in enumerate(stream):
        key = keys.radar(m.sensor_id) if isinstance(m, RadarPlot) else keys.gps(m.target_id)
        out.append((key, codec.encode(m), True))
        out += [(*forge(r, stream, keys), False) for r in after.get(i, [])]
    return out
