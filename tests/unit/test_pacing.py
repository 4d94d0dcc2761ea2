"""The one pace of `errxfer simulate` and `errxfer replay`: items at their own times / speed."""

from __future__ import annotations

import threading
import time

from errxfer.services.bus.lifecycle import paced


def test_items_come_at_their_times_over_the_speed_and_stop_ends_them():
    times = [10.0, 10.2, 10.4, 10.6]  # the first item's time is the start, whatever it is
    stop = threading.Event()
    start = time.monotonic()
    seen = [(t, time.monotonic() - start) for t in paced(times, lambda t: t, 4.0, stop)]
    assert [t for t, _ in seen] == times
    for t, wall in seen:
        assert wall >= (t - 10.0) / 4.0 - 1e-3  # never early
    assert seen[-1][1] < 0.15 + 0.5  # 0.6 s of data at 4x: 0.15 s, with room for a busy machine

    def stopped() -> list[float]:
        out = []
        for t in paced(times, lambda t: t, 4.0, stop):
            out.append(t)
            if t == 10.2:
                stop.set()
        return out

    assert stopped() == [10.0, 10.2]
    assert list(paced(times, lambda t: t, None, stop)) == []  # stopped: not one more
    assert list(paced(times, lambda t: t, None, threading.Event())) == times  # None: at once


def test_a_time_further_than_the_platform_can_wait_is_waited_for_until_stopped():
    """Two items 10¹² s apart at speed 1 (a recording with a time gone wrong): the second waits
    (until stopped, here from another thread), never an OverflowError out of the replay."""
    stop = threading.Event()
    timer = threading.Timer(0.05, stop.set)
    timer.start()
    assert list(paced([0.0, 1e12], lambda t: t, 1.0, stop)) == [0.0]
    timer.join()
