"""Plots that come one per message and are taken in one pass of the service loop are filed
together, a batch per run of one sensor's scan (`CorrectionService._file_plots`): what goes out,
and what is rejected, is what filing them one at a time gives, over real zenoh."""

from __future__ import annotations

import numpy as np

from errxfer.schemas import codec
from errxfer.schemas.codec import Refused
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import CorrectedPlot, GpsFix, Message, RadarPlot, Rejection
from errxfer.schemas.scenario import Correlation
from errxfer.services.bus.inbox import Received
from errxfer.services.bus.node import Node
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings

KEYS = Keys()
T0 = 1_000.0  # receive time of the first message, s
PLOTS = 6  # per scan and sensor, T1 (the reference) first


def plot(sensor: str, scan: int, i: int, rng: np.random.Generator) -> RadarPlot:
    xy = np.array([20_000.0 - 150.0 * scan, 30_000.0 + 500.0 * i])
    r, b = cartesian_to_polar(xy) + rng.normal(0, [100.0, 0.001]) + [60.0, 0.0015]
    return RadarPlot(
        sensor_id=sensor,
        scan=scan,
        plot_id=i,
        t_s=float(scan),
        target_id=f"T{i + 1}",
        range_m=float(r),
        bearing_rad=float(b),
        sigma_range_m=100.0,
        sigma_bearing_rad=0.001,
    )


def fix(scan: int) -> GpsFix:
    return GpsFix(
        target_id="T1", t_s=float(scan), x_m=20_000.0 - 150.0 * scan, y_m=30_000.0, sigma_m=1.0
    )


def stream() -> list[Message]:
    """Four scans: R1's alone (runs of a whole scan, broken by the next scan's GPS fix), then R1's
    and R2's interleaved plot by plot (runs of one), a duplicate in R1's third scan, and R1's last
    scan's reference plot right after the previous scan's plots without a fix between."""
    rng = np.random.default_rng(7)
    out: list[Message] = []
    for k in range(4):
        if k < 3:
            out.append(fix(k))
        r1 = [plot("R1", k, i, rng) for i in range(PLOTS)]
        if k == 2:
            r1.insert(3, r1[2])  # plot 2 again: refused as a duplicate, alone
            r2 = [plot("R2", k, i, rng) for i in range(PLOTS)]
            out += [p for pair in zip(r1, [*r2, r2[0]], strict=True) for p in pair][:-1]
        else:
            out += r1
    out.insert(len(out) - PLOTS + 1, fix(3))
    return out


def key_of(message: Message) -> str:
    if isinstance(message, GpsFix):
        return KEYS.gps(message.target_id)
    assert isinstance(message, RadarPlot)
    return KEYS.radar(message.sensor_id)


def test_plots_taken_in_one_pass_go_out_as_filed_one_by_one(client, observe):
    settings = CorrectionSettings(
        references=["T1"], correlation=Correlation(rho=0.9), max_clock_skew_s=None
    )
    messages = stream()
    end = T0 + 1e-4 * len(messages)

    # one by one: the engine, each plot filed alone
    engine = CorrectionEngine(settings.engine_config())
    refused: list[tuple[str, str]] = []
    for i, m in enumerate(messages):
        now = T0 + 1e-4 * i
        if isinstance(m, GpsFix):
            engine.take_gps(m, now)
        else:
            assert isinstance(m, RadarPlot)
            try:
                engine.take_plot(m, now)
            except Refused as exc:
                refused.append((exc.reason, exc.detail))
    want = {(p.sensor_id, p.scan, p.plot_id): p for p in engine.on_tick(end)}
    assert refused == [("duplicate", "plot 2 of scan 2 of R1 again")]
    assert len(want) == 4 * (PLOTS - 1) + (PLOTS - 1)  # R2 sent one scan

    # the service: every message taken in one pass, then its tick
    watch = observe(KEYS.corrected("**"), KEYS.rejected("**"))
    service = CorrectionService(settings, client)
    with Node(client, "correction") as node:
        service._node = node
        for i, m in enumerate(messages):
            payload, encoding = codec.encode(m), codec.encoding(type(m))
            service.take(Received(key_of(m), payload, encoding, T0 + 1e-4 * i), T0 + 1e-4 * i)
        service.tick(end)
        assert watch.wait_for(lambda s: len(s) >= len(want) + len(refused)), (
            f"got {len(watch.samples)} of {len(want) + len(refused)}"
        )
        service._node = None
    got = watch.messages(KEYS.corrected(""), KEYS)
    assert all(isinstance(p, CorrectedPlot) for p in got)
    assert sorted((p.sensor_id, p.scan, p.plot_id) for p in got) == sorted(want)
    for p in got:  # every field the same, the numbers to 1e-9
        w = want[(p.sensor_id, p.scan, p.plot_id)].model_dump()
        for field, value in p.model_dump().items():
            if isinstance(value, float) or field == "covariance":
                np.testing.assert_allclose(value, w[field], rtol=1e-9, atol=1e-9, err_msg=field)
            else:
                assert value == w[field], field
    rejections = watch.messages(KEYS.rejected(""), KEYS)
    assert all(isinstance(r, Rejection) for r in rejections)
    assert [(r.reason, r.detail, r.key) for r in rejections] == [
        (reason, detail, KEYS.radar("R1")) for reason, detail in refused
    ]
