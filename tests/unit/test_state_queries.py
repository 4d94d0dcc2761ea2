"""A flood of `state/` queries (any reader may ask, under the shipped access control) against a
correction of a thousand sensors: the answer is made again only once it is older than
`STATE_REUSE` times what making it took, so that the queries hold the engine's lock (which
the service loop needs for every batch) a tenth of the time at most. Before, each query made
every sensor's state afresh under the lock, 25 ms each for 1,000 sensors: 40 queries a second
held the loop up all the time. A change still shows within that age."""

from __future__ import annotations

import time

from errxfer.schemas.messages import RadarPlot
from errxfer.services.bus import clock
from tests.unit.test_fuzz import attacked_service

QUERIES = 40


def plot(sensor: str) -> RadarPlot:
    return RadarPlot(
        sensor_id=sensor,
        scan=0,
        plot_id=0,
        t_s=1.0,
        range_m=30_000.0,
        bearing_rad=0.5,
        sigma_range_m=100.0,
        sigma_bearing_rad=0.001,
    )


def test_a_flood_of_state_queries_makes_the_states_once_per_their_age() -> None:
    svc, _ = attacked_service()
    for i in range(1000):
        svc.engine.take_plot(plot(f"R{i}"), 1.0)
    start = time.process_time()
    one = svc.bias_states()
    made_s = time.process_time() - start
    assert len(one) == 1000
    start = time.process_time()
    for _ in range(QUERIES):
        svc.bias_states()
    flood_s = time.process_time() - start
    # each query making the states again costs QUERIES * made_s (before: 40 x 25 ms)
    assert flood_s < QUERIES * made_s / 4, f"{flood_s:.3f} s for {QUERIES} queries"


def test_a_change_is_answered_once_the_answer_is_as_old_as_its_reuse() -> None:
    """With one sensor, making the answer takes about a millisecond: a change is answered
    within ms (the loop polls the clock for a second at most)."""
    svc, _ = attacked_service()
    svc.engine.take_plot(plot("R1"), 1.0)
    assert list(svc.bias_states()) == ["errxfer/state/R1"]
    svc.engine.take_plot(plot("R2"), 1.0)
    deadline = clock.now() + 1.0
    while "errxfer/state/R2" not in svc.bias_states():
        assert clock.now() < deadline, "a change is not answered"
