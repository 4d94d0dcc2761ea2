"""The correction's wire columns: what the engine made is refused exactly as the row model would
refuse it, with its reason, though only what the engine computed is checked."""

from typing import get_args

import numpy as np
import pytest
from pydantic import ValidationError

from errxfer.schemas import CorrectedPlot, RadarPlot
from errxfer.schemas.columns import RadarScanColumns, of_rows
from errxfer.schemas.messages import PlotStatus
from errxfer.services.core.correction import Correction, Status
from errxfer.services.correction.wire import corrected, plot_arrays

ROWS = [
    RadarPlot(
        sensor_id="R1",
        scan=0,
        plot_id=i,
        t_s=5.0,
        target_id=f"T{i}",
        range_m=30_000.0 + i,
        bearing_rad=0.5,
        sigma_range_m=10.0,
        sigma_bearing_rad=0.001,
    )
    for i in range(3)
]


def _correction(**bad: tuple[int, int, float]) -> tuple[Correction, float]:
    """A good correction of ROWS with bad[name] = (row, channel, value) put in."""
    arrays = {
        "z": np.array([[30_000.0, 0.5], [31_000.0, 0.6], [32_000.0, -0.6]]),
        "variance": np.ones((3, 2)),
        "systematic": np.full((3, 2), 0.1),
        "random": np.full((3, 2), 0.01),
        "rho": np.array([[0.9, 0.8], [np.nan, np.nan], [0.0, 1.0]]),
    }
    tau = 0.0
    for name, (row, channel, value) in bad.items():
        if name == "tau":
            tau = value
        else:
            arrays[name][row, channel] = value
    corr = Correction(status=Status.CORRECTED, reason=None, time_offset_s=tau, **arrays)
    return corr, tau


def _within(value: float, low: float, high: float) -> float:
    """A finite corrected range kept in CorrectedPlot's [0, 1e8] m (a bad number left as is)."""
    return min(max(value, low), high) if np.isfinite(value) else value


def _row_model_refuses(corr: Correction, tau: float) -> bool:
    """Whether some plot fails the row model, each validated alone (the independent check)."""
    for i, plot in enumerate(ROWS):
        cov = np.diag(corr.variance[i])
        rho = [None if np.isnan(r) else float(r) for r in corr.rho[i]]
        try:
            CorrectedPlot(
                sensor_id="R1",
                scan=0,
                plot_id=plot.plot_id,
                t_s=plot.t_s - tau,
                target_id=plot.target_id,
                range_m=_within(float(corr.z[i, 0]), 0.0, 1e8),
                bearing_rad=float(corr.z[i, 1]),
                covariance=tuple(map(tuple, cov.tolist())),
                systematic_range_m=float(corr.systematic[i, 0]),
                systematic_bearing_rad=float(corr.systematic[i, 1]),
                systematic_time_s=tau,
                random_range_m=float(corr.random[i, 0]),
                random_bearing_rad=float(corr.random[i, 1]),
                rho_range=rho[0],
                rho_bearing=rho[1],
                reference_target_id="T0",
                status="corrected",
            )
        except ValidationError:
            return True
    return False


CASES = [
    {},
    {"z": (1, 0, np.nan)},
    {"z": (2, 0, np.inf)},
    {"z": (0, 0, -5.0)},  # a negative range is clipped to 0: fine
    {"z": (0, 0, 2e8)},  # clipped to the field's maximum, 1e8: fine
    {"z": (1, 1, np.pi)},
    {"z": (1, 1, -np.pi)},
    {"z": (2, 1, 4.0)},
    {"variance": (1, 1, np.nan)},
    {"systematic": (0, 0, np.inf)},
    {"random": (2, 1, -np.inf)},
    {"rho": (0, 0, 1.5)},
    {"rho": (2, 1, -0.25)},
    {"rho": (1, 0, 0.5)},
    {"tau": (0, 0, 6.0)},  # the stamp before 0
    {"tau": (0, 0, np.nan)},
    {"tau": (0, 0, 2.0)},
]


@pytest.mark.parametrize("bad", CASES, ids=[str(c) for c in CASES])
def test_corrected_refuses_exactly_what_the_row_model_refuses(bad):
    corr, tau = _correction(**bad)
    plots = of_rows(RadarScanColumns, "R1", 0, ROWS)
    if not _row_model_refuses(corr, tau):
        out = corrected(plots, corr, ["T0"])
        assert not out.refused
        assert out.data["plot_id"].tolist() == [0, 1, 2]
        return
    with pytest.raises(ValueError, match=r"corrected plot \d: (not_finite|out_of_range): "):
        corrected(plots, corr, ["T0"])


def test_a_reason_longer_than_the_row_model_allows_is_refused():
    corr, _ = _correction()
    corr = Correction(
        corr.z, corr.variance, corr.systematic, corr.random, corr.rho, Status.BIAS_ONLY, "x" * 501
    )
    with pytest.raises(ValueError, match="corrected plot 0: out_of_range: reason"):
        corrected(of_rows(RadarScanColumns, "R1", 0, ROWS), corr, ["T0"])


def test_plot_arrays_of_plots_and_of_their_columns_agree():
    z, sigma = plot_arrays(ROWS, 2)
    zc, sigmac = plot_arrays(of_rows(RadarScanColumns, "R1", 0, ROWS), 2)
    assert np.array_equal(z, zc) and np.array_equal(sigma, sigmac)
    assert z.tolist() == [[p.range_m, p.bearing_rad] for p in ROWS]


def test_each_row_names_its_nearest_reference_and_the_columns_are_the_corrections():
    corr, _ = _correction()
    plots = of_rows(RadarScanColumns, "R1", 0, ROWS)
    out = corrected(plots, corr, ("T0", "T2"), np.array([1, 0, 1]))
    assert out.data["reference_target_id"].tolist() == ["T2", "T0", "T2"]
    assert corrected(plots, corr, ("T0",)).data["reference_target_id"].tolist() == ["T0"] * 3
    d = out.data
    assert d["range_m"].tolist() == corr.z[:, 0].tolist()
    assert d["bearing_rad"].tolist() == corr.z[:, 1].tolist()
    assert d["covariance"].tolist() == [np.diag(v).ravel().tolist() for v in corr.variance]
    assert d["systematic_bearing_rad"].tolist() == corr.systematic[:, 1].tolist()
    assert d["random_range_m"].tolist() == corr.random[:, 0].tolist()
    assert np.array_equal(d["rho_range"], corr.rho[:, 0], equal_nan=True)
    assert d["t_s"].tolist() == [5.0] * 3 and d["systematic_time_s"].tolist() == [0.0] * 3
    assert [row["rho_range"] for row in out.rows()] == [0.9, None, 0.0]


def test_the_columns_not_judged_again_cannot_break_the_row_model():
    """`corrected` skips the checks of plot_id, target_id (the checked plots' own columns, as
    they are) and status (a `Status`, each a `PlotStatus`); the reference ids are judged."""
    assert {s.value for s in Status} == set(get_args(PlotStatus))
    corr, _ = _correction()
    plots = of_rows(RadarScanColumns, "R1", 0, ROWS)
    out = corrected(plots, corr, ("T0",))
    assert out.data["plot_id"] is plots.data["plot_id"]
    assert out.data["target_id"] is plots.data["target_id"]
    with pytest.raises(ValueError, match="corrected plot 0: bad_identifier: reference_target_id"):
        corrected(plots, corr, ("not an id!",))
