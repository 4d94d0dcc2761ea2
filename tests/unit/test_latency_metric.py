"""The correction's latency histogram against an independent count: each plot that goes out is
counted once, in the bucket of its own wait (the pass's publish time less the time its message
came), over a seeded stream of Arrow scans (some sent in two parts), lone plots, plots refused,
references that never go out, a scan that reopens and scans forgotten."""

from __future__ import annotations

import math

import numpy as np
import pytest

from errxfer.schemas import codec, columns
from errxfer.schemas.columns import RadarScanColumns
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import GpsFix, RadarPlot
from errxfer.schemas.scenario import Correlation
from errxfer.services.bus import clock
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.metrics import LATENCY_BUCKETS_S
from errxfer.services.bus.settings import BusSettings
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.demo import free_endpoint

KEYS = Keys()
PERIOD_S = 1.0


def plots_of(
    rng: np.random.Generator, sensor: str, k: int, n: int, first_id: int
) -> list[RadarPlot]:
    """n plots of scan k, T1 (the reference, at the radar's origin frame) the first when
    first_id is 0."""
    t = k * PERIOD_S
    ref_xy = np.array([20_000.0 - 150 * t, 30_000.0])
    out = []
    for i in range(first_id, first_id + n):
        r, b = cartesian_to_polar(ref_xy + np.array([0.0, 500.0 * i])) + rng.normal(0, [100, 1e-3])
        out.append(
            RadarPlot(
                sensor_id=sensor,
                scan=k,
                plot_id=i,
                t_s=t,
                target_id=f"T{i + 1}",
                range_m=float(r),
                bearing_rad=float(b),
                sigma_range_m=100.0,
                sigma_bearing_rad=0.001,
            )
        )
    return out


def arrow(sensor: str, k: int, plots: list[RadarPlot]) -> tuple[str, bytes, str]:
    payload, encoding = columns.encode(
        columns.of_rows(RadarScanColumns, sensor, k, plots), arrow=True
    )
    return KEYS.radar_scan(sensor), payload, encoding


def lone(plot: RadarPlot) -> tuple[str, bytes, str]:
    return KEYS.radar(plot.sensor_id), codec.encode(plot), codec.encoding(RadarPlot)


def fix(k: int) -> tuple[str, bytes, str]:
    t = k * PERIOD_S
    gps = GpsFix(target_id="T1", t_s=t, x_m=20_000.0 - 150 * t, y_m=30_000.0, sigma_m=1.0)
    return KEYS.gps("T1"), codec.encode(gps), codec.encoding(GpsFix)


def passes(seed: int) -> list[tuple[float, list[tuple[str, bytes, str]]]]:
    """The stream, pass by pass, each with the wait before it: R1 sends Arrow scans of 1-300
    plots, T1's first (a reference: never out, its scan forgotten), a few in two parts (the
    second a pass later: refused late), the fix a pass late now and then (the plots wait for
    it); R2 its plots one by one, half a pass and the rest the next or, now and then, after a
    silence its scan times out in (it reopens for them); now and then a scan of R3 (no
    reference: out uncorrected) and a plot of R2's scan long closed (refused late)."""
    rng = np.random.default_rng(seed)
    out: list[tuple[float, list[tuple[str, bytes, str]]]] = []  # (wait before, samples)
    for k in range(24):
        n1 = int(rng.integers(1, 300))
        scan1 = plots_of(rng, "R1", k, n1, 0)
        split = int(rng.integers(1, n1)) if n1 > 2 and rng.random() < 0.3 else n1
        scan2 = plots_of(rng, "R2", k, int(rng.integers(1, 20)), 0)
        late_fix = rng.random() < 0.3  # the scan's plots wait for it
        first = [] if late_fix else [fix(k)]
        first += [arrow("R1", k, scan1[:split]), *(lone(p) for p in scan2[: len(scan2) // 2])]
        out.append((PERIOD_S / 2, first))
        if rng.random() < 0.3:
            out.append((3 * PERIOD_S, []))  # R2's scan times out
        rest = [fix(k)] if late_fix else []
        rest += [lone(p) for p in scan2[len(scan2) // 2 :]]
        if split < n1:
            rest.append(arrow("R1", k, scan1[split:]))
        if rng.random() < 0.3:
            rest.append(arrow("R3", k, plots_of(rng, "R3", k, 5, 1)))  # out uncorrected
        if k > 4 and rng.random() < 0.3:
            rest.append(lone(plots_of(rng, "R2", k - 4, 1, 40)[0]))  # late: refused
        out.append((PERIOD_S / 2, rest))
    return out


@pytest.mark.parametrize("seed", [1, 2])
def test_each_plot_out_is_counted_once_at_its_own_wait(monkeypatch, seed):
    settings = CorrectionSettings(
        references=["T1"], correlation=Correlation(rho=0.9), max_clock_skew_s=None
    )
    bus = BusSettings(mode="peer", listen=[free_endpoint()], connect=[])
    service = CorrectionService(settings, bus, f"latency{seed}")
    now = {"t": 1000.0}
    monkeypatch.setattr(clock, "now", lambda: now["t"])  # the publish time of a pass
    engine = service.engine
    settle = engine.settle
    went_out: list[list[tuple[str, int, int]]] = []  # per tick, the plots the engine let go

    def settled(at: float) -> list[columns.Columns]:
        batches = settle(at)
        went_out.append(
            [(b.sensor_id, b.scan, i) for b in batches for i in b.data["plot_id"].tolist()]
        )
        return batches

    monkeypatch.setattr(engine, "settle", settled)
    came: dict[tuple[str, int, int], float] = {}  # each plot's latest arrival not counted yet
    want: list[float] = []
    t = now["t"]
    with service.opened():
        for wait, items in passes(seed):
            t += wait
            received = []
            for key, payload, encoding in items:
                t += 0.004
                received.append(Received(key, payload, encoding, t))
                model = KEYS.schema(key)
                assert model is not None
                message = columns.decode_sample(model, payload, encoding)
                rows: list[tuple[str, int, int]] = []
                if isinstance(message, columns.Columns):
                    ids = message.data["plot_id"].tolist()
                    rows = [(message.sensor_id, message.scan, i) for i in ids]
                elif isinstance(message, RadarPlot):
                    rows = [(message.sensor_id, message.scan, message.plot_id)]
                for row in rows:
                    came[row] = t
            now["t"] = t + 0.01
            service.serve(received)
            for plot in went_out.pop():
                want.append(now["t"] - came.pop(plot))  # KeyError: out twice, or never came
    reopened = sum(
        engine.bias_state(s, None).counters.get("scans_reopened", 0) for s in engine.sensors
    )
    assert reopened > 0 and len(want) > 1000
    assert ("R1", 0, 0) in came and ("R1", 0) not in service._received  # a reference, forgotten
    hist = service.metrics.latency
    counts = [b.get() for b in hist._buckets]
    expected = np.bincount(np.searchsorted(LATENCY_BUCKETS_S, want), minlength=len(counts))
    assert counts == expected.tolist()
    assert hist._sum.get() == pytest.approx(math.fsum(want), abs=1e-9)
