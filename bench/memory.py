"""Memory per sensor state and per reference GPS history, with many of each.

    python -m bench.memory [--count 1000]

Counted with tracemalloc (numpy's buffers included): `count` sensors that have each closed 20
scans of 10 labelled plots (one reference), and apart from them `count` reference targets with
full GPS histories (600 fixes: one minute at 10 Hz), each beside an engine with none.
"""

from __future__ import annotations

import argparse
import resource
import tracemalloc

from errxfer.schemas import GpsFix, RadarPlot
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.settings import CorrectionSettings


def traced(fn) -> int:  # type: ignore[no-untyped-def]
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    keep = fn()
    used = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    del keep
    return used


def sensors(n: int) -> CorrectionEngine:
    engine = CorrectionEngine(CorrectionSettings(references=["T0"]).engine_config())
    for s in range(n):
        for k in range(20):
            for p in range(10):
                engine.take_plot(
                    RadarPlot(
                        sensor_id=f"S{s}",
                        scan=k,
                        plot_id=p,
                        t_s=float(k),
                        target_id=f"T{p}",
                        range_m=30_000.0,
                        bearing_rad=0.5,
                        sigma_range_m=100.0,
                        sigma_bearing_rad=0.001,
                    ),
                    float(k),
                )
            engine.on_tick(1e9)
    return engine


def histories(n: int) -> CorrectionEngine:
    engine = CorrectionEngine(
        CorrectionSettings(references=[f"T{i}" for i in range(n)]).engine_config()
    )
    for i in range(n):
        for j in range(600):
            engine.take_gps(
                GpsFix(target_id=f"T{i}", t_s=j * 0.1, x_m=1000.0 + i, y_m=2000.0, sigma_m=1.0),
                j * 0.1,
            )
    return engine


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--count", type=int, default=1000)
    n = parser.parse_args().count
    empty = traced(lambda: CorrectionEngine(CorrectionSettings().engine_config()))
    per_sensor = (traced(lambda: sensors(n)) - empty) / n
    per_history = (traced(lambda: histories(n)) - empty) / n
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"errxfer memory benchmark, {n} sensors; apart, {n} references")
    print(f"  per sensor state (calibration, open scan, counters): {per_sensor / 1024:7.2f} KiB")
    print(f"  per reference GPS history (600 fixes)              : {per_history / 1024:7.2f} KiB")
    print(f"  the empty engine                                   : {empty / 1024:7.2f} KiB")
    print(f"  process peak RSS                                   : {rss:7.1f} MiB")


if __name__ == "__main__":
    main()
