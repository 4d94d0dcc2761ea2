"""A feed that declares a sigma far from its real noise, within the contract's bounds: the radar
says σ_r = 2 m where its noise is 20 m, or 200 m; its bearing 0.02 mrad where it is 0.2. The
service cannot tell it from the plots one at a time; a reference's errors, sample after sample,
tell it (`quality.scatter_scale`), and the service says it: a warning, a counter, the reason in
the sensor's state, and a refusal's reason naming it instead of a GPS jump. Before, nothing
said it: under-declared, the trust gate refused the reference's samples as "GPS jump?" and held
it out; over-declared, all went through, the published covariances ten times too wide."""

from __future__ import annotations

import contextlib

import pytest

from errxfer.schemas import GpsFix, RadarPlot
from errxfer.schemas.codec import Refused
from errxfer.services.correction.engine import CorrectionEngine
from errxfer.services.correction.finding import SCATTER_WINDOW
from errxfer.services.correction.settings import CorrectionSettings
from errxfer.services.simulator.feed import feed
from tests.offline import take
from tests.unit.test_trajectories import _clock


def _declared(
    range_factor: float, bearing_factor: float, seed: int = 3, kind: str = "cumulative"
) -> tuple[CorrectionEngine, float | None, set[str]]:
    """A reference passing 20 km from the radar (σ_r 20 m, σ_θ 0.2 mrad), 145 one-second scans,
    its plots declaring their sigmas times the factors; the engine after them, the time of the
    first scan whose reference's scatter was said (None: never), and every reason the state
    gave for not using the reference."""
    scenario = _clock(kind, offset_s=0.0)
    engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
    said: float | None = None
    reasons: set[str] = set()
    for m in feed(scenario, seed=seed):
        if isinstance(m, RadarPlot):
            m = m.model_copy(
                update={
                    "sigma_range_m": m.sigma_range_m * range_factor,
                    "sigma_bearing_rad": m.sigma_bearing_rad * bearing_factor,
                }
            )
        if not isinstance(m, RadarPlot | GpsFix):
            continue
        with contextlib.suppress(Refused):
            take(engine, m, now=m.t_s)
        rec = engine.sensors.get("R1")
        if said is None and rec is not None and rec.noise:
            said = m.t_s
        if rec is not None and "T1" in rec.dropped:
            reasons.add(rec.dropped["T1"])
    engine.on_tick(now=1e9)
    return engine, said, reasons


@pytest.mark.parametrize(
    ("range_factor", "bearing_factor", "side", "channel"),
    [(0.1, 1.0, "above", "range"), (10.0, 1.0, "below", "range"), (1.0, 0.1, "above", "bearing")],
)
def test_a_declared_sigma_ten_times_off_is_said_within_the_window(
    range_factor, bearing_factor, side, channel, caplog
):
    """Said once (a warning, `reference_noise_{side}_declared`) by the scan that fills the
    window (21 differences by scan t = 22 s, closed at the next message), and kept in the
    state's `noise` with the factor (√ŝ, 10 or 0.1, to the median's scatter)."""
    with caplog.at_level("WARNING", logger="errxfer.services.correction.finding"):
        engine, said, _ = _declared(range_factor, bearing_factor)
    assert said is not None and said < SCATTER_WINDOW + 2.0
    state = engine.bias_state("R1")
    assert state.counters[f"reference_noise_{side}_declared"] == 1
    other = "below" if side == "above" else "above"
    assert f"reference_noise_{other}_declared" not in state.counters
    reason = state.noise["T1"]
    factor = float(reason.split(f"{channel} ")[1].split(" ")[0])
    want = 1 / range_factor if channel == "range" else 1 / bearing_factor
    assert want / 2 < factor < want * 2
    assert f"too {'small' if side == 'above' else 'large'}" in reason
    warned = [r for r in caplog.records if "reference T1: its errors scatter" in r.getMessage()]
    assert len(warned) == 1


def test_an_under_declared_reference_refused_is_said_to_be_its_noise_not_a_jump():
    """σ_r declared 2 m on a 20 m radar: the trust gate refuses its samples (each is ~10 σ off
    the level), and holds it out; the reason names the declared noise, not a GPS jump."""
    engine, _, reasons = _declared(0.1, 1.0)
    assert engine.bias_state("R1").counters["reference_held_out"] == 1
    held = [r for r in reasons if "in a row since" in r]
    assert held and all("its declared noise?" in r and "GPS jump" not in r for r in held)
    assert all("times their declared sigmas" in r for r in held)


@pytest.mark.parametrize("seed", [3, 4, 5])
@pytest.mark.parametrize("kind", ["cumulative", "bias_model"])
def test_sigmas_declared_right_are_never_said(seed, kind):
    """The same pass, the sigmas declared as they are: nothing said over its 145 scans."""
    engine, said, _ = _declared(1.0, 1.0, seed=seed, kind=kind)
    assert said is None
    assert not [c for c in engine.bias_state("R1").counters if c.startswith("reference_noise")]


def test_a_spoofer_who_adds_noise_is_said_and_does_not_widen_the_gate():
    """T1's GPS given 60 m of extra noise from t = 40 s (three times the radar's σ_r), then
    stepped 300 m from t = 80 s: the noise is said (`reference_noise_above_declared`), and the
    step is refused as it is without the noise before it, every sample after it: the scatter
    only says, the gate stays the declared one. (A guard of the decision, not of a fault.)"""
    import numpy as np

    scenario = _clock("cumulative", offset_s=0.0, steps=160)
    rng = np.random.default_rng(7)

    def spoofed(noisy: bool) -> list[RadarPlot | GpsFix]:
        out: list[RadarPlot | GpsFix] = []
        for m in feed(scenario, seed=3):
            if isinstance(m, GpsFix) and m.t_s >= 40:
                x = (m.x_m or 0.0) + (300.0 if m.t_s >= 80 else 0.0)
                y = m.y_m or 0.0
                if noisy:
                    x, y = x + 60.0 * rng.standard_normal(), y + 60.0 * rng.standard_normal()
                m = m.model_copy(update={"x_m": x, "y_m": y})
            if isinstance(m, RadarPlot | GpsFix):
                out.append(m)
        return out

    for noisy in (True, False):
        engine = CorrectionEngine(CorrectionSettings.from_scenario(scenario).engine_config())
        used_after = 0
        for m in spoofed(noisy):
            out = []
            with contextlib.suppress(Refused):
                out = take(engine, m, now=m.t_s)
            used_after += sum(1 for p in out if p.t_s >= 81.0 and p.status == "corrected")
        counters = engine.bias_state("R1").counters
        assert used_after == 0
        assert ("reference_noise_above_declared" in counters) is noisy
