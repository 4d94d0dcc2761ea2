"""The service's clock: the wall clock's time, without its steps.

Every interval a service measures is a difference of two readings of this clock: a scan's
time-out (`max_wait_s`), a sensor's silence (`stale_after_s`), a GPS fix's age, a clock epoch's
confirmation, the inbox's virtual clock, the windows of its rate limits, its flush, Quality and
snapshot intervals, a plot's latency. It reads the monotonic clock offset by the wall clock's
lead over it when the process starts: so it runs at the wall clock's rate (NTP's slewing of the
rate reaches both), a reading is comparable with another process's wall-clock time and with a
snapshot's written before a restart, and a step of the wall clock (NTP stepping it, an operator
setting it, a VM resumed) does not reach it. Read from the wall clock, a step back of an hour
would hold every time-out and interval for that hour (scans waiting, Losses unannounced,
Rejections rate-limited, no snapshot, every established key of the inbox scheduled after every
new one), and a step forward would time everything out at once.

`wall(t)` is the wall clock's time at reading `t`: for what compares the service's time with
another clock (a sample's own `t_s`: the clock-skew check) and for the times the service puts
on its messages. After a step it differs from `t` by the step (until the process restarts).
"""

from __future__ import annotations

import time

_OFFSET = time.time() - time.monotonic()  # the wall clock's lead at start-up, s


def now() -> float:
    """The service's time, s (Unix time at start-up, then monotonic)."""
    return time.monotonic() + _OFFSET


def wall(t: float) -> float:
    """The wall-clock time, s, of the service's time `t` (the wall clock as it reads now)."""
    return t + (time.time() - now())
