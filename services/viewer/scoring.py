"""Running position RMSE of every estimate of every target, without IO.

Each estimate (a raw plot, a corrected plot, a raw or corrected track) of a labelled target at
time t is scored against the target's truth at t when truth is on the bus, otherwise against its
GPS (for a reference target), both interpolated to t. An estimate that arrives before the truth
that covers its time waits in a bounded queue. RMSE = √(Σ‖x̂ - x‖² / n) per (target, estimator).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from errxfer.services.core.metrics import ESTIMATORS
from errxfer.services.core.registration import Fix, GpsHistory, Verdict

K = TypeVar("K")
V = TypeVar("V")


class Recent(OrderedDict[K, V]):
    """A table of at most `limit` keys, for what the viewer keeps per target, track or sensor:
    a key written becomes the newest, and a new key past the limit pushes the one written
    longest ago out, so that made-up labels (each a target, a track) push each other out and
    never grow the viewer; a real one, seen all the time, stays."""

    def __init__(self, limit: int) -> None:
        if limit < 1:
            raise ValueError(f"a table needs room for one key at least, got {limit}")
        super().__init__()
        self.limit = limit

    def __setitem__(self, key: K, value: V) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        if len(self) > self.limit:
            self.popitem(last=False)

    def touch(self, key: K, make: Callable[[], V]) -> V:
        """The key's value, made the newest; one of `make` added for a key not there."""
        value = self.pop(key) if key in self else make()
        self[key] = value
        return value


@dataclass
class Sum:
    n: int = 0
    sse: float = 0.0
    t_s: float = float("-inf")  # the latest scored estimate's time


class Scoreboard:
    def __init__(
        self,
        history: int = 2000,
        max_age_s: float = 5.0,
        pending: int = 10_000,
        targets: int = 10_000,
    ) -> None:
        """`targets`: the targets whose truth and GPS are kept, and the (target, estimator)
        sums, each the most recently seen (`Recent`)."""
        self.history = history
        self.max_age_s = max_age_s
        self.truth: Recent[str, GpsHistory] = Recent(targets)
        self.gps: Recent[str, GpsHistory] = Recent(targets)
        self.sums: Recent[tuple[str, str], Sum] = Recent(targets * len(ESTIMATORS))
        self._pending: deque[tuple[str, str, float, np.ndarray]] = deque(maxlen=pending)
        self.changed: set[tuple[str, str]] = set()

    def add_truth(self, target_id: str, t_s: float, x_m: float, y_m: float) -> None:
        self.truth.touch(target_id, self._history).add(Fix(t_s, x_m, y_m, 0.0))
        self._retry()

    def add_gps(self, target_id: str, t_s: float, x_m: float, y_m: float, sigma_m: float) -> None:
        self.gps.touch(target_id, self._history).add(Fix(t_s, x_m, y_m, sigma_m))
        self._retry()

    def _history(self) -> GpsHistory:
        return GpsHistory(self.history)

    def score(self, target_id: str, estimator: str, t_s: float, xy_m: np.ndarray) -> None:
        if not self._try(target_id, estimator, t_s, xy_m):
            self._pending.append((target_id, estimator, t_s, xy_m))

    def rmse(self, target_id: str, estimator: str) -> float | None:
        s = self.sums.get((target_id, estimator))
        return None if s is None or s.n == 0 else float(np.sqrt(s.sse / s.n))

    def table(self) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        for (target, est), s in sorted(self.sums.items()):
            out.setdefault(target, {})[est] = float(np.sqrt(s.sse / s.n))
        return out

    def pooled(self, targets: set[str]) -> dict[str, float | None]:
        """RMSE per estimator pooled over the given targets."""
        out: dict[str, float | None] = {}
        for est in ESTIMATORS:
            parts = [s for (t, e), s in self.sums.items() if e == est and t in targets]
            n = sum(s.n for s in parts)
            out[est] = float(np.sqrt(sum(s.sse for s in parts) / n)) if n else None
        return out

    def count(self, target_id: str, estimator: str) -> int:
        s = self.sums.get((target_id, estimator))
        return 0 if s is None else s.n

    def _try(self, target_id: str, estimator: str, t_s: float, xy_m: np.ndarray) -> bool:
        """Score now if the reference position at t is known; False to wait (or never: dropped)."""
        history = self.truth.get(target_id) or self.gps.get(target_id)
        if history is None:
            return False
        reg = history.at(t_s, self.max_age_s)
        if reg.verdict is Verdict.WAIT:
            return False
        if reg.verdict is Verdict.OK and reg.xy_m is not None:
            s = self.sums.touch((target_id, estimator), Sum)
            s.n += 1
            s.sse += float(np.sum((np.asarray(xy_m) - reg.xy_m) ** 2))
            s.t_s = max(s.t_s, t_s)
            self.changed.add((target_id, estimator))
        return True

    def _retry(self) -> None:
        waiting = list(self._pending)
        self._pending.clear()
        for item in waiting:
            if not self._try(*item):
                self._pending.append(item)
