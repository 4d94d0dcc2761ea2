"""The experiment's speed: Monte-Carlo runs per second at the default scenario, against the same
maths run by run (no vectorisation), and the wall time of the default `errxfer experiment`.

    python -m bench.experiment
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import numpy as np

from errxfer.schemas import Scenario
from errxfer.services.cli import PAPER_RHOS
from errxfer.services.config import cv_model, transfer_config
from errxfer.services.core import tracking
from errxfer.services.core.correction import Scan, initial_state, step
from errxfer.services.core.geometry import (
    diagonal_covariance,
    polar_to_cartesian,
    polar_to_cartesian_covariance,
)
from errxfer.services.core.reference import Reference
from errxfer.services.experiment.montecarlo import sweep, with_rho
from errxfer.services.simulator.scenario import simulate


def run_by_run(scenario: Scenario, runs: int, seed: int) -> None:
    """The baseline: each run alone, batch shape (), filterpy's own KalmanFilter per track."""
    rng = np.random.default_rng(seed)
    m = simulate(scenario, runs, rng)
    cfg, model = transfer_config(scenario), cv_model(scenario)
    sigma = np.array([scenario.noise.sigma_range_m, scenario.noise.sigma_bearing_rad])
    for r in range(runs):
        state = initial_state(cfg)
        tracks: dict[str, tracking.CvTrack] = {}
        for k in range(scenario.steps):
            ref = Reference(
                z=m.z[r, k, 0], sigma=sigma, gps_m=m.gps_xy[r, k, 0], gps_sigma_m=np.asarray(1.0)
            )
            z = m.z[r, k, 1:]
            state, corr = step(state, Scan(t_s=float(k), z=z, sigma=sigma[None]), ref, cfg)
            for name, (zz, cov) in {
                "raw": (z, diagonal_covariance(np.square(sigma[None]))),
                "cor": (corr.z, diagonal_covariance(corr.variance)),
            }.items():
                xy = polar_to_cartesian(zz[0, 0], zz[0, 1])
                rxy = polar_to_cartesian_covariance(zz[0, 0], zz[0, 1], cov[0])
                if k == 0:
                    tracks[name] = tracking.CvTrack(model, xy, rxy, 0.0)
                else:
                    tracks[name].predict_to(float(k))
                    tracks[name].update(xy, rxy)


def median_time(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    scenario = Scenario()
    runs, base_runs = 200, 10
    vec = median_time(lambda: sweep(scenario, PAPER_RHOS, runs, 0), 5)

    def baseline() -> None:
        for r in PAPER_RHOS:
            run_by_run(with_rho(scenario, r), base_runs, 0)

    base = median_time(baseline, 3)
    vec_rate = runs * len(PAPER_RHOS) / vec
    base_rate = base_runs * len(PAPER_RHOS) / base
    print("errxfer experiment benchmark (200 scans per run, 4 rho)")
    print(
        f"  vectorised Monte-Carlo: {vec_rate:6.0f} runs/s (median of 5 sweeps of 200: {vec:.2f} s)"
    )
    print(f"  run by run (baseline) : {base_rate:6.0f} runs/s (median of 3 sweeps of {base_runs})")
    print(f"  ratio                 : {vec_rate / base_rate:6.1f} x")
    walls = []
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "errxfer", "experiment"], check=True, capture_output=True
        )
        walls.append(time.perf_counter() - t)
    wall = statistics.median(walls)
    print(f"  `errxfer experiment` with its defaults, wall time with start-up: median {wall:.2f} s")


if __name__ == "__main__":
    main()
