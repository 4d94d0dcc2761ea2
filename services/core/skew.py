"""The clock-skew rule: a sample's own time t_s, on a feed that stamps by the wall clock, is
taken only within S of the wall clock w of its receipt,

    |t_s - w| <= S                                         S = max_clock_skew_s

A stamp further off (1e10, a year back, a clock that jumped) is no time of this feed: taken, it
would become the latest time of whatever keeps one (a scan's, a source's epoch, the viewer's
timeline, stretched to centuries for good). Data on its own clock (a simulation, a replay of an
old recording) has no wall clock to compare with: S is None there, and the rule is off.
"""

from __future__ import annotations

from typing import overload

import numpy as np


@overload
def off_clock(t_s: float, wall_s: float, max_skew_s: float) -> bool: ...
@overload
def off_clock(t_s: np.ndarray, wall_s: float, max_skew_s: float) -> np.ndarray: ...
def off_clock(t_s: float | np.ndarray, wall_s: float, max_skew_s: float) -> bool | np.ndarray:
    """Whether |t_s - wall_s| > max_skew_s: of one time (a plain float, as a plot comes alone),
    or element-wise of a scan's."""
    if isinstance(t_s, np.ndarray):
        return np.abs(t_s - wall_s) > max_skew_s
    return abs(t_s - wall_s) > max_skew_s


def skew_detail(t_s: float, max_skew_s: float, wall_s: float) -> str:
    """Why a time is refused, for its Rejection."""
    return f"t_s {t_s} is more than {max_skew_s} s from the receive time {wall_s:.3f}"
