"""Several references per sensor through a real correction service on 127.0.0.1: the stream
equals the offline core, and the quality is read from the bus (quality/{sensor}, and the state)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from errxfer.schemas import BiasState, codec
from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import Quality
from errxfer.services.bus.node import Node
from errxfer.services.cli.ops import quality_summary
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from errxfer.services.simulator.service import publish_feed
from tests.integration.conftest import TIMEOUT_S, running
from tests.offline import offline_corrections
from tests.unit.test_correction_engine import LONG, MULTI

KEYS = Keys()


def test_streamed_corrections_equal_the_offline_core_with_four_references(client, observe):
    seed = 3
    want = offline_corrections(MULTI, feed(MULTI, seed))
    watch = observe(KEYS.corrected("**"))
    correction = CorrectionService(CorrectionSettings.from_scenario(MULTI), client)
    with running(correction):
        publish_feed(MULTI, seed, client, threading.Event(), wait_for=("correction",))
        assert watch.wait_for(lambda s: len(s) >= len(want)), f"{len(watch.samples)} of {len(want)}"
    got = watch.messages(KEYS.corrected(""), KEYS)
    assert len(got) == len(want)
    assert {(p.sensor_id, p.scan, p.plot_id) for p in got} == set(want)
    for plot in got:
        z, var, status = want[(plot.sensor_id, plot.scan, plot.plot_id)]
        assert plot.status == status
        np.testing.assert_allclose([plot.range_m, plot.bearing_rad], z, rtol=0, atol=1e-9)
        np.testing.assert_allclose([plot.covariance[0][0], plot.covariance[1][1]], var, rtol=1e-9)
    # every reference plot, scan 0's too (no GPS yet: out uncorrected, as any target's)
    assert sum(p.target_id in "ABCD" for p in got) == 4 * MULTI.steps


def stream_quality(client, observe, correlation: dict) -> tuple[list[Quality], BiasState]:
    """LONG's feed through a correction service with this model; every Quality it published
    on quality/R1, and its state once the last scan is in."""
    settings = CorrectionSettings.from_scenario(
        LONG,
        correlation=correlation,
        quality_window_scans=20,
        quality_alarm_s=40.0,
        quality_interval_s=0.0,
    )
    watch = observe(KEYS.quality("R1"))
    correction = CorrectionService(settings, client)
    with running(correction), Node(client, "probe") as probe:
        publish_feed(LONG, 3, client, threading.Event(), wait_for=("correction",))
        assert watch.wait_for(
            lambda s: any(codec.decode(Quality, x.payload).t_s >= LONG.steps - 1 for x in s),
            TIMEOUT_S,
        ), "the last scan's quality did not come"
        state = codec.decode(BiasState, probe.query_now(KEYS.state("R1"))[0][1])
    return watch.messages(KEYS.quality(""), KEYS), state


def test_the_quality_on_the_bus_is_quiet_on_the_right_model_and_alarms_on_a_wrong_rho(
    client, observe
):
    right, state = stream_quality(client, observe, {"alpha_per_m": 1e-4})
    assert right and not any(q.alarm for q in right)
    assert state.quality is not None and state.quality.nees_low <= state.quality.nees
    assert state.quality.nees <= state.quality.nees_high
    assert state.references == ["A", "B", "C", "D"]
    line = quality_summary(state)  # what `errxfer state` prints on stderr
    assert line is not None and line.startswith("R1: references A, B, C, D; α 0.0001 /m")
    assert "ALARM" not in line

    wrong, state = stream_quality(client, observe, {"rho": 0.999})
    assert any(q.alarm for q in wrong)
    assert state.quality is not None and state.quality.alarm
    assert "too optimistic" in (state.quality.reason or "")
    assert f"ALARM: {state.quality.reason}" in (quality_summary(state) or "")


def test_the_viewer_logs_the_quality_under_its_key(tmp_path):
    """The demo with four references, its recording read back: quality/R1 holds the leave-one-out
    RMSE in position and the NEES with its band, from its Quality messages and its states: the
    last of them the state's last quality."""
    from errxfer.services.demo import run_demo
    from errxfer.services.viewer.service import ViewerSettings
    from tests.integration.test_viewer import read

    path = tmp_path / "multi.rrd"
    result = run_demo(MULTI, seed=3, speed=None, viewer=ViewerSettings(save=path))
    assert result.drained
    data = read(path)
    last = result.bias["R1"].quality
    assert last is not None
    logged = {
        name: data[f"quality/R1/{name}"]["Scalars:scalars"]
        for name in ("rmse_position_m", "nees/nees", "nees/nees_low", "nees/nees_high")
    }
    assert all(len(v) >= 1 for v in logged.values())
    t_last = logged["nees/nees"][-1][0]
    assert t_last == round(last.t_s * 1e9)  # the t timeline, ns
    assert logged["nees/nees"][-1][1][0] == pytest.approx(last.nees, rel=1e-12)
    assert logged["nees/nees_low"][-1][1][0] == pytest.approx(last.nees_low, rel=1e-12)
    assert logged["nees/nees_high"][-1][1][0] == pytest.approx(last.nees_high, rel=1e-12)
    assert logged["rmse_position_m"][-1][1][0] == pytest.approx(last.rmse_position_m, rel=1e-12)
