"""The wall clock stepped while plots flow (NTP stepping it, an operator setting it, a VM
resumed): the correction's time-outs and intervals run on the service's clock
(`services.bus.clock`: the wall clock's time without its steps), so a step holds nothing for the
step's length. Here the process's wall clock (`time.time`) steps back an hour mid-stream, over
real zenoh: a scan that waits for its reference still times out `max_wait_s` later, the
Rejections of a key whose burst is spent come again once their window ends, and the snapshot is
still written every `snapshot_interval_s`; the times the service puts on its messages are the
wall clock's."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from errxfer.schemas.keys import Keys
from errxfer.schemas.messages import CorrectedPlot, RadarPlot
from errxfer.services.bus.node import REJECTION_BURST, Node
from errxfer.services.bus.settings import BusSettings
from errxfer.services.correction import snapshot
from errxfer.services.correction.service import CorrectionService
from errxfer.services.correction.settings import CorrectionSettings

from .conftest import running

KEYS = Keys()
STEP_S = -3600.0  # the wall clock's step: an hour back
WAIT_S = 10.0  # what a test waits for what is due in a second at most


def step_wall_clock(monkeypatch: pytest.MonkeyPatch, step_s: float) -> None:
    """From now on the process's wall clock reads `step_s` off (its monotonic clock does not)."""
    real: Callable[[], float] = time.time
    monkeypatch.setattr(time, "time", lambda: real() + step_s)


def plot(scan: int, plot_id: int) -> RadarPlot:
    """A plot of no reference (no target): it waits for its scan's reference plot."""
    return RadarPlot(
        sensor_id="R1",
        scan=scan,
        plot_id=plot_id,
        t_s=100.0 + scan,
        range_m=30_000.0,
        bearing_rad=0.5,
        sigma_range_m=100.0,
        sigma_bearing_rad=0.001,
    )


def settings(**kw: object) -> CorrectionSettings:
    return CorrectionSettings(references=["T1"], max_clock_skew_s=None, **kw)  # type: ignore[arg-type]


def test_a_scan_waiting_for_its_reference_times_out_after_a_step_back(
    client: BusSettings, observe, monkeypatch: pytest.MonkeyPatch
) -> None:
    service = CorrectionService(settings(max_wait_s=0.3), client)
    watch = observe(KEYS.corrected("**"))
    with running(service), Node(client, "feed") as feed:
        feed.publish(KEYS.radar("R1"), plot(0, 0))
        assert service.wait_until(lambda: service.processed >= 1, WAIT_S)
        step_wall_clock(monkeypatch, STEP_S)
        # (read from the wall clock, the scan opened an hour after every tick's time)
        assert watch.wait_for(lambda s: len(s) >= 1, WAIT_S), "the scan waits for the step"
        state = service.bias_states()[KEYS.state("R1")]
    (out,) = watch.messages(KEYS.corrected(""), KEYS)
    assert isinstance(out, CorrectedPlot) and (out.scan, out.plot_id) == (0, 0)
    # the times on messages are the wall clock's, as it reads now (stepped)
    assert state.last_plot_recv_s is not None
    assert abs(state.last_plot_recv_s - time.time()) < 60.0


def test_rejections_of_a_spent_burst_come_again_after_a_step_back(
    client: BusSettings, observe, monkeypatch: pytest.MonkeyPatch
) -> None:
    service = CorrectionService(settings(), client)
    watch = observe(KEYS.rejected("**"))
    with running(service), Node(client, "feed") as feed:
        for _ in range(REJECTION_BURST):
            feed.publish_raw(KEYS.radar("R1"), b"{junk", "application/json")
        assert watch.wait_for(lambda s: len(s) >= REJECTION_BURST, WAIT_S)
        step_wall_clock(monkeypatch, STEP_S)
        feed.publish_raw(KEYS.radar("R1"), b"{junk", "application/json")
        # (read from the wall clock, the window of the burst ends an hour later, and the
        # flush that would announce what it held back waits as long)
        assert watch.wait_for(lambda s: len(s) > REJECTION_BURST, WAIT_S), "refused unsaid"


def test_the_snapshot_is_written_on_after_a_step_back(
    client: BusSettings, tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    service = CorrectionService(settings(state_dir=tmp_path, snapshot_interval_s=0.2), client)
    path = snapshot.path_for(tmp_path, None)
    with running(service), Node(client, "feed") as feed:
        feed.publish(KEYS.radar("R1"), plot(0, 0))
        assert service.wait_until(lambda: service.processed >= 1 and path.exists(), WAIT_S)
        step_wall_clock(monkeypatch, STEP_S)
        path.unlink()
        assert service.wait_until(path.exists, WAIT_S), "no snapshot for the step's length"
