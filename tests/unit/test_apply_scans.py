"""Several queued scans of one sensor corrected together (`apply_scans`, issue #16) give the
numbers of `apply`, one scan at a time: the scans are calibrated in order, and every plot is
corrected with its own scan's calibration."""

import numpy as np
import pytest

from errxfer.services.core.biasmodel import BiasModel, Parameter
from errxfer.services.core.calibration import (
    CumulativeMean,
    ExponentialForgetting,
    RandomWalkKalman,
    SlidingWindowMean,
)
from errxfer.services.core.correction import (
    Correction,
    Status,
    TransferConfig,
    apply,
    apply_scans,
    calibrate,
    initial_state,
)
from errxfer.services.core.geometry import cartesian_to_polar
from errxfer.services.core.reference import Reference, stack_references
from errxfer.services.core.transfer import CorrelationModel, Gain

CALIBRATORS = [
    CumulativeMean(),
    ExponentialForgetting(0.9),
    SlidingWindowMean(3),
    RandomWalkKalman(),
    BiasModel(parameters=(*BiasModel().parameters, Parameter.RANGE_GAIN, Parameter.TIME_OFFSET)),
]
BIAS = np.array([120.0, 0.003, 0.002])
SIGMA = np.array([100.0, 0.001, 0.0015])


def references(rng, k, m, n, rates):
    refs = []
    for i in range(m):
        p = np.array([20_000.0 + 4_000 * i - 150 * k, 30_000.0 + 6_000 * i, 2_000.0])[: max(n, 2)]
        p = p[:n] + rng.normal(0, 30, n)
        z = cartesian_to_polar(p) + BIAS[:n] + rng.normal(0, SIGMA[:n])
        rate = rng.normal(0, [20.0, 1e-3, 1e-3][:n]) if rates else None
        refs.append(
            Reference(z=z, sigma=SIGMA[:n], gps_m=p, gps_sigma_m=np.asarray(2.0), rate=rate)
        )
    return stack_references(refs)


def scans(cfg, rng, n, m):
    """Seven scans in order: the first without a reference (uncorrected), one later without
    (bias_only), one with a reference fewer, the others with m; each with 0 to 9 plots."""
    state = initial_state(cfg, channels=n)
    cals, plots = [], []
    for k in range(7):
        refs = None if k in (0, 3) else references(rng, k, m - (k == 5 and m > 1), n, True)
        state, sc = calibrate(state, refs, float(k), cfg)
        count = [4, 9, 0, 5, 1, 6, 3][k]
        xy = np.array([25_000.0, 35_000.0, 3_000.0])[:n] + rng.normal(0, 9_000, (count, n))
        z = cartesian_to_polar(xy) + BIAS[:n]
        sigma = SIGMA[:n] * rng.uniform(0.5, 2.0, (count, n))
        cals.append(sc)
        plots.append((z, sigma))
    return cals, plots


def same(a: Correction, b: Correction, exact: bool) -> None:
    """The same numbers: exactly, or (the kriging's solve, of one plot's right-hand side or of
    a scan's together) to 1e-12 of the plots' size per channel (z and what is subtracted from
    it) or of the value (variance, ρ)."""
    size = np.max(np.abs(b.z), axis=0) if len(b.z) else 0.0
    for name in ("z", "variance", "systematic", "random", "rho"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        if exact:
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            atol = 1e-12 * size if name in ("z", "systematic", "random") else 0.0
            close = np.abs(x - y) <= atol + 1e-12 * np.abs(y)
            assert np.all(close | (np.isnan(x) & np.isnan(y))), (name, x, y)
    assert (a.status, a.reason) == (b.status, b.reason)
    np.testing.assert_array_equal(a.time_offset_s, b.time_offset_s)
    assert (a.nearest is None) == (b.nearest is None)
    if a.nearest is not None:
        np.testing.assert_array_equal(a.nearest, b.nearest)


@pytest.mark.parametrize("m", [1, 3])
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("gain", list(Gain))
@pytest.mark.parametrize("calibrator", CALIBRATORS, ids=lambda c: c.kind)
def test_scans_stacked_give_the_numbers_of_one_scan_at_a_time(calibrator, gain, n, m):
    rng = np.random.default_rng([m, n, len(gain.value), len(calibrator.kind)])
    for cfg in (
        TransferConfig(calibrator, gain=gain, rho=(0.9, 0.7)),
        TransferConfig(
            calibrator,
            gain=gain,
            correlation=CorrelationModel.COEFFICIENT,
            rho=None,
            alpha_per_m=(2e-5, 5e-5),
            c=(0.98, 1.01),
        ),
    ):
        cals, plots = scans(cfg, rng, n, m)
        z = np.concatenate([p[0] for p in plots])
        sigma = np.concatenate([p[1] for p in plots])
        together = apply_scans(cals, z, sigma, [len(p[0]) for p in plots], cfg)
        assert [c.status for c in together] == [
            Status.UNCORRECTED,
            *[Status.CORRECTED] * 2,
            Status.BIAS_ONLY,
            *[Status.CORRECTED] * 3,
        ]
        for sc, (zk, sk), corr in zip(cals, plots, together, strict=True):
            same(corr, apply(sc, zk, sk, cfg), exact=gain is Gain.PAPER)


def test_the_plots_must_be_the_scans():
    cfg = TransferConfig(CumulativeMean())
    cals, plots = scans(cfg, np.random.default_rng(0), 2, 1)
    z = np.concatenate([p[0] for p in plots])
    with pytest.raises(ValueError, match="plots for scans of"):
        apply_scans(cals, z, z, [1] * len(cals), cfg)


@pytest.mark.parametrize("queued", [3, 16])
@pytest.mark.parametrize("scenario", ["one reference", "four references, mmse"])
def test_the_engine_settles_queued_scans_together_with_the_numbers_of_one_a_tick(scenario, queued):
    """A tick that finds several scans of a radar ready (a service under load takes all that is
    queued) corrects them as one tick per scan would: the same messages, in the scans' order
    (with the paper's gain exactly, with the kriging's to rounding)."""
    from errxfer.services.correction.engine import CorrectionEngine
    from errxfer.services.correction.settings import CorrectionSettings
    from errxfer.services.simulator.feed import feed
    from tests.unit.test_correction_engine import MULTI, SCENARIO, by_scans

    spec = SCENARIO if scenario == "one reference" else MULTI
    messages = by_scans(feed(spec, seed=3), "arrow")
    config = CorrectionSettings.from_scenario(spec).engine_config()
    one, together = CorrectionEngine(config), CorrectionEngine(config)
    alone, batched, scans = _ticked(messages, one, together, queued)
    alone += one.on_tick(1e9)
    assert scans > queued and len(alone) > 100
    assert len(batched) == len(alone)
    for got, want in zip(batched, alone, strict=True):
        a, b = got.model_dump(), want.model_dump()
        if spec is MULTI:  # the kriging's solve: one plot's right-hand side, or a scan's
            for name in ("range_m", "bearing_rad", "systematic_range_m", "random_range_m"):
                assert a.pop(name) == pytest.approx(b.pop(name), rel=0, abs=1e-9)
            cov_a, cov_b = np.array(a.pop("covariance")), np.array(b.pop("covariance"))
            np.testing.assert_allclose(cov_a, cov_b, rtol=1e-12, atol=0)
            for name in ("systematic_bearing_rad", "random_bearing_rad"):
                assert a.pop(name) == pytest.approx(b.pop(name), rel=0, abs=1e-12)
        assert a == b
    assert together.bias_state("R1") == one.bias_state("R1")


def test_a_scan_that_raises_among_queued_scans_is_contained_at_once_and_the_others_go_out(
    monkeypatch,
):
    """Scan 20's columns raise (a stand-in for a bug no check foresaw) in a tick that settles 16
    scans: it is contained there (counted, its plots rejected, as its re-correction raises too),
    the other scans of its tick go out from the one computation of them all, with the messages of
    one tick per scan, and no scan is corrected twice."""
    from errxfer.services.correction import engine as engine_module
    from errxfer.services.correction.engine import CorrectionEngine
    from errxfer.services.correction.settings import CorrectionSettings
    from errxfer.services.simulator.feed import feed
    from tests.unit.test_correction_engine import SCENARIO, by_scans

    class Failing(CorrectionEngine):
        @staticmethod
        def _columns(queued, batch, corr):
            if queued.scan.scan == 20:
                raise RuntimeError("a bug")
            return CorrectionEngine._columns(queued, batch, corr)

    scans_applied: list[int] = []

    def counted(scan_cals, *args):
        scans_applied.append(len(scan_cals))
        return apply_scans(scan_cals, *args)

    monkeypatch.setattr(engine_module, "apply_scans", counted)
    messages = by_scans(feed(SCENARIO, seed=3), "arrow")
    config = CorrectionSettings.from_scenario(SCENARIO).engine_config()
    one, together = Failing(config), Failing(config)

    def ticked(scans: int) -> None:
        if scans == 32:  # the tick of scans 16 to 31
            assert scans_applied == [16, 1]  # all at once, then scan 20's containment

    alone, batched, scans = _ticked(messages, one, together, 16, scans_applied.clear, ticked)
    assert scans > 32
    assert [p.model_dump() for p in batched] == [p.model_dump() for p in alone]
    assert not [p for p in batched if p.scan == 20]
    rejected = [(p.scan, p.plot_id, r.reason) for p, r in together.rejected]
    assert rejected == [(p.scan, p.plot_id, r.reason) for p, r in one.rejected]
    assert rejected
    assert {(k, reason) for k, _, reason in rejected} == {(20, "internal_error")}
    assert together.bias_state("R1").counters["internal_error"] == 1
    assert together.bias_state("R1") == one.bias_state("R1")


def _ticked(messages, one, together, queued, before_scan=None, after_tick=None):
    """The messages into two engines: `one` ticked after every scan, `together` after every
    `queued` scans (`after_tick(scans)` then) and once more at the end; `before_scan()` before
    each scan goes into `together`. Returns both engines' corrected plots and the scans fed."""
    from errxfer.schemas import GpsFix

    alone, batched, scans = [], [], 0
    for m in messages:
        if isinstance(m, GpsFix):
            one.take_gps(m, 0.0)
            together.take_gps(m, 0.0)
            continue
        assert one.take_scan(m, 0.0) == []
        alone += one.on_tick(0.0)
        if before_scan is not None:
            before_scan()
        assert together.take_scan(m, 0.0) == []
        scans += 1
        if scans % queued == 0:
            batched += together.on_tick(0.0)
            if after_tick is not None:
                after_tick(scans)
    batched += together.on_tick(1e9)
    return alone, batched, scans
